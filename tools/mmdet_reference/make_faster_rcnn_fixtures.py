#!/usr/bin/env python3
"""Reference fixtures for hlcf's Faster R-CNN parity test (issue 12).

Builds the REAL mmdet 3.3.0 Faster R-CNN (two-stage detector, ResNet + FPN,
RPN, Shared2FC RoI head) on the CPU, configured as the HybridLateCascadeFusion
release configures it (../shared/reference/RELEASED_CODE_FACTS.md, "RGB
branch": 4 anchors per location, ratios [0.5, 1, 2, 3], 3 classes, soft-NMS
at test time), with mmcv-lite and the stand-in `mmcv._ext` of
../mmdet3d_reference/mmcv_ext_standin.py (nms, softnms, roi_align).

Random weights; the backbone's BatchNorm statistics are calibrated on a real
KITTI image, and the heads are scaled so that scores and box deltas spread
(the stock init gives every class score 0.25 and every delta 0).

Models:
  tiny  (committed, tests/fixtures/faster_rcnn/): ResNet-101's depth
        (3, 4, 23, 3 bottlenecks) with base_channels 8, FPN and heads
        16 wide, fc 32; on a 200x400 crop of 000107's image_2, resized with
        the release's Resize op at a reduced scale (480, 288).
  full  (--full, not committed, default /work/frcnn_full/): the release's
        config unchanged on the whole image_2 / image_3 of 000107 (for the
        full-size check and the benchmark).

Also written: the release's resize (scale (1333, 800), cv2 bilinear) of the
real 1242x375 image_2 and image_3 of 000107, every 4th row, so the Rust test
can check its own resize against mmcv's.

Run by a maintainer, not by CI:
    /work/venv-mm/bin/python tools/mmdet_reference/make_faster_rcnn_fixtures.py
See README.md beside this file.
"""

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / 'mmdet3d_reference'))
import mmcv_ext_standin  # noqa: E402

mmcv_ext_standin.install()

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import mmdet  # noqa: E402
from mmengine.config import Config  # noqa: E402
from mmengine.structures import InstanceData  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

from mmdet.utils import register_all_modules  # noqa: E402
from mmdet.registry import MODELS  # noqa: E402
from mmdet.structures import DetDataSample  # noqa: E402
from mmdet.structures.bbox import bbox2roi  # noqa: E402
from mmdet.datasets.transforms import Resize  # noqa: E402

register_all_modules()

MMDET_CFG = Path(mmdet.__file__).parent / '.mim/configs/faster_rcnn/faster-rcnn_r101_fpn_1x_coco.py'
REPO = HERE.parent.parent
BN_TYPES = (torch.nn.BatchNorm2d,)

# The release's image test pipeline scale and the tiny fixture's.
RELEASE_SCALE = (1333, 800)
TINY_SCALE = (480, 288)
TINY_CROP = (120, 320, 380, 780)  # rows y0:y1, cols x0:x1 of image_2


def release_config():
    """The release's Faster R-CNN (src/model_configs/faster_rcnn.py, as the facts file states)."""
    cfg = Config.fromfile(str(MMDET_CFG))
    m = cfg.model
    m.backbone.init_cfg = None  # no download: random weights
    m.rpn_head.anchor_generator.ratios = [0.5, 1.0, 2.0, 3.0]
    m.rpn_head.anchor_generator.scales = [4]
    m.roi_head.bbox_head.num_classes = 3
    m.test_cfg.rpn.nms_pre = 1000
    m.test_cfg.rpn.max_per_img = 1000
    m.test_cfg.rpn.nms = dict(type='nms', iou_threshold=0.7)
    m.test_cfg.rpn.min_bbox_size = 0
    m.test_cfg.rcnn.score_thr = 0.05
    m.test_cfg.rcnn.nms = dict(type='soft_nms', iou_threshold=0.7)
    m.test_cfg.rcnn.max_per_img = 100
    return cfg


def tiny_config():
    cfg = release_config()
    m = cfg.model
    m.backbone.base_channels = 8
    m.neck.in_channels = [32, 64, 128, 256]
    m.neck.out_channels = 16
    m.rpn_head.in_channels = 16
    m.rpn_head.feat_channels = 16
    m.roi_head.bbox_roi_extractor.out_channels = 16
    m.roi_head.bbox_head.in_channels = 16
    m.roi_head.bbox_head.fc_out_channels = 32
    return cfg


