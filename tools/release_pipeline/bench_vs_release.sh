#!/usr/bin/env bash
# The authors' released Python pipeline (mmdet3d PointPillars + mmdet Faster R-CNN x2 + the
# release's fusion with its Frustum PointNet; bench_release_pipeline.py) against `hlcf bench`, with
# the same weights on the same frames, in alternating rounds within this one command so that both
# see the same machine; then one side-by-side markdown table (stage, release ms, hlcf ms, ratio)
# and the whole-pipeline ratio per round. Maintainer-only: needs the venv of
# ../mmdet3d_reference/README.md, the release work tree and the full-size checkpoints; builds
# nothing (HLCF_BIN must exist).
#
# Usage: tools/release_pipeline/bench_vs_release.sh [--rounds N] [--frames N] [--data ROOT]
#          [--split FILE] [--no-localizer] [--no-counts] [--out DIR]
#   --rounds N      alternating rounds, release first (default 2)
#   --frames N      timed frames per round and side, after one warm-up frame each (default 3)
#   --data ROOT     KITTI root (default data/sample: frame 000107, the only one with image_3 here)
#   --no-localizer  Detection Recovery without the Frustum PointNet on both sides (the release
#                   then skips recovery; hlcf runs its geometric baseline: not comparable)
#   --no-counts     skip the one extra `hlcf detect` + `hlcf fuse` run that prints hlcf's
#                   detection counts next to the release's (same inputs -> same work per stage?)
#   --out DIR       where the JSON of every run goes (default /work/scratch/release_pipeline/run-<time>)
# Environment: HLCF_BIN (default /var/cache/hlcf/target/release/hlcf), HLCF_MM_PYTHON
# (/work/venv-mm/bin/python), HLCF_RELEASE_SRC (/work/hlcf-release), HLCF_PP_FULL (/work/pp_full),
# HLCF_FRCNN_FULL (/work/frcnn_full), HLCF_LOCALIZER
# (tests/fixtures/frustum_pointnet/release_random.pth), HLCF_BENCH_THREADS (2).
set -euo pipefail
cd "$(dirname "$0")/../.."
HLCF=${HLCF_BIN:-/var/cache/hlcf/target/release/hlcf}
PY=${HLCF_MM_PYTHON:-/work/venv-mm/bin/python}
REL=${HLCF_RELEASE_SRC:-/work/hlcf-release}
PP=${HLCF_PP_FULL:-/work/pp_full}
FR=${HLCF_FRCNN_FULL:-/work/frcnn_full}
LOC=${HLCF_LOCALIZER:-tests/fixtures/frustum_pointnet/release_random.pth}
THREADS=${HLCF_BENCH_THREADS:-2}
ROUNDS=2 FRAMES=3 DATA=data/sample SPLIT="" COUNTS=1 OUT=""
while [ $# -gt 0 ]; do
    case "$1" in
        --rounds) ROUNDS=$2; shift 2 ;;
        --frames) FRAMES=$2; shift 2 ;;
        --data) DATA=$2; shift 2 ;;
        --split) SPLIT=$2; shift 2 ;;
        --no-localizer) LOC=none; shift ;;
        --no-counts) COUNTS=0; shift ;;
        --out) OUT=$2; shift 2 ;;
        -h|--help) sed -n '2,25p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1" >&2; exit 2 ;;
    esac
done
OUT=${OUT:-/work/scratch/release_pipeline/run-$(date +%Y%m%d-%H%M%S)}
mkdir -p "$OUT"
for f in "$HLCF" "$PY" "$PP/full.pth" "$PP/full.safetensors" "$FR/full.pth" "$FR/full.safetensors"; do
    [ -e "$f" ] || { echo "missing: $f (the .safetensors: weights_convert of the .pth)" >&2; exit 1; }
done
[ "$LOC" = none ] || [ -e "$LOC" ] || { echo "missing localizer: $LOC" >&2; exit 1; }
split_args=(); [ -n "$SPLIT" ] && split_args=(--split "$SPLIT")
loc_args=(); [ "$LOC" = none ] || loc_args=(--localizer "$LOC")
export OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS

echo "# $(date -Is) $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg); $ROUNDS rounds x $FRAMES frames; JSON in $OUT" >&2
for r in $(seq "$ROUNDS"); do
    echo "# round $r: release (load $(cut -d' ' -f1 /proc/loadavg))" >&2
    "$PY" tools/release_pipeline/bench_release_pipeline.py --release-src "$REL" --data "$DATA" \
        "${split_args[@]}" --frames "$FRAMES" --threads "$THREADS" --pp-ckpt "$PP/full.pth" \
        --frcnn-ckpt "$FR/full.pth" --localizer "$LOC" --json "$OUT/release_$r.json" \
        >"$OUT/release_$r.log" 2>&1 || { tail -30 "$OUT/release_$r.log" >&2; exit 1; }
    echo "# round $r: hlcf (load $(cut -d' ' -f1 /proc/loadavg))" >&2
    "$HLCF" bench --data "$DATA" "${split_args[@]}" --lidar-weights "$PP/full.safetensors" \
        --rgb-weights "$FR/full.safetensors" "${loc_args[@]}" --device cpu --frames "$FRAMES" \
        --json "$OUT/hlcf_$r.json" >"$OUT/hlcf_$r.log" 2>&1 || { tail -30 "$OUT/hlcf_$r.log" >&2; exit 1; }
