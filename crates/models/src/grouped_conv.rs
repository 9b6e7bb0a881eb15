//! PointNet++'s grouping fused with the first 1x1 conv of its MLP, as ONE operation on Burn's
//! CPU backend, forward and backward: row `r` of the output is
//! `(xyz[idx[r]] - centres[r / ns]) Wx^T + feats[idx[r]] Wf^T + b`, with `W = [Wx | Wf]`
//! (mmcv's `QueryAndGroup` puts the centred coordinates before the features).
//!
//! Why: the conv is linear, so the features' part of the product can be taken once per point
//! and gathered, instead of once per grouped row. At batch 32 the release's segmentation net
//! groups each of its 4096 level-1 points 16 to 32 times per scale (65 to 131 thousand grouped
//! rows of 323 channels, up to 170 MB a map), which made the first convs of that level about a
//! quarter of a training step's products. Composed of Burn ops, the gather, the centring, the
//! concatenation and the product are each a pass over the grouped map forward and again
//! backward. Here the forward is one product over the points and one pass writing the output;
//! the backward one pass over the output's gradient (scattered onto the points, with the bias
//! and coordinate sums) and two products over the points. The coordinates' three columns
//! stay per row, so their centring is exact as in the composition.
//!
//! The op is a Burn backend extension on flex and on autodiff-over-flex, like
//! [`crate::pointwise`]; other devices keep the composition in
//! [`crate::frustum_pointnet::network`].

use crate::batch_norm_relu::Moments;
use crate::cpu_engine::{matmul, transposed_product, View};
use crate::normalized_conv::Normalized;
use crate::flex_host::{dims2, flex_tensor, flex_vector, register_parents, values};
use crate::simd::kernel;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, AutodiffBackend, Backend, Dispatch, Flex};
use burn::tensor::Tensor;
use gemm::Parallelism;
use rayon::prelude::*;
use std::sync::Arc;

/// Tasks of the backward's scatter: each keeps its own copy of the points' gradient (the points
/// are few: a few thousand at batch 32), summed in task order, so the result does not depend on
/// the thread count.
const SCATTER_TASKS: usize = 8;
/// Values per parallel task of the sum of the scatter tasks' point gradients.
const MERGE_CHUNK: usize = 64 * 1024;
/// Rows per task of the forward's output pass (rounded to whole groups).
const ROWS_PER_TASK: usize = 4096;

/// The grouping: row `r` of the output takes point `rows[r]` and centre `r / per_centre`.
#[derive(Debug, Clone)]
pub struct Groups {
    pub rows: Arc<Vec<u32>>,
    pub per_centre: usize,
}

