//! Training-mode BatchNorm followed by ReLU over the rows of `[rows, channels]`, as ONE operation
//! on Burn's CPU backend, forward and backward.
//!
//! Why: composed of tensor ops, train-mode BatchNorm + ReLU records about ten autodiff nodes,
//! and each is a full pass over the map forward and again backward (about 35 passes and as many
//! fresh buffers); the localizer's largest maps are 0.5M rows x 128 channels. Here the forward
//! is two passes (statistics, then the normalised and rectified output) and the backward two
//! (the two per-channel sums, then the input gradient); the sums go into f64 accumulators as
//! PyTorch's CPU kernels do, after runs of [`F32_RUN`] rows in f32. Burn's own `batch_norm_train` is one autodiff node too, but flex runs its
//! default body (strided copies and a pass per primitive op), which measured slower than the
//! composition (`cargo bench --workspace --bench batch_norm`).
//!
//! A set-abstraction level ends in BatchNorm + ReLU and the max over each group of samples; the
//! second op ([`batch_norm_relu_max_train`]) does the three at once and never writes the
//! rectified map (the last and widest of each MLP: 0.5M rows x 128 channels at the release's
//! batch 32): forward, the statistics and then a pass keeping each group's maximum and the input
//! there; backward, the sums over the pooled values only, then one pass writing the input
//! gradient, which places each group's gradient on its first maximal row (PyTorch's max) by
//! recomputing the output there.
//!
//! The ops are Burn backend extensions on flex and on autodiff-over-flex; other devices keep the
//! composition in [`crate::frustum_pointnet::network::batch_norm_rows`].

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{AutodiffBackend, Backend, Dispatch, Flex, backend_extension};
use crate::flex_host::{dims2, flex_tensor, flex_vector, grouped_dims, register_parents, values};
use burn::tensor::{Device, Tensor};
use crate::simd::kernel;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Rows per task of the parallel passes: small enough that the localizer's maps of a few
/// thousand rows (T-Net, FP layers, segmentation head) are cut into several tasks.
pub(crate) const ROWS_PER_TASK: usize = 1024;

