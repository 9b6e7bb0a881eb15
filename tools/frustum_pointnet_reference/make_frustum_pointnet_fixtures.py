#!/usr/bin/env python3
"""Parity fixtures for hlcf's Frustum PointNet localizer (the released one).

Builds the HybridLateCascadeFusion release's FrustumPointNet (its own mmdet3d
fork, imported at run time from --release-src; nothing of it is copied here)
from the release's model config on the CPU, with mmcv-lite and the stand-in
`mmcv._ext` of tools/mmdet3d_reference/mmcv_ext_standin.py. Random weights
(seeded), BatchNorm statistics calibrated on real KITTI frustums, then:

  release_random.pth         the checkpoint ({"meta", "state_dict"})
  forward.safetensors        one eval-mode predict() of all frustums, with the
                             two np.random.choice draws recorded and every
                             intermediate
  train_release.safetensors  five training steps of the release's loss()
                             (AdamW, grad clip 10, the release's warm-up
                             schedule), per-step rates, draws and losses, the
                             final state_dict; the same five steps under the
                             fixed loss; the first step's gradient norms
  manifest.json              frames, objects, seeds, versions, shapes, sha256

Run by a maintainer, not by CI (see README.md beside this file):
    /work/venv-mm/bin/python \\
        tools/frustum_pointnet_reference/make_frustum_pointnet_fixtures.py \\
        --release-src /work/hlcf-release
"""

import argparse
import hashlib
import importlib
import json
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
sys.path.insert(0, str(REPO / 'tools' / 'mmdet3d_reference'))
import mmcv_ext_standin  # noqa: E402

mmcv_ext_standin.install()  # before anything imports mmcv.ops

import numpy as np  # noqa: E402
import torch  # noqa: E402

RELEASE_COMMIT = '12c3dc6c90c03549935362524f451e66ba49ff2d'
CLASSES = ['Pedestrian', 'Cyclist', 'Car']  # the config's class_names order

# Objects: every Car / Pedestrian / Cyclist of these frames, in label-file
# order, at most MAX_PER_FRAME per frame, frustums with > 10 points only.
FRAMES = ['000000', '000001', '000005', '000007', '000076', '000142',
          '000217']
MAX_PER_FRAME = 4
MIN_POINTS = 10  # kept if n > MIN_POINTS (the release's dataset script)
TRAIN_BATCH = 8
TRAIN_STEPS = 5


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--release-src', required=True, type=Path,
                    help='work tree of the release (holds src/mmdetection3d '
                    'and src/model_configs/frustum_pointnet.py)')
    ap.add_argument('--release-commit', default=RELEASE_COMMIT,
                    help='commit the work tree was made from (recorded)')
    ap.add_argument('--data-root', type=Path,
                    default=REPO.parent / 'shared' / 'data' / 'kitti' /
                    'training')
    ap.add_argument('--keys', type=Path,
                    default=REPO.parent / 'shared' / 'reference' /
                    'release_frustum_pointnet_keys.tsv')
    ap.add_argument('--out', type=Path,
                    default=REPO / 'tests' / 'fixtures' / 'frustum_pointnet')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--skip-train', action='store_true')
    return ap.parse_args()


# ------------------------------------------------------- release import ----
def import_release(release_src):
    """Make `import mmdet3d` the release's fork and build nothing yet."""
    mmcv_ext_standin.install()
    pkg_root = (release_src / 'src' / 'mmdetection3d').resolve()
    if not (pkg_root / 'mmdet3d' / 'models' / 'detectors' /
            'frustum_pointnet.py').is_file():
        sys.exit(f'{pkg_root}: not the release (no mmdet3d/models/detectors/'
                 'frustum_pointnet.py)')
    sys.path.insert(0, str(pkg_root))
    for name in [m for m in sys.modules if m.split('.')[0] == 'mmdet3d']:
        del sys.modules[name]
    import mmdet3d
    got = Path(mmdet3d.__file__).resolve()
    assert pkg_root in got.parents, f'mmdet3d imported from {got}'
    # Not mmdet3d.utils.register_all_modules(): it imports
    # mmdet3d.evaluation, whose release-only frustum_loc_metric imports a
    # numba.cuda kernel at module level (needs a CUDA driver). The model
    # needs only the model registries of mmdet and mmdet3d.
    import mmdet.models  # noqa: F401  (mmdet.SmoothL1Loss, CrossEntropyLoss)
    import mmdet3d.models  # noqa: F401
    from mmengine.registry import DefaultScope
    if DefaultScope.get_current_instance() is None:
        DefaultScope.get_instance('hlcf_frustum_fixtures',
                                  scope_name='mmdet3d')
    mmcv_ext_standin.patch_cpu_wrappers()
    return mmdet3d, pkg_root


# ----------------------------------------------------------------- data ----
def read_calib(path):
    """KITTI calib -> P2 (3x4), R0_rect and Tr_velo_to_cam as 4x4, float64."""
    vals = {}
    for line in Path(path).read_text().splitlines():
        if ':' not in line:
            continue
        k, v = line.split(':', 1)
        vals[k.strip()] = np.array([float(x) for x in v.split()])
    p2 = vals['P2'].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = vals['R0_rect'].reshape(3, 3)
    tr = np.eye(4)
    tr[:3, :] = vals['Tr_velo_to_cam'].reshape(3, 4)
    return p2, r0, tr


def read_labels(path):
    """label_2 rows of the three classes: (row in file, class, box2d (4,)
    float64, kitti 3D fields h w l x y z ry as float32 (the release's
    read_kitti_labels parses them as float32))."""
    out = []
    for row, line in enumerate(Path(path).read_text().splitlines()):
        f = line.split()
        if not f or f[0] not in CLASSES:
            continue
        out.append((row, f[0], np.array([float(x) for x in f[4:8]]),
                    np.array([float(x) for x in f[8:15]], dtype=np.float32)))
    return out


