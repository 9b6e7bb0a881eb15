#!/usr/bin/env bash
# Training throughput, batch 32, on the CPU: the release's PyTorch Frustum PointNet
# (bench_train_vs_torch.py, 2 torch threads) and `hlcf train-localizer --device cpu` on the
# train-split frames of the shared KITTI data, in alternating rounds within this one command
# (this VM's speed drifts). Frustums/s and peak resident memory of each, and the ratio per round.
# Maintainer-only (the venv and the release tree of README.md).
#   HLCF_FP_ROUNDS (default 2), HLCF_RELEASE_SRC (default /work/hlcf-release), HLCF_MM_PYTHON
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${HLCF_MM_PYTHON:-/work/venv-mm/bin/python}
SRC=${HLCF_RELEASE_SRC:-/work/hlcf-release}
ROUNDS=${HLCF_FP_ROUNDS:-2}
DATA=${HLCF_SHARED:-$(pwd)/../shared}/data/kitti
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/cache/hlcf/target}
cargo build --release -q --workspace
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# the train-split frames that have a point cloud here
for f in "$DATA"/training/velodyne/*.bin; do
    id=$(basename "$f" .bin)
    grep -qx "$id" "$DATA/ImageSets/train.txt" && echo "$id"
done > "$tmp/train.txt"
frames=$(paste -sd, "$tmp/train.txt")
for r in $(seq "$ROUNDS"); do
    "$PY" tools/frustum_pointnet_reference/bench_train_vs_torch.py --release-src "$SRC" \
        --frames "$frames" 2>/dev/null | tail -1 > "$tmp/torch.json"
    rm -rf "$tmp/out"
    /usr/bin/time -f '%M' -o "$tmp/rss" "$CARGO_TARGET_DIR/release/hlcf" train-localizer \
        --data "$DATA" --split "$tmp/train.txt" --val-split "$tmp/train.txt" --out "$tmp/out" \
        --epochs 1 --batch 32 --no-augment --device cpu 2>/dev/null
    python3 - "$r" "$tmp/torch.json" "$tmp/out/metrics.jsonl" "$tmp/rss" <<'PY'
import json, sys
r, t, h, rss = sys.argv[1], json.load(open(sys.argv[2])), json.loads(open(sys.argv[3]).readline()), int(open(sys.argv[4]).read().split()[-1]) / 1024
print(f"round {r}: hlcf {h['frustums_per_s']:.2f} frustums/s (peak RSS {rss:.0f} MB, {h['frustums']} frustums) | "
      f"pytorch {t['frustums_per_s']:.2f} frustums/s (peak RSS {t['peak_rss_mb']:.0f} MB, torch {t['torch']}, "
      f"{t['threads']} threads) | hlcf / pytorch {h['frustums_per_s'] / t['frustums_per_s']:.2f}")
PY
done
