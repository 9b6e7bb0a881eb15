"""A pure-Python stand-in for mmcv's compiled extension module `mmcv._ext`.

mmcv-lite ships mmcv's Python code without the C++/CUDA ops; building the full
mmcv takes more than 20 minutes on two cores. mmcv's Python wrappers only look
the ops up by name (`mmcv.utils.ext_loader.load_ext`), so registering a module
under the name `mmcv._ext` before `mmcv.ops` is imported is enough to run the
stock mmdet3d PointPillars model on the CPU.

Implemented (the ops on PointPillars' inference path, written to follow
mmcv 2.1.0's CPU kernels in mmcv/ops/csrc/pytorch/cpu/):

* hard_voxelize_forward / dynamic_voxelize_forward
  (csrc/pytorch/cpu/voxelization.cpp): per point, c_j = floor((p_j - min_j) /
  size_j) in float32, the point is dropped if any c_j is outside [0, grid_j)
  with grid_j = round((max_j - min_j) / size_j); coordinates are written in
  (z, y, x) order. Points are visited in input order; a voxel is numbered when
  its first point arrives (so voxels are in order of first appearance), no new
  voxel is opened once max_voxels exist (points of new voxels are then
  dropped), and a voxel keeps its first max_points points.
* nms_rotated (csrc/pytorch/cpu/nms_rotated.cpp): greedy NMS in descending
  score order; a box is suppressed when its IoU with a kept box is >= the
  threshold (the CPU kernel's comparison). IoU is the exact overlap of the two
  rotated rectangles (x_ctr, y_ctr, w, h, angle), computed with shapely in
  float64 (mmcv computes it in float32).
* nms: torchvision.ops.nms (offset 0 only), roi_align_forward: torchvision's
  roi_align (average pooling only). Neither is on the PointPillars path.

Every other name resolves to a stub that raises NotImplementedError when it is
called, so that `import mmcv.ops` succeeds.
"""

import sys
import types

import numpy as np
import torch


def _grid_size(voxel_size, coors_range, ndim):
    vs = np.asarray(voxel_size, dtype=np.float32)
    cr = np.asarray(coors_range, dtype=np.float32)
    # C++: round((float)(max - min) / (float)size), round half away from zero
    g = (cr[ndim:2 * ndim] - cr[:ndim]) / vs[:ndim]
    return np.sign(g) * np.floor(np.abs(g) + 0.5), vs, cr


def _point_coors(points_np, voxel_size, coors_range, ndim):
    """Voxel coordinates (z, y, x) of each point, -1 rows for dropped points."""
    grid, vs, cr = _grid_size(voxel_size, coors_range, ndim)
    grid = grid.astype(np.int64)
    p = points_np[:, :ndim].astype(np.float32)
    # float32 arithmetic, as the kernel (points, range and size are float)
    c = np.floor((p - cr[:ndim]) / vs[:ndim]).astype(np.int64)
    ok = np.all((c >= 0) & (c < grid[None, :]), axis=1)
    coor = c[:, ::-1].copy()  # (x, y, z) -> (z, y, x)
    coor[~ok] = -1
    return coor, ok, grid


def dynamic_voxelize_forward(points, voxel_size, coors_range, coors, NDim=3):
    coor, _, _ = _point_coors(points.detach().cpu().numpy(),
                              voxel_size.tolist(), coors_range.tolist(), NDim)
    coors.copy_(torch.from_numpy(coor.astype(np.int32)))


def hard_voxelize_forward(points, voxel_size, coors_range, voxels, coors,
                          num_points_per_voxel, voxel_num, max_points=35,
                          max_voxels=20000, NDim=3, deterministic=True):
    pts = points.detach().cpu().numpy()
    coor, ok, grid = _point_coors(pts, voxel_size.tolist(),
                                  coors_range.tolist(), NDim)
    n_feat = pts.shape[1]
    valid = np.nonzero(ok)[0]
    # linear cell id in the (z, y, x) grid
    cz, cy, cx = coor[valid, 0], coor[valid, 1], coor[valid, 2]
    cell = (cz * grid[1] + cy) * grid[0] + cx
    # voxel index of each cell in order of first appearance
    uniq, first_pos, inverse = np.unique(cell, return_index=True,
                                         return_inverse=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(first_pos, kind='stable')] = np.arange(len(uniq))
    vid = rank[inverse]  # voxel id of every valid point, in point order
    if max_voxels != -1:
        keep = vid < max_voxels
        valid, vid = valid[keep], vid[keep]
    n_vox = int(vid.max()) + 1 if len(vid) else 0
    # slot of each point inside its voxel: its rank among that voxel's points
    order = np.argsort(vid, kind='stable')  # groups by voxel, keeps point order
    sorted_vid = vid[order]
    starts = np.searchsorted(sorted_vid, np.arange(n_vox), side='left')
    slot_sorted = np.arange(len(order)) - starts[sorted_vid]
    slot = np.empty_like(slot_sorted)
    slot[order] = slot_sorted
    if max_points != -1:
        take = slot < max_points
    else:
        take = np.ones_like(slot, dtype=bool)
    out = np.zeros((voxels.shape[0], voxels.shape[1], n_feat),
                   dtype=pts.dtype)
    out[vid[take], slot[take]] = pts[valid[take]]
    counts = np.bincount(vid[take], minlength=n_vox).astype(np.int32)
    vox_coor = np.zeros((n_vox, NDim), dtype=np.int32)
    # coordinates of each voxel = those of its first point
    first_of_voxel = order[starts]
    vox_coor[:] = coor[valid[first_of_voxel]]
    voxels.copy_(torch.from_numpy(out))
    coors[:n_vox].copy_(torch.from_numpy(vox_coor))
    num_points_per_voxel[:n_vox].copy_(torch.from_numpy(counts))
    voxel_num.fill_(n_vox)
    return n_vox