#[backend_extension(Flex, Autodiff)]
pub trait BatchNormReluBackend: Backend {
    /// `relu(gamma * (x - mean) / sqrt(var + eps) + beta)` with the batch's per-channel mean
    /// and biased variance over the rows of `x` `[rows, channels]`; returns the output, the
    /// mean and the variance (`[channels]` each).
    fn batch_norm_relu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// [`BatchNormReluBackend::batch_norm_relu_train`] followed by the max over each group of
    /// `group` consecutive rows (PointNet++'s pooling of a grouped map), without the full
    /// output: the pooled `[rows / group, channels]`, the input at each pooled maximum (its
    /// first row), the mean and the variance.
    fn batch_norm_relu_max_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        group: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// [`BatchNormReluBackend::batch_norm_relu_max_train`] with the batch's mean and biased
    /// variance of `x` given (computed by the op that wrote `x`,
    /// [`crate::normalized_conv`]): the pooled output and the input at each maximum. The
    /// backward treats them as the statistics of `x`, so they must be exactly that.
    fn batch_norm_relu_max_given(
        x: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        group: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// The backward of [`BatchNormReluBackend::batch_norm_relu_train`], on the inner backend that the
/// autodiff node calls (never dispatched from a tensor, so not part of the extension).
pub trait BatchNormReluBackward: Backend {
    /// The gradients for `x`, `gamma` and `beta`, from the forward's input, parameters and
    /// statistics and the output's gradient (the ReLU's mask is recomputed from the input: one
    /// pass less over the map than reading the output).
    fn batch_norm_relu_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f32,
        output_grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// The gradients for `x`, `gamma` and `beta` of
    /// [`BatchNormReluBackend::batch_norm_relu_max_train`], from its input and outputs.
    fn batch_norm_relu_max_train_backward(pooled: Pooled<Self>, output_grad: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// What the backward of the pooled op keeps: the input, the parameters, the outputs.
#[derive(Debug, Clone)]
pub struct Pooled<B: Backend> {
    pub x: B::FloatTensorPrimitive,
    pub gamma: B::FloatTensorPrimitive,
    pub beta: B::FloatTensorPrimitive,
    pub pooled: B::FloatTensorPrimitive,
    pub at_max: B::FloatTensorPrimitive,
    pub mean: B::FloatTensorPrimitive,
    pub var: B::FloatTensorPrimitive,
    pub epsilon: f32,
    pub group: usize,
}

/// Rows summed in f32 before their sums go into the f64 accumulators: the per-channel sums
/// were bound by f64 conversions and adds, and a run of 8 values loses at most 7 roundings of
/// f32 (about 4e-7 of its absolute sum) before f64 takes over.
pub(crate) const F32_RUN: usize = 8;

/// Two per-channel sums over `$rows` rows of `$c` channels: `$body` adds row `$r`'s terms to
/// `$ra` and `$rb`, the f32 sums of the current run of [`F32_RUN`] rows, which then go into
/// `$sums` (f64). A macro, not a function taking a closure: a closure is compiled apart from the
/// kernel's AVX2 version that calls it and loses its vectors (a training step measured 20%
/// slower so).
macro_rules! run_sums {
    ($rows:expr, $c:expr, $sums:expr, |$r:ident, $ra:ident, $rb:ident| $body:block) => {{
        let (rows, c) = ($rows, $c);
        let [a, b]: [&mut [f64]; 2] = $sums;
        let (a, b) = (&mut a[..c], &mut b[..c]);
        let (mut run_a, mut run_b) = (vec![0f32; c], vec![0f32; c]);
        for r0 in (0..rows).step_by(F32_RUN) {
            run_a.fill(0.0);
            run_b.fill(0.0);
            for $r in r0..(r0 + F32_RUN).min(rows) {
                // equal lengths up front, so that the body's loop carries no bounds checks
                let ($ra, $rb) = (&mut run_a[..c], &mut run_b[..c]);
                $body
            }
            for j in 0..c {
                a[j] += run_a[j] as f64;
                b[j] += run_b[j] as f64;
            }
        }
    }};
}

kernel! {
    /// Adds `x - shift` and its square, row by row, to `a` and `b` (`run_sums!`).
    pub(crate) fn k_shifted_sums(x: &[f32], shift: &[f32], a: &mut [f64], b: &mut [f64]) {
        let c = shift.len();
        if c == 0 {
            return;
        }
        run_sums!(x.len() / c, c, [a, b], |r, ra, rb| {
            let row = &x[r * c..(r + 1) * c];
            for j in 0..c {
                let d = row[j] - shift[j];
                ra[j] += d;
                rb[j] += d * d;
            }
        });
    }
}

kernel! {
    /// `x += bias` row by row, then [`k_shifted_sums`] of the result into `sums`.
    pub(crate) fn k_biased_shifted_sums(x: &mut [f32], bias: &[f32], shift: &[f32], sums: [&mut [f64]; 2]) {
        let c = shift.len();
        if c == 0 {
            return;
        }
        let bias = &bias[..c];
        run_sums!(x.len() / c, c, sums, |r, ra, rb| {
            let row = &mut x[r * c..(r + 1) * c];
            for j in 0..c {
                let v = row[j] + bias[j];
                row[j] = v;
                let d = v - shift[j];
                ra[j] += d;
                rb[j] += d * d;
            }
        });
    }
}

kernel! {
    /// Per group of `group` rows of `x` (`[rows, c]`), the largest and the smallest value of each
    /// channel, into `high` and `low` (`[rows / group, c]`).
    pub(crate) fn k_group_extremes(x: &[f32], c: usize, group: usize, high: &mut [f32], low: &mut [f32]) {
        if c == 0 || group == 0 {
            return;
        }
        for ((xg, hr), lr) in x.chunks_exact(group * c).zip(high.chunks_exact_mut(c)).zip(low.chunks_exact_mut(c)) {
            let (head, rest) = xg.split_at(c);
            let (hr, lr) = (&mut hr[..c], &mut lr[..c]);
            hr.copy_from_slice(head);
            lr.copy_from_slice(head);
            for xr in rest.chunks_exact(c) {
                let xr = &xr[..c];
                for j in 0..c {
                    hr[j] = if xr[j] > hr[j] { xr[j] } else { hr[j] };
                    lr[j] = if xr[j] < lr[j] { xr[j] } else { lr[j] };
                }
            }
        }
    }
}

kernel! {
    /// `y = max(0, (x - mean) * scale + beta)`, row by row.
    pub(crate) fn k_output(x: &[f32], y: &mut [f32], mean: &[f32], scale: &[f32], beta: &[f32]) {
        let c = mean.len();
        for (yr, xr) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ((((o, &v), &mu), &k), &b) in yr.iter_mut().zip(xr).zip(mean).zip(scale).zip(beta) {
                *o = ((v - mu) * k + b).max(0.0);
            }
        }
    }
}

kernel! {
    /// Adds the gradient through the ReLU, `g' = g where the output is positive` (the output's
    /// expression of [`k_output`] before its max), and `g' * (x - mean)` to `a` and `b`
    /// (`run_sums!`).
    pub(crate) fn k_grad_sums(x: &[f32], g: &[f32], bn: &[&[f32]; 3], a: &mut [f64], b: &mut [f64]) {
        let [mean, scale, beta] = *bn;
        let c = mean.len();
        if c == 0 {
            return;
        }
        let (scale, beta) = (&scale[..c], &beta[..c]);
        run_sums!(x.len() / c, c, [a, b], |r, ra, rb| {
            let (xr, gr) = (&x[r * c..(r + 1) * c], &g[r * c..(r + 1) * c]);
            for j in 0..c {
                let gi = if (xr[j] - mean[j]) * scale[j] + beta[j] > 0.0 { gr[j] } else { 0.0 };
                ra[j] += gi;
                rb[j] += gi * (xr[j] - mean[j]);
            }
        });
    }
}

kernel! {
    /// [`k_output`] of `x` into `y` and, in the same pass, [`k_grad_sums`] of `x` and `g` into
    /// `sums`.
    pub(crate) fn k_output_and_grad_sums(x: &[f32], g: &[f32], bn: &[&[f32]; 3], y: &mut [f32], sums: [&mut [f64]; 2]) {
        let [mean, scale, beta] = *bn;
        let c = mean.len();
        if c == 0 {
            return;
        }
        let (scale, beta) = (&scale[..c], &beta[..c]);
        run_sums!(x.len() / c, c, sums, |r, ra, rb| {
            let (xr, gr, yr) = (&x[r * c..(r + 1) * c], &g[r * c..(r + 1) * c], &mut y[r * c..(r + 1) * c]);
            for j in 0..c {
                let t = (xr[j] - mean[j]) * scale[j] + beta[j];
                yr[j] = t.max(0.0);
                let gi = if t > 0.0 { gr[j] } else { 0.0 };
                ra[j] += gi;
                rb[j] += gi * (xr[j] - mean[j]);
            }
        });
    }
}

kernel! {
    /// `dx = k_scale * (g' - k_mean - (x - mean) * k_proj)`, row by row.
    fn k_input_grad(x: &[f32], g: &[f32], dx: &mut [MaybeUninit<f32>], bn: &[&[f32]; 6]) {
        let [mean, scale, beta, k_scale, k_mean, k_proj] = *bn;
        let c = mean.len();
        let [scale, beta, k_scale, k_mean, k_proj] = [scale, beta, k_scale, k_mean, k_proj].map(|v| &v[..c]);
        for ((xr, gr), dr) in x.chunks_exact(c).zip(g.chunks_exact(c)).zip(dx.chunks_exact_mut(c)) {
            let (xr, gr, dr) = (&xr[..c], &gr[..c], &mut dr[..c]);
            for j in 0..c {
                let gi = if (xr[j] - mean[j]) * scale[j] + beta[j] > 0.0 { gr[j] } else { 0.0 };
                dr[j].write(k_scale[j] * (gi - k_mean[j] - (xr[j] - mean[j]) * k_proj[j]));
            }
        }
    }
}

kernel! {
    /// [`k_input_grad`] in place: `g` (the gradient after BatchNorm + ReLU) becomes the input's.
    pub(crate) fn k_input_grad_in_place(x: &[f32], g: &mut [f32], bn: &[&[f32]; 6]) {
        let [mean, scale, beta, k_scale, k_mean, k_proj] = *bn;
        let c = mean.len();
        let [scale, beta, k_scale, k_mean, k_proj] = [scale, beta, k_scale, k_mean, k_proj].map(|v| &v[..c]);
        for (xr, gr) in x.chunks_exact(c).zip(g.chunks_exact_mut(c)) {
            let (xr, gr) = (&xr[..c], &mut gr[..c]);
            for j in 0..c {
                let gi = if (xr[j] - mean[j]) * scale[j] + beta[j] > 0.0 { gr[j] } else { 0.0 };
                gr[j] = k_scale[j] * (gi - k_mean[j] - (xr[j] - mean[j]) * k_proj[j]);
            }
        }
    }
}

/// Per-channel f64 sums in parallel tasks of rows: `task(rows_of_x_offset, a, b)`.
pub(crate) fn channel_sums<F>(len: usize, c: usize, task: F) -> (Vec<f64>, Vec<f64>)
where
    F: Fn(std::ops::Range<usize>, &mut [f64], &mut [f64]) + Sync,
{
    let chunk = ROWS_PER_TASK * c;
    let starts: Vec<usize> = (0..len).step_by(chunk).collect();
    let partial: Vec<(Vec<f64>, Vec<f64>)> = starts
        .par_iter()
        .map(|&o| {
            let (mut a, mut b) = (vec![0f64; c], vec![0f64; c]);
            task(o..(o + chunk).min(len), &mut a, &mut b);
            (a, b)
        })
        .collect();
    let (mut a, mut b) = (vec![0f64; c], vec![0f64; c]);
    for (pa, pb) in partial {
        a.iter_mut().zip(&pa).for_each(|(s, v)| *s += v);
        b.iter_mut().zip(&pb).for_each(|(s, v)| *s += v);
    }
    (a, b)
}

/// The forward on host slices: output, mean, biased variance.
pub fn forward_host(x: &[f32], c: usize, gamma: &[f32], beta: &[f32], epsilon: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    if x.is_empty() {
        return (Vec::new(), vec![f32::NAN; c], vec![f32::NAN; c]);
    }
    let (mean, var) = statistics(x, c);
    let scale = scales(gamma, &var, epsilon);
    let mut y = vec![0f32; x.len()];
    let chunk = ROWS_PER_TASK * c;
    y.par_chunks_mut(chunk).zip(x.par_chunks(chunk)).for_each(|(yo, xi)| k_output(xi, yo, &mean, &scale, beta));
    (y, mean, var)
}

/// The backward on host slices: the gradients of `x`, `gamma` and `beta`.
#[allow(clippy::too_many_arguments)]
pub fn backward_host(
    x: &[f32],
    g: &[f32],
    c: usize,
    [gamma, beta, mean, var]: [&[f32]; 4],
    epsilon: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let m = x.len() / c;
    let scale = scales(gamma, var, epsilon);
    let forward: [&[f32]; 3] = [mean, &scale, beta];
    let (sum_g, sum_gx) = channel_sums(x.len(), c, |r, a, b| k_grad_sums(&x[r.clone()], &g[r], &forward, a, b));
    let k = InputGrad::new(&sum_g, &sum_gx, m, gamma, var, epsilon);
    let mut dx: Vec<f32> = Vec::with_capacity(x.len());
    let chunk = ROWS_PER_TASK * c;
    let factors: [&[f32]; 6] = [mean, &scale, beta, &k.k_scale, &k.k_mean, &k.k_proj];
    let out = &mut dx.spare_capacity_mut()[..x.len()];
    out.par_chunks_mut(chunk).zip(x.par_chunks(chunk).zip(g.par_chunks(chunk))).for_each(|(out, (xs, gs))| k_input_grad(xs, gs, out, &factors));
    // SAFETY: k_input_grad wrote every element (whole rows of c)
    unsafe { dx.set_len(x.len()) };
    (dx, k.gamma_grad, k.beta_grad)
}

kernel! {
    /// Per group of `group` rows of `x`: the maximum over its rows of
    /// `max(0, (x - mean) * scale + beta)` (the same expression as [`k_output`]) into `pooled`,
    /// and the input of its first maximal row into `at_max`. Selects, not branches, so that
    /// the channels vectorise.
    fn k_pool(x: &[f32], group: usize, pooled: &mut [f32], at_max: &mut [f32], mean: &[f32], scale: &[f32], beta: &[f32]) {
        let c = mean.len();
        let (scale, beta) = (&scale[..c], &beta[..c]);
        for ((xg, pr), ar) in x.chunks_exact(group * c).zip(pooled.chunks_exact_mut(c)).zip(at_max.chunks_exact_mut(c)) {
            let (head, rest) = xg.split_at(c);
            for j in 0..c {
                pr[j] = ((head[j] - mean[j]) * scale[j] + beta[j]).max(0.0);
                ar[j] = head[j];
            }
            for xr in rest.chunks_exact(c) {
                let xr = &xr[..c];
                for j in 0..c {
                    let y = ((xr[j] - mean[j]) * scale[j] + beta[j]).max(0.0);
                    let better = y > pr[j];
                    pr[j] = if better { y } else { pr[j] };
                    ar[j] = if better { xr[j] } else { ar[j] };
                }
            }
        }
    }
}

kernel! {
    /// Adds the pooled gradient through the ReLU, `g' = g where pooled > 0`, and
    /// `g' * (at_max - mean)` to `a` and `b` (f64).
    pub(crate) fn k_pooled_grad_sums(at_max: &[f32], pooled: &[f32], g: &[f32], mean: &[f32], a: &mut [f64], b: &mut [f64]) {
        let c = mean.len();
        for ((xr, pr), gr) in at_max.chunks_exact(c).zip(pooled.chunks_exact(c)).zip(g.chunks_exact(c)) {
            for j in 0..c {
                let gi = if pr[j] > 0.0 { gr[j] } else { 0.0 };
                a[j] += gi as f64;
                b[j] += (gi * (xr[j] - mean[j])) as f64;
            }
        }
    }
}

kernel! {
    /// The input gradient of the pooled op, group by group: `k_scale * (g' - k_mean - (x - mean)
    /// * k_proj)`, where `g'` is the group's pooled gradient on the first row whose output equals
    /// the positive pooled value, and zero elsewhere (the max's gradient, as PyTorch's).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn k_pooled_input_grad(
        x: &[f32],
        group: usize,
        pooled: &[f32],
        g: &[f32],
        dx: &mut [MaybeUninit<f32>],
        bn: &[&[f32]; 6],
        open: &mut [f32],
    ) {
        let [mean, scale, beta, k_scale, k_mean, k_proj] = *bn;
        let c = mean.len();
        // equal lengths up front, so that the loops below carry no bounds checks
        let [scale, beta, k_scale, k_mean, k_proj] = [scale, beta, k_scale, k_mean, k_proj].map(|v| &v[..c]);
        let open = &mut open[..c];
        let groups = x.chunks_exact(group * c).zip(dx.chunks_exact_mut(group * c)).zip(pooled.chunks_exact(c).zip(g.chunks_exact(c)));
        for ((xg, dg), (pr, gr)) in groups {
            // the pooled gradient still to place, per channel (selects, so that channels vectorise)
            open.iter_mut().zip(pr.iter().zip(gr)).for_each(|(o, (&p, &g))| *o = if p > 0.0 { g } else { 0.0 });
            let pr = &pr[..c];
            for (xr, dr) in xg.chunks_exact(c).zip(dg.chunks_exact_mut(c)) {
                let (xr, dr) = (&xr[..c], &mut dr[..c]);
                for j in 0..c {
                    let y = ((xr[j] - mean[j]) * scale[j] + beta[j]).max(0.0);
                    let hit = y == pr[j];
                    let gi = if hit { open[j] } else { 0.0 };
                    open[j] = if hit { 0.0 } else { open[j] };
                    dr[j].write(k_scale[j] * (gi - k_mean[j] - (xr[j] - mean[j]) * k_proj[j]));
                }
            }
        }
    }
}

/// Per-channel moments of a run of rows, for the batch statistics: the sums of the deviations
/// from the run's first row (close to the mean, so the variance loses nothing to cancellation)
/// and of their squares, in f64. Runs are merged in a fixed order (Chan's pairwise formula), so
/// the statistics do not depend on the thread count.
#[derive(Debug, Clone)]
pub(crate) struct Moments {
    rows: usize,
    shift: Vec<f32>,
    s1: Vec<f64>,
    s2: Vec<f64>,
}

impl Moments {
    pub(crate) fn new(c: usize) -> Self {
        Moments { rows: 0, shift: Vec::new(), s1: vec![0.0; c], s2: vec![0.0; c] }
    }

    /// Adds the rows of `x` (`[rows, c]`).
    pub(crate) fn add(&mut self, x: &[f32]) {
        let c = self.s1.len();
        if x.len() < c || c == 0 {
            return;
        }
        if self.rows == 0 {
            self.shift = x[..c].to_vec();
        }
        self.rows += x.len() / c;
        k_shifted_sums(x, &self.shift, &mut self.s1, &mut self.s2);
    }

    /// Adds `bias` to every row of `x` (`[rows, c]`) in place, then the rows, in one pass.
    pub(crate) fn add_biased(&mut self, x: &mut [f32], bias: &[f32]) {
        let c = self.s1.len();
        if x.len() < c || c == 0 {
            return;
        }
        if self.rows == 0 {
            self.shift = x[..c].iter().zip(bias).map(|(v, b)| v + b).collect();
        }
        self.rows += x.len() / c;
        k_biased_shifted_sums(x, bias, &self.shift, [&mut self.s1, &mut self.s2]);
    }

    /// The mean and biased variance of every run's rows, merged in order.
    pub(crate) fn merge(c: usize, runs: impl IntoIterator<Item = Moments>) -> (Vec<f32>, Vec<f32>) {
        let (mut n, mut mean, mut m2) = (0f64, vec![0f64; c], vec![0f64; c]);
        for run in runs.into_iter().filter(|r| r.rows > 0) {
            let nb = run.rows as f64;
            let total = n + nb;
            for j in 0..c {
                let d = run.s1[j] / nb;
                let (mean_b, m2_b) = (run.shift[j] as f64 + d, (run.s2[j] - run.s1[j] * d).max(0.0));
                let delta = mean_b - mean[j];
                mean[j] += delta * nb / total;
                m2[j] += m2_b + delta * delta * n * nb / total;
            }
            n = total;
        }
        if n == 0.0 {
            return (vec![f32::NAN; c], vec![f32::NAN; c]);
        }
        (mean.iter().map(|&v| v as f32).collect(), m2.iter().map(|&v| (v / n) as f32).collect())
    }
}

/// The batch's mean and biased variance over the rows of `x` `[rows, c]` ([`Moments`] of tasks
/// of rows).
pub(crate) fn statistics(x: &[f32], c: usize) -> (Vec<f32>, Vec<f32>) {
    let runs: Vec<Moments> = x
        .par_chunks((ROWS_PER_TASK * c).max(1))
        .map(|part| {
            let mut m = Moments::new(c);
            m.add(part);
            m
        })
        .collect();
    Moments::merge(c, runs)
}

/// `gamma / sqrt(var + eps)` per channel.
pub(crate) fn scales(gamma: &[f32], var: &[f32], epsilon: f32) -> Vec<f32> {
    gamma.iter().zip(var).map(|(g, v)| g / (v + epsilon).sqrt()).collect()
}

/// The backward's per-channel factors from the sums of `g'` and `g' (x - mean)`:
/// `dx = k_scale * (g' - k_mean - (x - mean) * k_proj)`; with the gamma and beta gradients.
pub(crate) struct InputGrad {
    pub(crate) k_scale: Vec<f32>,
    pub(crate) k_mean: Vec<f32>,
    pub(crate) k_proj: Vec<f32>,
    pub(crate) gamma_grad: Vec<f32>,
    pub(crate) beta_grad: Vec<f32>,
}

impl InputGrad {
    pub(crate) fn new(sum_g: &[f64], sum_gx: &[f64], m: usize, gamma: &[f32], var: &[f32], epsilon: f32) -> Self {
        let c = gamma.len();
        let inv_std: Vec<f32> = var.iter().map(|v| 1.0 / (v + epsilon).sqrt()).collect();
        InputGrad {
            // dx = gamma / std * (g' - mean(g') - xhat * mean(g' xhat)), g' the gradient after the ReLU
            k_scale: (0..c).map(|j| gamma[j] * inv_std[j]).collect(),
            k_mean: (0..c).map(|j| (sum_g[j] / m as f64) as f32).collect(),
            k_proj: (0..c).map(|j| (sum_gx[j] / m as f64) as f32 * inv_std[j] * inv_std[j]).collect(),
            gamma_grad: (0..c).map(|j| (sum_gx[j] * inv_std[j] as f64) as f32).collect(),
            beta_grad: sum_g.iter().map(|&v| v as f32).collect(),
        }
    }
}

/// The pooled forward on host slices: pooled output, input at the maxima, mean, biased variance.
pub fn max_forward_host(x: &[f32], c: usize, group: usize, gamma: &[f32], beta: &[f32], epsilon: f32) -> [Vec<f32>; 4] {
    let (mean, var) = statistics(x, c);
    let [pooled, at_max] = max_forward_given(x, c, group, [&mean, &var, gamma, beta], epsilon);
    [pooled, at_max, mean, var]
}

/// The pooled forward with the statistics given: pooled output, input at the maxima.
pub fn max_forward_given(x: &[f32], c: usize, group: usize, [mean, var, gamma, beta]: [&[f32]; 4], epsilon: f32) -> [Vec<f32>; 2] {
    let scale = scales(gamma, &var, epsilon);
    let groups = x.len() / (c * group);
    let (mut pooled, mut at_max) = (vec![0f32; groups * c], vec![0f32; groups * c]);
    let per_task = ROWS_PER_TASK.div_ceil(group).max(1);
    pooled.par_chunks_mut(per_task * c).zip(at_max.par_chunks_mut(per_task * c)).zip(x.par_chunks(per_task * group * c)).for_each(
        |((p, a), xs)| k_pool(xs, group, p, a, mean, &scale, beta),
    );
    [pooled, at_max]
}

/// The pooled backward on host slices: the gradients of `x`, `gamma` and `beta`.
pub fn max_backward_host(x: &[f32], c: usize, group: usize, [gamma, beta, pooled, at_max, mean, var]: [&[f32]; 6], epsilon: f32, g: &[f32]) -> [Vec<f32>; 3] {
    let m = x.len() / c;
    let (sum_g, sum_gx) = channel_sums(pooled.len(), c, |r, a, b| k_pooled_grad_sums(&at_max[r.clone()], &pooled[r.clone()], &g[r], mean, a, b));
    let k = InputGrad::new(&sum_g, &sum_gx, m, gamma, var, epsilon);
    let scale = scales(gamma, var, epsilon);
    // written in place of a zero-filled map (a pass less over the last and widest maps)
    let mut dx: Vec<f32> = Vec::with_capacity(x.len());
    let per_task = ROWS_PER_TASK.div_ceil(group).max(1);
    let factors: [&[f32]; 6] = [mean, &scale, beta, &k.k_scale, &k.k_mean, &k.k_proj];
    dx.spare_capacity_mut()[..x.len()].par_chunks_mut(per_task * group * c).zip(x.par_chunks(per_task * group * c)).zip(pooled.par_chunks(per_task * c).zip(g.par_chunks(per_task * c))).for_each(
        |((out, xs), (ps, gs))| k_pooled_input_grad(xs, group, ps, gs, out, &factors, &mut vec![0f32; c]),
    );
    // SAFETY: k_pooled_input_grad wrote every element (x holds whole groups of rows, checked
    // by the op, and each task a whole number of groups)
    unsafe { dx.set_len(x.len()) };
    [dx, k.gamma_grad, k.beta_grad]
}

impl BatchNormReluBackend for Flex {
    fn batch_norm_relu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (m, c) = dims2(&x, "batch_norm_relu's input");
        let (y, mean, var) = forward_host(&values(&x), c, &values(&gamma), &values(&beta), epsilon);
        (flex_tensor(y, [m, c]), flex_vector(mean), flex_vector(var))
    }

    fn batch_norm_relu_max_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        group: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (m, c) = grouped_dims(&x, group, "batch_norm_relu_max's input");
        let [pooled, at_max, mean, var] = max_forward_host(&values(&x), c, group, &values(&gamma), &values(&beta), epsilon);
        (flex_tensor(pooled, [m / group, c]), flex_tensor(at_max, [m / group, c]), flex_vector(mean), flex_vector(var))
    }

