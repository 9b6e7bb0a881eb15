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
* nms: torchvision.ops.nms (offset 0 only; the same rule as mmcv's nms_cpu:
  descending scores, suppress at IoU > threshold), roi_align_forward:
  torchvision's roi_align (average pooling only; mmcv's RoIAlign is the same
  Detectron2 algorithm, aligned and adaptive sampling alike). Neither is on
  the PointPillars path; Faster R-CNN uses both.
* softnms: mmcv's softnms_cpu step for step (see the function).

PointNet++ ops (the Frustum PointNet localizer), after mmcv 2.1.0's CUDA
kernels in mmcv/ops/csrc/common/cuda/*_cuda_kernel.cuh (mmcv has no CPU
kernels for them), with the semantics documented in hlcf's
crates/fusion/src/sampling.rs. Every squared distance is computed in float32
as ((dx*dx + dy*dy) + dz*dz), each operation rounded separately (no FMA):

* furthest_point_sampling_forward: first index 0, distances start at the
  `temp` tensor (1e10), d2 = min(d2, temp) per step, arg-max with the CUDA
  block's tie-breaking: T = 2^floor(log(N)/log(2)) threads (at most 1024),
  thread t scans k = t, t+T, ... keeping its first strict maximum, then the
  tree reduction h = T/2, ..., 1 where slot s keeps its candidate unless slot
  s+h is strictly larger. The mmcv wrapper allocates its outputs with
  torch.cuda.*Tensor, so `patch_cpu_wrappers()` replaces
  FurthestPointSampling.forward by the same code with CPU allocations.
* ball_query_forward: for each centre the first `nsample` indices in index
  order with d2 == 0 or (min_r2 <= d2 < max_r2) (radii squared in float32);
  the first hit fills every slot, later hits overwrite slots 1, 2, ...; no hit
  leaves the zero-filled output.
* three_nn_forward: the 3 smallest SQUARED distances by a scan in index order
  with strict `<` (ties: lower index first); missing neighbours (m < 3) get
  1e40 in float32 (inf) and index 0. The wrapper takes the sqrt;
  `patch_cpu_wrappers()` makes that sqrt the correctly rounded one (as on
  the GPU; torch's vectorised CPU float32 sqrt can be 1 ulp off).
* group_points_forward / _backward, gather_points_forward / _backward: plain
  gathers and their scatter-add gradients.
* three_interpolate_forward / _backward: out = (f[i0]*w0 + f[i1]*w1) + f[i2]*w2
  and its scatter-add gradient.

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


def softnms(boxes, scores, dets, iou_threshold=0.3, sigma=0.5, min_score=1e-3,
            method=1, offset=0):
    """mmcv 2.1.0's softnms_cpu (csrc/pytorch/cpu/nms.cpp), step for step in float32.

    For i = 0, 1, ...: the highest remaining score (the first on ties) is
    swapped into slot i and written to `dets[i]`; every later box's score is
    multiplied by its weight (linear: 1 - IoU when IoU >= iou_threshold;
    gaussian: exp(-IoU^2 / sigma); hard: 0 when IoU >= iou_threshold); a box
    whose score falls under min_score is replaced by the LAST box, which is
    then examined in its slot, and the count shrinks. The weights of one step
    depend only on the box and box i, so they are computed at once; only the
    replacement order is walked box by box.
    """
    f32 = np.float32
    b = boxes.detach().cpu().numpy().astype(f32)
    x1, y1, x2, y2 = (b[:, k].copy() for k in range(4))
    sc = scores.detach().cpu().numpy().astype(f32).copy()
    off = f32(offset)
    areas = (x2 - x1 + off) * (y2 - y1 + off)
    inds = np.arange(len(sc), dtype=np.int64)
    cols = [x1, y1, x2, y2, sc, areas, inds]
    de = np.zeros((len(sc), 5), dtype=f32)
    thr, sig, mins = f32(iou_threshold), f32(sigma), f32(min_score)
    n = len(sc)
    i = 0
    while i < n:
        mp = i + int(np.argmax(sc[i:n]))  # first maximum, as the strict `<` scan
        de[i] = (x1[mp], y1[mp], x2[mp], y2[mp], sc[mp])
        for c in cols:
            c[i], c[mp] = c[mp], c[i]
        s = slice(i + 1, n)
        w = np.maximum(f32(0), np.minimum(x2[i], x2[s]) - np.maximum(x1[i], x1[s]) + off)
        h = np.maximum(f32(0), np.minimum(y2[i], y2[s]) - np.maximum(y1[i], y1[s]) + off)
        inter = w * h
        ovr = inter / (areas[i] + areas[s] - inter)
        if method == 0:
            weight = np.where(ovr >= thr, f32(0), f32(1))
        elif method == 1:
            weight = np.where(ovr >= thr, f32(1) - ovr, f32(1))
        else:
            weight = np.exp(-(ovr * ovr) / sig)
        sc[s] = sc[s] * weight.astype(f32)
        pos = i + 1
        while pos < n:
            low = np.nonzero(sc[pos:n] < mins)[0]
            if len(low) == 0:
                break
            pos += int(low[0])
            for c in cols:
                c[pos] = c[n - 1]
            n -= 1
        i += 1
    dets[:n] = torch.from_numpy(de[:n])
    return torch.from_numpy(inds[:n].copy())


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


# ------------------------------------------------------- PointNet++ ops ----
def _sq_dist(a, b):
    """Squared distances [.., n, m] of a [.., n, 3] and b [.., m, 3] in f32,
    ((dx*dx + dy*dy) + dz*dz), every operation rounded separately."""
    a = a.float()
    b = b.float()
    dx = a[..., :, None, 0] - b[..., None, :, 0]
    dy = a[..., :, None, 1] - b[..., None, :, 1]
    dz = a[..., :, None, 2] - b[..., None, :, 2]
    return (dx * dx + dy * dy) + dz * dz


def fps_block_size(n):
    """mmcv's opt_n_threads: max(min(1 << int(log(n) / log(2)), 1024), 1)."""
    import math
    if n <= 0:
        return 1
    pow2 = int(math.log(n) / math.log(2.0))
    return max(min(1 << pow2, 1024), 1)


def _fps(xyz, temp, m):
    """furthest_point_sampling_forward_cuda_kernel, all batch elements at
    once: xyz [B, n, 3], temp [B, n] -> indices [B, m] int32, final temp."""
    bsz, n = xyz.shape[:2]
    t_cnt = fps_block_size(n)
    pts = xyz.float()
    temp = temp.float().clone()
    out = torch.zeros((bsz, max(m, 0)), dtype=torch.int32)
    if m <= 0:
        return out, temp
    # thread t owns k = t, t + T, ...: a [B, rows, T] grid, padded with -1
    # (below every distance, like the kernel's initial best = -1)
    rows = (n + t_cnt - 1) // t_cnt
    pad = torch.full((bsz, rows * t_cnt - n), -1.0)
    lane = torch.arange(t_cnt)
    ar = torch.arange(bsz)
    old = torch.zeros(bsz, dtype=torch.int64)
    for j in range(1, m):
        d = _sq_dist(pts[ar, old][:, None, :], pts)[:, 0, :]  # [B, n]
        temp = torch.minimum(d, temp)
        grid = torch.cat([temp, pad], dim=1).view(bsz, rows, t_cnt)
        # per thread: its first strict maximum along k = t, t + T, ...
        best = grid.max(dim=1).values  # [B, T]
        first = (grid == best[:, None, :]).to(torch.int64).argmax(dim=1)
        best_i = first * t_cnt + lane[None, :]
        # tree reduction: slot s keeps its value unless slot s + h is larger
        h = t_cnt // 2
        while h >= 1:
            v1, v2 = best[:, :h], best[:, h:2 * h]
            i1, i2 = best_i[:, :h], best_i[:, h:2 * h]
            best_i = torch.where(v2 > v1, i2, i1)
            best = torch.maximum(v1, v2)
            h //= 2
        old = best_i[:, 0]
        out[:, j] = old.to(torch.int32)
    return out, temp


def furthest_point_sampling_forward(points_tensor, temp_tensor, idx_tensor,
                                    b, n, m):
    out, t = _fps(points_tensor.detach().cpu(), temp_tensor.detach().cpu(), m)
    idx_tensor.copy_(out)
    temp_tensor.copy_(t)


def ball_query_forward(new_xyz, xyz, idx, b, n, m, min_radius, max_radius,
                       nsample):
    min_r2 = np.float32(min_radius) * np.float32(min_radius)
    max_r2 = np.float32(max_radius) * np.float32(max_radius)
    d2 = _sq_dist(new_xyz.detach().cpu(), xyz.detach().cpu())  # [b, m, n]
    hit = (d2 == 0) | ((d2 >= float(min_r2)) & (d2 < float(max_r2)))
    # rank of each hit in index order; keep the first nsample
    rank = torch.cumsum(hit.to(torch.int64), dim=-1) - 1
    cnt = hit.sum(dim=-1)  # [b, m]
    first = hit.to(torch.int64).argmax(dim=-1)  # first hit (0 if none)
    out = first[..., None].expand(b, m, nsample).clone()
    sel = hit & (rank < nsample)
    bb, mm, kk = torch.nonzero(sel, as_tuple=True)
    out[bb, mm, rank[bb, mm, kk]] = kk
    out[cnt == 0] = 0
    idx.copy_(out.to(torch.int32))


def group_points_forward(points, idx, out, b, c, n, npoints, nsample):
    # points [b, c, n], idx [b, npoints, nsample] -> out [b, c, npoints, ns]
    il = idx.long().reshape(b, 1, npoints * nsample).expand(b, c, -1)
    out.copy_(torch.gather(points, 2, il).view(b, c, npoints, nsample))


def group_points_backward(grad_out, idx, grad_points, b, c, n, npoints,
                          nsample):
    il = idx.long().reshape(b, 1, npoints * nsample).expand(b, c, -1)
    grad_points.scatter_add_(2, il, grad_out.reshape(b, c, -1))


def gather_points_forward(points, idx, out, b, c, n, npoints):
    il = idx.long().reshape(b, 1, npoints).expand(b, c, npoints)
    out.copy_(torch.gather(points, 2, il))


def gather_points_backward(grad_out, idx, grad_points, b, c, n, npoints):
    il = idx.long().reshape(b, 1, npoints).expand(b, c, npoints)
    grad_points.scatter_add_(2, il, grad_out.contiguous())


def three_nn_forward(unknown, known, dist2, idx, b, n, m):
    d2 = _sq_dist(unknown.detach().cpu(), known.detach().cpu())  # [b, n, m]
    # strict-< scan in index order == stable ascending sort, first three
    srt, order = torch.sort(d2, dim=-1, stable=True)
    k = min(3, m)
    best = torch.full((b, n, 3), float("inf"))  # (float)1e40
    besti = torch.zeros((b, n, 3), dtype=torch.int64)
    best[..., :k] = srt[..., :k]
    besti[..., :k] = order[..., :k]
    dist2.copy_(best)
    idx.copy_(besti.to(torch.int32))


def three_interpolate_forward(points, idx, weight, out, b, c, m, n):
    il = idx.long()  # [b, n, 3]
    g = [torch.gather(points, 2, il[:, None, :, j].expand(b, c, n))
         for j in range(3)]
    w = [weight[:, None, :, j] for j in range(3)]
    out.copy_((g[0] * w[0] + g[1] * w[1]) + g[2] * w[2])


def three_interpolate_backward(grad_out, idx, weight, grad_points, b, c, n,
                               m):
    il = idx.long()
    for j in range(3):
        grad_points.scatter_add_(
            2, il[:, None, :, j].expand(b, c, n),
            grad_out * weight[:, None, :, j])


def patch_cpu_wrappers():
    """mmcv's FurthestPointSampling.forward allocates torch.cuda tensors; the
    same code with allocations on the input's device (call after install())."""
    import importlib
    # (mmcv.ops.furthest_point_sample is also the name of the function)
    fps_mod = importlib.import_module('mmcv.ops.furthest_point_sample')

    def forward(ctx, points_xyz, num_points):
        assert points_xyz.is_contiguous()
        B, N = points_xyz.size()[:2]
        output = points_xyz.new_zeros((B, num_points), dtype=torch.int32)
        temp = points_xyz.new_zeros((B, N), dtype=torch.float32).fill_(1e10)
        fps_mod.ext_module.furthest_point_sampling_forward(
            points_xyz, temp, output, b=B, n=N, m=num_points)
        ctx.mark_non_differentiable(output)
        return output

    fps_mod.FurthestPointSampling.forward = staticmethod(forward)

    # ThreeNN returns torch.sqrt(dist2). On the GPU that is correctly
    # rounded; torch's vectorised CPU sqrt (float32) is not always (1 ulp
    # off on real inputs). Same code, the sqrt taken in float64 and rounded
    # to float32 (= the correctly rounded float32 sqrt).
    nn_mod = importlib.import_module('mmcv.ops.three_nn')

    def nn_forward(ctx, target, source):
        target = target.contiguous()
        source = source.contiguous()
        B, N, _ = target.size()
        m = source.size(1)
        dist2 = target.new_empty(B, N, 3)
        idx = target.new_empty(B, N, 3, dtype=torch.int32)
        nn_mod.ext_module.three_nn_forward(target, source, dist2, idx, b=B,
                                           n=N, m=m)
        ctx.mark_non_differentiable(idx)
        return torch.sqrt(dist2.double()).to(dist2.dtype), idx

    nn_mod.ThreeNN.forward = staticmethod(nn_forward)


_IMPLEMENTED = {
    'furthest_point_sampling_forward': furthest_point_sampling_forward,
    'ball_query_forward': ball_query_forward,
    'group_points_forward': group_points_forward,
    'group_points_backward': group_points_backward,
    'gather_points_forward': gather_points_forward,
    'gather_points_backward': gather_points_backward,
    'three_nn_forward': three_nn_forward,
    'three_interpolate_forward': three_interpolate_forward,
    'three_interpolate_backward': three_interpolate_backward,
    'hard_voxelize_forward': hard_voxelize_forward,
    'dynamic_voxelize_forward': dynamic_voxelize_forward,
    'nms_rotated': nms_rotated,
    'nms': nms,
    'softnms': softnms,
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