def frustum_of(pts, p2, r0, tr, box):
    """Points of the label_2 box's frustum in the frustum frame.

    LiDAR points with x > 0 whose projection u, v = P2 R0 Tr [x y z 1] lies in
    the box (bounds inclusive); channel L = exp(-(u-xc)^2/(2w^2) -
    (v-yc)^2/(2h^2)); points turned by Rz(-yaw) with yaw the atan2 of the
    LiDAR-frame direction of the ray inv(P2[:, :3]) [xc, yc, 1] (the
    release's get_bbox_fov_stereo with the left view only). float64 maths,
    float32 result (x, y, z, intensity, L), file order."""
    keep = pts[:, 0] > 0
    src = np.nonzero(keep)[0]
    p = pts[keep].astype(np.float64)
    hom = np.concatenate([p[:, :3], np.ones((len(p), 1))], axis=1)
    cam = (r0 @ tr @ hom.T)
    img = p2 @ cam
    u = img[0] / img[2]
    v = img[1] / img[2]
    x0, y0, x1, y1 = box
    inside = (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
    p, u, v, src = p[inside], u[inside], v[inside], src[inside]
    xc, yc = (x0 + x1) / 2, (y0 + y1) / 2
    w, h = x1 - x0, y1 - y0
    lik = np.exp(-(u - xc) ** 2 / (2 * w ** 2) - (v - yc) ** 2 / (2 * h ** 2))
    ray = np.linalg.inv(p2[:, :3]) @ np.array([xc, yc, 1.0])
    ray_l = np.linalg.inv(r0 @ tr) @ np.append(ray, 0.0)
    yaw = float(np.arctan2(ray_l[1], ray_l[0]))
    rot = np.array([[np.cos(-yaw), -np.sin(-yaw), 0],
                    [np.sin(-yaw), np.cos(-yaw), 0], [0, 0, 1]])
    xyz = p[:, :3] @ rot.T
    out = np.concatenate([xyz, p[:, 3:4], lik[:, None]], axis=1)
    return out.astype(np.float32), yaw, rot, src


def gt_box_frustum(kitti3d, r0, tr, rot, yaw):
    """The label's 3D box as the release's dataset script makes it: camera
    box (x, y, z, l, h, w, ry) -> the fork's Box3DMode.convert to LiDAR
    (bottom centre, x_size l, y_size w, z_size h, yaw), centre turned by the
    frustum rotation, yaw - frustum yaw (not wrapped, as the release)."""
    from mmdet3d.structures.bbox_3d import Box3DMode
    cam = kitti3d[None, (3, 4, 5, 2, 0, 1, 6)].copy()
    lidar = Box3DMode.convert(
        cam, src=Box3DMode.CAM, dst=Box3DMode.LIDAR,
        rt_mat=np.linalg.inv(r0.astype(np.float32) @ tr.astype(np.float32)))
    b = np.asarray(lidar, dtype=np.float64).copy()
    b[:, :3] = b[:, :3] @ rot.T
    b[:, -1] -= yaw
    return b[0].astype(np.float32)


def points_in_box(points, box):
    """mmcv's points_in_boxes rule (float64): |z - (cz + h/2)| <= h/2, and in
    the box frame |local x| < l/2, |local y| < w/2 (strict)."""
    p = points[:, :3].astype(np.float64)
    cx, cy, cz, dx, dy, dz, rz = [float(v) for v in box]
    cz = cz + dz / 2
    sx, sy = p[:, 0] - cx, p[:, 1] - cy
    ca, sa = np.cos(-rz), np.sin(-rz)
    lx = sx * ca - sy * sa
    ly = sx * sa + sy * ca
    return ((np.abs(p[:, 2] - cz) <= dz / 2) & (lx > -dx / 2) &
            (lx < dx / 2) & (ly > -dy / 2) & (ly < dy / 2))


def load_frustums(root):
    frustums = []
    for frame in FRAMES:
        p2, r0, tr = read_calib(root / 'calib' / f'{frame}.txt')
        pts = np.fromfile(root / 'velodyne' / f'{frame}.bin',
                          dtype=np.float32).reshape(-1, 4)
        taken = 0
        for row, cls, box, k3d in read_labels(root / 'label_2' /
                                              f'{frame}.txt'):
            if taken >= MAX_PER_FRAME:
                break
            fp, yaw, rot, src = frustum_of(pts, p2, r0, tr, box)
            if len(fp) <= MIN_POINTS:
                continue
            gt = gt_box_frustum(k3d, r0, tr, rot, yaw)
            frustums.append(dict(
                frame=frame, label_row=row, cls=cls, label=CLASSES.index(cls),
                box2d=box, points=fp, yaw=yaw, src_index=src, gt_box=gt,
                seg_mask=points_in_box(fp, gt)))
            taken += 1
    return frustums


# ---------------------------------------------------------------- model ----
def build_model(release_src, seed, keys_tsv):
    from mmengine.config import Config
    from mmdet3d.registry import MODELS
    cfg = Config.fromfile(str(release_src / 'src' / 'model_configs' /
                              'frustum_pointnet.py'))
    import logging
    import warnings
    from mmengine.logging import MMLogger
    MMLogger.get_instance('mmengine').setLevel(logging.WARNING)
    warnings.filterwarnings('ignore', 'Unnecessary conv bias')
    torch.manual_seed(seed)
    model = MODELS.build(cfg.model)
    model.init_weights()
    # BN affine parameters default to (1, 0) and mmcv's ConvModule init sets
    # conv biases to 0: draw them so the parity test exercises them.
    g = torch.Generator().manual_seed(seed + 1)
    for mod in model.modules():
        if isinstance(mod, BN_TYPES):
            n = mod.num_features
            mod.weight.data = 0.5 + torch.rand(n, generator=g)
            mod.bias.data = 0.1 * torch.randn(n, generator=g)
    from mmcv.cnn import ConvModule
    for mod in model.modules():
        if isinstance(mod, ConvModule) and mod.conv.bias is not None:
            mod.conv.bias.data = 0.1 * torch.randn(mod.conv.out_channels,
                                                   generator=g)
    check_keys(model, keys_tsv)
    return model, cfg


def check_keys(model, keys_tsv):
    want = []
    for line in Path(keys_tsv).read_text().splitlines():
        if line.strip():
            k, shape = line.split('\t')
            want.append((k, json.loads(shape)))
    sd = model.state_dict()
    got = [(k, list(v.shape)) for k, v in sd.items()]
    assert got == want, 'state_dict differs from ' + str(keys_tsv) + ': ' + \
        str(sorted(set(map(str, got)) ^ set(map(str, want)))[:10])
    n_par = sum(v.numel() for k, v in sd.items()
                if not k.endswith(('running_mean', 'running_var',
                                   'num_batches_tracked')))
    assert n_par == 1885868, n_par
    return len(got), n_par


class DrawRecorder:
    """Stands in for numpy inside the release's frustum_pointnet module (its
    global `np`): everything is numpy's, but np.random.choice results are
    recorded in call order. Behaviour is unchanged (same generator)."""

    def __init__(self):
        self.calls = []
        rec = self

        class _Random:
            def __getattr__(self, name):
                return getattr(np.random, name)

            def choice(self, *a, **k):
                r = np.random.choice(*a, **k)
                rec.calls.append(np.asarray(r).copy())
                return r

        self.random = _Random()

    def __getattr__(self, name):
        return getattr(np, name)


def make_samples(frustums, with_gt):
    from mmengine.structures import InstanceData
    from mmdet3d.structures import (Det3DDataSample, LiDARInstance3DBoxes,
                                    PointData)
    samples = []
    for f in frustums:
        oh = torch.zeros(len(CLASSES), dtype=torch.float32)
        oh[f['label']] = 1
        ds = Det3DDataSample()
        ds.set_metainfo(dict(one_hot_vector=oh,
                             box_type_3d=LiDARInstance3DBoxes,
                             box_mode_3d='LiDAR', sample_idx=f['frame']))
        if with_gt:
            gi = InstanceData()
            gi.bboxes_3d = LiDARInstance3DBoxes(
                torch.from_numpy(f['gt_box'][None].copy()))
            gi.labels_3d = torch.tensor([f['label']], dtype=torch.long)
            ds.gt_instances_3d = gi
            ps = PointData()
            ps.pts_semantic_mask = torch.from_numpy(
                f['seg_mask'].astype(np.int64))
            ds.gt_pts_seg = ps
        samples.append(ds)
    inputs = dict(points=[torch.from_numpy(f['points'].copy())
                          for f in frustums])
    return inputs, samples


class Capture:
    """Forward hooks and a wrapper of model._forward that record every
    intermediate of one _forward (cloned at once: predict() later modifies
    the output slices in place, extract_feat empties sa_features[0])."""

    def __init__(self, model):
        self.model = model
        self.t = {}
        self.handles = []
        self.orig_forward = model._forward
        m = model

        def save(name, x):
            self.t[name] = x.detach().clone()

        def sa_dict(prefix):
            def hook(_mod, _inp, out):
                for key in ('sa_xyz', 'sa_features', 'sa_indices'):
                    for k, v in enumerate(out[key]):
                        if v is not None:
                            save(f'{prefix}{key}.{k}', v)
            return hook

        def pre(name):
            def hook(_mod, inp):
                save(name, inp[0])
            return hook

        def post(name):
            def hook(_mod, _inp, out):
                save(name, out)
            return hook

        H = self.handles
        H.append(m.seg_backbone.register_forward_pre_hook(pre('points')))
        H.append(m.seg_backbone.register_forward_hook(sa_dict('')))
        for i, fp in enumerate(m.seg_decode_head.FP_modules):
            H.append(fp.register_forward_hook(post(f'fp.{i}')))
        H.append(m.tnet.register_forward_pre_hook(pre('tnet_input')))
        H.append(m.box_estimation_backbone.register_forward_pre_hook(
            pre('box_input')))
        H.append(m.box_estimation_backbone.register_forward_hook(
            sa_dict('box_')))
        for i, bn in enumerate(m.bn_layers):
            H.append(bn.register_forward_hook(post(f'fc_bn.{i}')))
        H.append(m.output_fc.register_forward_hook(post('outputs')))

        def wrapped(*a, **k):
            ret = self.orig_forward(*a, **k)
            names = ['sampled_indices', 'one_hot', 'seg_logits', 'seg_center',
                     'tnet_center']
            for n, v in zip(names, ret[:5]):
                if n == 'sampled_indices':
                    self.t[n] = torch.stack(v).long()
                else:
                    save(n, v)
            return ret

        model._forward = wrapped

    def close(self):
        for h in self.handles:
            h.remove()
        self.model._forward = self.orig_forward


def run_forward(model, frustums, inputs, samples, draw_seed, mode):
    """One predict() or loss() with np.random seeded to draw_seed; returns
    the captured tensors, the recorded draws resolved into indices, and the
    result of the call."""
    fpn = importlib.import_module('mmdet3d.models.detectors.frustum_pointnet')
    rec = DrawRecorder()
    fpn.np = rec
    cap = Capture(model)
    np.random.seed(draw_seed)
    try:
        if mode == 'predict':
            with torch.no_grad():
                res = model.predict(inputs, samples)
        else:
            res = model.loss(inputs, samples)
    finally:
        cap.close()
        fpn.np = np
    t = cap.t
    B = len(frustums)
    draws = rec.calls
    # first draw: one call per frustum, in batch order
    N = t['points'].shape[1]
    sidx = t['sampled_indices']
    for i, f in enumerate(frustums):
        n = len(f['points'])
        d = draws[i].astype(np.int64)
        full = d if n > N else np.concatenate([np.arange(n), d])
        assert np.array_equal(full, sidx[i].numpy()), i
        assert torch.equal(t['points'][i],
                           inputs['points'][i][sidx[i]]), i
    # second draw: one call per frustum with a predicted object point
    mask = torch.argmax(t['seg_logits'].transpose(1, 2), dim=-1)
    S = t['box_input'].shape[1]
    seg_choice = torch.zeros((B, S), dtype=torch.int64)
    it = iter(draws[B:])
    for i in range(B):
        pos = torch.where(mask[i, :] > 0.5)[0]
        if len(pos) == 0:
            continue
        d = next(it).astype(np.int64)
        c = d if len(pos) > S else np.concatenate([np.arange(len(pos)), d])
        seg_choice[i] = pos[torch.from_numpy(c)]
    assert next(it, None) is None, 'unexpected extra draws'
    # the gathered points must be what T-Net saw
    seg_pts = torch.stack([t['points'][i, seg_choice[i], :]
                           for i in range(B)])
    assert torch.equal(t['tnet_input'],
                       (seg_pts[..., :3] - t['seg_center'].unsqueeze(1))
                       .transpose(1, 2).contiguous())
    t['mask'] = mask
    t['seg_choice'] = seg_choice
    t['num_seg_points'] = torch.tensor([S], dtype=torch.int64)
    t['box_features'] = t['box_sa_features.3'].squeeze(2)
    for i in range(len(model.bn_layers)):
        t[f'fc.{i}'] = torch.relu(t.pop(f'fc_bn.{i}'))
    del t['tnet_input']
    t['draws'] = [d.tolist() for d in draws]
    return t, res


BN_TYPES = (torch.nn.modules.batchnorm._BatchNorm, )


def calibrate_bn(model, inputs, samples, frustums, draw_seed, passes=3):
    """BN running statistics from real frustums: BN layers (only) in train
    mode with momentum None (cumulative average) and reset statistics,
    `passes` predict() passes without grad (np.random seeded), then eval."""
    model.eval()
    saved = {}
    for mod in model.modules():
        if isinstance(mod, BN_TYPES):
            saved[mod] = mod.momentum
            mod.reset_running_stats()
            mod.momentum = None
            mod.train()
    for k in range(passes):
        run_forward(model, frustums, inputs, samples, draw_seed + k,
                    'predict')
    model.eval()
    for mod, mom in saved.items():
        mod.momentum = mom


def balance_seg(model, inputs, samples, frustums, draw_seed):
    """mmdet3d's conv_seg init (std 0.01, bias 0) splits the points at
    random; set its bias so that the median point of the batch sits on the
    decision boundary (about half the points predicted as object)."""
    t, _ = run_forward(model, frustums, inputs, samples, draw_seed, 'predict')
    lg = t['seg_logits']
    diff = (lg[:, 1] - lg[:, 0]).flatten()
    med = float(diff.median())
    b = model.seg_decode_head.conv_seg.bias
    b.data[1] -= med / 2
    b.data[0] += med / 2
    return med


def margins(t):
    """Smallest distances to the forward's decision boundaries."""
    lg = t['seg_logits']
    seg = (lg[:, 1] - lg[:, 0]).abs().min()
    out = t['outputs']

    def gap(x):
        s = x.sort(dim=-1, descending=True).values
        return float((s[:, 0] - s[:, 1]).min())
    return dict(seg_logit_gap=float(seg),
                size_cls_gap=gap(out[:, 12:15]),
                heading_cls_gap=gap(out[:, 27:39]))


# -------------------------------------------------------- op self-check ----
def literal_fps(xyz, m):
    """Per-thread transcription of furthest_point_sampling_forward_cuda_kernel
    for one batch element (slow; numpy float32)."""
    n = len(xyz)
    T = mmcv_ext_standin.fps_block_size(n)
    x = xyz.astype(np.float32)
    temp = np.full(n, np.float32(1e10), dtype=np.float32)
    idx = [0]
    old = 0
    for _ in range(1, m):
        dists = np.zeros(T, dtype=np.float32)
        dists_i = np.zeros(T, dtype=np.int64)
        for tid in range(T):
            best, besti = np.float32(-1), 0
            for k in range(tid, n, T):
                dx = x[k, 0] - x[old, 0]
                dy = x[k, 1] - x[old, 1]
                dz = x[k, 2] - x[old, 2]
                d = np.float32(np.float32(dx * dx) + np.float32(dy * dy))
                d = np.float32(d + np.float32(dz * dz))
                d2 = min(d, temp[k])
                temp[k] = d2
                if d2 > best:
                    best, besti = d2, k
            dists[tid], dists_i[tid] = best, besti
        h = T // 2
        while h >= 1:
            for tid in range(h):
                v1, v2 = dists[tid], dists[tid + h]
                i1, i2 = dists_i[tid], dists_i[tid + h]
                dists[tid] = max(v1, v2)
                dists_i[tid] = i2 if v2 > v1 else i1
            h //= 2
        old = int(dists_i[0])
        idx.append(old)
    return np.array(idx)


def literal_ball_query(xyz, centres, r_min, r_max, ns):
    x = xyz.astype(np.float32)
    r1 = np.float32(r_min) * np.float32(r_min)
    r2 = np.float32(r_max) * np.float32(r_max)
    out = np.zeros((len(centres), ns), dtype=np.int64)
    for j, c in enumerate(centres.astype(np.float32)):
        cnt = 0
        for k in range(len(x)):
            dx, dy, dz = c[0] - x[k, 0], c[1] - x[k, 1], c[2] - x[k, 2]
            d2 = np.float32(np.float32(np.float32(dx * dx) +
                                       np.float32(dy * dy)) +
                            np.float32(dz * dz))
            if d2 == 0 or (d2 >= r1 and d2 < r2):
                if cnt == 0:
                    out[j, :] = k
                out[j, cnt] = k
                cnt += 1
                if cnt >= ns:
                    break
    return out


def literal_three_nn(unknown, known):
    out_d = np.zeros((len(unknown), 3), dtype=np.float32)
    out_i = np.zeros((len(unknown), 3), dtype=np.int64)
    for j, u in enumerate(unknown.astype(np.float32)):
        b = [np.float32(np.inf)] * 3
        bi = [0, 0, 0]
        for k, p in enumerate(known.astype(np.float32)):
            dx, dy, dz = u[0] - p[0], u[1] - p[1], u[2] - p[2]
            d = np.float32(np.float32(np.float32(dx * dx) +
                                      np.float32(dy * dy)) +
                           np.float32(dz * dz))
            if d < b[0]:
                b = [d, b[0], b[1]]
                bi = [k, bi[0], bi[1]]
            elif d < b[1]:
                b = [b[0], d, b[1]]
                bi = [bi[0], k, bi[1]]
            elif d < b[2]:
                b[2], bi[2] = d, k
        out_d[j], out_i[j] = b, bi
    return out_d, out_i


def self_check_ops(t, frustum_ids=(0, 1, 2, 5)):
    """The stand-in's vectorised ops against the literal transcriptions on
    the fixture's own inputs: FPS of seg SA1 (128 of 128, with the padded
    duplicates of small frustums), seg SA2 (32 of 128) and box SA1 (32 of
    S); ball query r 0.8 / 128 of seg SA1; three_nn of FP level 1 -> 0."""
    from mmcv.ops import ball_query, furthest_point_sample, three_nn
    S = t['box_input'].shape[1]
    with np.errstate(over='ignore'):
        for i in frustum_ids:
            xyz = t['points'][i:i + 1, :, :3].contiguous()
            fps = furthest_point_sample(xyz, 128)[0].long().numpy()
            assert np.array_equal(fps, literal_fps(xyz[0].numpy(), 128)), i
            assert np.array_equal(fps, t['sa_indices.1'][i].numpy()), i
            l2 = literal_fps(t['sa_xyz.1'][i].numpy(), 32)
            assert np.array_equal(t['sa_indices.1'][i].numpy()[l2],
                                  t['sa_indices.2'][i].numpy()), i
            b1 = literal_fps(t['box_sa_xyz.0'][i].numpy(), 32)
            assert np.array_equal(b1, t['box_sa_indices.1'][i].numpy()), i
            assert S == t['box_sa_xyz.0'].shape[1]
            c = t['sa_xyz.1'][i:i + 1].contiguous()
            bq = ball_query(0.0, 0.8, 128, xyz, c)[0].long().numpy()
            assert np.array_equal(bq, literal_ball_query(
                xyz[0].numpy(), c[0].numpy(), 0.0, 0.8, 128)), i
            d, k = three_nn(xyz, c)
            ld, lk = literal_three_nn(xyz[0].numpy(), c[0].numpy())
            assert np.array_equal(k[0].long().numpy(), lk), i
            assert np.array_equal(d[0].numpy(), np.sqrt(ld)), i
    return len(frustum_ids)


# ------------------------------------------------------------- training ----
LOSS_NAMES = ['loss_seg', 'loss_tnet', 'loss_center', 'loss_size_reg',
              'loss_size_cls', 'loss_heading_reg', 'loss_heading_cls',
              'loss_corner']


def pick_train_batch(frustums):
    """TRAIN_BATCH frustums: round-robin over the classes (Car, Pedestrian,
    Cyclist) in frustum order, so that every class present is in it."""
    by_cls = {c: [i for i, f in enumerate(frustums) if f['cls'] == c]
              for c in ['Car', 'Pedestrian', 'Cyclist']}
    out = []
    while len(out) < TRAIN_BATCH and any(by_cls.values()):
        for c in ['Car', 'Pedestrian', 'Cyclist']:
            if by_cls[c] and len(out) < TRAIN_BATCH:
                out.append(by_cls[c].pop(0))
    return sorted(out)


def train_steps(model, cfg, frustums, seed, fixed=False):
    """TRAIN_STEPS optimizer steps from the model's current weights; with
    `fixed`, under fixed_loss() instead of the release's loss(), and every key
    prefixed 'fixed.'."""
    import types
    from mmengine.optim import build_optim_wrapper
    model.train()
    for mod in model.modules():
        if isinstance(mod, torch.nn.Dropout):
            mod.p = 0.0
    ow = build_optim_wrapper(model, cfg.optim_wrapper)
    opt = ow.optimizer
    assert type(opt) is torch.optim.AdamW
    # The release's schedule from its config, built by mmengine: the iteration-based warm-up
    # (LinearLR from 0.001x) steps after every optimizer step, as mmengine's
    # ParamSchedulerHook.after_train_iter does; the plateau scheduler is by epoch and does
    # not act within these steps.
    from mmengine.registry import PARAM_SCHEDULERS
    import copy
    schedulers = [PARAM_SCHEDULERS.build(sc, default_args=dict(optimizer=ow, epoch_length=1000))
                  for sc in copy.deepcopy(cfg.param_scheduler)]
    clip = dict(cfg.optim_wrapper.clip_grad)
    inputs, samples = make_samples(frustums, with_gt=True)
    steps = []
    tensors = {}
    for s in range(1, TRAIN_STEPS + 1):
        lr = opt.param_groups[0]['lr']
        draw_seed = seed + 1000 + s
        release_loss = model.loss
        if fixed:
            model.loss = types.MethodType(fixed_loss, model)
        try:
            t, losses = run_forward(model, frustums, inputs, samples,
                                    draw_seed, 'loss')
        finally:
            model.loss = release_loss
        assert list(losses) == LOSS_NAMES, list(losses)
        total, log_vars = model.parse_losses(losses)  # mmengine's sum
        opt.zero_grad()
        total.backward()
        params = [p for p in model.parameters()
                  if p.requires_grad and p.grad is not None]
        if s == 1 and not fixed:
            # per-parameter gradient norms of the first step (before clipping)
            for k, prm in model.named_parameters():
                if prm.grad is not None:
                    tensors[f'step1.grad_norm.{k}'] = prm.grad.detach().norm().reshape(1)
        gnorm = torch.nn.utils.clip_grad_norm_(params, **clip)
        opt.step()
        for sc in schedulers:
            if not sc.by_epoch:
                sc.step()
        p = f'fixed.step{s}.' if fixed else f'step{s}.'
        tensors[p + 'lr'] = torch.tensor([lr], dtype=torch.float64)
        for k in ('sampled_indices', 'points', 'seg_choice',
                  'num_seg_points', 'mask', 'seg_logits', 'seg_center',
                  'tnet_center', 'outputs'):
            tensors[p + k] = t[k]
        if s == 1 and not fixed:
            # the box net's inputs, sampling and features of the first step (training mode),
            # to tell a discrete divergence from a numerical one
            for k in ('box_input', 'box_sa_indices.1', 'box_sa_indices.2', 'box_features', 'fc.0'):
                tensors[p + k] = t[k]
        for k in LOSS_NAMES:
            tensors[p + k] = losses[k].detach().reshape(1)
        tensors[p + 'loss_total'] = total.detach().reshape(1)
        tensors[p + 'grad_norm'] = gnorm.detach().reshape(1)
        steps.append(dict(step=s, draw_seed=draw_seed, lr=lr,
                          num_seg_points=int(t['num_seg_points'][0]),
                          losses={k: float(losses[k]) for k in LOSS_NAMES},
                          loss_total=float(total), grad_norm=float(gnorm),
                          draw_lengths=[len(d) for d in t['draws']]))
    for k, v in model.state_dict().items():
        tensors[('fixed.final.' if fixed else 'final.') + k] = v.detach().clone()
    opt_info = dict(type='AdamW', **{k: v for k, v in opt.defaults.items()
                                     if isinstance(v, (int, float, tuple,
                                                       bool, type(None)))},
                    clip_grad=clip)
    return tensors, steps, opt_info


# ------------------------------------------------------- the fixed loss ----
def fixed_loss(self, batch_inputs_dict, batch_data_samples, **kwargs):
    """hlcf's `LossKind::Fixed` written from its specification (crates/train
    /src/loss.rs), on the release's own training forward: the release's eight
    terms and weights with its three bugs fixed: cross-entropy on the raw
    size and heading logits (no softmax first), the heading-residual target
    wrapped to [-pi, pi) before normalising, and the corner loss on the
    de-normalised box (anchor * (1 + residual), bin + residual * pi / bins)
    against the ground truth and the ground truth turned by pi."""
    import torch.nn.functional as F
    from mmdet3d.structures import LiDARInstance3DBoxes
    (sampled, _one_hot, seg_logits, seg_center, tnet_center, res_center,
     size_reg, size_logits, head_reg, head_logits) = self._forward(
         batch_inputs_dict, batch_data_samples, train=True)
    B = seg_logits.shape[0]
    A = len(self.anchors)
    H = len(self.rotations)
    rows = torch.arange(B)
    seg_t = torch.stack([d.gt_pts_seg.pts_semantic_mask[sampled[i]]
                         for i, d in enumerate(batch_data_samples)]).long()
    gt = torch.cat([d.gt_instances_3d.bboxes_3d.tensor[0:1]
                    for d in batch_data_samples])
    labels = torch.cat([d.gt_instances_3d.labels_3d[0:1]
                        for d in batch_data_samples])
    beta = 1.0 / 9.0

    def sl1(d):
        d = d.abs()
        return torch.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta)

    anchors = seg_logits.new_tensor(self.anchors)            # [A, 3]
    bins = seg_logits.new_tensor(self.rotations)             # [H]
    centre_tnet = seg_center + tnet_center
    centre = centre_tnet + res_center
    cgt = gt[:, :3]
    loss_seg = F.cross_entropy(seg_logits, seg_t)
    loss_tnet = 5.0 * sl1(centre_tnet - cgt).mean()
    loss_center = 1.0 * sl1(centre - cgt).mean()
    size_reg = size_reg.view(B, A, 3)
    size_t = (gt[:, None, 3:6] - anchors[None]) / anchors[None]
    w = torch.zeros(B, A, 3)
    w[rows, labels] = 1
    loss_size_reg = 5.0 * (sl1(size_reg - size_t) * w).sum() / w.sum()
    loss_size_cls = 1.0 * F.cross_entropy(size_logits, labels)
    two_pi = 2 * np.pi

    def wrap(v):
        return v - torch.floor(v / two_pi + 0.5) * two_pi

    g = wrap(gt[:, 6])
    per = two_pi / H
    head_cls = (torch.remainder(g + np.pi + per / 2, two_pi) / per).long()
    head_cls = head_cls.clamp(max=H - 1)
    head_t = wrap(g[:, None] - bins[None]) / (np.pi / H)
    hw = torch.zeros(B, H)
    hw[rows, head_cls] = 1
    loss_heading_reg = 10.0 * (sl1(head_reg - head_t) * hw).sum() / hw.sum()
    loss_heading_cls = 1.0 * F.cross_entropy(head_logits, head_cls)
    dims = anchors[labels] * (1 + size_reg[rows, labels])
    yaw = bins[head_cls] + head_reg[rows, head_cls] * (np.pi / H)
    pred = LiDARInstance3DBoxes(torch.cat([centre, dims, yaw[:, None]], 1))
    turned = gt.clone()
    turned[:, 6] = turned[:, 6] + np.pi
    cp = pred.corners
    d0 = ((cp - LiDARInstance3DBoxes(gt).corners) ** 2).sum(-1).sqrt().sum(-1)
    d1 = ((cp - LiDARInstance3DBoxes(turned).corners) ** 2).sum(-1).sqrt().sum(-1)
    loss_corner = 0.1 * torch.minimum(d0, d1).mean()
    return dict(loss_seg=loss_seg, loss_tnet=loss_tnet, loss_center=loss_center,
                loss_size_reg=loss_size_reg, loss_size_cls=loss_size_cls,
                loss_heading_reg=loss_heading_reg,
                loss_heading_cls=loss_heading_cls, loss_corner=loss_corner)


