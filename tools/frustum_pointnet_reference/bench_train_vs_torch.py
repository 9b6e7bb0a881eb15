#!/usr/bin/env python3
"""Training throughput of the release's PyTorch Frustum PointNet on the CPU.

The release's own model (its mmdet3d fork imported from --release-src, as
make_frustum_pointnet_fixtures.py builds it: nothing of it is copied here),
trained with its own loss() and its config's AdamW + gradient clipping on real
frustums of the shared KITTI frames, batches of --batch frustums. Prints one
JSON line: frustums/s over the timed steps (after --warmup untimed ones), the
mean step time, and the peak resident memory of the process.
bench_train_vs_torch.sh runs this and `hlcf train-localizer` in one command.
"""

import argparse
import json
import resource
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import make_frustum_pointnet_fixtures as gen  # noqa: E402  (installs the stand-in ops)

import torch  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--release-src', required=True, type=Path)
    ap.add_argument('--data-root', type=Path, default=gen.REPO.parent / 'shared' / 'data' / 'kitti' / 'training')
    ap.add_argument('--frames', default='000000,000003,000007,000009,000142,000217',
                    help='frames to cut frustums from (default: the train-split frames of the shared data)')
    ap.add_argument('--batch', type=int, default=32)
    ap.add_argument('--steps', type=int, default=4)
    ap.add_argument('--warmup', type=int, default=1)
    ap.add_argument('--threads', type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    gen.import_release(a.release_src)
    gen.FRAMES = a.frames.split(',')
    gen.MAX_PER_FRAME = 10 ** 6
    frustums = gen.load_frustums(a.data_root)
    keys = gen.REPO.parent / 'shared' / 'reference' / 'release_frustum_pointnet_keys.tsv'
    model, cfg = gen.build_model(a.release_src, 0, keys)
    model.train()
    from mmengine.optim import build_optim_wrapper
    ow = build_optim_wrapper(model, cfg.optim_wrapper)
    clip = dict(cfg.optim_wrapper.clip_grad)
    params = [p for p in model.parameters() if p.requires_grad]
    times = []
    for s in range(a.warmup + a.steps):
        batch = [frustums[(s * a.batch + j) % len(frustums)] for j in range(a.batch)]
        inputs, samples = gen.make_samples(batch, with_gt=True)
        t0 = time.perf_counter()
        losses = model.loss(inputs, samples)
        total, _ = model.parse_losses(losses)
        ow.optimizer.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, **clip)
        ow.optimizer.step()
        if s >= a.warmup:
            times.append(time.perf_counter() - t0)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps(dict(
        engine='pytorch', torch=torch.__version__, threads=a.threads, batch=a.batch,
        frustums_available=len(frustums), steps=len(times),
        step_s=sum(times) / len(times), frustums_per_s=a.batch * len(times) / sum(times),
        peak_rss_mb=peak_kb / 1024)))


if __name__ == '__main__':
    main()
