#!/usr/bin/env python3
"""Reference fixtures for hlcf's PointPillars parity test (issue 6).

Builds the REAL mmdet3d 1.4.0 PointPillars model from its stock KITTI 3-class
config on the CPU (mmcv-lite + the stand-in `mmcv._ext` of
mmcv_ext_standin.py), gives it random weights with BatchNorm statistics
calibrated on a real KITTI frame, runs it on that frame and writes the
checkpoint, the config numbers and every intermediate tensor.

Two models:
  tiny  (committed, tests/fixtures/pointpillars/): same architecture and key
        names, tiny channels, a reduced point cloud range, a cropped frame.
  full  (not committed, default /work/pp_full/): the stock config unchanged
        (apart from the release's test-time NMS overrides) on the whole
        FOV-cropped frame; its forward pass is timed.

Run by a maintainer, not by CI:
    /work/venv-mm/bin/python tools/mmdet3d_reference/make_pointpillars_fixtures.py
See README.md beside this file.
"""

import argparse
import hashlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import mmcv_ext_standin  # noqa: E402

mmcv_ext_standin.install()

import numpy as np  # noqa: E402
import torch  # noqa: E402
from mmengine.config import Config  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

import mmdet3d  # noqa: E402
from mmdet3d.registry import MODELS  # noqa: E402
from mmdet3d.structures import Det3DDataSample, LiDARInstance3DBoxes  # noqa
from mmdet3d.structures.ops import box_np_ops  # noqa: E402
from mmdet3d.structures.points import LiDARPoints  # noqa: E402
from mmdet3d.utils import register_all_modules  # noqa: E402
import mmdet3d.models.dense_heads.base_3d_dense_head as base_head  # noqa

REPO = HERE.parent.parent
STOCK_CONFIG = (Path(mmdet3d.__file__).parent / '.mim' / 'configs' /
                'pointpillars' /
                'pointpillars_hv_secfpn_8xb6-160e_kitti-3d-3class.py')

# The release's test-time overrides (shared/reference/RELEASED_CODE_FACTS.md).
RELEASE_TEST_CFG = dict(nms_thr=0.3, score_thr=0.1, nms_pre=100, max_num=100)
# Class-wise score thresholds the release applies after the model.
RELEASE_CLASS_SCORE_THR = dict(Pedestrian=0.2, Cyclist=0.3, Car=0.3)

TINY_RANGE = [0.0, -5.12, -3.0, 10.24, 5.12, 1.0]  # 64 x 64 pillars


# ----------------------------------------------------------------- data ----
def read_calib(path):
    """KITTI calib file -> 4x4 P2, R0_rect, Tr_velo_to_cam (float64)."""
    vals = {}
    for line in Path(path).read_text().splitlines():
        if ':' not in line:
            continue
        k, v = line.split(':', 1)
        vals[k.strip()] = np.array([float(x) for x in v.split()])

    p2 = np.eye(4)
    p2[:3, :] = vals['P2'].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = vals['R0_rect'].reshape(3, 3)
    tr = np.eye(4)
    tr[:3, :] = vals['Tr_velo_to_cam'].reshape(3, 4)
    return p2, r0, tr


def image_shape(path):
    from PIL import Image
    w, h = Image.open(path).size
    return h, w


def load_frame(root, frame, pc_range):
    """velodyne -> FOV crop (mmdet3d's own remove_outside_points, which made
    the release's velodyne_reduced) -> PointsRangeFilter (strict bounds)."""
    root = Path(root)
    pts = np.fromfile(root / 'velodyne' / f'{frame}.bin',
                      dtype=np.float32).reshape(-1, 4)
    p2, r0, tr = read_calib(root / 'calib' / f'{frame}.txt')
    hw = image_shape(root / 'image_2' / f'{frame}.png')
    fov = box_np_ops.remove_outside_points(pts, r0, tr, p2, hw)
    lp = LiDARPoints(torch.from_numpy(fov.copy()), points_dim=4)
    keep = lp.in_range_3d(pc_range)
    return pts, fov, lp.tensor[keep].contiguous(), hw


# --------------------------------------------------------------- config ----
def stock_config():
    cfg = Config.fromfile(str(STOCK_CONFIG))
    cfg.model.test_cfg.update(RELEASE_TEST_CFG)
    return cfg


