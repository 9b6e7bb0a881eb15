#!/usr/bin/env bash
# The full-size Faster R-CNN on image_2 of 000107: mmdet 3.3 (the generator's saved
# /work/frcnn_full/full.pth, 2 torch threads) against hlcf's CPU engine (the same weights through
# weights_convert), in alternating rounds within this one command so both see the same machine;
# then hlcf's Burn engines (flex, wgpu) once. mmdet's network (convs, torchvision's compiled
# RoIAlign, FCs) and its post-processing (RPN decode + NMS, RCNN decode + soft-NMS: Python
# stand-ins for mmcv's compiled nms/softnms) are timed apart, and so are ours; the ratios are
# printed for each, per round. Maintainer-only (needs the venv of ../mmdet3d_reference/README.md).
#   HLCF_FRCNN_ROUNDS (default 3), HLCF_FRCNN_BENCH_RUNS (default 3), HLCF_FRCNN_FULL, HLCF_MM_PYTHON,
#   HLCF_FRCNN_OTHER_ENGINES (default flex,wgpu)
set -euo pipefail
cd "$(dirname "$0")/../.."
FULL=${HLCF_FRCNN_FULL:-/work/frcnn_full}
PY=${HLCF_MM_PYTHON:-/work/venv-mm/bin/python}
RUNS=${HLCF_FRCNN_BENCH_RUNS:-3}
ROUNDS=${HLCF_FRCNN_ROUNDS:-3}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/cache/hlcf/target}
# --workspace: the features every other build uses (a -p build would rebuild Burn)
cargo build --release -q --workspace --bins
"$CARGO_TARGET_DIR/release/weights_convert" --model faster-rcnn-r101-fpn-kitti3class \
    "$FULL/full.pth" "$FULL/full.safetensors" >/dev/null
cargo bench -q --workspace --bench faster_rcnn --no-run 2>/dev/null
hlcf() {
    HLCF_FRCNN_WEIGHTS="$FULL/full.safetensors" HLCF_FRCNN_BENCH_RUNS="$RUNS" HLCF_FRCNN_BENCH_ENGINES="$1" \
        cargo bench -q --workspace --bench faster_rcnn 2>/dev/null
}
log=$(mktemp)
for r in $(seq "$ROUNDS"); do
    echo "mmdet $("$PY" tools/mmdet_reference/make_faster_rcnn_fixtures.py --time-only \
        --runs "$RUNS" --full-out "$FULL" 2>/dev/null | tail -1)" | tee -a "$log"
    hlcf host | tee -a "$log"
done
hlcf "${HLCF_FRCNN_OTHER_ENGINES:-flex,wgpu}" | tee -a "$log"
python3 - "$log" <<'PY'
import json, re, statistics, sys
mm, eng = [], {}
for line in open(sys.argv[1]):
    if line.startswith('mmdet '):
        d = json.loads(line[6:])
        mm.append((statistics.median(d['mmdet_network_ms']), statistics.median(d['mmdet_post_ms'])))
    m = re.match(r'(\w+)\s*:\s+([\d.]+) ms/image.*network ([\d.]+), post-processing ([\d.]+)', line)
    if m:
        eng.setdefault(m.group(1), []).append((float(m.group(3)), float(m.group(4))))
for i, ((hn, hp), (mn, mp)) in enumerate(zip(eng.get('host', []), mm)):
    print(f"round {i + 1}: network hlcf {hn:.0f} ms vs mmdet {mn:.0f} ms: mmdet/hlcf {mn / hn:.2f}x; "
          f"post-processing {hp:.0f} vs {mp:.0f} ms: {mp / hp:.2f}x; whole {mn + mp:.0f} vs {hn + hp:.0f} ms: {(mn + mp) / (hn + hp):.2f}x")
if mm:
    mn = statistics.median(m[0] for m in mm)
    for name in ('flex', 'wgpu'):
        for n, p in eng.get(name, []):
            print(f"{name}: network {n:.0f} ms, mmdet/{name} {mn / n:.2f}x (mmdet's median {mn:.0f} ms)")
PY
rm -f "$log"