    fn batch_norm_relu_max_given(
        x: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        group: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (m, c) = grouped_dims(&x, group, "batch_norm_relu_max's input");
        let params = [values(&mean), values(&var), values(&gamma), values(&beta)];
        let [pooled, at_max] = max_forward_given(&values(&x), c, group, params.each_ref().map(|t| t.as_ref()), epsilon);
        (flex_tensor(pooled, [m / group, c]), flex_tensor(at_max, [m / group, c]))
    }
}

impl BatchNormReluBackward for Flex {
    fn batch_norm_relu_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f32,
        output_grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (m, c) = dims2(&x, "batch_norm_relu's input");
        let params = [values(&gamma), values(&beta), values(&mean), values(&variance)];
        let [gamma, beta, mean, var] = params.each_ref().map(|t| t.as_ref());
        let (dx, dg, db) = backward_host(&values(&x), &values(&output_grad), c, [gamma, beta, mean, var], epsilon);
        (flex_tensor(dx, [m, c]), flex_vector(dg), flex_vector(db))
    }

    fn batch_norm_relu_max_train_backward(p: Pooled<Self>, output_grad: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (m, c) = dims2(&p.x, "batch_norm_relu_max's input");
        let v = |t: &FloatTensor<Self>| values(t).into_owned();
        let params = [v(&p.gamma), v(&p.beta), v(&p.pooled), v(&p.at_max), v(&p.mean), v(&p.var)];
        let [gamma, beta, pooled, at_max, mean, var] = params.each_ref().map(|t| t.as_slice());
        let [dx, dg, db] = max_backward_host(&values(&p.x), c, p.group, [gamma, beta, pooled, at_max, mean, var], p.epsilon, &values(&output_grad));
        (flex_tensor(dx, [m, c]), flex_vector(dg), flex_vector(db))
    }
}

