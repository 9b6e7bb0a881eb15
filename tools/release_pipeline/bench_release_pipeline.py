#!/usr/bin/env python3
"""Per-stage timing of the authors' RELEASED Python pipeline on the CPU.

Runs the HybridLateCascadeFusion release's own `LateFusionStereoViewInferencer.predict`
(src/inference.py: mmdet3d PointPillars, mmdet Faster R-CNN on image_2 and image_3, the release's
Bbox Matching, Semantic Fusion and Detection Recovery with its Frustum PointNet) frame by frame,
with the checkpoints hlcf's `hlcf bench` uses (converted there, the .pth files here), and times
each stage with time.perf_counter by wrapping the inferencer's own methods; nothing of the
release is re-implemented or copied: it is imported from --release-src at run time.

Stages (the keys of `hlcf bench --json`):
  io                  calibration (the release's read_kitti_calibration_data + calibration_to_torch,
                      as its eval.py / demo.py), and the file loaders inside the release's test
                      pipelines: LoadPointsFromFile (velodyne_reduced .bin) and LoadImageFromFile
                      (both PNGs, read + decoded)
  lidar               lidar_branch_inference minus its loader: mmdet3d's pipeline (range filter,
                      packing), test_step (voxelization, network, decoding, rotated NMS), corners,
                      class-wise score thresholds
  rgb_left/rgb_right  rgb_branch_inference minus its loader: Resize, packing, test_step
                      (normalisation, network, RPN NMS, soft-NMS), class mapping and thresholds;
  rgb_both_views      their sum
  bbox_matching       bbox_matching()
  semantic_fusion     semantic_fusion() on the matched boxes (its second call, inside
                      detection_recovery on the recovered boxes, counts as detection_recovery,
                      as hlcf's recovery does its own label and score fusion)
  detection_recovery  detection_recovery(): epipolar pairing, frustums, the localizer (one
                      test_step per frustum, as released), verification, their fusion
  fusion_other        the rest of predict() (merge, concatenations, box format)
  whole pipeline      frames/s over the timed frames (calib + predict), warm-up excluded

Also reported (not separate stages): the time inside the Python stand-ins for mmcv's compiled
ops (tools/mmdet3d_reference/mmcv_ext_standin.py), per stage and op, and the localizer's
network time inside detection_recovery; and the per-stage detection counts of the last frame.

Adaptations (the release assumes a GPU workstation with its own files):
  - `mmcv._ext` is the stand-in (mmcv-lite has no compiled ops); mmcv's FPS wrapper is patched to
    allocate on the CPU (mmcv_ext_standin.patch_cpu_wrappers()).
  - `ultralytics` and `open3d` are not installed: inference.py imports them for the YOLO path and
    the 3D viewer only; empty stand-in modules are registered when they are missing.
  - device 'cpu' (inferencer and calibration_to_torch; demo.py hard-codes 'cuda:0').
  - the late-fusion config is the release's example_cfg.json with the detectors' config and
    checkpoint paths replaced (the release's own model configs, our random-weight checkpoints).
  - velodyne_reduced (what the release's eval.py reads) is made once, untimed, from velodyne/
    with mmdet3d's box_np_ops.remove_outside_points (what mmdet3d's KITTI converter writes).

Run by a maintainer with the venv of tools/mmdet3d_reference/README.md:
    /work/venv-mm/bin/python tools/release_pipeline/bench_release_pipeline.py --frames 5
See README.md beside this file.
"""

import argparse
import json
import os
import sys
import time
import types
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
sys.path.insert(0, str(REPO / 'tools' / 'mmdet3d_reference'))
import mmcv_ext_standin  # noqa: E402

_ext = mmcv_ext_standin.install()  # before anything imports mmcv.ops
if getattr(_ext, '__spec__', None) is None:
    # mmengine's mmcv_full_available() (called by mmdet's init_detector) asks pkgutil for the
    # module's loader, which needs a spec; a loader-less spec reads as "no full mmcv", the truth
    import importlib.machinery
    _ext.__spec__ = importlib.machinery.ModuleSpec('mmcv._ext', None)

