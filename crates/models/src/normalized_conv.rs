//! A 1x1 convolution whose input is the train-mode BatchNorm + ReLU of the previous conv's
//! output, as ONE operation on Burn's CPU backend, forward and backward, with the batch
//! statistics of its own output: the inner layers of the localizer's set-abstraction MLPs in
//! training, `conv -> BN -> ReLU -> conv -> ...`.
//!
//! Why: with BatchNorm + ReLU and the conv as two ops, the rectified map is written, read by
//! the product, kept for the weight gradient and read again there, and the product's output is
//! read once more for its statistics; backward, the input gradient of the conv is written and
//! read twice by BatchNorm's two passes. These maps are the step's largest (0.5M rows x 96 and
//! x 128 at the release's batch 32), and the passes over them ran at memory speed, about a
//! quarter of a step. Here the work goes by blocks of rows small enough to stay in the
//! cache: forward, each block is rectified into a scratch buffer, multiplied, and its output's
//! moments taken while it is still in cache (the next op gets the statistics with the map);
//! backward, each block is rectified again for the weight gradient, the conv's input gradient
//! is written once and BatchNorm's sums taken on it in cache, and one pass then turns it into
//! the gradient of the map before the BatchNorm.
//!
//! The MLP's last conv comes with its own BatchNorm + ReLU and the max over each group of
//! samples ([`Normalized::linear_max`]): forward, each group's largest and smallest conv output
//! per channel are kept in the block loop and the pool is taken from them once the statistics
//! are known (the map is not read again); backward, the conv output's gradient is made block by
//! block from the pooled one (the batch_norm_relu module's pooled kernel) while the block is in
//! cache, never written as a map.
//!
//! The statistics given with the input must be exactly its batch statistics: the backward
//! differentiates through them as functions of the input (the full BatchNorm gradient). They
//! come from the op that wrote the map: this op, or [`batch_statistics`] for a map from
//! elsewhere. Products go through [`crate::cpu_engine::matmul`] (`gemm`), one block on one
//! thread; the work is cut into a fixed number of tasks summed in order, so results do not
//! depend on the thread count.
//!
//! A Burn backend extension on flex and on autodiff-over-flex, like [`crate::pointwise`];
//! other devices keep the composition in [`crate::frustum_pointnet::network`].

use crate::batch_norm_relu::{
    channel_sums, k_group_extremes, k_input_grad_in_place, k_output, k_output_and_grad_sums, k_pooled_grad_sums, k_pooled_input_grad, scales, statistics,
    InputGrad, Moments,
};
use crate::cpu_engine::{matmul, matmul_uninit, View};
use crate::flex_host::{dims2, flex_tensor, flex_vector, grouped_dims, register_parents, values};
use crate::simd::k_column_sums;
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
use std::mem::MaybeUninit;

/// Values per map of one block (its input or its output): 1 MiB. A block's input, rectified
/// input and output then outgrow a core's L2 (1 MiB on the AVX-512 EPYC measured) but stay in
/// the shared L3, and the fewer, larger products pack each weight fewer times: a training step
/// measured 1.5% faster than with 64 Ki values (blocks that fit L2), and 32 Ki 3% slower.
const BLOCK_VALUES: usize = 256 * 1024;
/// The work is cut into this many tasks (fewer for small maps): partial sums per task, merged
/// in task order.
const TASKS: usize = 16;

/// Rows per block (a whole number of groups of `group` rows) and rows per task (a whole number
/// of blocks) of a map of `rows` rows.
fn partition(rows: usize, cin: usize, cout: usize, group: usize) -> (usize, usize) {
    let block = (BLOCK_VALUES / cin.max(cout).max(1)).clamp(16, 4096).next_multiple_of(group.max(1));
    let task = rows.div_ceil(TASKS).next_multiple_of(block).max(block);
    (block, task)
}

/// The gradient of the op's output, as the backward reads it block by block.
#[derive(Clone, Copy)]
pub enum OutputGrad<'a> {
    /// The gradient itself, `[rows, out]`.
    Given(&'a [f32]),
    /// The output was BatchNorm + ReLU + the max over groups
    /// ([`NormalizedConvBackend::normalized_linear_max_train`]): each block's gradient is made
    /// from the pooled one where the block is in cache, never written as a map.
    Pooled(PooledGrad<'a>),
}

/// See [`OutputGrad::Pooled`].
#[derive(Clone, Copy)]
pub struct PooledGrad<'a> {
    /// The op's output (before its BatchNorm), `[rows, out]`.
    pub y: &'a [f32],
    pub group: usize,
    /// The pooled output and its gradient, `[rows / group, out]`.
    pub pooled: &'a [f32],
    pub g: &'a [f32],
    /// That BatchNorm's mean, scale and beta, then its backward's factors (`InputGrad`).
    pub factors: [&'a [f32]; 6],
}

impl OutputGrad<'_> {
    fn group(&self) -> usize {
        match self {
            OutputGrad::Given(_) => 1,
            OutputGrad::Pooled(p) => p.group,
        }
    }

    /// The gradient of output rows `r0..r0 + n` (`cout` wide); a pooled one is made in `scratch`.
    fn rows<'s>(&'s self, r0: usize, n: usize, cout: usize, scratch: &'s mut [MaybeUninit<f32>], open: &mut [f32]) -> &'s [f32] {
        match self {
            OutputGrad::Given(g) => &g[r0 * cout..(r0 + n) * cout],
            OutputGrad::Pooled(p) => {
                let (q0, q1) = (r0 / p.group * cout, (r0 + n) / p.group * cout);
                let out = &mut scratch[..n * cout];
                k_pooled_input_grad(&p.y[r0 * cout..(r0 + n) * cout], p.group, &p.pooled[q0..q1], &p.g[q0..q1], out, &p.factors, open);
                // SAFETY: k_pooled_input_grad wrote every element (n is a whole number of
                // groups); MaybeUninit<f32> has f32's layout
                unsafe { std::slice::from_raw_parts(out.as_ptr().cast::<f32>(), out.len()) }
            }
        }
    }
}