#[derive(Debug)]
struct BatchNormReluOp;

impl<B: BatchNormReluBackend + BatchNormReluBackward> Backward<B, 3> for BatchNormReluOp {
    /// The forward's input, gamma, beta, mean and variance, and epsilon.
    type State = (
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        f32,
    );

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, gamma, beta, mean, var, epsilon) = ops.state;
        let (dx, dgamma, dbeta) = B::batch_norm_relu_train_backward(x, gamma, beta, mean, var, epsilon, grad);
        register_parents::<B, 3>(grads, [node_x, node_gamma, node_beta].map(|p| p.map(|n| n.id)), [Some(dx), Some(dgamma), Some(dbeta)]);
    }
}

impl<B: BatchNormReluBackend + BatchNormReluBackward, C: CheckpointStrategy> BatchNormReluBackend for Autodiff<B, C> {
    fn batch_norm_relu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (xp, xn) = x.into_parts();
        let (gp, gn) = gamma.into_parts();
        let (bp, bn) = beta.into_parts();
        let (y, mean, var) = B::batch_norm_relu_train(xp.clone(), gp.clone(), bp.clone(), epsilon);
        let out = match BatchNormReluOp.prepare::<C>([xn, gn, bn]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((xp, gp, bp, mean.clone(), var.clone(), epsilon), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        (out, <Self as AutodiffBackend>::from_inner(mean), <Self as AutodiffBackend>::from_inner(var))
    }

    fn batch_norm_relu_max_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        group: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (xp, xn) = x.into_parts();
        let (gp, gn) = gamma.into_parts();
        let (bp, bn) = beta.into_parts();
        let (pooled, at_max, mean, var) = B::batch_norm_relu_max_train(xp.clone(), gp.clone(), bp.clone(), epsilon, group);
        let out = match BatchNormReluMaxOp.prepare::<C>([xn, gn, bn]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let state = Pooled { x: xp, gamma: gp, beta: bp, pooled: pooled.clone(), at_max: at_max.clone(), mean: mean.clone(), var: var.clone(), epsilon, group };
                prep.finish(state, pooled)
            }
            OpsKind::UnTracked(prep) => prep.finish(pooled),
        };
        let inner = <Self as AutodiffBackend>::from_inner;
        (out, inner(at_max), inner(mean), inner(var))
    }

    fn batch_norm_relu_max_given(
        x: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        group: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (xp, xn) = x.into_parts();
        let (gp, gn) = gamma.into_parts();
        let (bp, bn) = beta.into_parts();
        // the statistics are the op's state, not its parents: the backward differentiates
        // through them as functions of x
        let (mean, var) = (mean.into_parts().0, var.into_parts().0);
        let (pooled, at_max) = B::batch_norm_relu_max_given(xp.clone(), mean.clone(), var.clone(), gp.clone(), bp.clone(), epsilon, group);
        let out = match BatchNormReluMaxOp.prepare::<C>([xn, gn, bn]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let state = Pooled { x: xp, gamma: gp, beta: bp, pooled: pooled.clone(), at_max: at_max.clone(), mean, var, epsilon, group };
                prep.finish(state, pooled)
            }
            OpsKind::UnTracked(prep) => prep.finish(pooled),
        };
        (out, <Self as AutodiffBackend>::from_inner(at_max))
    }
}