import numpy as np  # noqa: E402
import torch  # noqa: E402


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--release-src', type=Path, default=Path('/work/hlcf-release'),
                    help='work tree of the release (holds src/inference.py and src/mmdetection3d)')
    ap.add_argument('--data', type=Path, default=REPO / 'data' / 'sample',
                    help='KITTI object root (holding training/, or training/ itself)')
    ap.add_argument('--split', type=Path, default=None,
                    help='ImageSets file of the frames to cycle through; default: every frame of calib/')
    ap.add_argument('--frames', type=int, default=20, help='timed frames, after one warm-up frame')
    ap.add_argument('--pp-ckpt', type=Path, default=Path('/work/pp_full/full.pth'))
    ap.add_argument('--frcnn-ckpt', type=Path, default=Path('/work/frcnn_full/full.pth'))
    ap.add_argument('--localizer', default=str(REPO / 'tests' / 'fixtures' / 'frustum_pointnet' /
                                               'release_random.pth'),
                    help="the release's Frustum PointNet checkpoint, or 'none' (no Detection Recovery)")
    ap.add_argument('--fusion-config', type=Path, default=None,
                    help="late-fusion JSON; default: the release's src/example_cfg.json")
    ap.add_argument('--work-dir', type=Path, default=Path('/work/scratch/release_pipeline'),
                    help='where velodyne_reduced/ and the resolved late-fusion config are written')
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--seed', type=int, default=0, help='numpy seed before each frame (localizer draws)')
    ap.add_argument('--json', type=Path, default=None, help='also write the result here')
    ap.add_argument('--no-weight-check', action='store_true',
                    help="skip checking that every checkpoint tensor was loaded (mmengine's "
                    'load_checkpoint is not strict)')
    return ap.parse_args()


# ------------------------------------------------------------- the release ----
def import_release(release_src):
    """`import mmdet3d` -> the release's fork, `import inference` -> its src/inference.py."""
    src = (release_src / 'src').resolve()
    fork = src / 'mmdetection3d'
    if not (src / 'inference.py').is_file() or not (fork / 'mmdet3d' / 'models' / 'detectors' /
                                                     'frustum_pointnet.py').is_file():
        sys.exit(f'{release_src}: not the release work tree (src/inference.py, src/mmdetection3d)')
    sys.path.insert(0, str(fork))
    sys.path.insert(1, str(src))
    for name in [m for m in sys.modules if m.split('.')[0] == 'mmdet3d']:
        del sys.modules[name]
    # inference.py imports ultralytics (its YOLO path) and visualization_3d imports open3d (a
    # viewer); neither is on predict()'s path with an mmdet detector, and neither is installed.
    stubbed = []
    for name, attrs in (('ultralytics', ('YOLO',)), ('open3d', ())):
        try:
            __import__(name)
        except ImportError:
            mod = types.ModuleType(name)
            for a in attrs:
                def _missing(*_a, _n=f'{name}.{a}', **_k):
                    raise RuntimeError(f'{_n} is a stand-in (not installed)')
                setattr(mod, a, _missing)
            sys.modules[name] = mod
            stubbed.append(name)
    import mmdet3d
    assert fork in Path(mmdet3d.__file__).resolve().parents, mmdet3d.__file__
    import inference as release
    assert src in Path(release.__file__).resolve().parents, release.__file__
    import utils as release_utils
    mmcv_ext_standin.patch_cpu_wrappers()
    return release, release_utils, fork, stubbed


def kitti_training(root):
    root = root.resolve()
    return root / 'training' if (root / 'training' / 'calib').is_dir() else root


def make_velodyne_reduced(train, ids, out_dir):
    """velodyne/ -> velodyne_reduced/ (points in image_2's view), as mmdet3d's KITTI converter
    (tools/dataset_converters/kitti_converter._create_reduced_point_cloud) writes it."""
    from PIL import Image
    from mmdet3d.structures.ops import box_np_ops
    out_dir.mkdir(parents=True, exist_ok=True)
    for i in ids:
        src = train / 'velodyne' / f'{i}.bin'
        dst = out_dir / f'{i}.bin'
        if dst.is_file() and dst.stat().st_mtime >= src.stat().st_mtime:
            continue
        pts = np.fromfile(src, dtype=np.float32).reshape(-1, 4)
        vals = {}
        for line in (train / 'calib' / f'{i}.txt').read_text().splitlines():
            if ':' in line:
                k, v = line.split(':', 1)
                vals[k.strip()] = np.array([float(x) for x in v.split()])
        p2, r0, tr = np.eye(4), np.eye(4), np.eye(4)
        p2[:3] = vals['P2'].reshape(3, 4)
        r0[:3, :3] = vals['R0_rect'].reshape(3, 3)
        tr[:3] = vals['Tr_velo_to_cam'].reshape(3, 4)
        w, h = Image.open(train / 'image_2' / f'{i}.png').size
        red = box_np_ops.remove_outside_points(pts, r0, tr, p2, (h, w))
        tmp = dst.with_suffix('.tmp')
        red.astype(np.float32).tofile(tmp)
        os.replace(tmp, dst)