def _rect_polygon(box):
    from shapely.geometry import Polygon
    x, y, w, h, a = [float(v) for v in box[:5]]
    c, s = np.cos(a), np.sin(a)
    dx = np.array([-w, w, w, -w]) / 2
    dy = np.array([-h, -h, h, h]) / 2
    return Polygon(np.stack([x + c * dx - s * dy, y + s * dx + c * dy], 1))


def rotated_iou(box_a, box_b):
    """IoU of two rotated rectangles (x_ctr, y_ctr, w, h, angle)."""
    pa, pb = _rect_polygon(box_a), _rect_polygon(box_b)
    area_a, area_b = pa.area, pb.area
    if area_a < 1e-14 or area_b < 1e-14:
        return 0.0
    inter = pa.intersection(pb).area
    return inter / max(area_a + area_b - inter, 1e-14)


def nms_rotated(dets, scores, order, dets_sorted, labels, iou_threshold,
                multi_label):
    if multi_label:
        raise NotImplementedError('stand-in nms_rotated: multi_label')
    d = dets.detach().cpu().double().numpy()
    # CPU kernel: its own descending sort of the scores
    order_np = torch.sort(scores.detach().cpu(), 0,
                          descending=True)[1].numpy()
    polys = [_rect_polygon(b) for b in d]
    areas = [p.area for p in polys]
    suppressed = np.zeros(len(d), dtype=bool)
    keep = []
    for ii, i in enumerate(order_np):
        if suppressed[i]:
            continue
        keep.append(int(i))
        for j in order_np[ii + 1:]:
            if suppressed[j]:
                continue
            if areas[i] < 1e-14 or areas[j] < 1e-14:
                iou = 0.0
            else:
                inter = polys[i].intersection(polys[j]).area
                iou = inter / max(areas[i] + areas[j] - inter, 1e-14)
            if iou >= iou_threshold:
                suppressed[j] = True
    return torch.tensor(keep, dtype=torch.long, device=dets.device)


def nms(boxes, scores, iou_threshold=0.5, offset=0):
    import torchvision
    if offset != 0:
        raise NotImplementedError('stand-in nms: offset != 0')
    return torchvision.ops.nms(boxes, scores, float(iou_threshold))


def roi_align_forward(input, rois, output, argmax_y, argmax_x,
                      aligned_height=0, aligned_width=0, spatial_scale=1.0,
                      sampling_ratio=0, pool_mode=1, aligned=True):
    import torchvision
    if pool_mode != 1:
        raise NotImplementedError('stand-in roi_align: max pooling')
    out = torchvision.ops.roi_align(input, rois, (aligned_height,
                                                  aligned_width),
                                    spatial_scale, sampling_ratio, aligned)
    output.copy_(out)


_IMPLEMENTED = {
    'hard_voxelize_forward': hard_voxelize_forward,
    'dynamic_voxelize_forward': dynamic_voxelize_forward,
    'nms_rotated': nms_rotated,
    'nms': nms,
    'roi_align_forward': roi_align_forward,
}


def _make_stub(name):
    def stub(*args, **kwargs):
        raise NotImplementedError(
            f'mmcv._ext.{name} is not provided by the stand-in extension')
    stub.__name__ = name
    return stub


def install():
    """Register the stand-in as `mmcv._ext` (call before importing mmcv.ops)."""
    if 'mmcv._ext' in sys.modules:
        return sys.modules['mmcv._ext']
    mod = types.ModuleType('mmcv._ext')
    mod.__dict__.update(_IMPLEMENTED)
    mod.__getattr__ = lambda name: (_make_stub(name) if not name.startswith(
        '__') else (_ for _ in ()).throw(AttributeError(name)))
    sys.modules['mmcv._ext'] = mod
    import mmcv
    mmcv._ext = mod
    return mod