#[derive(Debug)]
struct BatchNormReluMaxOp;

impl<B: BatchNormReluBackend + BatchNormReluBackward> Backward<B, 3> for BatchNormReluMaxOp {
    type State = Pooled<B>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (dx, dgamma, dbeta) = B::batch_norm_relu_max_train_backward(ops.state, grad);
        register_parents::<B, 3>(grads, ops.parents.map(|p| p.map(|n| n.id)), [Some(dx), Some(dgamma), Some(dbeta)]);
    }
}

/// Train-mode BatchNorm + ReLU over the rows of `x` `[rows, channels]`, then the max over each
/// group of `group` consecutive rows: the pooled `[rows / group, channels]`, and the batch's
/// mean and biased variance (detached). Only where [`supported`].
pub fn batch_norm_relu_max_train(x: Tensor<2>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f32, group: usize) -> (Tensor<2>, Tensor<1>, Tensor<1>) {
    let (pooled, _, mean, var) = Dispatch::batch_norm_relu_max_train(x.into_dispatch(), gamma.into_dispatch(), beta.into_dispatch(), epsilon, group);
    (Tensor::from_dispatch(pooled), Tensor::<1>::from_dispatch(mean).detach(), Tensor::<1>::from_dispatch(var).detach())
}

/// [`batch_norm_relu_max_train`] on a map whose statistics its producer computed (`mean`,
/// `var`: exactly the batch statistics of `x`'s rows). Only where [`supported`].
pub fn batch_norm_relu_max_given(x: Tensor<2>, mean: Tensor<1>, var: Tensor<1>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f32, group: usize) -> Tensor<2> {
    let d = |t: Tensor<1>| t.into_dispatch();
    let (pooled, _) = Dispatch::batch_norm_relu_max_given(x.into_dispatch(), d(mean), d(var), d(gamma), d(beta), epsilon, group);
    Tensor::from_dispatch(pooled)
}