def fusion_config(args, fork):
    src = (args.release_src / 'src').resolve()
    path = args.fusion_config or src / 'example_cfg.json'
    cfg = json.loads(Path(path).read_text())
    cfg['detector2d'] = dict(model_type='mmdet', cfg_path=str(src / 'model_configs' / 'faster_rcnn.py'),
                             checkpoint_path=str(args.frcnn_ckpt))
    cfg['detector3d'] = dict(cfg_path=str(fork / 'configs' / 'pointpillars' /
                                          'pointpillars_hv_secfpn_8xb6-160e_kitti-3d-3class_low_nms.py'),
                             checkpoint_path=str(args.pp_ckpt))
    if args.localizer.lower() == 'none':
        cfg.pop('frustum_detector', None)
    else:
        cfg['frustum_detector'] = dict(cfg_path=str(src / 'model_configs' / 'frustum_pointnet.py'),
                                       checkpoint_path=str(Path(args.localizer).resolve()))
    args.work_dir.mkdir(parents=True, exist_ok=True)
    (args.work_dir / 'late_fusion_cfg.json').write_text(json.dumps(cfg, indent=1) + '\n')
    return cfg


def check_weights(model, ckpt_path, what):
    """mmengine's load_checkpoint only warns about missing / unexpected keys: require an exact load."""
    sd = torch.load(ckpt_path, map_location='cpu')
    sd = sd.get('state_dict', sd)
    got = model.state_dict()
    missing = [k for k in got if k not in sd]
    extra = [k for k in sd if k not in got]
    differ = [k for k in got if k in sd and not torch.equal(got[k].cpu(), sd[k])]
    if missing or extra or differ:
        sys.exit(f'{what}: {ckpt_path} not loaded exactly: missing {missing[:5]}, unexpected '
                 f'{extra[:5]}, different {differ[:5]}')
    return len(got)


# ----------------------------------------------------------------- timing ----
class StageClock:
    """Exclusive wall time per stage: a stage's time excludes the stages nested in it."""

    def __init__(self):
        self.stack = []
        self.frame = {}
        self.info = {}  # (stage, name) -> inclusive ms, informational only

    def enter(self, name):
        self.stack.append([name, time.perf_counter(), 0.0])

    def leave(self):
        name, t0, child = self.stack.pop()
        dur = time.perf_counter() - t0
        self.frame[name] = self.frame.get(name, 0.0) + (dur - child) * 1e3
        if self.stack:
            self.stack[-1][2] += dur
        return dur

    def current(self):
        return self.stack[-1][0] if self.stack else None

    def wrap(self, fn, stage_of):
        """fn timed as the stage stage_of(call) returns (None: not a separate stage)."""
        def timed(*a, **k):
            st = stage_of()
            if st is None:
                return fn(*a, **k)
            self.enter(st)
            try:
                return fn(*a, **k)
            finally:
                self.leave()
        return timed

    def wrap_info(self, fn, name):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                key = (self.current(), name)
                self.info[key] = self.info.get(key, 0.0) + (time.perf_counter() - t0) * 1e3
        return timed


def find_transform(compose, cls_name):
    for t in compose.transforms:
        if type(t).__name__ == cls_name:
            return t
    sys.exit(f'no {cls_name} in the test pipeline {compose}')