def tiny_config(pc_range=TINY_RANGE):
    cfg = stock_config()
    m = cfg.model
    vs = m.data_preprocessor.voxel_layer.voxel_size
    m.data_preprocessor.voxel_layer.point_cloud_range = list(pc_range)
    m.voxel_encoder.point_cloud_range = list(pc_range)
    m.voxel_encoder.feat_channels = [16]
    nx = round((pc_range[3] - pc_range[0]) / vs[0])
    ny = round((pc_range[4] - pc_range[1]) / vs[1])
    m.middle_encoder.in_channels = 16
    m.middle_encoder.output_shape = [ny, nx]
    m.backbone.in_channels = 16
    m.backbone.out_channels = [16, 24, 32]
    m.neck.in_channels = [16, 24, 32]
    m.neck.out_channels = [16, 16, 16]
    m.bbox_head.in_channels = 48
    m.bbox_head.feat_channels = 48
    ranges = []
    for r in m.bbox_head.anchor_generator.ranges:
        ranges.append([pc_range[0], pc_range[1], r[2], pc_range[3],
                       pc_range[4], r[5]])
    m.bbox_head.anchor_generator.ranges = ranges
    return cfg


def config_numbers(cfg):
    """Every number the Rust model needs, from the (resolved) config."""
    m = cfg.model
    vl = m.data_preprocessor.voxel_layer
    ve = m.voxel_encoder
    head = m.bbox_head
    ag = head.anchor_generator
    out = dict(
        mmdet3d_version=mmdet3d.__version__,
        stock_config=STOCK_CONFIG.name,
        class_names=['Pedestrian', 'Cyclist', 'Car'],
        point_cloud_range=list(vl.point_cloud_range),
        voxel_size=list(vl.voxel_size),
        max_num_points=vl.max_num_points,
        max_voxels_train_test=list(vl.max_voxels),
        voxel_encoder=dict(
            type=ve.type, in_channels=ve.in_channels,
            feat_channels=list(ve.feat_channels),
            with_distance=ve.with_distance,
            with_cluster_center=ve.get('with_cluster_center', True),
            with_voxel_center=ve.get('with_voxel_center', True),
            legacy=ve.get('legacy', True), mode=ve.get('mode', 'max'),
            norm=dict(type='BN1d', eps=1e-3, momentum=0.01),
            linear_bias=False,
            linear_in_channels=ve.in_channels + 6 + int(ve.with_distance),
            input_channel_order='x-xc, y-yc, z-zc, r, x-xm, y-ym, z-zm, '
            'x-xc, y-yc, z-zc (legacy)'),
        middle_encoder=dict(type=m.middle_encoder.type,
                            in_channels=m.middle_encoder.in_channels,
                            output_shape_ny_nx=list(
                                m.middle_encoder.output_shape)),
        backbone=dict(type=m.backbone.type,
                      in_channels=m.backbone.in_channels,
                      layer_nums=list(m.backbone.layer_nums),
                      layer_strides=list(m.backbone.layer_strides),
                      out_channels=list(m.backbone.out_channels),
                      norm=dict(type='BN', eps=1e-3, momentum=0.01),
                      conv_bias=False, conv_kernel=3, conv_padding=1),
        neck=dict(type=m.neck.type, in_channels=list(m.neck.in_channels),
                  upsample_strides=list(m.neck.upsample_strides),
                  out_channels=list(m.neck.out_channels),
                  norm=dict(type='BN', eps=1e-3, momentum=0.01),
                  upsample=dict(type='deconv (ConvTranspose2d)',
                                kernel_equals_stride=True, bias=False)),
        bbox_head=dict(
            type=head.type, num_classes=head.num_classes,
            in_channels=head.in_channels,
            feat_channels=head.feat_channels,
            use_direction_classifier=head.use_direction_classifier,
            use_sigmoid_cls=True, box_code_size=7,
            diff_rad_by_sin=head.diff_rad_by_sin,
            dir_offset=float(head.get('dir_offset', -np.pi / 2)),
            dir_limit_offset=float(head.get('dir_limit_offset', 0)),
            bbox_coder=head.bbox_coder.type,
            anchor_generator=dict(
                type=ag.type, ranges=[list(r) for r in ag.ranges],
                sizes=[list(s) for s in ag.sizes],
                rotations=list(ag.rotations), scales=[1],
                align_corner=False, reshape_out=ag.reshape_out,
                num_anchors_per_location=len(ag.sizes) * len(ag.rotations),
                per_location_order='(size/range index, rotation index)')),
        test_cfg=dict(m.test_cfg),
        release_class_score_thr=RELEASE_CLASS_SCORE_THR,
    )
    return out