def config_numbers(cfg, scale):
    """What the Rust model config needs, as JSON (hlcf's FasterRcnnConfig)."""
    m = cfg.model
    ag = m.rpn_head.anchor_generator
    return dict(
        depth=m.backbone.depth,
        base_channels=m.backbone.get('base_channels', 64),
        fpn_channels=m.neck.out_channels,
        fc_channels=m.roi_head.bbox_head.fc_out_channels,
        num_classes=m.roi_head.bbox_head.num_classes,
        anchor_ratios=list(ag.ratios),
        anchor_scales=list(ag.scales),
        anchor_strides=list(ag.strides),
        resize_scale=list(scale),
        rpn=dict(m.test_cfg.rpn),
        rcnn=dict(m.test_cfg.rcnn),
    )


def build(cfg, seed):
    torch.manual_seed(seed)
    model = MODELS.build(cfg.model)
    model.init_weights()
    # BN affine parameters: drawn (init gives (1, 0), and zero_init_residual
    # zeroes every bottleneck's last gamma) so the parity test exercises them.
    # The last BN of each bottleneck (norm3) gets a small gamma (0.1-0.3): mmdet's init sets it
    # to 0 (zero_init_residual) and trained ResNets keep it small, so each residual branch adds
    # a fraction of the identity. With gammas near 1 instead, the 33 branches of ResNet-101
    # amplify f32 rounding differences (summation order of the convs) to 2.4e-4 of C5.
    g = torch.Generator().manual_seed(seed + 1)
    for name, mod in model.named_modules():
        if isinstance(mod, BN_TYPES):
            n = mod.num_features
            if name.endswith('.bn3'):
                mod.weight.data = 0.1 + 0.2 * torch.rand(n, generator=g)
            else:
                mod.weight.data = 0.5 + torch.rand(n, generator=g)
            mod.bias.data = 0.1 * torch.randn(n, generator=g)
    return model.eval()


def read_bgr(path):
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # mmcv.imread's cv2 backend: BGR uint8
    if img is None:
        raise SystemExit(f'{path}: unreadable image')
    return img


def make_inputs(model, img_bgr, scale):
    """The release's test pipeline: Resize(keep_ratio) then DetDataPreprocessor."""
    r = Resize(scale=scale, keep_ratio=True)
    res = r.transform(dict(img=img_bgr, img_shape=img_bgr.shape[:2], ori_shape=img_bgr.shape[:2]))
    resized = res['img']
    ds = DetDataSample()
    ds.set_metainfo(dict(img_shape=res['img_shape'], ori_shape=img_bgr.shape[:2],
                         scale_factor=res['scale_factor'], img_id=0))
    chw = torch.from_numpy(np.ascontiguousarray(resized.transpose(2, 0, 1)))
    data = model.data_preprocessor(dict(inputs=[chw], data_samples=[ds]), training=False)
    return resized, data['inputs'], data['data_samples']


def calibrate_bn(model, inputs):
    """BN statistics of the real image's activations (batch statistics of one pass)."""
    for mod in model.modules():
        if isinstance(mod, BN_TYPES):
            mod.reset_running_stats()
            mod.momentum = None  # cumulative average: one pass gives that pass's statistics
            mod.train()
    with torch.no_grad():
        model.backbone(inputs)
    model.eval()


def scale_conv_to(layer, x, target_std):
    """Redraw a head layer from N(0, 1), scaled so its outputs have `target_std` on `x`, each
    output centred on `x` (ReLU features are all positive, so raw N(0, 1) weights give every
    output a large common offset, and one class would win everywhere)."""
    with torch.no_grad():
        layer.weight.normal_()
        layer.bias.zero_()
        xs = x if isinstance(x, (list, tuple)) else [x]
        outs = [layer(t) for t in xs]
        # per output channel: [C, everything else]
        flat = torch.cat([o.transpose(0, 1).reshape(o.shape[1], -1) for o in outs], 1)
        layer.weight.mul_(target_std / flat.std(1).mean().item())
        mean = flat.mean(1) * (target_std / flat.std(1).mean().item())
        layer.bias.copy_(-mean + 0.3 * target_std * torch.randn(mean.shape))


def set_heads(model, feats, data_samples, rpn_std=2.0):
    """Scores and deltas with a spread (mmdet's init: std 0.01, all scores equal).

    `rpn_std` is the objectness logits' spread: the full model has 35 times the tiny one's
    anchors, and at 2.0 its best logits reach 17 (sigmoid 1.0 in f32), so the RPN's order
    among them is a tie; it uses 1.0."""
    rpn = model.rpn_head
    with torch.no_grad():
        hidden = [torch.relu(rpn.rpn_conv(f)) for f in feats]
    scale_conv_to(rpn.rpn_cls, hidden, rpn_std)
    scale_conv_to(rpn.rpn_reg, hidden, 0.3)
    with torch.no_grad():
        props = rpn.predict(feats, data_samples, rescale=False)
        rois = bbox2roi([p.bboxes for p in props])
        head = model.roi_head.bbox_head
        x = model.roi_head.bbox_roi_extractor(feats[:4], rois).flatten(1)
        for fc in head.shared_fcs:
            x = torch.relu(fc(x))
    scale_conv_to(head.fc_cls, x, 2.0)
    scale_conv_to(head.fc_reg, x, 3.0)  # stds (0.1, 0.1, 0.2, 0.2): deltas of 0.3-0.6