def instrument(inf, clock, counts):
    """Wrap the inferencer's own methods and its pipelines' loaders (instance attributes: the
    release's code is untouched)."""
    rgb_calls = [0]

    def rgb_stage():
        rgb_calls[0] += 1
        return 'rgb_left' if rgb_calls[0] % 2 == 1 else 'rgb_right'  # predict(): left, then right

    lidar = clock.wrap(inf.lidar_branch_inference, lambda: 'lidar')
    rgb = clock.wrap(inf.rgb_branch_inference, rgb_stage)

    def lidar_counted(*a, **k):
        out = lidar(*a, **k)
        counts['lidar_boxes'] = int(out[0].shape[0])
        counts['points_in_range'] = int(out[4]['inputs']['points'][0].shape[0])
        return out

    def rgb_counted(*a, **k):
        out = rgb(*a, **k)
        counts['left_2d' if rgb_calls[0] % 2 == 1 else 'right_2d'] = int(out[0].shape[0])
        return out

    matching = clock.wrap(inf.bbox_matching, lambda: 'bbox_matching')

    def matching_counted(*a, **k):
        out = matching(*a, **k)
        counts['lidar_matched'] = int(out['matching']['bboxes_3d'].shape[0])
        counts['left_unmatched'] = int(out['unmatched_rgb_left']['bboxes_2d'].shape[0])
        counts['right_unmatched'] = int(out['unmatched_rgb_right']['bboxes_2d'].shape[0])
        counts['lidar_out_of_view'] = int(out['oov_bboxes']['bboxes_3d'].shape[0])
        return out

    inf.lidar_branch_inference = lidar_counted
    inf.rgb_branch_inference = rgb_counted
    inf.bbox_matching = matching_counted
    # nested in detection_recovery: part of that stage (as in hlcf)
    inf.semantic_fusion = clock.wrap(
        inf.semantic_fusion,
        lambda: None if clock.current() == 'detection_recovery' else 'semantic_fusion')
    if inf.frustum_detector is not None and inf.use_detection_recovery:
        rec = clock.wrap(inf.detection_recovery, lambda: 'detection_recovery')

        def rec_counted(*a, **k):
            counts['localizer_calls'] = 0
            out = rec(*a, **k)
            counts['recovered'] = int(out['bboxes_3d'].shape[0])
            return out

        inf.detection_recovery = rec_counted
        step = clock.wrap_info(inf.frustum_detector.test_step, 'localizer test_step')

        def step_counted(*a, **k):
            counts['localizer_calls'] = counts.get('localizer_calls', 0) + 1
            return step(*a, **k)

        inf.frustum_detector.test_step = step_counted
    for compose, cls in ((inf.test_pipeline_3d, 'LoadPointsFromFile'),
                         (inf.test_pipeline_2d, 'LoadImageFromFile')):
        t = find_transform(compose, cls)
        t.transform = clock.wrap(t.transform, lambda: 'io')
    # the stand-ins for mmcv's compiled ops: how much of each stage they are
    ext = sys.modules['mmcv._ext']
    for name in list(mmcv_ext_standin._IMPLEMENTED):
        setattr(ext, name, clock.wrap_info(getattr(ext, name), f'mmcv._ext.{name} (stand-in)'))


# stand-ins that call torchvision's compiled kernels (the same algorithms as mmcv's compiled CPU
# ops); every other stand-in is Python / NumPy / vectorised torch in place of a C++ or CUDA kernel
COMPILED_STANDINS = {'nms', 'roi_align_forward'}

STAGES = ['io', 'lidar', 'rgb_both_views', 'rgb_left', 'rgb_right', 'bbox_matching',
          'detection_recovery', 'semantic_fusion', 'fusion_other']


def stats(v):
    s = sorted(v)
    p95 = s[min(max(int(np.ceil(len(s) * 0.95)), 1), len(s)) - 1]  # hlcf's definition
    return dict(mean_ms=float(np.mean(s)), p95_ms=float(p95), n=len(s))