# ---------------------------------------------------------------- model ----
BN_TYPES = (torch.nn.modules.batchnorm._BatchNorm, )


def build(cfg, seed):
    torch.manual_seed(seed)
    model = MODELS.build(cfg.model)
    model.init_weights()
    # BN affine parameters default to (1, 0): draw them so the parity test
    # exercises them.
    g = torch.Generator().manual_seed(seed + 1)
    for mod in model.modules():
        if isinstance(mod, BN_TYPES):
            n = mod.num_features
            mod.weight.data = 0.5 + torch.rand(n, generator=g)
            mod.bias.data = 0.1 * torch.randn(n, generator=g)
    return model.eval()


def make_batch(model, points):
    ds = Det3DDataSample()
    ds.set_metainfo(dict(box_type_3d=LiDARInstance3DBoxes,
                         box_mode_3d='LiDAR', sample_idx=0))
    data = dict(inputs=dict(points=[points]), data_samples=[ds])
    return data


def preprocess(model, points):
    with torch.no_grad():
        return model.data_preprocessor(make_batch(model, points),
                                       training=False)


def calibrate_bn(model, points, passes=2):
    """Cumulative-average BN statistics of real activations (train mode)."""
    saved = {}
    for mod in model.modules():
        if isinstance(mod, BN_TYPES):
            saved[mod] = mod.momentum
            mod.reset_running_stats()
            mod.momentum = None
    model.train()
    with torch.no_grad():
        for _ in range(passes):
            batch = preprocess(model, points)
            x = model.extract_feat(batch['inputs'])
            model.bbox_head(x)
    model.eval()
    for mod, mom in saved.items():
        mod.momentum = mom


def set_head(model, points, seed, per_channel_above=6, top_spread=3.0):
    """Random head weights with a spread of scores and deltas.

    init_weights gives conv_cls/conv_reg std 0.01 and a cls bias of
    -log(99): every score sits near 0.01 and no box passes score_thr 0.1.
    Instead we draw the three 1x1 convs from N(0, 1) and scale them on the
    frame (most of the BEV map is empty, so the scales are measured where it
    matters):
      conv_cls: each output channel (anchor a, class c) scaled so that its
        best logit over the map minus its `per_channel_above`-th best is
        `top_spread`; then a bias per channel so that `per_channel_above`
        locations of each channel score above score_thr (scores then reach
        about 0.7 and do not saturate, and part of the nms_pre top-k falls
        below score_thr);
      conv_reg / conv_dir_cls: weights scaled so that over those best anchors
        the deltas have std 0.3 and the direction logits std 1.0; biases
        N(0, 0.1).
    """
    g = torch.Generator().manual_seed(seed + 2)
    head = model.bbox_head
    nc = head.num_classes
    k = per_channel_above
    thr = float(model.test_cfg.score_thr)
    with torch.no_grad():
        x = model.extract_feat(preprocess(model, points)['inputs'])[0]

        def rows(conv, width):
            return conv(x)[0].permute(1, 2, 0).reshape(-1, width)

        for conv in (head.conv_cls, head.conv_reg, head.conv_dir_cls):
            conv.weight.data = torch.randn(conv.weight.shape, generator=g)
            conv.bias.data.zero_()
        # per output channel (anchor a, class c at channel a * nc + c)
        na = head.num_anchors
        srt = torch.sort(rows(head.conv_cls, na * nc), 0, descending=True)[0]
        spread = srt[0] - srt[k]  # [na * nc]
        head.conv_cls.weight.data *= (top_spread / spread).view(-1, 1, 1, 1)
        srt = torch.sort(rows(head.conv_cls, na * nc), 0, descending=True)[0]
        mid = 0.5 * (srt[k - 1] + srt[k])
        bias = float(np.log(thr / (1 - thr))) - mid
        head.conv_cls.bias.data = bias
        top = torch.sort(rows(head.conv_cls, nc).max(1)[0],
                         descending=True)[1][:na * k]
        for conv, width, std in ((head.conv_reg, 7, 0.3),
                                 (head.conv_dir_cls, 2, 1.0)):
            conv.weight.data *= std / float(rows(conv, width)[top].std())
            conv.bias.data = 0.1 * torch.randn(conv.bias.shape, generator=g)
    return [round(float(b), 4) for b in bias]