/// Whether [`batch_norm_relu_train`] runs natively on `device` (flex, with or without autodiff).
pub fn supported(device: &Device) -> bool {
    device.clone().inner() == Device::flex()
}

/// Train-mode BatchNorm + ReLU over the rows of `x` `[rows, channels]`: the output, and the
/// batch's mean and biased variance (`[channels]`, detached). Only where [`supported`].
pub fn batch_norm_relu_train(x: Tensor<2>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f32) -> (Tensor<2>, Tensor<1>, Tensor<1>) {
    let (y, mean, var) = Dispatch::batch_norm_relu_train(x.into_dispatch(), gamma.into_dispatch(), beta.into_dispatch(), epsilon);
    (Tensor::from_dispatch(y), Tensor::<1>::from_dispatch(mean).detach(), Tensor::<1>::from_dispatch(var).detach())
}

#[cfg(test)]
mod tests {
    use crate::frustum_pointnet::network::{batch_norm_relu_chunks, batch_norm_relu_max_rows, batch_norm_relu_rows, batch_norm_rows, max_pool_groups};
    use crate::flex_host::max_rel;
    use burn::module::Module;
    use burn::nn::{BatchNorm, BatchNormConfig};
    use burn::tensor::activation::relu;
    use burn::tensor::{Device, Int, Tensor, TensorData};