#[backend_extension(Flex, Autodiff)]
pub trait GroupedConvBackend: Backend {
    /// `xyz` `[points, 3]`, `centres` `[rows / per_centre, 3]`, `feats` `[points, F]`, `w`
    /// `[C, 3 + F]`, `b` `[C]`; the output `[rows, C]` and its batch mean and biased variance
    /// over the rows (taken while each task's rows are in cache, for the BatchNorm after it;
    /// no gradient flows through them).
    fn grouped_conv(
        xyz: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        feats: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        groups: Groups,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Which of the op's inputs need a gradient.
#[derive(Debug, Clone, Copy)]
pub struct Wanted {
    pub xyz: bool,
    pub centres: bool,
    pub feats: bool,
    pub w: bool,
    pub b: bool,
}

/// The gradients of `xyz`, `centres`, `feats`, `w` and `b`, each where wanted.
pub type Grads<T> = [Option<T>; 5];

/// The backward on the inner backend.
pub trait GroupedConvBackward: Backend {
    #[allow(clippy::too_many_arguments)]
    fn grouped_conv_backward(
        xyz: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        feats: FloatTensor<Self>,
        w: FloatTensor<Self>,
        groups: &Groups,
        g: FloatTensor<Self>,
        wanted: Wanted,
    ) -> Grads<FloatTensor<Self>>;
}

/// Shapes of one call: `points`, features `f`, output channels `c`.
#[derive(Debug, Clone, Copy)]
pub struct Dims {
    pub points: usize,
    pub f: usize,
    pub c: usize,
}

/// The coordinate columns of `w` (`[C, 3 + f]`) transposed: `[3][C]`.
fn coordinate_columns(w: &[f32], d: Dims) -> [Vec<f32>; 3] {
    std::array::from_fn(|j| (0..d.c).map(|o| w[o * (3 + d.f) + j]).collect())
}

/// `feats Wf^T`, `[points, C]`.
fn feature_products(feats: &[f32], w: &[f32], d: Dims) -> Vec<f32> {
    let mut p = vec![0f32; d.points * d.c];
    // Wf^T (f x C): element (i, o) at o * (3 + f) + 3 + i
    matmul((d.points, d.c, d.f), &mut p, View::rows(0, d.c), false, feats, View::rows(0, d.f), w, View { off: 3, rs: 1, cs: 3 + d.f }, Parallelism::Rayon(0));
    p
}

kernel! {
    /// Output rows `y` (the rows of `first` on): `b + p[point] + (xyz[point] - centre) Wx^T`.
    fn k_rows(y: &mut [std::mem::MaybeUninit<f32>], first: usize, rows: &[u32], per: usize, p: &[f32], xyz: &[f32], centres: &[f32], wx: &[Vec<f32>; 3], b: &[f32]) {
        let c = b.len();
        // equal lengths up front, so that the loops below carry no bounds checks
        let wx = [&wx[0][..c], &wx[1][..c], &wx[2][..c]];
        for (k, out) in y.chunks_exact_mut(c).enumerate() {
            let r = first + k;
            let i = rows[r] as usize;
            let q = r / per;
            let d = [xyz[3 * i] - centres[3 * q], xyz[3 * i + 1] - centres[3 * q + 1], xyz[3 * i + 2] - centres[3 * q + 2]];
            let (pr, out) = (&p[i * c..(i + 1) * c], &mut out[..c]);
            for o in 0..c {
                out[o].write(b[o] + pr[o] + (d[0] * wx[0][o] + d[1] * wx[1][o] + d[2] * wx[2][o]));
            }
        }
    }
}

/// The forward on host slices: the output, its mean and biased variance.
#[allow(clippy::too_many_arguments)]
pub fn forward_host(xyz: &[f32], centres: &[f32], feats: &[f32], w: &[f32], b: &[f32], groups: &Groups, d: Dims) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let rows = groups.rows.len();
    let p = feature_products(feats, w, d);
    let wx = coordinate_columns(w, d);
    // written in place of a zero-filled map: a pass less over the largest maps
    let mut y: Vec<f32> = Vec::with_capacity(rows * d.c);
    let task = ROWS_PER_TASK.div_ceil(groups.per_centre) * groups.per_centre;
    let moments: Vec<Moments> = y.spare_capacity_mut()[..rows * d.c]
        .par_chunks_mut(task * d.c)
        .enumerate()
        .map(|(t, out)| {
            k_rows(out, t * task, &groups.rows, groups.per_centre, &p, xyz, centres, &wx, b);
            // SAFETY: k_rows wrote every element of `out` (whole rows of C); MaybeUninit<f32>
            // has f32's layout
            let out = unsafe { std::slice::from_raw_parts(out.as_ptr().cast::<f32>(), out.len()) };
            let mut m = Moments::new(d.c);
            m.add(out);
            m
        })
        .collect();
    // SAFETY: k_rows wrote every element of the first rows * C (whole rows of C, each chunk a
    // whole number of rows)
    unsafe { y.set_len(rows * d.c) };
    let (mean, var) = Moments::merge(d.c, moments);
    (y, mean, var)
}

/// What one scatter task accumulates.
struct Partial {
    /// The points' gradient through the features' product, `[points, C]`.
    dp: Vec<f32>,
    /// The bias gradient, f64.
    db: Vec<f64>,
    /// The coordinate columns' weight gradient `[3][C]`, f64.
    dwx: [Vec<f64>; 3],
    /// The points' coordinate gradient `[points, 3]`.
    dxyz: Vec<f32>,
}

kernel! {
    /// One task's rows (the rows of `first` on) of the output gradient `g`: scattered onto the
    /// points (`dp`), summed for the bias and the coordinate weights, and, where `dcentres` is
    /// given (the task's own centres), through `Wx` onto the coordinates and the centres.
    #[allow(clippy::too_many_arguments)]
    fn k_scatter(
        g: &[f32],
        first: usize,
        rows: &[u32],
        per: usize,
        xyz: &[f32],
        centres: &[f32],
        wx: &[Vec<f32>; 3],
        part: &mut Partial,
        dcentres: Option<&mut [f32]>,
    ) {
        let c = part.db.len();
        let mut dcentres = dcentres;
        for (k, gr) in g.chunks_exact(c).enumerate() {
            let r = first + k;
            let i = rows[r] as usize;
            let q = r / per;
            let dp = &mut part.dp[i * c..(i + 1) * c];
            for o in 0..c {
                dp[o] += gr[o];
            }
            for o in 0..c {
                part.db[o] += gr[o] as f64;
            }
            let d = [xyz[3 * i] - centres[3 * q], xyz[3 * i + 1] - centres[3 * q + 1], xyz[3 * i + 2] - centres[3 * q + 2]];
            for j in 0..3 {
                let dj = d[j] as f64;
                for (a, &v) in part.dwx[j].iter_mut().zip(gr) {
                    *a += dj * v as f64;
                }
            }
            if let Some(dc) = dcentres.as_deref_mut() {
                let q0 = first / per;
                for j in 0..3 {
                    let s: f32 = gr.iter().zip(&wx[j]).map(|(&a, &b)| a * b).sum();
                    part.dxyz[3 * i + j] += s;
                    dc[3 * (q - q0) + j] -= s;
                }
            }
        }
    }
}

/// The gradients on host slices, each where wanted.
#[allow(clippy::too_many_arguments)]
pub fn backward_host(xyz: &[f32], centres: &[f32], feats: &[f32], w: &[f32], groups: &Groups, g: &[f32], d: Dims, wanted: Wanted) -> Grads<Vec<f32>> {
    let rows = groups.rows.len();
    let per = groups.per_centre;
    let coords = wanted.xyz || wanted.centres;
    let wx = coordinate_columns(w, d);
    let mut dcentres = vec![0f32; if coords { centres.len() } else { 0 }];
    // whole groups per task, so that each task owns its centres' gradient rows
    let task = (rows / per).div_ceil(SCATTER_TASKS).max(1) * per;
    let new_partial = || Partial { dp: vec![0f32; d.points * d.c], db: vec![0f64; d.c], dwx: std::array::from_fn(|_| vec![0f64; d.c]), dxyz: vec![0f32; if coords { 3 * d.points } else { 0 }] };
    let partials: Vec<Partial> = if coords {
        g.par_chunks(task * d.c)
            .zip(dcentres.par_chunks_mut(3 * task / per))
            .enumerate()
            .map(|(t, (gs, dc))| {
                let mut part = new_partial();
                k_scatter(gs, t * task, &groups.rows, per, xyz, centres, &wx, &mut part, Some(dc));
                part
            })
            .collect()
    } else {
        g.par_chunks(task * d.c)
            .enumerate()
            .map(|(t, gs)| {
                let mut part = new_partial();
                k_scatter(gs, t * task, &groups.rows, per, xyz, centres, &wx, &mut part, None);
                part
            })
            .collect()
    };
    let mut parts = partials.into_iter();
    let mut total = parts.next().unwrap_or_else(new_partial);
    let rest: Vec<Partial> = parts.collect();
    // the points' gradient is the largest sum (points x C per task): in parallel over its
    // elements, each summed in task order as below
    total.dp.par_chunks_mut(MERGE_CHUNK).enumerate().for_each(|(i, out)| {
        for p in &rest {
            out.iter_mut().zip(&p.dp[i * MERGE_CHUNK..]).for_each(|(a, v)| *a += v);
        }
    });
    for p in rest {
        total.db.iter_mut().zip(&p.db).for_each(|(a, v)| *a += v);
        for j in 0..3 {
            total.dwx[j].iter_mut().zip(&p.dwx[j]).for_each(|(a, v)| *a += v);
        }
        total.dxyz.iter_mut().zip(&p.dxyz).for_each(|(a, v)| *a += v);
    }
    let dfeats = wanted.feats.then(|| {
        // dfeats = dp Wf: (points x C)(C x f), Wf's element (o, i) at o * (3 + f) + 3 + i
        let mut out = vec![0f32; d.points * d.f];
        matmul((d.points, d.f, d.c), &mut out, View::rows(0, d.f), false, &total.dp, View::rows(0, d.c), w, View::rows(3, 3 + d.f), Parallelism::Rayon(0));
        out
    });
    let dw = wanted.w.then(|| {
        // dWf = dp^T feats: (C x points)(points x f)
        let dwf = transposed_product(&total.dp, feats, d.points, d.c, d.f);
        let mut dw = Vec::with_capacity(d.c * (3 + d.f));
        for o in 0..d.c {
            dw.extend((0..3).map(|j| total.dwx[j][o] as f32));
            dw.extend_from_slice(&dwf[o * d.f..(o + 1) * d.f]);
        }
        dw
    });
    let db = wanted.b.then(|| total.db.iter().map(|&v| v as f32).collect());
    [wanted.xyz.then_some(total.dxyz), wanted.centres.then_some(dcentres), dfeats, dw, db]
}

fn dims(xyz: &FloatTensor<Flex>, feats: &FloatTensor<Flex>, w: &FloatTensor<Flex>, groups: &Groups) -> Dims {
    let (points, three) = dims2(xyz, "grouped_conv's xyz");
    let (fp, f) = dims2(feats, "grouped_conv's feats");
    let (c, win) = dims2(w, "grouped_conv's w");
    assert!(three == 3 && fp == points && win == 3 + f, "grouped_conv: xyz {points}x{three}, feats {fp}x{f}, w {c}x{win}");
    assert!(groups.per_centre > 0 && groups.rows.iter().copied().max().is_none_or(|r| (r as usize) < points), "grouped_conv: a row index outside the points");
    Dims { points, f, c }
}

impl GroupedConvBackend for Flex {
    fn grouped_conv(
        xyz: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        feats: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        groups: Groups,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let d = dims(&xyz, &feats, &w, &groups);
        let (m, _) = dims2(&centres, "grouped_conv's centres");
        assert_eq!(m * groups.per_centre, groups.rows.len(), "grouped_conv: centres and rows");
        let (y, mean, var) = forward_host(&values(&xyz), &values(&centres), &values(&feats), &values(&w), &values(&b), &groups, d);
        (flex_tensor(y, [groups.rows.len(), d.c]), flex_vector(mean), flex_vector(var))
    }
}

impl GroupedConvBackward for Flex {
    fn grouped_conv_backward(
        xyz: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        feats: FloatTensor<Self>,
        w: FloatTensor<Self>,
        groups: &Groups,
        g: FloatTensor<Self>,
        wanted: Wanted,
    ) -> Grads<FloatTensor<Self>> {
        let d = dims(&xyz, &feats, &w, groups);
        let m = groups.rows.len() / groups.per_centre;
        let [dxyz, dc, df, dw, db] = backward_host(&values(&xyz), &values(&centres), &values(&feats), &values(&w), groups, &values(&g), d, wanted);
        [
            dxyz.map(|v| flex_tensor(v, [d.points, 3])),
            dc.map(|v| flex_tensor(v, [m, 3])),
            df.map(|v| flex_tensor(v, [d.points, d.f])),
            dw.map(|v| flex_tensor(v, [d.c, 3 + d.f])),
            db.map(flex_vector),
        ]
    }
}

#[derive(Debug)]
struct GroupedConvOp;

impl<B: GroupedConvBackend + GroupedConvBackward> Backward<B, 5> for GroupedConvOp {
    /// The forward's xyz, centres, features, weight and grouping.
    type State = (B::FloatTensorPrimitive, B::FloatTensorPrimitive, B::FloatTensorPrimitive, B::FloatTensorPrimitive, Groups);

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let [nx, nc, nf, nw, nb] = ops.parents;
        let wanted = Wanted { xyz: nx.is_some(), centres: nc.is_some(), feats: nf.is_some(), w: nw.is_some(), b: nb.is_some() };
        let (xyz, centres, feats, w, groups) = ops.state;
        let out = B::grouped_conv_backward(xyz, centres, feats, w, &groups, grad, wanted);
        register_parents::<B, 5>(grads, [nx, nc, nf, nw, nb].map(|p| p.map(|n| n.id)), out);
    }
}

