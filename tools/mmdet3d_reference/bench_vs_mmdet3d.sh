#!/usr/bin/env bash
# One full-size PointPillars forward on frame 000107: mmdet3d 1.4.0 (the generator's saved
# /work/pp_full/full.pth, 2 torch threads) and hlcf's engines (the same weights converted by
# weights_convert), one after the other in this one command so both see the same machine.
# Maintainer-only (needs the venv of README.md). Prints both reports and the ratios.
set -euo pipefail
cd "$(dirname "$0")/../.."
FULL=${HLCF_PP_FULL:-/work/pp_full}
PY=${HLCF_MM_PYTHON:-/work/venv-mm/bin/python}
RUNS=${HLCF_PP_BENCH_RUNS:-5}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/cache/hlcf/target}
cargo run --release -q -p hlcf-weights-convert -- --model pointpillars-kitti-3class \
    "$FULL/full.pth" "$FULL/full.safetensors" >/dev/null
cargo bench -q -p hlcf-models --bench pointpillars --no-run 2>/dev/null
mm=$("$PY" tools/mmdet3d_reference/make_pointpillars_fixtures.py --time-only --runs "$RUNS" --full-out "$FULL" 2>/dev/null | tail -1)
echo "mmdet3d: $mm"
out=$(HLCF_PP_WEIGHTS="$FULL/full.safetensors" HLCF_PP_BENCH_RUNS="$RUNS" cargo bench -q -p hlcf-models --bench pointpillars 2>/dev/null)
echo "$out"
python3 - "$mm" "$out" <<'PY'
import json, re, sys
mm = json.loads(sys.argv[1])
for line in sys.argv[2].splitlines():
    m = re.match(r'(\w+)\s*:\s+([\d.]+) ms/frame.*network\+readback ([\d.]+)', line)
    if m:
        name, tot, net = m.group(1), float(m.group(2)), float(m.group(3))
        print(f"{name:5} / mmdet3d: whole frame {tot / mm['total_ms']:.2f} ({tot:.0f} vs {mm['total_ms']:.0f} ms), "
              f"network {net / mm['network_ms']:.2f} ({net:.0f} vs {mm['network_ms']:.0f} ms)")
PY