    /// Random inputs of `rows` x `c` (mean `mean`), an output gradient and BatchNorm parameters;
    /// `run` gives, for one way of computing train-mode BatchNorm + ReLU (through autodiff on
    /// flex), the output, the input/gamma/beta gradients and the running statistics.
    struct Case {
        c: usize,
        x: Tensor<2>,
        g: Tensor<2>,
        gamma: Tensor<1>,
        beta: Tensor<1>,
    }

    impl Case {
        /// Fixed values (not Burn's shared random generator, which tests running beside each
        /// other draw from in any order: the case changed from run to run, and one draw in
        /// many put an output close enough to zero for the two paths' ReLU masks to differ).
        fn new(rows: usize, c: usize, mean: f64, spread: f64) -> Self {
            let cpu = Device::flex();
            let mut state = 0x2545_f491_4f6c_dd1du64;
            let mut uniform = |lo: f64, hi: f64| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                lo + (hi - lo) * ((state >> 11) as f64 / (1u64 << 53) as f64)
            };
            // about N(0, 1): the sum of 12 uniforms less 6
            let mut normal = move || (0..12).map(|_| uniform(0.0, 1.0)).sum::<f64>() - 6.0;
            let draw = |n: usize, f: &mut dyn FnMut() -> f64| (0..n).map(|_| f() as f32).collect::<Vec<f32>>();
            let x = draw(rows * c, &mut || normal() * spread + mean);
            let g = draw(rows * c, &mut || normal());
            let gamma = draw(c, &mut || 1.0 + 0.5 * (normal() / 3.0).clamp(-1.0, 1.0));
            let beta = draw(c, &mut || 0.4 * (normal() / 3.0).clamp(-1.0, 1.0));
            let t2 = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [rows, c]), &cpu);
            let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [c]), &cpu);
            Case { c, x: t2(x), g: t2(g), gamma: t1(gamma), beta: t1(beta) }
        }

        fn run(&self, f: impl Fn(&BatchNorm, Tensor<2>) -> Tensor<2>) -> [Tensor<2>; 6] {
            let dev = Device::flex().autodiff();
            let mut bn = BatchNormConfig::new(self.c).init(&Device::flex());
            bn.gamma = bn.gamma.map(|_| self.gamma.clone());
            bn.beta = bn.beta.map(|_| self.beta.clone());
            let bn = bn.fork(&dev).train();
            let x = Tensor::<2>::from_data(self.x.to_data(), &dev).require_grad();
            let y = f(&bn, x.clone());
            // a pooled output has fewer rows: the gradient's first ones
            let g = Tensor::<2>::from_data(self.g.to_data(), &dev).narrow(0, 0, y.dims()[0]);
            let grads = (y.clone() * g).sum().backward();
            let row = |t: Tensor<1>| t.unsqueeze_dim::<2>(0);
            [
                y.inner(),
                x.grad(&grads).unwrap(),
                row(bn.gamma.grad(&grads).unwrap()),
                row(bn.beta.grad(&grads).unwrap()),
                row(bn.running_mean.value().inner()),
                row(bn.running_var.value().inner()),
            ]
        }
    }

    /// Each of `ours` against the composition's `reference`, within its tolerance.
    fn assert_close(ours: [Tensor<2>; 6], reference: [Tensor<2>; 6], tols: [f32; 6]) {
        let names = ["output", "input gradient", "gamma gradient", "beta gradient", "running mean", "running variance"];
        for (((name, a), b), tol) in names.iter().zip(ours).zip(reference).zip(tols) {
            let e = max_rel(a, b);
            assert!(e <= tol, "{name}: relative difference {e:e}");
        }
    }

    fn composition(bn: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
        relu(batch_norm_rows(bn, x))
    }

    /// The fused op against the composition of tensor ops (autodiff through each of them), on a
    /// map with a large mean (the one-pass variance must not cancel) and half its outputs clipped.
    #[test]
    fn fused_batch_norm_relu_equals_the_composition() {
        // the fused path is taken here (training, autodiff, flex), so the comparison is not moot
        assert!(super::supported(&Device::flex().autodiff()));
        let case = Case::new(9_000, 24, 50.0, 3.0);
        let fused = case.run(batch_norm_relu_rows);
        let clipped: f32 = fused[0].clone().equal_elem(0.0).float().mean().into_scalar();
        assert!((0.3..0.7).contains(&clipped), "share of clipped outputs {clipped}");
        assert_close(fused, case.run(composition), [1e-5, 1e-4, 1e-4, 1e-5, 1e-6, 1e-4]);
    }

    /// The chunked form (a map too large for one GPU buffer, in row chunks sharing the whole
    /// map's statistics) against the composition over the concatenated map.
    #[test]
    fn chunks_share_the_whole_maps_statistics() {
        let sizes = [3000usize, 2500, 1700];
        let case = Case::new(sizes.iter().sum(), 16, 5.0, 2.0);
        let chunked = case.run(|bn, x| {
            let mut parts = Vec::new();
            let mut at = 0;
            for &n in &sizes {
                parts.push(x.clone().narrow(0, at, n));
                at += n;
            }
            let ys = batch_norm_relu_chunks(bn, parts);
            assert_eq!(ys.len(), sizes.len());
            Tensor::cat(ys, 0)
        });
        assert_close(chunked, case.run(composition), [1e-5, 1e-4, 1e-4, 1e-5, 1e-6, 1e-5]);
    }

    /// The pooled op (BatchNorm + ReLU + the max over groups of rows, as the set-abstraction
    /// levels end) against the composition and Burn's max: output, gradients, running
    /// statistics. Each group repeats its first row at its end, as ball query pads a group with
    /// fewer points than samples: the positive maxima must pass the gradient once, not twice.
    #[test]
    fn pooled_batch_norm_relu_equals_the_composition_and_max() {
        let (groups, group) = (600usize, 15usize);
        let case = Case::new(groups * 12, 20, 50.0, 3.0);
        // group q takes rows 12q..12q+12 of x, then its first row three more times
        let rows: Vec<i64> = (0..groups * group).map(|r| (12 * (r / group) + if r % group < 12 { r % group } else { 0 }) as i64).collect();
        let padded = |x: Tensor<2>| {
            let idx = Tensor::<1, Int>::from_data(TensorData::new(rows.clone(), [rows.len()]), &x.device());
            x.select(0, idx)
        };
        let positive = std::cell::Cell::new(0.0f32);
        let fused = case.run(|bn, x| {
            let y = batch_norm_relu_max_rows(bn, padded(x), group);
            positive.set(y.clone().greater_elem(0.0).float().mean().into_scalar());
            y
        });
        assert!((0.5..1.0).contains(&positive.get()), "share of positive pooled outputs {}", positive.get());
        let reference = case.run(|bn, x| max_pool_groups(relu(batch_norm_rows(bn, padded(x))), group));
        // the same op with the statistics from its producer (here `batch_statistics`), as the
        // fused MLPs call it: output and gradients (it leaves the running statistics to its
        // caller)
        let given = case.run(|bn, x| {
            let map = crate::normalized_conv::Normalized::of(padded(x));
            super::batch_norm_relu_max_given(map.y, map.mean, map.var, bn.gamma.val(), bn.beta.val(), bn.epsilon as f32, group)
        });
        let names = ["output", "input gradient", "gamma gradient", "beta gradient"];
        for ((name, a), b) in names.iter().zip(given).zip(reference.clone()).take(4) {
            let e = max_rel(a, b);
            assert!(e <= 1e-4, "given statistics, {name}: relative difference {e:e}");
        }
        assert_close(fused, reference, [1e-5, 1e-4, 1e-4, 1e-5, 1e-6, 1e-4]);
    }
}