impl<B: GroupedConvBackend + GroupedConvBackward, C: CheckpointStrategy> GroupedConvBackend for Autodiff<B, C> {
    fn grouped_conv(
        xyz: FloatTensor<Self>,
        centres: FloatTensor<Self>,
        feats: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        groups: Groups,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (xp, xn) = xyz.into_parts();
        let (cp, cn) = centres.into_parts();
        let (fp, fnode) = feats.into_parts();
        let (wp, wn) = w.into_parts();
        let (bp, bn) = b.into_parts();
        let (y, mean, var) = B::grouped_conv(xp.clone(), cp.clone(), fp.clone(), wp.clone(), bp, groups.clone());
        let y = match GroupedConvOp.prepare::<C>([xn, cn, fnode, wn, bn]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((xp, cp, fp, wp, groups), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        let inner = <Self as AutodiffBackend>::from_inner;
        (y, inner(mean), inner(var))
    }
}

/// The grouping and first conv of a PointNet++ MLP (see the module doc) over `xyz` `[points, 3]`
/// and `feats` `[points, F]`; `centres` `[rows / per_centre, 3]`, `w` `[C, 3 + F]`, `b` `[C]`.
/// The output comes with its batch statistics (detached), as the BatchNorm after it takes them.
/// Only where [`crate::batch_norm_relu::supported`] (flex, with or without autodiff).
pub fn grouped_conv(xyz: Tensor<2>, centres: Tensor<2>, feats: Tensor<2>, w: Tensor<2>, b: Tensor<1>, groups: Groups) -> Normalized {
    let (y, mean, var) = Dispatch::grouped_conv(xyz.into_dispatch(), centres.into_dispatch(), feats.into_dispatch(), w.into_dispatch(), b.into_dispatch(), groups);
    Normalized { y: Tensor::from_dispatch(y), mean: Tensor::<1>::from_dispatch(mean).detach(), var: Tensor::<1>::from_dispatch(var).detach() }
}

#[cfg(test)]
mod tests {
    use super::{grouped_conv, Groups};
    use crate::flex_host::max_rel;
    use burn::tensor::{Device, Int, Tensor, TensorData};
    use std::sync::Arc;

    /// The one operation against Burn's composition (gather, centring, concatenation, product,
    /// bias) through autodiff on flex: the output and every input's gradient, with repeated
    /// points in a group (ball query pads so) and points that no group takes; then with the
    /// coordinates constant (the segmentation net's input), which get no gradient.
    #[test]
    fn grouped_conv_equals_the_composition_forward_and_backward() {
        let dev = Device::flex().autodiff();
        let (points, f, c, per) = (300, 6, 7, 16);
        let centres_n = 40;
        // rows: each centre takes points of its own block of 60, the first one repeated at the end
        let rows: Vec<u32> = (0..centres_n * per)
            .map(|r| {
                let (q, k) = (r / per, r % per);
                let base = (q / 8) * 60;
                (base + if k >= per - 3 { 0 } else { (k * 7 + q) % 50 }) as u32
            })
            .collect();
        let t2 = |v: Vec<f32>, s: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, s), &dev);
        for coords_tracked in [true, false] {
            let scaled = |v: Vec<f32>, k: f32| v.into_iter().map(|x| x * k).collect::<Vec<f32>>();
            let xyz = t2(scaled(testdata::uniform(points * 3, 1), 20.0), [points, 3]);
            let centres = t2(scaled(testdata::uniform(centres_n * 3, 2), 20.0), [centres_n, 3]);
            let (xyz, centres) = if coords_tracked { (xyz.require_grad(), centres.require_grad()) } else { (xyz, centres) };
            let feats = t2(testdata::uniform(points * f, 3), [points, f]).require_grad();
            let w = t2(testdata::uniform(c * (3 + f), 4), [c, 3 + f]).require_grad();
            let b = Tensor::<1>::from_data(TensorData::new(testdata::uniform(c, 5), [c]), &dev).require_grad();
            let g = t2(testdata::uniform(centres_n * per * c, 6), [centres_n * per, c]);
            let groups = Groups { rows: Arc::new(rows.clone()), per_centre: per };
            let map = grouped_conv(xyz.clone(), centres.clone(), feats.clone(), w.clone(), b.clone(), groups);
            let ours = map.y;

            let idx = Tensor::<1, Int>::from_data(TensorData::new(rows.iter().map(|&r| r as i64).collect::<Vec<_>>(), [rows.len()]), &dev);
            let gathered = xyz.clone().select(0, idx.clone()).reshape([centres_n, per, 3]);
            let diff = (gathered - centres.clone().reshape([centres_n, 1, 3])).reshape([centres_n * per, 3]);
            let x = Tensor::cat(vec![diff, feats.clone().select(0, idx)], 1);
            let theirs = x.matmul(w.clone().transpose()) + b.clone().unsqueeze_dim::<2>(0);
            assert!(max_rel(ours.clone().inner(), theirs.clone().inner()) <= 1e-5, "output");
            let row = |t: Tensor<1>| t.unsqueeze_dim::<2>(0);
            let (mean, var) = (theirs.clone().inner().mean_dim(0), theirs.clone().inner().var_bias(0));
            assert!(max_rel(row(map.mean.inner()), mean) <= 1e-5, "the output's mean");
            assert!(max_rel(row(map.var.inner()), var) <= 1e-5, "the output's variance");

            let ga = (ours * g.clone()).sum().backward();
            let gb = (theirs * g).sum().backward();
            assert!(max_rel(w.grad(&ga).unwrap(), w.grad(&gb).unwrap()) <= 1e-5, "weight gradient");
            assert!(max_rel(row(b.grad(&ga).unwrap()), row(b.grad(&gb).unwrap())) <= 1e-5, "bias gradient");
            assert!(max_rel(feats.grad(&ga).unwrap(), feats.grad(&gb).unwrap()) <= 1e-5, "feature gradient");
            if coords_tracked {
                assert!(max_rel(xyz.grad(&ga).unwrap(), xyz.grad(&gb).unwrap()) <= 1e-5, "coordinate gradient");
                assert!(max_rel(centres.grad(&ga).unwrap(), centres.grad(&gb).unwrap()) <= 1e-5, "centre gradient");
            } else {
                assert!(xyz.grad(&ga).is_none() && centres.grad(&ga).is_none(), "constant coordinates got a gradient");
            }
        }
    }
}