def run(model, inputs, data_samples):
    """Every intermediate the Rust test compares, through mmdet's own methods."""
    t = {}
    with torch.no_grad():
        cs = model.backbone(inputs)
        feats = model.neck(cs)
        cls, reg = model.rpn_head(feats)
        props = model.rpn_head.predict(feats, data_samples, rescale=False)
        rois = bbox2roi([p.bboxes for p in props])
        br = model.roi_head._bbox_forward(feats, rois)
        dets = model.roi_head.predict(feats, props, data_samples, rescale=True)[0]
        whole = model.predict(inputs, data_samples, rescale=True)[0].pred_instances
    assert torch.equal(whole.bboxes, dets.bboxes) and torch.equal(whole.scores, dets.scores)
    for i, c in enumerate(cs):
        t[f'backbone.{i}'] = c[0].contiguous()
    for i, f in enumerate(feats):
        t[f'neck.{i}'] = f[0].contiguous()
    for i, (c, r) in enumerate(zip(cls, reg)):
        t[f'rpn_cls.{i}'] = c[0].contiguous()
        t[f'rpn_reg.{i}'] = r[0].contiguous()
    t['proposals'] = props[0].bboxes.contiguous()
    t['proposal_scores'] = props[0].scores.contiguous()
    t['roi_feats_first64'] = br['bbox_feats'][:64].contiguous()
    t['cls_score'] = br['cls_score'].contiguous()
    t['bbox_pred'] = br['bbox_pred'].contiguous()
    t['det_bboxes'] = dets.bboxes.contiguous()
    t['det_scores'] = dets.scores.contiguous()
    t['det_labels'] = dets.labels.to(torch.int64).contiguous()
    return t


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_model(model, cfg, scale, out_dir, prefix, extra):
    out_dir.mkdir(parents=True, exist_ok=True)
    sd = model.state_dict()
    meta = dict(mmdet_version=mmdet.__version__, torch_version=torch.__version__, **extra)
    torch.save(dict(meta=meta, state_dict=sd), out_dir / f'{prefix}.pth')
    with open(out_dir / f'{prefix}_keys.tsv', 'w') as f:
        for k, v in sd.items():
            f.write(f'{k}\t{list(v.shape)}\n')
    nums = config_numbers(cfg, scale)
    nums['generator'] = extra
    with open(out_dir / f'{prefix}_config.json', 'w') as f:
        json.dump(nums, f, indent=1, default=float)
        f.write('\n')
    return [out_dir / f'{prefix}{s}' for s in ('.pth', '_keys.tsv', '_config.json')]


def resize_rows(kitti, frame, out_dir):
    """mmdet's Resize at the release scale on the real images, every 4th row (uint8 BGR)."""
    t = {}
    for view in ('image_2', 'image_3'):
        img = read_bgr(kitti / view / f'{frame}.png')
        r = Resize(scale=RELEASE_SCALE, keep_ratio=True)
        res = r.transform(dict(img=img, img_shape=img.shape[:2], ori_shape=img.shape[:2]))
        t[f'{view}.rows_every_4'] = torch.from_numpy(np.ascontiguousarray(res['img'][::4]))
        t[f'{view}.shape'] = torch.tensor(list(res['img'].shape), dtype=torch.int64)
        t[f'{view}.scale_factor'] = torch.tensor(list(res['scale_factor']), dtype=torch.float64)
    path = out_dir / 'resize_release.safetensors'
    save_file(t, str(path))
    return path