def fixed_step1(model, frustums, seed):
    """The first training step's loss terms and gradient norms under the fixed
    loss (same weights, batch and draws as the release's first step)."""
    import types
    model.train()
    for mod in model.modules():
        if isinstance(mod, torch.nn.Dropout):
            mod.p = 0.0
    release_loss = model.loss
    model.loss = types.MethodType(fixed_loss, model)
    try:
        inputs, samples = make_samples(frustums, with_gt=True)
        model.zero_grad()
        _, losses = run_forward(model, frustums, inputs, samples,
                                seed + 1000 + 1, 'loss')
    finally:
        model.loss = release_loss
    assert list(losses) == LOSS_NAMES, list(losses)
    total, _ = model.parse_losses(losses)
    total.backward()
    out = {f'fixed_step1.{k}': losses[k].detach().reshape(1) for k in LOSS_NAMES}
    out['fixed_step1.loss_total'] = total.detach().reshape(1)
    sq = 0.0
    for k, prm in model.named_parameters():
        if prm.grad is not None:
            n = prm.grad.detach().norm()
            out[f'fixed_step1.grad_norm.{k}'] = n.reshape(1)
            sq += float(n) ** 2
    out['fixed_step1.grad_norm'] = torch.tensor([sq ** 0.5])
    model.zero_grad()
    return out