done
if [ "$COUNTS" = 1 ]; then
    # hlcf's per-stage counts on the same inputs: `hlcf detect` writes the branches' files, `hlcf
    # fuse` on them prints its statistics (the same fusion code and configuration as bench)
    rm -rf "$OUT/detect" "$OUT/fuse"
    "$HLCF" detect --data "$DATA" "${split_args[@]}" --lidar-weights "$PP/full.safetensors" \
        --rgb-weights "$FR/full.safetensors" "${loc_args[@]}" --device cpu --out "$OUT/detect" \
        --keep-branches >"$OUT/detect.log" 2>&1
    "$HLCF" fuse --data "$DATA" "${split_args[@]}" --lidar "$OUT/detect/branches/lidar" \
        --rgb-left "$OUT/detect/branches/image_2" --rgb-right "$OUT/detect/branches/image_3" \
        "${loc_args[@]}" --device cpu --out "$OUT/fuse" >"$OUT/counts.log" 2>&1
fi
python3 - "$OUT" "$ROUNDS" "$COUNTS" <<'PY'
import json, statistics, sys
from pathlib import Path
out, rounds, counts = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == '1'
rel = [json.loads((out / f'release_{r}.json').read_text()) for r in range(1, rounds + 1)]
hl = [json.loads((out / f'hlcf_{r}.json').read_text()) for r in range(1, rounds + 1)]
rows = [('io', 'I/O (calib, points, both PNGs)'), ('lidar', 'voxelization + PointPillars'),
        ('rgb_both_views', 'Faster R-CNN x2 (image_2, image_3)'), ('rgb_left', '  of which image_2'),
        ('rgb_right', '  of which image_3'), ('bbox_matching', 'Bbox Matching'),
        ('detection_recovery', 'Detection Recovery'), ('semantic_fusion', 'Semantic Fusion'),
        ('fusion_other', 'fusion: the rest')]
mean = lambda xs: sum(xs) / len(xs)
def fmt(x):
    return '-' if x is None else (f'{x:.1f}' if x < 100 else f'{x:.0f}')
def ratio(a, b):
    # hlcf's tiny stages round to 0.0 ms: then a bound against its 0.05 ms resolution
    return '-' if a is None or b is None else (f'{a / b:.2f}x' if b >= 0.05 else f'>{a / 0.05:.0f}x')
loc = rel[0].get('localizer') is not None
print(f"\n{rounds} alternating rounds, {rel[0]['frames']} timed frames each per side (warm-up excluded), "
      f"frames {', '.join(rel[0]['frame_ids'])}; {rel[0]['threads']} torch threads; hlcf on the "
      f"{hl[0]['device']}; Detection Recovery {'with the Frustum PointNet' if loc else 'OFF in the release (no localizer)'}")
print('mean ms per frame (mean of the rounds\' means); ratio = release / hlcf (above 1: hlcf is faster)\n')
print('"stand-ins": release time inside the Python/NumPy stand-ins for mmcv\'s compiled ops (not '
      'the torchvision-backed nms and roi_align); the last column is a bound for a release with '
      'mmcv\'s compiled ops, counting those as free\n')
print('| stage | release ms | of which stand-ins | hlcf ms | release / hlcf | (release - stand-ins) / hlcf |')
print('| --- | --- | --- | --- | --- | --- |')
sin = lambda r, k: r.get('python_standin_ms_per_frame', {}).get(k, 0.0)
for key, what in rows:
    a = mean([r['stages'][key]['mean_ms'] for r in rel]) if key in rel[0]['stages'] else None
    b = mean([h['stages'][key]['mean_ms'] for h in hl]) if key in hl[0]['stages'] else None
    s = mean([sin(r, key) for r in rel])
    print(f"| {what} | {fmt(a)} | {fmt(s) if s else '-'} | {fmt(b)} | {ratio(a, b)} | "
          f"{ratio(a - s, b) if s and a is not None else '-'} |")
ra = mean([1e3 / r['frames_per_s'] for r in rel]); hb = mean([1e3 / h['frames_per_s'] for h in hl])
sa = mean([sum(sin(r, k) for k in ('io', 'lidar', 'rgb_both_views', 'bbox_matching', 'detection_recovery',
                                   'semantic_fusion', 'fusion_other')) for r in rel])
print(f"| **whole pipeline** | {fmt(ra)} ({1e3 / ra:.3f} frames/s) | {fmt(sa)} | {fmt(hb)} ({1e3 / hb:.3f} frames/s) "
      f"| **{ra / hb:.2f}x** | {(ra - sa) / hb:.2f}x |")
print()
per = []
for i, (r, h) in enumerate(zip(rel, hl)):
    x, y = 1e3 / r['frames_per_s'], 1e3 / h['frames_per_s']
    per.append(x / y)
    la = r.get('load_avg', [None])[0]
    print(f'round {i + 1}: whole pipeline release {x:.0f} ms vs hlcf {y:.0f} ms per frame: {x / y:.2f}x'
          + (f' (1-min load average at the end of the release run {la:.2f})' if la is not None else ''))
print(f'whole-pipeline ratio, median over {len(per)} rounds: {statistics.median(per):.2f}x')
nested = rel[-1].get('nested_ms_per_frame', {})
if nested:
    print('\nrelease, last round: time inside nested calls (ms per frame; included in the stage above)')
    for stage, d in nested.items():
        for name, ms in d.items():
            print(f'  {stage}: {name}: {ms:.1f}')
print('\nrelease counts (last frame):', json.dumps(rel[-1].get('counts_last_frame', {})))
if counts and (out / 'counts.log').is_file():
    print('hlcf counts (hlcf detect --keep-branches, then hlcf fuse on its files):')
    for line in (out / 'counts.log').read_text().splitlines():
        if line.startswith('  ') and ('boxes' in line or 'recovery' in line):
            print(' ', line.strip())
PY