def time_model(model, inputs, data_samples, runs):
    """mmdet's network and its post-processing timed apart (the stand-in ops are Python)."""
    net, post = [], []
    with torch.no_grad():
        for _ in range(runs):
            t0 = time.perf_counter()
            feats = model.neck(model.backbone(inputs))
            cls, reg = model.rpn_head(feats)
            t1 = time.perf_counter()
            props = model.rpn_head.predict_by_feat(cls, reg, batch_img_metas=[d.metainfo for d in data_samples],
                                                   rescale=False)
            rois = bbox2roi([p.bboxes for p in props])
            t2 = time.perf_counter()
            br = model.roi_head._bbox_forward(feats, rois)
            t3 = time.perf_counter()
            model.roi_head.bbox_head.predict_by_feat(
                rois=(rois,), cls_scores=(br['cls_score'],), bbox_preds=(br['bbox_pred'],),
                batch_img_metas=[d.metainfo for d in data_samples], rcnn_test_cfg=model.roi_head.test_cfg,
                rescale=True)
            t4 = time.perf_counter()
            # RoIAlign is on the network side here: it is mmcv's compiled op in the real mmdet
            # (torchvision's here, also compiled); the RPN decode + NMS and the RCNN decode +
            # soft-NMS are post-processing.
            net.append((t1 - t0) + (t3 - t2))
            post.append((t2 - t1) + (t4 - t3))
    return net, post


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--kitti', default=str(REPO.parent / 'shared/data/kitti/training'))
    ap.add_argument('--frame', default='000107')
    ap.add_argument('--out', default=str(REPO / 'tests/fixtures/faster_rcnn'))
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--full', action='store_true', help='also the full-size release model')
    ap.add_argument('--full-out', default='/work/frcnn_full')
    ap.add_argument('--time-only', action='store_true', help='only time the saved full model')
    ap.add_argument('--runs', type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    kitti = Path(args.kitti)
    out = Path(args.out)

    if not args.time_only:
        img = read_bgr(kitti / 'image_2' / f'{args.frame}.png')
        y0, y1, x0, x1 = TINY_CROP
        crop = np.ascontiguousarray(img[y0:y1, x0:x1])
        out.mkdir(parents=True, exist_ok=True)
        # the crop as a PNG: the Rust test reads it as a user's image would be read
        cv2.imwrite(str(out / 'tiny_crop.png'), crop)
        cfg = tiny_config()
        model = build(cfg, args.seed)
        resized, inputs, ds = make_inputs(model, crop, TINY_SCALE)
        calibrate_bn(model, inputs)
        with torch.no_grad():
            feats = model.neck(model.backbone(inputs))
        set_heads(model, feats, ds)
        t = run(model, inputs, ds)
        t['resized'] = torch.from_numpy(np.ascontiguousarray(resized))
        t['scale_factor'] = torch.tensor(list(ds[0].metainfo['scale_factor']), dtype=torch.float64)
        files = save_model(model, cfg, TINY_SCALE, out, 'tiny',
                           dict(seed=args.seed, frame=args.frame, crop=list(TINY_CROP)))
        save_file(t, str(out / 'tiny_io.safetensors'))
        files.append(out / 'tiny_io.safetensors')
        files.append(out / 'tiny_crop.png')
        files.append(resize_rows(kitti, args.frame, out))
        n = len(t['det_scores'])
        print(f'tiny: {sum(p.numel() for p in model.parameters())} parameters, input {tuple(inputs.shape)}, '
              f'{len(t["proposals"])} proposals, {n} detections, scores {t["det_scores"].max():.4f}..'
              f'{t["det_scores"].min():.4f}, labels {torch.bincount(t["det_labels"], minlength=3).tolist()}')
        for f in files:
            print(f'{sha256(f)}  {f.relative_to(REPO) if f.is_relative_to(REPO) else f}')

    if args.full or args.time_only:
        full = Path(args.full_out)
        cfg = release_config()
        if args.time_only:
            model = MODELS.build(cfg.model)
            sd = torch.load(full / 'full.pth', map_location='cpu')['state_dict']
            model.load_state_dict(sd)
            model.eval()
        else:
            model = build(cfg, args.seed)
        img2 = read_bgr(kitti / 'image_2' / f'{args.frame}.png')
        img3 = read_bgr(kitti / 'image_3' / f'{args.frame}.png')
        r2, in2, ds2 = make_inputs(model, img2, RELEASE_SCALE)
        r3, in3, ds3 = make_inputs(model, img3, RELEASE_SCALE)
        if not args.time_only:
            calibrate_bn(model, in2)
            with torch.no_grad():
                feats = model.neck(model.backbone(in2))
            set_heads(model, feats, ds2, rpn_std=1.0)
            save_model(model, cfg, RELEASE_SCALE, full, 'full', dict(seed=args.seed, frame=args.frame))
            for name, resized, inp, ds in (('image_2', r2, in2, ds2), ('image_3', r3, in3, ds3)):
                t = run(model, inp, ds)
                t['resized'] = torch.from_numpy(np.ascontiguousarray(resized))
                t['scale_factor'] = torch.tensor(list(ds[0].metainfo['scale_factor']), dtype=torch.float64)
                save_file(t, str(full / f'full_io_{name}.safetensors'))
                print(f'full {name}: input {tuple(inp.shape)}, {len(t["det_scores"])} detections')
        net, post = time_model(model, in2, ds2, args.runs)
        for k, (a, b) in enumerate(zip(net, post)):
            print(f'mmdet round {k}: network {a * 1e3:.1f} ms, post-processing {b * 1e3:.1f} ms')
        print(json.dumps(dict(mmdet_network_ms=[a * 1e3 for a in net], mmdet_post_ms=[b * 1e3 for b in post])))


if __name__ == '__main__':
    main()