# ----------------------------------------------------------------- main ----
def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def finalize(tensors):
    out = {}
    for k, v in tensors.items():
        v = v.detach().cpu().contiguous()
        if v.is_floating_point():
            v = v.to(torch.float32)
        else:
            v = v.to(torch.int64)
        out[k] = v.clone().contiguous()
    return out


def describe(tensors):
    return {k: [str(v.dtype).replace('torch.', ''), list(v.shape)]
            for k, v in sorted(tensors.items())}


def main():
    args = parse_args()
    t0 = time.time()
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    release_src = args.release_src.resolve()
    mmdet3d, pkg_root = import_release(release_src)
    from safetensors.torch import save_file

    frustums = load_frustums(args.data_root)
    B = len(frustums)
    print(f'{B} frustums: ' + ', '.join(
        f"{f['frame']}:{f['label_row']} {f['cls']} n={len(f['points'])}"
        for f in frustums))
    inputs, samples = make_samples(frustums, with_gt=False)

    model, cfg = build_model(release_src, args.seed, args.keys)
    s_bn = args.seed + 100
    calibrate_bn(model, inputs, samples, frustums, s_bn)
    seg_median = balance_seg(model, inputs, samples, frustums, s_bn + 10)
    calibrate_bn(model, inputs, samples, frustums, s_bn + 20)
    model.eval()

    args.out.mkdir(parents=True, exist_ok=True)
    meta = dict(generator='tools/frustum_pointnet_reference/'
                'make_frustum_pointnet_fixtures.py',
                release_commit=args.release_commit,
                config='src/model_configs/frustum_pointnet.py',
                seed=args.seed, torch_version=str(torch.__version__),
                classes=list(CLASSES))
    ckpt = args.out / 'release_random.pth'
    init_sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    torch.save(dict(meta=meta, state_dict=model.state_dict()), ckpt)

    # ---- forward fixture (eval, predict) ----
    s_fwd = args.seed + 200
    t, (_, bboxes) = run_forward(model, frustums, inputs, samples, s_fwd,
                                 'predict')
    t2, (_, bboxes2) = run_forward(model, frustums, inputs, samples, s_fwd,
                                   'predict')
    assert torch.equal(bboxes, bboxes2) and t['draws'] == t2['draws']
    n_checked = self_check_ops(t)
    fwd = {k: v for k, v in t.items() if k != 'draws'}
    fwd['bboxes'] = bboxes
    fwd['one_hot'] = t['one_hot']
    for i, f in enumerate(frustums):
        fwd[f'raw_points.{i}'] = torch.from_numpy(f['points'])
    fwd['labels'] = torch.tensor([f['label'] for f in frustums])
    fwd['frustum_yaw'] = torch.tensor([f['yaw'] for f in frustums])
    fwd['box2d'] = torch.tensor(np.stack([f['box2d'] for f in frustums]))
    fwd['gt_bboxes_3d'] = torch.from_numpy(
        np.stack([f['gt_box'] for f in frustums]))
    fwd = finalize(fwd)
    fwd_path = args.out / 'forward.safetensors'
    save_file(fwd, str(fwd_path))
    marg = margins(t)

    # ---- training fixture ----
    train_info = None
    files = [ckpt, fwd_path]
    if not args.skip_train:
        batch_ids = pick_train_batch(frustums)
        tb = [frustums[i] for i in batch_ids]
        model.load_state_dict(init_sd)
        model.load_state_dict(init_sd)
        fixed = fixed_step1(model, tb, args.seed)
        model.load_state_dict(init_sd)
        ts, steps, opt_info = train_steps(model, cfg, tb, args.seed)
        ts.update(fixed)
        model.load_state_dict(init_sd)
        fts, fixed_steps, _ = train_steps(model, cfg, tb, args.seed, fixed=True)
        ts.update(fts)
        for j, f in enumerate(tb):
            ts[f'raw_points.{j}'] = torch.from_numpy(f['points'])
            ts[f'pts_semantic_mask.{j}'] = torch.from_numpy(
                f['seg_mask'].astype(np.int64))
        oh = torch.zeros(len(tb), len(CLASSES))
        oh[torch.arange(len(tb)), torch.tensor([f['label'] for f in tb])] = 1
        ts['one_hot'] = oh
        ts['gt_bboxes_3d'] = torch.from_numpy(
            np.stack([f['gt_box'] for f in tb]))
        ts['gt_labels_3d'] = torch.tensor([f['label'] for f in tb])
        ts['batch_index'] = torch.tensor(batch_ids)
        ts = finalize(ts)
        tr_path = args.out / 'train_release.safetensors'
        save_file(ts, str(tr_path))
        files.append(tr_path)
        train_info = dict(
            file=tr_path.name, batch_index=batch_ids,
            objects=[f"{f['frame']}:{f['label_row']} {f['cls']}" for f in tb],
            mode='model.train() with every nn.Dropout p = 0 (BN in train '
            'mode: batch statistics, running stats updated, momentum 0.1)',
            loss="the release's FrustumPointNet.loss() unchanged; total = "
            "mmengine BaseModel.parse_losses (sum of the 8 terms in dict "
            "order)",
            fixed_step1="fixed_step1.*: from the initial weights, the first "
            "step's batch and draws, the loss terms and per-parameter "
            "gradient norms (before clipping) of fixed_loss() (hlcf's "
            "LossKind::Fixed written from its specification; no optimizer "
            "step)",
            optimizer=opt_info,
            lr_schedule="the release config's param_scheduler built by mmengine "
            "(LinearLR from 0.001x over 1000 iterations, stepped after each "
            "optimizer step; ReduceOnPlateauLR by epoch, inactive here); "
            "step{k}.lr is the rate step k used",
            step_order='zero_grad, backward(total), clip_grad_norm_(params '
            'with grad, max_norm 10, norm_type 2), AdamW step',
            fixed_loss_steps="fixed.step{k}.* and fixed.final.*: the same steps "
            "under fixed_loss()",
            steps=steps, fixed_steps_record=fixed_steps, shapes=describe(ts))

    import mmcv
    import mmdet
    import mmengine
    import safetensors
    rel_files = ['src/model_configs/frustum_pointnet.py',
                 'src/mmdetection3d/mmdet3d/models/detectors/'
                 'frustum_pointnet.py']
    manifest = dict(
        generator=meta['generator'],
        options=dict(seed=args.seed, threads=args.threads,
                     skip_train=bool(args.skip_train)),
        release=dict(repo='quocthang0507/HybridLateCascadeFusion',
                     commit=args.release_commit,
                     mmdet3d_version=mmdet3d.__version__,
                     sha256={p: sha256(release_src / p) for p in rel_files}),
        versions=dict(python=platform.python_version(),
                      torch=torch.__version__, mmcv=mmcv.__version__,
                      mmengine=mmengine.__version__, mmdet=mmdet.__version__,
                      numpy=np.__version__,
                      safetensors=safetensors.__version__),
        seeds=dict(torch_init=args.seed, bn_affine_and_conv_bias=args.seed + 1,
                   bn_calibration_draws=[s_bn + k for k in range(3)] +
                   [s_bn + 20 + k for k in range(3)],
                   seg_balance_draws=s_bn + 10, forward_draws=s_fwd,
                   train_draws=[args.seed + 1000 + s
                                for s in range(1, TRAIN_STEPS + 1)]),
        weights=dict(
            init='torch.manual_seed(seed); MODELS.build(cfg.model); '
            "model.init_weights() (mmcv ConvModule kaiming, conv_seg "
            "N(0, 0.01), torch defaults for TNet / fc); then every BN "
            "weight U(0.5, 1.5), bias N(0, 0.1) and every ConvModule conv "
            "bias N(0, 0.1) (generator seed + 1)",
            bn_calibration='BN layers only in train mode, momentum None '
            '(cumulative average), statistics reset, 3 predict() passes '
            'over all frustums without grad; then conv_seg bias shifted '
            'by -/+ median/2 (median of logit1 - logit0 over the batch = '
            f'{seg_median:.6g}) and the BN statistics calibrated again '
            '(3 passes); eval(). num_batches_tracked = 3.',
            checkpoint='release_random.pth: torch.save({"meta", '
            '"state_dict"}) (zip)'),
        data=dict(root=str(args.data_root), frames=FRAMES,
                  selection=f'Car / Pedestrian / Cyclist rows of label_2 in '
                  f'file order, at most {MAX_PER_FRAME} per frame, frustum '
                  f'kept if n > {MIN_POINTS} points',
                  frustum="LiDAR points with x > 0 whose P2 R0_rect "
                  "Tr_velo_to_cam projection lies in the label_2 box "
                  "(inclusive); L = exp(-(u-xc)^2/(2w^2) - (v-yc)^2/(2h^2)); "
                  "yaw = atan2 of inv(R0 Tr) (inv(P2[:, :3]) [xc, yc, 1], 0); "
                  "points Rz(-yaw); (x, y, z, intensity, L) f32 in file "
                  "order; float64 maths",
                  gt_box="fork's Box3DMode.convert(CAM -> LIDAR) of (x, y, z, "
                  "l, h, w, ry) in float32, centre Rz(-yaw), yaw - frustum "
                  "yaw (not wrapped): LiDARInstance3DBoxes (bottom centre, "
                  "l, w, h, yaw)",
                  seg_mask="mmcv points_in_boxes rule in float64 on the "
                  "frustum points: |z - (cz + h/2)| <= h/2, |local x| < l/2, "
                  "|local y| < w/2",
                  objects=[dict(index=i, frame=f['frame'],
                                label_row=f['label_row'], cls=f['cls'],
                                label=f['label'], box2d=f['box2d'].tolist(),
                                num_points=len(f['points']),
                                frustum_yaw=f['yaw'],
                                gt_box=f['gt_box'].tolist(),
                                gt_points_inside=int(f['seg_mask'].sum()))
                           for i, f in enumerate(frustums)]),
        forward=dict(
            file=fwd_path.name, batch=B, mode='eval, model.predict()',
            num_points=int(fwd['points'].shape[1]),
            num_seg_points=int(fwd['num_seg_points'][0]),
            draws=dict(
                how="np.random.seed(forward_draws) before predict(); the "
                "release module's `np` is wrapped so every np.random.choice "
                "result is recorded (behaviour unchanged)",
                first='per frustum: choice(n, N, replace=False) if n > N '
                'else arange(n) ++ choice(n, N - n, replace=True); stored '
                'resolved as sampled_indices',
                second='per frustum with positives: choice over pos_indices '
                '(same rule with S), stored resolved as seg_choice = '
                'pos_indices[choices]; zeros for a frustum without '
                'positives',
                np_random_choice_calls=[len(d) for d in t['draws']]),
            margins=marg, ops_self_check_frustums=n_checked,
            shapes=describe(fwd)),
        train=train_info,
        stubs=[
            'mmcv._ext: tools/mmdet3d_reference/mmcv_ext_standin.py '
            '(pure-torch FPS, ball query, group/gather points, three_nn, '
            'three_interpolate with mmcv CUDA semantics; checked against '
            'literal kernel transcriptions on the fixture inputs)',
            'mmcv.ops.furthest_point_sample.FurthestPointSampling.forward: '
            'the same code with CPU allocations (mmcv allocates '
            'torch.cuda.IntTensor)',
            'registration: import mmdet.models and mmdet3d.models instead '
            'of mmdet3d.utils.register_all_modules (the fork\'s evaluation '
            'package compiles a numba.cuda kernel at import)',
            "the release module's global `np` during each forward: a "
            'recorder of np.random.choice results (delegates to numpy)'],
        files={},
        seconds=None)
    manifest['files'] = {p.name: dict(bytes=p.stat().st_size,
                                      sha256=sha256(p)) for p in files}
    manifest['seconds'] = round(time.time() - t0, 1)
    # the run time varies: keep it out of the deterministic manifest
    secs = manifest.pop('seconds')
    with open(args.out / 'manifest.json', 'w') as f:
        json.dump(manifest, f, indent=1)
        f.write('\n')
    for p in files + [args.out / 'manifest.json']:
        print(f'  {p}  {p.stat().st_size} B  sha256 {sha256(p)}')
    print(f'margins {marg}')
    print(f'done in {secs:.1f} s')


if __name__ == '__main__':
    main()