def run_with_capture(model, batch):
    caps = {}
    hooks = []

    def hook(name):
        def f(_m, _inp, out):
            caps[name] = out
        return f

    for name in ['voxel_encoder', 'middle_encoder', 'backbone', 'neck',
                 'bbox_head']:
        hooks.append(getattr(model, name).register_forward_hook(hook(name)))
    orig = base_head.box3d_multiclass_nms

    def nms_spy(mlvl_bboxes, mlvl_bboxes_for_nms, mlvl_scores, *a, **k):
        caps['pre_nms'] = (mlvl_bboxes.clone(), mlvl_bboxes_for_nms.clone(),
                           mlvl_scores.clone(),
                           a[3].clone() if len(a) > 3 else None)
        return orig(mlvl_bboxes, mlvl_bboxes_for_nms, mlvl_scores, *a, **k)

    base_head.box3d_multiclass_nms = nms_spy
    try:
        with torch.no_grad():
            res = model(**batch, mode='predict')
    finally:
        base_head.box3d_multiclass_nms = orig
        for h in hooks:
            h.remove()
    return res[0].pred_instances_3d, caps


def collect(model, batch, points, pred, caps, raw_voxels):
    vd = batch['inputs']['voxels']
    cls, reg, dirc = caps['bbox_head']
    t = dict(
        points=points,
        voxels=raw_voxels,
        num_points=vd['num_points'].to(torch.int32),
        coors=vd['coors'].to(torch.int32),
        pfn_out=caps['voxel_encoder'],
        canvas=caps['middle_encoder'],
        neck_out=caps['neck'][0],
        cls_score=cls[0], bbox_pred=reg[0], dir_cls_pred=dirc[0],
        boxes=pred.bboxes_3d.tensor,
        scores=pred.scores_3d,
        labels=pred.labels_3d.to(torch.int32),
    )
    for i, b in enumerate(caps['backbone']):
        t[f'backbone_out_{i}'] = b
    fs = cls[0].shape[-2:]
    anchors = model.bbox_head.prior_generator.grid_anchors([fs],
                                                           device='cpu')
    t['anchors'] = anchors[0].reshape(-1, 7)
    b, bnms, sc, dsc = caps['pre_nms']
    t['pre_nms_boxes'] = b  # decoded nms_pre top-k, before dir correction
    t['pre_nms_scores'] = sc[:, :-1]  # drop the dummy background column
    t['pre_nms_dir'] = dsc.to(torch.int32)
    return {k: v.detach().contiguous().float() if v.dtype == torch.float64
            else v.detach().contiguous() for k, v in t.items()}


def margins(t, cfg):
    """How close the run is to decision boundaries (for test tolerances)."""
    nc = 3
    cls = t['cls_score'][0].permute(1, 2, 0).reshape(-1, nc).sigmoid()
    mx = torch.sort(cls.max(1)[0], descending=True)[0]
    k = cfg.model.test_cfg.nms_pre
    thr = cfg.model.test_cfg.score_thr
    s = t['pre_nms_scores'].flatten()
    return dict(
        topk_gap=float(mx[k - 1] - mx[k]) if len(mx) > k else None,
        min_abs_score_minus_thr=float((s - thr).abs().min()),
        n_scores_above_thr_pre_nms=int((s > thr).sum()),
    )


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_all(model, cfg, tensors, out_dir, prefix, meta_extra):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sd = model.state_dict()
    meta = dict(mmdet3d_version=mmdet3d.__version__,
                torch_version=torch.__version__,
                config=STOCK_CONFIG.name, **meta_extra)
    torch.save(dict(meta=meta, state_dict=sd), out_dir / f'{prefix}.pth')
    with open(out_dir / f'{prefix}_keys.tsv', 'w') as f:
        for k, v in sd.items():
            f.write(f'{k}\t{list(v.shape)}\n')
    nums = config_numbers(cfg)
    nums['generator'] = meta_extra
    with open(out_dir / f'{prefix}_config.json', 'w') as f:
        json.dump(nums, f, indent=1, default=float)
        f.write('\n')
    save_file(tensors, str(out_dir / f'{prefix}_io.safetensors'))
    return [out_dir / f'{prefix}{s}' for s in
            ('.pth', '_keys.tsv', '_config.json', '_io.safetensors')]