# ------------------------------------------------------------------- main ----
def main():
    args = parse_args()
    if args.frames < 1:
        sys.exit('--frames must be at least 1')
    torch.set_num_threads(args.threads)
    warnings.filterwarnings('ignore')
    import logging
    from mmengine.logging import MMLogger
    MMLogger.get_instance('mmengine').setLevel(logging.ERROR)
    release, rutils, fork, stubbed = import_release(args.release_src)
    MMLogger.get_current_instance().setLevel(logging.ERROR)

    train = kitti_training(args.data)
    if args.split:
        ids = [l.strip() for l in args.split.read_text().splitlines() if l.strip()]
    else:
        ids = sorted(p.stem for p in (train / 'calib').glob('*.txt'))
    if not ids:
        sys.exit('no frames')
    reduced = args.work_dir / 'velodyne_reduced'
    make_velodyne_reduced(train, ids, reduced)
    cfg = fusion_config(args, fork)

    t = time.perf_counter()
    inf = release.LateFusionStereoViewInferencer(late_fusion_cfg=cfg, device='cpu')
    load_s = time.perf_counter() - t
    checked = {}
    if not args.no_weight_check:
        checked['pointpillars'] = check_weights(inf.detector3d, args.pp_ckpt, 'PointPillars')
        checked['faster_rcnn'] = check_weights(inf.detector2d, args.frcnn_ckpt, 'Faster R-CNN')
        if inf.frustum_detector is not None:
            checked['frustum_pointnet'] = check_weights(inf.frustum_detector, args.localizer,
                                                        'Frustum PointNet')
    clock = StageClock()
    counts = {}
    instrument(inf, clock, counts)

    def frame(i):
        clock.frame = {}
        np.random.seed(args.seed)
        f0 = time.perf_counter()
        clock.enter('io')
        calib = rutils.read_kitti_calibration_data(train / 'calib' / f'{i}.txt')
        calib = rutils.calibration_to_torch(calib, device='cpu')
        lidar_to_cam = calib['R0_rect'] @ calib['Tr_velo_to_cam']
        clock.leave()
        clock.enter('fusion_other')
        out = inf.predict(str(train / 'image_2' / f'{i}.png'), str(train / 'image_3' / f'{i}.png'),
                          str(reduced / f'{i}.bin'), lidar_to_cam, calib['P2'], calib['P3'])
        clock.leave()
        counts['out'] = int(out.scores_3d.shape[0])
        ms = (time.perf_counter() - f0) * 1e3
        assert not clock.stack
        return dict(clock.frame), ms

    t = time.perf_counter()
    frame(ids[0])
    warm_ms = (time.perf_counter() - t) * 1e3
    print(f'warm-up frame {ids[0]}: {warm_ms:.0f} ms (models loaded in {load_s:.1f} s)', file=sys.stderr)
    clock.info = {}
    per = {k: [] for k in STAGES}
    frame_ms = []
    t0 = time.perf_counter()
    for k in range(args.frames):
        f, ms = frame(ids[k % len(ids)])
        f['rgb_both_views'] = f.get('rgb_left', 0.0) + f.get('rgb_right', 0.0)
        for s in STAGES:
            per[s].append(f.get(s, 0.0))
        frame_ms.append(ms)
        print(f'frame {k + 1}/{args.frames} {ids[k % len(ids)]}: {ms:.0f} ms', file=sys.stderr)
    total = time.perf_counter() - t0
    fps = args.frames / total
    standin = {}
    python_standin = {}
    for (stage, name), v in sorted(clock.info.items(), key=lambda kv: (str(kv[0][0]), kv[0][1])):
        standin.setdefault(str(stage), {})[name] = v / args.frames
        op = name.split('.')[-1].split(' ')[0]
        if name.startswith('mmcv._ext.') and op not in COMPILED_STANDINS:
            python_standin[str(stage)] = python_standin.get(str(stage), 0.0) + v / args.frames
    python_standin['rgb_both_views'] = (python_standin.get('rgb_left', 0.0) +
                                        python_standin.get('rgb_right', 0.0))
    import mmcv
    import mmdet
    import mmengine
    import mmdet3d
    res = dict(
        pipeline="HybridLateCascadeFusion release: LateFusionStereoViewInferencer.predict (CPU)",
        frames=args.frames, frame_ids=ids, frames_per_s=fps,
        whole_ms=dict(mean_ms=1e3 / fps, **{k: v for k, v in stats(frame_ms).items() if k != 'mean_ms'}),
        stages={s: stats(per[s]) for s in STAGES},
        nested_ms_per_frame=standin,
        python_standin_ms_per_frame=python_standin,
        counts_last_frame=counts,
        warmup_ms=warm_ms, threads=torch.get_num_threads(), load_avg=os.getloadavg(),
        localizer=None if inf.frustum_detector is None else str(args.localizer),
        checkpoints=dict(pointpillars=str(args.pp_ckpt), faster_rcnn=str(args.frcnn_ckpt)),
        tensors_checked=checked, stubbed_modules=stubbed,
        late_fusion_cfg=str(args.work_dir / 'late_fusion_cfg.json'),
        points=str(reduced), versions=dict(torch=torch.__version__, mmcv=mmcv.__version__ + ' (lite, '
                                           'stand-in _ext)', mmdet=mmdet.__version__,
                                           mmdet3d=mmdet3d.__version__ + ' (release fork)',
                                           mmengine=mmengine.__version__),
    )
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + '\n')


if __name__ == '__main__':
    main()