/// The BatchNorm of the op's input: its batch statistics and parameters.
#[derive(Clone, Copy)]
pub struct Norm<'a> {
    pub mean: &'a [f32],
    pub var: &'a [f32],
    pub gamma: &'a [f32],
    pub beta: &'a [f32],
    pub epsilon: f32,
}

#[backend_extension(Flex, Autodiff)]
pub trait NormalizedConvBackend: Backend {
    /// The batch's mean and biased variance over the rows of `x` `[rows, channels]` (no
    /// gradient: they are given to [`NormalizedConvBackend::normalized_linear_train`], which
    /// differentiates through them).
    fn batch_statistics(x: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// `relu(gamma * (y - mean) / sqrt(var + eps) + beta) W^T + b` over the rows of `y`
    /// `[rows, in]` (`mean`, `var`: `y`'s batch statistics), `w` `[out, in]`, `b` `[out]`;
    /// returns the output `[rows, out]` and its batch mean and biased variance.
    #[allow(clippy::too_many_arguments)]
    fn normalized_linear_train(
        y: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// [`NormalizedConvBackend::normalized_linear_train`] followed by its output's train-mode
    /// BatchNorm (`gamma2`, `beta2`, `pool.epsilon`) + ReLU and the max over each group of
    /// `pool.group` rows (a set-abstraction MLP's last layer): the pooled `[rows / group, out]`,
    /// the input at each maximum, the conv's output, and its batch mean and biased variance.
    /// The backward makes the conv's output gradient block by block from the pooled one.
    #[allow(clippy::too_many_arguments)]
    fn normalized_linear_max_train(
        y: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gamma2: FloatTensor<Self>,
        beta2: FloatTensor<Self>,
        pool: Pool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Which of the op's inputs need a gradient.
#[derive(Debug, Clone, Copy)]
pub struct Wanted {
    pub y: bool,
    pub gamma: bool,
    pub beta: bool,
    pub w: bool,
    pub b: bool,
}

/// The gradients of `y`, `gamma`, `beta`, `w` and `b`, each where wanted.
pub type Grads<T> = [Option<T>; 5];

/// What the backward keeps: the input, its BatchNorm, the weight.
#[derive(Debug, Clone)]
pub struct State<B: Backend> {
    pub y: B::FloatTensorPrimitive,
    pub mean: B::FloatTensorPrimitive,
    pub var: B::FloatTensorPrimitive,
    pub gamma: B::FloatTensorPrimitive,
    pub beta: B::FloatTensorPrimitive,
    pub epsilon: f32,
    pub w: B::FloatTensorPrimitive,
}

/// The max-pool of [`NormalizedConvBackend::normalized_linear_max_train`]: rows per group, and
/// the epsilon of the BatchNorm before it.
#[derive(Debug, Clone, Copy)]
pub struct Pool {
    pub group: usize,
    pub epsilon: f32,
}

/// What the pooled op's backward keeps besides [`State`]: the conv's output and its
/// BatchNorm, the pooled output and the input at its maxima.
#[derive(Debug, Clone)]
pub struct PooledState<B: Backend> {
    pub conv: State<B>,
    pub out: B::FloatTensorPrimitive,
    pub mean2: B::FloatTensorPrimitive,
    pub var2: B::FloatTensorPrimitive,
    pub gamma2: B::FloatTensorPrimitive,
    pub beta2: B::FloatTensorPrimitive,
    pub pooled: B::FloatTensorPrimitive,
    pub at_max: B::FloatTensorPrimitive,
    pub pool: Pool,
}

/// The backward on the inner backend.
pub trait NormalizedConvBackward: Backend {
    fn normalized_linear_backward(state: State<Self>, g: FloatTensor<Self>, wanted: Wanted) -> Grads<FloatTensor<Self>>;

    /// The pooled op's gradients: those of [`NormalizedConvBackward::normalized_linear_backward`],
    /// then `gamma2`'s and `beta2`'s (always).
    fn normalized_linear_max_backward(state: PooledState<Self>, g: FloatTensor<Self>, wanted: Wanted) -> [Option<FloatTensor<Self>>; 7];
}

/// The forward on host slices: the output `[rows, cout]`, its mean and biased variance.
pub fn forward_host(y: &[f32], cin: usize, norm: Norm<'_>, w: &[f32], b: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (out, mean, var, _) = forward_blocks(y, cin, norm, w, b, None);
    (out, mean, var)
}

/// [`forward_host`], and where `group` is given, the largest and smallest output of each channel
/// over each group of `group` rows (`[rows / group, cout]` each), taken while the block is in
/// cache.
#[allow(clippy::type_complexity)]
fn forward_blocks(y: &[f32], cin: usize, norm: Norm<'_>, w: &[f32], b: &[f32], group: Option<usize>) -> (Vec<f32>, Vec<f32>, Vec<f32>, Option<[Vec<f32>; 2]>) {
    let cout = b.len();
    let rows = y.len() / cin;
    let scale = scales(norm.gamma, norm.var, norm.epsilon);
    let g = group.unwrap_or(1);
    let (block, task) = partition(rows, cin, cout, g);
    let mut extremes = group.map(|_| [vec![0f32; rows / g * cout], vec![0f32; rows / g * cout]]);
    let mut out: Vec<f32> = Vec::with_capacity(rows * cout);
    let run = |z: &mut Vec<f32>, o: &mut [MaybeUninit<f32>], yt: &[f32], mut ext: Option<(&mut [f32], &mut [f32])>| {
        let mut m = Moments::new(cout);
        for (k, (ob, yb)) in o.chunks_mut(block * cout).zip(yt.chunks(block * cin)).enumerate() {
            let n = yb.len() / cin;
            let z = &mut z[..n * cin];
            k_output(yb, z, norm.mean, &scale, norm.beta);
            // W^T (in x out): element (i, o) at o * in + i
            let ob = matmul_uninit((n, cout, cin), ob, z, View::rows(0, cin), w, View { off: 0, rs: 1, cs: cin });
            // the bias added in the moments' pass over the block
            m.add_biased(ob, b);
            if let Some((high, low)) = ext.as_mut() {
                let (q0, q1) = (k * block / g * cout, (k * block + n) / g * cout);
                k_group_extremes(ob, cout, g, &mut high[q0..q1], &mut low[q0..q1]);
            }
        }
        m
    };
    let out_tasks = out.spare_capacity_mut()[..rows * cout].par_chunks_mut(task * cout).zip(y.par_chunks(task * cin));
    let moments: Vec<Moments> = match extremes.as_mut() {
        Some([high, low]) => {
            let per_task = task / g * cout;
            out_tasks
                .zip(high.par_chunks_mut(per_task).zip(low.par_chunks_mut(per_task)))
                .map_init(|| vec![0f32; block * cin], |z, ((o, yt), (h, l))| run(z, o, yt, Some((h, l))))
                .collect()
        }
        None => out_tasks.map_init(|| vec![0f32; block * cin], |z, (o, yt)| run(z, o, yt, None)).collect(),
    };
    // SAFETY: the tasks above wrote every element of the first rows * cout (each block by its
    // product)
    unsafe { out.set_len(rows * cout) };
    let (mean, var) = Moments::merge(cout, moments);
    (out, mean, var, extremes)
}

/// The pooled output of BatchNorm (`mean`, `scale`, `beta` per channel) + ReLU over groups of
/// `group` rows of `out`, and the input at each pooled maximum, from each group's largest and
/// smallest input (`high`, `low`): `relu((x - mean) * scale + beta)` is monotonic in x for each
/// channel, in f32 too (each step rounds monotonically), so its maximum over a group is taken
/// at the largest x where the scale is positive, at the smallest where it is negative, and
/// anywhere (the group's first row, as PyTorch's max) where it is zero. (Where distinct inputs
/// round to the same maximal output, the input kept is the extreme one rather than the first:
/// the same pooled value, an input within rounding of the first's.)
fn pool_from_extremes(out: &[f32], group: usize, [high, low]: [&[f32]; 2], [mean, scale, beta]: [&[f32]; 3]) -> [Vec<f32>; 2] {
    let c = mean.len();
    let (mut pooled, mut at_max) = (vec![0f32; high.len()], vec![0f32; high.len()]);
    pooled.par_chunks_exact_mut(c).zip(at_max.par_chunks_exact_mut(c)).enumerate().with_min_len(64).for_each(|(q, (pr, ar))| {
        let first = &out[q * group * c..(q * group + 1) * c];
        for j in 0..c {
            let x = match scale[j] {
                k if k > 0.0 => high[q * c + j],
                k if k < 0.0 => low[q * c + j],
                _ => first[j],
            };
            ar[j] = x;
            pr[j] = ((x - mean[j]) * scale[j] + beta[j]).max(0.0);
        }
    });
    [pooled, at_max]
}

/// What one backward task sums.
struct Partial {
    /// The weight gradient `[out, in]`.
    dw: Vec<f32>,
    /// The bias gradient (f64).
    db: Vec<f64>,
    /// BatchNorm's sums: the gradient through the ReLU, and times `y - mean` (f64).
    sum_g: Vec<f64>,
    sum_gx: Vec<f64>,
}

/// The backward on host slices: the gradients of `y`, `gamma`, `beta`, `w` and `b`, each
/// where wanted, from the output's gradient `g`.
pub fn backward_host(y: &[f32], cin: usize, norm: Norm<'_>, w: &[f32], g: OutputGrad<'_>, cout: usize, wanted: Wanted) -> Grads<Vec<f32>> {
    let rows = y.len() / cin;
    let scale = scales(norm.gamma, norm.var, norm.epsilon);
    let (block, task) = partition(rows, cin, cout, g.group());
    // the gradient of the conv's input is needed for every BatchNorm gradient
    let through = wanted.y || wanted.gamma || wanted.beta;
    let mut dy: Vec<f32> = Vec::with_capacity(if through { rows * cin } else { 0 });
    let forward: [&[f32]; 3] = [norm.mean, &scale, norm.beta];
    // per thread: the rectified block, a pooled gradient's block, its open gradients
    let scratch = || (vec![0f32; block * cin], vec![MaybeUninit::<f32>::uninit(); block * cout], vec![0f32; cout]);
    type Scratch = (Vec<f32>, Vec<MaybeUninit<f32>>, Vec<f32>);
    let run = |(z, gs, open): &mut Scratch, t: usize, mut dyt: Option<&mut [MaybeUninit<f32>]>| {
        let mut p = Partial {
            dw: vec![0f32; if wanted.w { cout * cin } else { 0 }],
            db: vec![0f64; if wanted.b { cout } else { 0 }],
            sum_g: vec![0f64; cin],
            sum_gx: vec![0f64; cin],
        };
        let first = t * task;
        let yt = &y[first * cin..((first + task).min(rows)) * cin];
        for (k, yb) in yt.chunks(block * cin).enumerate() {
            let n = yb.len() / cin;
            let gb = g.rows(first + k * block, n, cout, gs, open);
            let z = &mut z[..n * cin];
            // the conv's input gradient first, then one pass over the block's input while it is
            // in cache: BatchNorm's sums on that gradient and the rectified input for the
            // weight's product (two separate passes read the input from memory twice)
            match dyt.as_deref_mut() {
                Some(dyt) => {
                    let at = k * block * cin;
                    let d = matmul_uninit((n, cin, cout), &mut dyt[at..at + n * cin], gb, View::rows(0, cout), w, View::rows(0, cin));
                    k_output_and_grad_sums(yb, d, &forward, z, [&mut p.sum_g, &mut p.sum_gx]);
                }
                None => k_output(yb, z, norm.mean, &scale, norm.beta),
            }
            if wanted.w {
                // g^T (out x n): element (o, r) at r * out + o
                matmul((cout, cin, n), &mut p.dw, View::rows(0, cin), true, gb, View { off: 0, rs: 1, cs: cout }, z, View::rows(0, cin), Parallelism::None);
            }
            if wanted.b {
                k_column_sums(gb, &mut p.db);
            }
        }
        p
    };
    let parts: Vec<Partial> = if through {
        dy.spare_capacity_mut()[..rows * cin].par_chunks_mut(task * cin).enumerate().map_init(scratch, |s, (t, dyt)| run(s, t, Some(dyt))).collect()
    } else {
        (0..rows.div_ceil(task)).into_par_iter().map_init(scratch, |s, t| run(s, t, None)).collect()
    };
    if through {
        // SAFETY: the tasks above wrote every element of the first rows * cin (each block by its
        // product)
        unsafe { dy.set_len(rows * cin) };
    }
    let mut parts = parts.into_iter();
    let mut total = parts.next().expect("at least one task");
    for p in parts {
        total.dw.iter_mut().zip(&p.dw).for_each(|(s, v)| *s += v);
        total.db.iter_mut().zip(&p.db).for_each(|(s, v)| *s += v);
        total.sum_g.iter_mut().zip(&p.sum_g).for_each(|(s, v)| *s += v);
        total.sum_gx.iter_mut().zip(&p.sum_gx).for_each(|(s, v)| *s += v);
    }
    let k = InputGrad::new(&total.sum_g, &total.sum_gx, rows, norm.gamma, norm.var, norm.epsilon);
    let dy = (through && wanted.y).then(|| {
        let factors: [&[f32]; 6] = [norm.mean, &scale, norm.beta, &k.k_scale, &k.k_mean, &k.k_proj];
        let chunk = task * cin;
        dy.par_chunks_mut(chunk).zip(y.par_chunks(chunk)).for_each(|(d, ys)| k_input_grad_in_place(ys, d, &factors));
        dy
    });
    [
        dy,
        wanted.gamma.then_some(k.gamma_grad),
        wanted.beta.then_some(k.beta_grad),
        wanted.w.then_some(total.dw),
        wanted.b.then(|| total.db.into_iter().map(|v| v as f32).collect()),
    ]
}

impl NormalizedConvBackend for Flex {
    fn batch_statistics(x: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (_, c) = dims2(&x, "batch_statistics' input");
        let (mean, var) = statistics(&values(&x), c);
        (flex_vector(mean), flex_vector(var))
    }

    fn normalized_linear_train(
        y: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (rows, cin) = dims2(&y, "normalized_linear's input");
        let (cout, win) = dims2(&w, "normalized_linear's weight");
        assert_eq!(cin, win, "normalized_linear: the input has {cin} channels, the weight takes {win}");
        let p = [values(&mean), values(&var), values(&gamma), values(&beta), values(&b)];
        let [mean, var, gamma, beta, b] = p.each_ref().map(|t| t.as_ref());
        assert!([mean, var, gamma, beta].iter().all(|v| v.len() == cin) && b.len() == cout, "normalized_linear: parameter sizes");
        let (out, m, v) = forward_host(&values(&y), cin, Norm { mean, var, gamma, beta, epsilon }, &values(&w), b);
        (flex_tensor(out, [rows, cout]), flex_vector(m), flex_vector(v))
    }

    fn normalized_linear_max_train(
        y: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gamma2: FloatTensor<Self>,
        beta2: FloatTensor<Self>,
        pool: Pool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let group = pool.group;
        let (rows, cin) = grouped_dims(&y, group, "normalized_linear_max's input");
        let (cout, _) = dims2(&w, "normalized_linear_max's weight");
        let p = [values(&mean), values(&var), values(&gamma), values(&beta), values(&b), values(&gamma2), values(&beta2)];
        let [mean, var, gamma, beta, b, gamma2, beta2] = p.each_ref().map(|t| t.as_ref());
        let norm = Norm { mean, var, gamma, beta, epsilon };
        let (out, m, v, extremes) = forward_blocks(&values(&y), cin, norm, &values(&w), b, Some(group));
        let [high, low] = extremes.expect("extremes were asked for");
        let scale2 = scales(gamma2, &v, pool.epsilon);
        let [pooled, at_max] = pool_from_extremes(&out, group, [&high, &low], [&m, &scale2, beta2]);
        (flex_tensor(pooled, [rows / group, cout]), flex_tensor(at_max, [rows / group, cout]), flex_tensor(out, [rows, cout]), flex_vector(m), flex_vector(v))
    }
}

impl NormalizedConvBackward for Flex {
    fn normalized_linear_backward(s: State<Self>, g: FloatTensor<Self>, wanted: Wanted) -> Grads<FloatTensor<Self>> {
        let (rows, cin) = dims2(&s.y, "normalized_linear's input");
        let (cout, _) = dims2(&s.w, "normalized_linear's weight");
        let p = [values(&s.mean), values(&s.var), values(&s.gamma), values(&s.beta)];
        let [mean, var, gamma, beta] = p.each_ref().map(|t| t.as_ref());
        let norm = Norm { mean, var, gamma, beta, epsilon: s.epsilon };
        let [dy, dgamma, dbeta, dw, db] = backward_host(&values(&s.y), cin, norm, &values(&s.w), OutputGrad::Given(&values(&g)), cout, wanted);
        [dy.map(|v| flex_tensor(v, [rows, cin])), dgamma.map(flex_vector), dbeta.map(flex_vector), dw.map(|v| flex_tensor(v, [cout, cin])), db.map(flex_vector)]
    }

    fn normalized_linear_max_backward(s: PooledState<Self>, g: FloatTensor<Self>, wanted: Wanted) -> [Option<FloatTensor<Self>>; 7] {
        let (rows, cin) = dims2(&s.conv.y, "normalized_linear_max's input");
        let (cout, _) = dims2(&s.conv.w, "normalized_linear_max's weight");
        let c = &s.conv;
        let p = [values(&c.mean), values(&c.var), values(&c.gamma), values(&c.beta), values(&s.mean2), values(&s.var2), values(&s.gamma2), values(&s.beta2)];
        let [mean, var, gamma, beta, mean2, var2, gamma2, beta2] = p.each_ref().map(|t| t.as_ref());
        let (pooled, at_max, g) = (values(&s.pooled), values(&s.at_max), values(&g));
        // the pooled BatchNorm's sums (over the pooled values only), then its backward's factors
        let (sum_g, sum_gx) = channel_sums(pooled.len(), cout, |r, a, b| k_pooled_grad_sums(&at_max[r.clone()], &pooled[r.clone()], &g[r], mean2, a, b));
        let k2 = InputGrad::new(&sum_g, &sum_gx, rows, gamma2, var2, s.pool.epsilon);
        let scale2 = scales(gamma2, var2, s.pool.epsilon);
        let out = values(&s.out);
        let source = OutputGrad::Pooled(PooledGrad { y: &out, group: s.pool.group, pooled: &pooled, g: &g, factors: [mean2, &scale2, beta2, &k2.k_scale, &k2.k_mean, &k2.k_proj] });
        let norm = Norm { mean, var, gamma, beta, epsilon: c.epsilon };
        let [dy, dgamma, dbeta, dw, db] = backward_host(&values(&c.y), cin, norm, &values(&c.w), source, cout, wanted);
        [
            dy.map(|v| flex_tensor(v, [rows, cin])),
            dgamma.map(flex_vector),
            dbeta.map(flex_vector),
            dw.map(|v| flex_tensor(v, [cout, cin])),
            db.map(flex_vector),
            Some(flex_vector(k2.gamma_grad)),
            Some(flex_vector(k2.beta_grad)),
        ]
    }
}

#[derive(Debug)]
struct NormalizedLinearMaxOp;

impl<B: NormalizedConvBackend + NormalizedConvBackward> Backward<B, 7> for NormalizedLinearMaxOp {
    type State = PooledState<B>;

    fn backward(self, ops: Ops<Self::State, 7>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let [y, gamma, beta, w, b, _, _] = ops.parents.each_ref().map(Option::is_some);
        let out = B::normalized_linear_max_backward(ops.state, grad, Wanted { y, gamma, beta, w, b });
        register_parents::<B, 7>(grads, ops.parents.map(|p| p.map(|n| n.id)), out);
    }
}

#[derive(Debug)]
struct NormalizedLinearOp;

impl<B: NormalizedConvBackend + NormalizedConvBackward> Backward<B, 5> for NormalizedLinearOp {
    type State = State<B>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let [y, gamma, beta, w, b] = ops.parents.each_ref().map(Option::is_some);
        let out = B::normalized_linear_backward(ops.state, grad, Wanted { y, gamma, beta, w, b });
        register_parents::<B, 5>(grads, ops.parents.map(|p| p.map(|n| n.id)), out);
    }
}

impl<B: NormalizedConvBackend + NormalizedConvBackward, C: CheckpointStrategy> NormalizedConvBackend for Autodiff<B, C> {
    fn batch_statistics(x: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (mean, var) = B::batch_statistics(x.into_parts().0);
        let inner = <Self as AutodiffBackend>::from_inner;
        (inner(mean), inner(var))
    }

    fn normalized_linear_train(
        y: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (yp, yn) = y.into_parts();
        let (gp, gn) = gamma.into_parts();
        let (bp, bn) = beta.into_parts();
        let (wp, wn) = w.into_parts();
        let (cp, cn) = b.into_parts();
        // the statistics are state, not parents: the backward differentiates through them as
        // functions of y
        let (mean, var) = (mean.into_parts().0, var.into_parts().0);
        let (out, m, v) = B::normalized_linear_train(yp.clone(), mean.clone(), var.clone(), gp.clone(), bp.clone(), epsilon, wp.clone(), cp);
        let out = match NormalizedLinearOp.prepare::<C>([yn, gn, bn, wn, cn]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(State { y: yp, mean, var, gamma: gp, beta: bp, epsilon, w: wp }, out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        let inner = <Self as AutodiffBackend>::from_inner;
        (out, inner(m), inner(v))
    }

    fn normalized_linear_max_train(
        y: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f32,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gamma2: FloatTensor<Self>,
        beta2: FloatTensor<Self>,
        pool: Pool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (yp, yn) = y.into_parts();
        let (gp, gn) = gamma.into_parts();
        let (bp, bn) = beta.into_parts();
        let (wp, wn) = w.into_parts();
        let (cp, cn) = b.into_parts();
        let (g2p, g2n) = gamma2.into_parts();
        let (b2p, b2n) = beta2.into_parts();
        // the statistics are state, not parents (see normalized_linear_train)
        let (mean, var) = (mean.into_parts().0, var.into_parts().0);
        let (pooled, at_max, out, m, v) =
            B::normalized_linear_max_train(yp.clone(), mean.clone(), var.clone(), gp.clone(), bp.clone(), epsilon, wp.clone(), cp, g2p.clone(), b2p.clone(), pool);
        let tracked = match NormalizedLinearMaxOp.prepare::<C>([yn, gn, bn, wn, cn, g2n, b2n]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let conv = State { y: yp, mean, var, gamma: gp, beta: bp, epsilon, w: wp };
                let state = PooledState { conv, out: out.clone(), mean2: m.clone(), var2: v.clone(), gamma2: g2p, beta2: b2p, pooled: pooled.clone(), at_max: at_max.clone(), pool };
                prep.finish(state, pooled)
            }
            OpsKind::UnTracked(prep) => prep.finish(pooled),
        };
        let inner = <Self as AutodiffBackend>::from_inner;
        (tracked, inner(at_max), inner(out), inner(m), inner(v))
    }
}

/// A conv's output in training with its batch statistics (mean and biased variance over the
/// rows, detached), as the next BatchNorm needs them.
#[derive(Debug, Clone)]
pub struct Normalized {
    pub y: Tensor<2>,
    pub mean: Tensor<1>,
    pub var: Tensor<1>,
}

impl Normalized {
    /// `y` with its statistics, computed here (a pass over `y`). Only where
    /// [`crate::batch_norm_relu::supported`].
    pub fn of(y: Tensor<2>) -> Self {
        let (mean, var) = Dispatch::batch_statistics(y.clone().into_dispatch());
        Normalized { y, mean: Tensor::<1>::from_dispatch(mean).detach(), var: Tensor::<1>::from_dispatch(var).detach() }
    }

    /// `relu(batch_norm(self)) W^T + b` with BatchNorm's `gamma`, `beta`, `epsilon`
    /// (`w` `[out, in]`, `b` `[out]`), and the output's statistics. Only where
    /// [`crate::batch_norm_relu::supported`].
    pub fn linear(&self, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f32, w: Tensor<2>, b: Tensor<1>) -> Normalized {
        let d = |t: Tensor<1>| t.into_dispatch();
        let (y, mean, var) = Dispatch::normalized_linear_train(
            self.y.clone().into_dispatch(),
            d(self.mean.clone()),
            d(self.var.clone()),
            d(gamma),
            d(beta),
            epsilon,
            w.into_dispatch(),
            d(b),
        );
        Normalized { y: Tensor::from_dispatch(y), mean: Tensor::<1>::from_dispatch(mean).detach(), var: Tensor::<1>::from_dispatch(var).detach() }
    }

    /// [`Normalized::linear`] followed by the output's train-mode BatchNorm (`gamma2`, `beta2`,
    /// `pool.epsilon`) + ReLU and the max over each group of `pool.group` rows, as one op: the
    /// pooled `[rows / group, out]` and the conv output's mean and biased variance (detached,
    /// for that BatchNorm's running statistics). Only where
    /// [`crate::batch_norm_relu::supported`].
    #[allow(clippy::too_many_arguments)]
    pub fn linear_max(&self, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f32, w: Tensor<2>, b: Tensor<1>, gamma2: Tensor<1>, beta2: Tensor<1>, pool: Pool) -> (Tensor<2>, Tensor<1>, Tensor<1>) {
        let d = |t: Tensor<1>| t.into_dispatch();
        let (pooled, _, _, mean, var) = Dispatch::normalized_linear_max_train(
            self.y.clone().into_dispatch(),
            d(self.mean.clone()),
            d(self.var.clone()),
            d(gamma),
            d(beta),
            epsilon,
            w.into_dispatch(),
            d(b),
            d(gamma2),
            d(beta2),
            pool,
        );
        (Tensor::from_dispatch(pooled), Tensor::<1>::from_dispatch(mean).detach(), Tensor::<1>::from_dispatch(var).detach())
    }
}

#[cfg(test)]
mod tests {
    use super::{Normalized, Pool};
    use crate::flex_host::max_rel;
    use crate::frustum_pointnet::network::batch_norm_rows;
    use burn::module::Module;
    use burn::tensor::activation::relu;
    use burn::tensor::{Device, Tensor, TensorData};

    /// Fixed pseudo-random values in [lo, hi) (not Burn's shared generator: tests beside each
    /// other would draw from it in any order).
    fn values(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                lo + (hi - lo) * ((state >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect()
    }

    /// Two layers, `y -> relu(BN(y)) W1^T + b1 -> relu(BN(.)) W2^T + b2`, the fused ops against
    /// Burn's composition through autodiff on flex: the outputs, the statistics and every
    /// gradient. The rows are no whole number of blocks or tasks, about half the rectified
    /// values are clipped, and one case has no bias gradient (a constant bias).
    #[test]
    fn normalized_linear_equals_the_composition_forward_and_backward() {
        assert!(crate::batch_norm_relu::supported(&Device::flex().autodiff()));
        let dev = Device::flex().autodiff();
        let (rows, c0, c1, c2) = (9_123, 24, 40, 9);
        let eps = 1e-5f32;
        let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), &dev);
        let t2 = |v: Vec<f32>, s: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, s), &dev);
        for b_tracked in [true, false] {
            let y = t2(values(rows * c0, 1, -2.0, 3.0), [rows, c0]).require_grad();
            let gamma0 = t1(values(c0, 2, 0.5, 1.5)).require_grad();
            let beta0 = t1(values(c0, 3, -0.3, 0.3)).require_grad();
            let w1 = t2(values(c1 * c0, 4, -0.5, 0.5), [c1, c0]).require_grad();
            let b1 = t1(values(c1, 5, -0.2, 0.2));
            let b1 = if b_tracked { b1.require_grad() } else { b1 };
            let gamma1 = t1(values(c1, 6, 0.5, 1.5)).require_grad();
            let beta1 = t1(values(c1, 7, -0.3, 0.3)).require_grad();
            let w2 = t2(values(c2 * c1, 8, -0.5, 0.5), [c2, c1]).require_grad();
            let b2 = t1(values(c2, 9, -0.2, 0.2)).require_grad();
            let g = t2(values(rows * c2, 10, -1.0, 1.0), [rows, c2]);

            let first = Normalized::of(y.clone());
            let second = first.linear(gamma0.clone(), beta0.clone(), eps, w1.clone(), b1.clone());
            let ours = second.linear(gamma1.clone(), beta1.clone(), eps, w2.clone(), b2.clone());

            // the composition, with Burn's BatchNorm modules' math (batch statistics)
            let bn_relu = |x: Tensor<2>, gamma: &Tensor<1>, beta: &Tensor<1>| {
                let mut bn = burn::nn::BatchNormConfig::new(gamma.dims()[0]).with_epsilon(eps as f64).init(&dev).train();
                bn.gamma = bn.gamma.map(|_| gamma.clone());
                bn.beta = bn.beta.map(|_| beta.clone());
                relu(batch_norm_rows(&bn, x))
            };
            let linear = |x: Tensor<2>, w: &Tensor<2>, b: &Tensor<1>| x.matmul(w.clone().transpose()) + b.clone().unsqueeze_dim::<2>(0);
            let mid = linear(bn_relu(y.clone(), &gamma0, &beta0), &w1, &b1);
            let theirs = linear(bn_relu(mid.clone(), &gamma1, &beta1), &w2, &b2);

            let row = |t: Tensor<1>| t.unsqueeze_dim::<2>(0);
            // every comparison is made and printed before any fails
            let mut report: Vec<(String, f32, f32)> = Vec::new();
            let mut check = |name: &str, e: f32, tol: f32| report.push((name.to_string(), e, tol));
            check("first output", max_rel(second.y.clone().inner(), mid.clone().inner()), 1e-5);
            check("second output", max_rel(ours.y.clone().inner(), theirs.clone().inner()), 1e-5);
            let (m, v) = (mid.clone().inner().mean_dim(0), mid.clone().inner().var_bias(0));
            // against Burn's f32 mean over the rows (the f64 test below holds ours to 1e-6)
            check("the output's mean", max_rel(row(second.mean.clone().inner()), m), 1e-5);
            check("the output's variance", max_rel(row(second.var.clone().inner()), v), 1e-5);
            let clipped: f32 = bn_relu(mid.clone(), &gamma1, &beta1).inner().equal_elem(0.0).float().mean().into_scalar();
            assert!((0.3..0.7).contains(&clipped), "share of clipped values {clipped}");

            let ga = (ours.y * g.clone()).sum().backward();
            let gb = (theirs * g).sum().backward();
            for (name, t, tol) in [("input gradient", &y, 1e-4), ("first weight gradient", &w1, 1e-4), ("second weight gradient", &w2, 1e-5)] {
                check(name, max_rel(t.grad(&ga).unwrap(), t.grad(&gb).unwrap()), tol);
            }
            let vectors = [("gamma 0 gradient", &gamma0, 1e-4), ("beta 0 gradient", &beta0, 1e-4), ("gamma 1 gradient", &gamma1, 1e-4), ("beta 1 gradient", &beta1, 1e-5), ("second bias gradient", &b2, 1e-5)];
            for (name, t, tol) in vectors {
                check(name, max_rel(row(t.grad(&ga).unwrap()), row(t.grad(&gb).unwrap())), tol);
            }
            // a bias before a BatchNorm has no effect, so its gradient is zero up to rounding on
            // both sides: compared on the scale of the next beta's gradient
            match b_tracked {
                true => {
                    let diff: f32 = (b1.grad(&ga).unwrap() - b1.grad(&gb).unwrap()).abs().max().into_scalar();
                    let scale: f32 = beta1.grad(&gb).unwrap().abs().max().into_scalar();
                    check("first bias gradient (on beta 1's scale)", diff / scale, 1e-5);
                }
                false => assert!(b1.grad(&ga).is_none(), "a constant bias got a gradient"),
            }
            for (name, e, tol) in &report {
                eprintln!("{name}: relative difference {e:e} (tolerance {tol:e})");
            }
            let failed: Vec<&String> = report.iter().filter(|(_, e, tol)| !(e <= tol)).map(|(n, _, _)| n).collect();
            assert!(failed.is_empty(), "beyond tolerance: {failed:?}");
        }
    }

    /// The forward on a map whose mean is far from zero against an f64 evaluation: the moments
    /// must not cancel. (Burn's composition, with f32 statistics, is itself about 1e-5 off here.)
    #[test]
    fn moments_of_a_map_far_from_zero_are_exact() {
        let dev = Device::flex().autodiff();
        let (rows, cin, cout) = (9_123, 24, 40);
        let eps = 1e-5f32;
        let (y, gamma, beta) = (values(rows * cin, 11, 45.0, 55.0), values(cin, 12, 0.5, 1.5), values(cin, 13, -0.3, 0.3));
        let (w, b) = (values(cout * cin, 14, -0.5, 0.5), values(cout, 15, 1.0, 2.0));
        let t1 = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev);
        let input = Normalized::of(Tensor::<2>::from_data(TensorData::new(y.clone(), [rows, cin]), &dev));
        let out = input.linear(t1(&gamma), t1(&beta), eps, Tensor::<2>::from_data(TensorData::new(w.clone(), [cout, cin]), &dev), t1(&b));
        let host = |t: Tensor<1>| t.inner().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let (ours, ours_mean, ours_var) = (out.y.inner().into_data().convert::<f32>().try_into_vec::<f32>().unwrap(), host(out.mean), host(out.var));

        let moments = |v: &[f64], c: usize| -> (Vec<f64>, Vec<f64>) {
            let n = (v.len() / c) as f64;
            let mean: Vec<f64> = (0..c).map(|j| v.iter().skip(j).step_by(c).sum::<f64>() / n).collect();
            let var = (0..c).map(|j| v.iter().skip(j).step_by(c).map(|x| (x - mean[j]).powi(2)).sum::<f64>() / n).collect();
            (mean, var)
        };
        let y64: Vec<f64> = y.iter().map(|&v| v as f64).collect();
        let (mean, var) = moments(&y64, cin);
        let mut reference = vec![0f64; rows * cout];
        for r in 0..rows {
            let z: Vec<f64> = (0..cin).map(|j| ((y64[r * cin + j] - mean[j]) / (var[j] + eps as f64).sqrt() * gamma[j] as f64 + beta[j] as f64).max(0.0)).collect();
            for o in 0..cout {
                reference[r * cout + o] = b[o] as f64 + (0..cin).map(|j| z[j] * w[o * cin + j] as f64).sum::<f64>();
            }
        }
        let (out_mean, out_var) = moments(&reference, cout);
        let rel = |a: &[f32], b: &[f64]| {
            let scale = b.iter().fold(0f64, |m, v| m.max(v.abs()));
            a.iter().zip(b).fold(0f64, |m, (&x, &r)| m.max((x as f64 - r).abs())) / scale
        };
        let errors = [("output", rel(&ours, &reference)), ("output mean", rel(&ours_mean, &out_mean)), ("output variance", rel(&ours_var, &out_var))];
        for (name, e) in errors {
            assert!(e <= 1e-6, "{name}: relative difference {e:e} from f64");
        }
    }

    /// The pooled op (the last conv, its BatchNorm + ReLU and the max over groups) against the
    /// two ops it replaces ([`Normalized::linear`], then
    /// `batch_norm_relu::batch_norm_relu_max_given`), through autodiff on flex: the pooled
    /// output, the statistics and every gradient. Each group repeats its first row at its end,
    /// as ball query pads a group, so the conv's output has ties at the maxima.
    #[test]
    fn pooled_op_equals_the_conv_then_the_pooled_batch_norm() {
        let dev = Device::flex().autodiff();
        let (groups, group, real, c0, c1) = (150usize, 36usize, 30usize, 20usize, 24usize);
        let eps = 1e-5f32;
        // the pooled BatchNorm with an epsilon of its own, so that a mix-up of the two shows
        let eps2 = 1e-2f32;
        let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), &dev);
        let t2 = |v: Vec<f32>, s: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, s), &dev);
        let rows: Vec<i64> = (0..groups * group).map(|r| (real * (r / group) + if r % group < real { r % group } else { 0 }) as i64).collect();
        let idx = burn::tensor::Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(rows.clone(), [rows.len()]), &dev);
        let g = t2(values(groups * c1, 28, -1.0, 1.0), [groups, c1]);
        // each way on its own leaves (a tape is consumed by its backward): the pooled output,
        // the conv output's statistics, and the gradients of x, w, b, gamma, beta, gamma 2, beta 2
        let run = |fused: bool| {
            let x = t2(values(groups * real * c0, 21, -2.0, 3.0), [groups * real, c0]).require_grad();
            let gamma = t1(values(c0, 22, 0.5, 1.5)).require_grad();
            let beta = t1(values(c0, 23, -0.3, 0.3)).require_grad();
            let w = t2(values(c1 * c0, 24, -0.5, 0.5), [c1, c0]).require_grad();
            let b = t1(values(c1, 25, -0.2, 0.2)).require_grad();
            // negative scales (the pool keeps a group's smallest input) and one of zero (its
            // first row), beside positive ones
            let mut gamma2 = values(c1, 26, -1.5, 1.5);
            gamma2[0] = 0.0;
            let gamma2 = t1(gamma2).require_grad();
            // some channels shifted far down, so that some groups' maxima are clipped to zero
            let beta2 = t1(values(c1, 27, -3.0, 0.3)).require_grad();
            let map = Normalized::of(x.clone().select(0, idx.clone()));
            let (pooled, mean2, var2) = if fused {
                map.linear_max(gamma.clone(), beta.clone(), eps, w.clone(), b.clone(), gamma2.clone(), beta2.clone(), Pool { group, epsilon: eps2 })
            } else {
                let conv = map.linear(gamma.clone(), beta.clone(), eps, w.clone(), b.clone());
                let pooled = crate::batch_norm_relu::batch_norm_relu_max_given(conv.y, conv.mean.clone(), conv.var.clone(), gamma2.clone(), beta2.clone(), eps2, group);
                (pooled, conv.mean, conv.var)
            };
            let grads = (pooled.clone() * g.clone()).sum().backward();
            let vectors = [&b, &gamma, &beta, &gamma2, &beta2].map(|t| t.grad(&grads).unwrap().unsqueeze_dim::<2>(0));
            (pooled.inner(), [mean2.inner().unsqueeze_dim::<2>(0), var2.inner().unsqueeze_dim::<2>(0)], [x.grad(&grads).unwrap(), w.grad(&grads).unwrap()], vectors)
        };
        let (ours, theirs) = (run(true), run(false));
        let positive: f32 = theirs.0.clone().greater_elem(0.0).float().mean().into_scalar();
        assert!((0.3..0.97).contains(&positive), "share of positive pooled outputs {positive}");
        let mut report = vec![
            ("pooled output", max_rel(ours.0, theirs.0)),
            ("the conv output's mean", max_rel(ours.1[0].clone(), theirs.1[0].clone())),
            ("the conv output's variance", max_rel(ours.1[1].clone(), theirs.1[1].clone())),
            ("input gradient", max_rel(ours.2[0].clone(), theirs.2[0].clone())),
            ("weight gradient", max_rel(ours.2[1].clone(), theirs.2[1].clone())),
        ];
        for (k, name) in ["gamma", "beta", "gamma 2", "beta 2"].into_iter().enumerate() {
            report.push((name, max_rel(ours.3[k + 1].clone(), theirs.3[k + 1].clone())));
        }
        // a bias before a BatchNorm: zero up to rounding on both sides, on beta 2's scale
        let diff: f32 = (ours.3[0].clone() - theirs.3[0].clone()).abs().max().into_scalar();
        let scale: f32 = theirs.3[4].clone().abs().max().into_scalar();
        report.push(("bias gradient (on beta 2's scale)", diff / scale));
        for (name, e) in &report {
            eprintln!("{name}: relative difference {e:e}");
        }
        let failed: Vec<&str> = report.iter().filter(|(_, e)| !(*e <= 1e-5)).map(|(n, _)| *n).collect();
        assert!(failed.is_empty(), "beyond 1e-5: {failed:?}");
    }
}