def report(name, tensors, files):
    print(f'== {name}')
    for k, v in tensors.items():
        print(f'  {k:16s} {str(v.dtype):14s} {list(v.shape)}')
    s = tensors['scores']
    print(f'  final boxes: {len(s)}; scores '
          f'{float(s.min()) if len(s) else 0:.4f}..'
          f'{float(s.max()) if len(s) else 0:.4f}; labels '
          f'{torch.bincount(tensors["labels"].long(), minlength=3).tolist()}')
    for p in files:
        print(f'  {p}  {p.stat().st_size} B  sha256 {sha256(p)}')


# ------------------------------------------------------------ self-check --
def check_voxelizer(points, cfg):
    """Our vectorised stand-in against a literal per-point loop transcription
    of mmcv's CPU kernel."""
    vl = cfg.model.data_preprocessor.voxel_layer
    vs = np.float32(vl.voxel_size)
    r = np.float32(vl.point_cloud_range)
    mp, mv = vl.max_num_points, vl.max_voxels[1]
    grid = [int(np.floor(x + np.float32(0.5))) for x in (r[3:] - r[:3]) / vs]
    p = points.numpy()
    table = {}
    vox = np.zeros((mv, mp, p.shape[1]), np.float32)
    coors = np.zeros((mv, 3), np.int32)
    num = np.zeros(mv, np.int32)
    n = 0
    for i in range(len(p)):
        c = [int(np.floor((p[i, j] - r[j]) / vs[j])) for j in range(3)]
        if any(c[j] < 0 or c[j] >= grid[j] for j in range(3)):
            continue
        key = (c[2], c[1], c[0])
        v = table.get(key, -1)
        if v == -1:
            if n >= mv:
                continue
            v = n
            n += 1
            table[key] = v
            coors[v] = key
        if num[v] < mp:
            vox[v, num[v]] = p[i]
            num[v] += 1
    from mmcv.ops import Voxelization
    layer = Voxelization(vl.voxel_size, vl.point_cloud_range, mp,
                         tuple(vl.max_voxels)).eval()
    v2, c2, n2 = layer(points)
    ok = (len(v2) == n and np.array_equal(v2.numpy(), vox[:n])
          and np.array_equal(c2.numpy(), coors[:n])
          and np.array_equal(n2.numpy(), num[:n]))
    print(f'  voxelizer self-check: {n} voxels, '
          f'{"identical" if ok else "MISMATCH"}')
    if not ok:
        raise SystemExit('stand-in voxelizer differs from the kernel loop')


# ----------------------------------------------------------------- main ----
def run_model(name, cfg, points, seed, out_dir, prefix, check=True,
              time_runs=0):
    print(f'[{name}] building {STOCK_CONFIG.name} '
          f'(range {cfg.model.data_preprocessor.voxel_layer.point_cloud_range}'
          f'), {len(points)} points')
    if check:
        check_voxelizer(points, cfg)
    model = build(cfg, seed)
    calibrate_bn(model, points)
    bias = set_head(model, points, seed)
    # NOTE: PillarFeatureNet(legacy=True) subtracts the pillar centres from
    # its input voxels IN PLACE, so every forward needs a fresh preprocess,
    # and the voxels are saved from a copy taken before the forward.
    batch = preprocess(model, points)
    raw_voxels = batch['inputs']['voxels']['voxels'].clone()
    pred, caps = run_with_capture(model, batch)
    tensors = collect(model, batch, points, pred, caps, raw_voxels)
    mg = margins(tensors, cfg)
    extra = dict(seed=seed, frame=FRAME, n_points=len(points),
                 cls_bias=bias, bn='affine drawn U(0.5,1.5)/N(0,0.1); '
                 'running stats = cumulative average over 2 train-mode '
                 'passes on the frame', margins=mg)
    timing = None
    if time_runs:
        timing = time_forward(model, points, time_runs)
        extra['timing'] = timing
    files = save_all(model, cfg, tensors, out_dir, prefix, extra)
    report(name, tensors, files)
    print(f'  margins: {mg}')
    if timing:
        print(f'  timing: {json.dumps(timing)}')
    return tensors, timing


