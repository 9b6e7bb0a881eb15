#!/usr/bin/env bash
# One full-size PointPillars frame (000107): mmdet3d 1.4.0 (the generator's saved
# /work/pp_full/full.pth, 2 torch threads) against hlcf's host engine (the same weights converted
# by weights_convert), in alternating rounds within this one command, so that both see the same
# machine (this VM's speed drifts by tens of percent over minutes); then hlcf's Burn engines
# (flex, wgpu) once. Prints every report, the ratio per round and the median ratio.
# Maintainer-only (needs the venv of README.md).
#   HLCF_PP_ROUNDS (default 3), HLCF_PP_BENCH_RUNS (default 5), HLCF_PP_FULL, HLCF_MM_PYTHON,
#   HLCF_PP_HOST_ONLY=1 (skip the Burn engines)
set -euo pipefail
cd "$(dirname "$0")/../.."
FULL=${HLCF_PP_FULL:-/work/pp_full}
PY=${HLCF_MM_PYTHON:-/work/venv-mm/bin/python}
RUNS=${HLCF_PP_BENCH_RUNS:-5}
ROUNDS=${HLCF_PP_ROUNDS:-3}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/cache/hlcf/target}
# --workspace, never -p: a single package resolves other features and rebuilds the world
cargo build --release -q --workspace --bins
"$CARGO_TARGET_DIR/release/weights_convert" --model pointpillars-kitti-3class \
    "$FULL/full.pth" "$FULL/full.safetensors" >/dev/null
cargo bench -q --workspace --bench pointpillars --no-run 2>/dev/null
hlcf() {
    HLCF_PP_WEIGHTS="$FULL/full.safetensors" HLCF_PP_BENCH_RUNS="$RUNS" HLCF_PP_BENCH_ENGINES="$1" \
        cargo bench -q --workspace --bench pointpillars 2>/dev/null | grep -v '^PointPillars'
}
log=$(mktemp)
for r in $(seq "$ROUNDS"); do
    echo "mmdet3d $("$PY" tools/mmdet3d_reference/make_pointpillars_fixtures.py --time-only \
        --runs "$RUNS" --full-out "$FULL" 2>/dev/null | tail -1)" | tee -a "$log"
    hlcf host | tee -a "$log"
done
[ -n "${HLCF_PP_HOST_ONLY:-}" ] || hlcf flex,wgpu | tee -a "$log"
python3 - "$log" <<'PY'
import json, re, statistics, sys
mm, eng = [], {}
for line in open(sys.argv[1]):
    if line.startswith('mmdet3d '):
        mm.append(json.loads(line[8:]))
    m = re.match(r'(\w+)\s*:\s+([\d.]+) ms/frame.*network\+readback ([\d.]+)', line)
    if m:
        eng.setdefault(m.group(1), []).append((float(m.group(2)), float(m.group(3))))
host = eng.get('host', [])
ratios = [h[0] / m['total_ms'] for h, m in zip(host, mm)]
for i, (h, m) in enumerate(zip(host, mm)):
    print(f"round {i + 1}: host {h[0]:.0f} ms vs mmdet3d {m['total_ms']:.0f} ms whole frame "
          f"(network {h[1]:.0f} vs {m['network_ms']:.0f}): ratio {h[0] / m['total_ms']:.2f}")
if ratios:
    print(f"host / mmdet3d, median over {len(ratios)} rounds: {statistics.median(ratios):.2f}")
mmed = statistics.median(m['total_ms'] for m in mm)
for name in ('flex', 'wgpu'):
    for t, n in eng.get(name, []):
        print(f"{name} / mmdet3d (median of the rounds, {mmed:.0f} ms): {t / mmed:.2f} ({t:.0f} ms)")
PY
rm -f "$log"