def time_forward(model, points, runs):
    """Median wall time of one forward on the frame (torch threads set by
    main): preprocess (voxelization, stand-in NumPy) + network + decoding and
    NMS (stand-in shapely), and the split."""
    tot, vox, net, cpu = [], [], [], []
    with torch.no_grad():
        for i in range(runs + 1):
            c0 = time.process_time()
            t0 = time.perf_counter()
            batch = model.data_preprocessor(make_batch(model, points),
                                            training=False)
            t1 = time.perf_counter()
            x = model.extract_feat(batch['inputs'])
            outs = model.bbox_head(x)
            t2 = time.perf_counter()
            metas = [s.metainfo for s in batch['data_samples']]
            model.bbox_head.predict_by_feat(*outs, batch_input_metas=metas)
            t3 = time.perf_counter()
            c3 = time.process_time()
            if i == 0:
                continue  # warm-up
            cpu.append(c3 - c0)
            vox.append(t1 - t0)
            net.append(t2 - t1)
            tot.append(t3 - t0)
    ms = lambda xs: round(1000 * statistics.median(xs), 1)  # noqa: E731
    return dict(runs=runs, threads=torch.get_num_threads(),
                total_ms=ms(tot), voxelize_ms=ms(vox),
                network_ms=ms(net), postprocess_ms=ms(
                    [a - b - c for a, b, c in zip(tot, vox, net)]),
                total_cpu_ms=ms(cpu), load_avg_1min=os.getloadavg()[0],
                torch=torch.__version__)


FRAME = '000107'


def main():
    global FRAME
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--data-root',
                    default=str(REPO.parent / 'shared' / 'data' / 'kitti' /
                                'training'))
    ap.add_argument('--frame', default='000107')
    ap.add_argument('--out', default=str(REPO / 'tests' / 'fixtures' /
                                         'pointpillars'))
    ap.add_argument('--full-out', default='/work/pp_full')
    ap.add_argument('--skip-full', action='store_true')
    ap.add_argument('--skip-tiny', action='store_true')
    ap.add_argument('--time-only', action='store_true',
                    help='only time the saved full-size model (full.pth)')
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--runs', type=int, default=5)
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()
    FRAME = args.frame
    torch.set_num_threads(args.threads)
    register_all_modules()

    if args.time_only:
        args.skip_tiny = True
    cfg_t = tiny_config()
    raw, fov, pts_t, hw = load_frame(args.data_root, args.frame,
                                     TINY_RANGE)
    print(f'frame {args.frame}: {len(raw)} points, {len(fov)} in the FOV '
          f'of image_2 {hw[1]}x{hw[0]}')
    if not args.skip_tiny:
        run_model('tiny', cfg_t, pts_t, args.seed, args.out, 'tiny')

    if args.time_only:
        # time the saved full-size model again (e.g. next to the Rust bench)
        cfg_f = stock_config()
        pr = cfg_f.model.data_preprocessor.voxel_layer.point_cloud_range
        _, _, pts_f, _ = load_frame(args.data_root, args.frame, pr)
        model = MODELS.build(cfg_f.model)
        ck = torch.load(Path(args.full_out) / 'full.pth', map_location='cpu')
        model.load_state_dict(ck['state_dict'])
        print(json.dumps(time_forward(model.eval(), pts_f, args.runs)))
        return

    if not args.skip_full:
        cfg_f = stock_config()
        pr = cfg_f.model.data_preprocessor.voxel_layer.point_cloud_range
        _, _, pts_f, _ = load_frame(args.data_root, args.frame, pr)
        run_model('full', cfg_f, pts_f, args.seed, args.full_out, 'full',
                  check=True, time_runs=args.runs)


if __name__ == '__main__':
    main()
