//! The Burn modules of the released Frustum PointNet. Parameter paths mirror the release's
//! state_dict keys, with one rename done at load: mmcv's `nn.Sequential` of `ConvModule`s names
//! its entries `layer0`, `layer1`, ..., which are `Vec` indices here (`mlps.0.layer1.conv` ->
//! `mlps.0.1.conv`; see [`super::weights`]).
//!
//! Layout: every per-point tensor is channels-last, `[points, channels]` with the batch folded
//! into the rows (batch-major), so each 1x1 conv is one matrix product and the grouping of
//! PointNet++ is a row gather (on the CPU backend fused with the first conv:
//! [`crate::grouped_conv`]). The point ops (farthest point sampling, ball query, three-NN)
//! run on the host or on the network's device ([`super::sampler`]); their indices pick rows
//! here. The same code runs inference (BatchNorm on running statistics) and training (on an
//! autodiff device, BatchNorm on batch statistics, as PyTorch's `train()`).

// `SA_modules` and `FP_modules` are the release's names (its state_dict keys).
#![allow(non_snake_case)]

use super::config::{FrustumPointNetConfig, SaLevel};
use crate::Error;
use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};
use super::sampler::{host_rows, Sampler, Xyz};
use crate::normalized_conv::Normalized;

/// mmcv's `ConvModule` with a 1x1 `Conv2d` (the SA and FP MLPs): conv, BN, ReLU.
#[derive(Module, Debug)]
pub struct ConvBn2d {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

/// mmcv's `ConvModule` with a `Conv1d` of kernel 1 (`pre_seg_conv`): conv, BN, ReLU.
#[derive(Module, Debug)]
pub struct ConvBn1d {
    pub conv: Conv1d,
    pub bn: BatchNorm,
}

/// `x W^T + b` on `[rows, in]`: one operation on the CPU backend ([`crate::pointwise`]), the
/// composition elsewhere.
fn pointwise(x: Tensor<2>, w: Tensor<2>, b: Option<Tensor<1>>) -> Tensor<2> {
    let device = x.device();
    if crate::batch_norm_relu::supported(&device) {
        // a bias of zeros where there is none: a constant, so it gets no gradient
        let b = b.unwrap_or_else(|| Tensor::zeros([w.dims()[0]], &device));
        return crate::pointwise::pointwise_linear(x, w, b);
    }
    let y = x.matmul(w.transpose());
    match b {
        Some(b) => y + b.unsqueeze_dim::<2>(0),
        None => y,
    }
}

/// BatchNorm over the rows of `[rows, channels]`: batch statistics on an autodiff device in
/// training mode (biased variance; the running variance gets the unbiased one, as PyTorch),
/// running statistics otherwise.
pub fn batch_norm_rows(bn: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    let device = x.device();
    let gamma = bn.gamma.val().unsqueeze_dim::<2>(0);
    let beta = bn.beta.val().unsqueeze_dim::<2>(0);
    if device.is_autodiff() && bn.training.is_enabled() {
        // In blocks of about sqrt(rows) rows: every long sum (the statistics, and in the
        // backward the broadcasts' reductions) becomes a two-level one, so f32 rounding stays
        // small (PyTorch accumulates them in f64 on the CPU; one flat f32 sum of 8192 rows was
        // already 3e-4 off).
        let [m, c] = x.dims();
        let k = block_rows(m);
        let x = x.reshape([m / k, k, c]);
        let mean = x.clone().mean_dim(1).mean_dim(0);
        let centred = x - mean.clone();
        let var = centred.clone().powi_scalar(2).mean_dim(1).mean_dim(0);
        let (gamma, beta) = (gamma.unsqueeze_dim::<3>(0), beta.unsqueeze_dim::<3>(0));
        // one pass over the rows for the scale: gamma / std is per channel
        let scale = gamma / var.clone().add_scalar(bn.epsilon).sqrt();
        let y = (centred * scale + beta).reshape([m, c]);
        update_running_stats(bn, mean.detach().reshape([c]), var.detach().reshape([c]), m, c);
        y
    } else {
        let rm = bn.running_mean.value().to_device(&device).unsqueeze_dim::<2>(0);
        let rv = bn.running_var.value().to_device(&device).unsqueeze_dim::<2>(0);
        (x - rm) * (gamma / rv.add_scalar(bn.epsilon).sqrt()) + beta
    }
}

/// `relu(batch_norm_rows(bn, x))`. In training on the CPU backend, one fused operation
/// ([`crate::batch_norm_relu`]) computes it with its own backward; elsewhere the composition.
pub fn batch_norm_relu_rows(bn: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    let device = x.device();
    if !fused_training(bn, &device) {
        return relu(batch_norm_rows(bn, x));
    }
    let [m, c] = x.dims();
    let (y, mean, var) = crate::batch_norm_relu::batch_norm_relu_train(x, bn.gamma.val(), bn.beta.val(), bn.epsilon as f32);
    update_running_stats(bn, mean, var, m, c);
    y
}

/// The running statistics' update from a batch's mean and biased variance (`[channels]`,
/// detached), as PyTorch: the running variance takes the unbiased variance.
fn update_running_stats(bn: &BatchNorm, mean: Tensor<1>, var: Tensor<1>, m: usize, c: usize) {
    let device = mean.device();
    let unbiased = if m > 1 { var.mul_scalar(m as f64 / (m - 1) as f64) } else { var };
    let mom = bn.momentum;
    let rm = bn.running_mean.value_sync().to_device(&device);
    let rv = bn.running_var.value_sync().to_device(&device);
    bn.running_mean.update((rm.mul_scalar(1.0 - mom) + mean.reshape([c]).mul_scalar(mom)).detach());
    bn.running_var.update((rv.mul_scalar(1.0 - mom) + unbiased.reshape([c]).mul_scalar(mom)).detach());
    // Burn keeps the update pending until a sync: the next one here, or `valid()`, which every
    // checkpoint and inference copy goes through
}

/// The largest divisor of `m` not above sqrt(m): rows per block of a two-level reduction.
fn block_rows(m: usize) -> usize {
    let target = ((m as f64).sqrt() as usize).max(1);
    (1..=target).rev().find(|k| m % k == 0).unwrap_or(1)
}

impl ConvBn2d {
    fn new(cin: usize, cout: usize, bias: bool, cfg: &FrustumPointNetConfig, device: &Device) -> Self {
        ConvBn2d { conv: Conv2dConfig::new([cin, cout], [1, 1]).with_bias(bias).init(device), bn: bn(cout, cfg, device) }
    }
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        batch_norm_relu_rows(&self.bn, self.conv_only(x))
    }

    /// The 1x1 conv alone, before the BatchNorm.
    fn conv_only(&self, x: Tensor<2>) -> Tensor<2> {
        let [o, i, _, _] = self.conv.weight.dims();
        let w = self.conv.weight.val().reshape([o, i]);
        pointwise(x, w, self.conv.bias.as_ref().map(|b| b.val()))
    }

    /// The 1x1 conv of a grouped map, from the points it groups, with its batch statistics (the
    /// CPU backend only, see [`crate::grouped_conv`]).
    fn grouped_conv_only(&self, xyz: Tensor<2>, centres: Tensor<2>, feats: Tensor<2>, groups: crate::grouped_conv::Groups) -> Normalized {
        let (w, b) = conv_weights(&self.conv);
        crate::grouped_conv::grouped_conv(xyz, centres, feats, w, b, groups)
    }
}

impl ConvBn1d {
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        batch_norm_relu_rows(&self.bn, conv1(&self.conv, x))
    }
}

/// A kernel-1 `Conv1d` on `[rows, in]`.
fn conv1(conv: &Conv1d, x: Tensor<2>) -> Tensor<2> {
    let [o, i, _] = conv.weight.dims();
    pointwise(x, conv.weight.val().reshape([o, i]), conv.bias.as_ref().map(|b| b.val()))
}

fn bn(c: usize, cfg: &FrustumPointNetConfig, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c).with_epsilon(cfg.norm_eps).with_momentum(cfg.norm_momentum).init(device)
}

fn mlp(cin: usize, widths: &[usize], bias: bool, cfg: &FrustumPointNetConfig, device: &Device) -> Vec<ConvBn2d> {
    let mut c = cin;
    widths
        .iter()
        .map(|&w| {
            let l = ConvBn2d::new(c, w, bias, cfg, device);
            c = w;
            l
        })
        .collect()
}

/// Train-mode BatchNorm + ReLU of one map held in row chunks (`[rows_i, channels]` each): the
/// statistics are the whole map's (sums over every chunk), so the result is
/// `relu(batch_norm_rows(cat(chunks)))` chunk by chunk, without the concatenated map. On a GPU a
/// training batch's grouped map (0.5M rows x 128 at the release's batch 32: 256 MiB) exceeds
/// what one buffer binding may hold (128 MiB on lavapipe and wgpu's defaults), and a matmul
/// over it more workgroups than a dispatch may have.
pub fn batch_norm_relu_chunks(bn: &BatchNorm, ys: Vec<Tensor<2>>) -> Vec<Tensor<2>> {
    if ys.len() == 1 {
        return vec![batch_norm_relu_rows(bn, ys.into_iter().next().expect("one chunk"))];
    }
    let c = ys[0].dims()[1];
    let m: usize = ys.iter().map(|y| y.dims()[0]).sum();
    // per chunk, two-level sums (blocks of about sqrt(rows) rows) as batch_norm_rows
    let sum = |ts: Vec<Tensor<2>>| -> Tensor<2> {
        ts.into_iter()
            .map(|t| {
                let [r, _] = t.dims();
                let k = block_rows(r);
                t.reshape([r / k, k, c]).sum_dim(1).sum_dim(0).reshape([1, c])
            })
            .reduce(|a, b| a + b)
            .expect("at least one chunk")
    };
    let mean = sum(ys.clone()).div_scalar(m as f64);
    let centred: Vec<Tensor<2>> = ys.into_iter().map(|y| y - mean.clone()).collect();
    let var = sum(centred.iter().map(|t| t.clone().powi_scalar(2)).collect()).div_scalar(m as f64);
    let scale = bn.gamma.val().unsqueeze_dim::<2>(0) / var.clone().add_scalar(bn.epsilon).sqrt();
    let beta = bn.beta.val().unsqueeze_dim::<2>(0);
    update_running_stats(bn, mean.detach().reshape([c]), var.detach().reshape([c]), m, c);
    centred.into_iter().map(|t| relu(t * scale.clone() + beta.clone())).collect()
}

/// The max over each group of `ns` consecutive rows of `[rows, C]`.
pub fn max_pool_groups(y: Tensor<2>, ns: usize) -> Tensor<2> {
    let [r, c] = y.dims();
    y.reshape([r / ns, ns, c]).max_dim(1).reshape([r / ns, c])
}

/// A grouped map's MLP after its first layer's conv (`pre`: that conv's output), then the max
/// over each group of `ns` rows, per chunk. Several chunks are a training map too large for one
/// GPU buffer: they share its statistics ([`batch_norm_relu_chunks`]). Training on the CPU
/// backend takes the map whole and runs [`fused_mlp_pool`].
fn finish_mlp_pool(layers: &[ConvBn2d], pre: FirstConv, ns: usize) -> Vec<Tensor<2>> {
    let fused = |y: &Tensor<2>| layers.first().is_some_and(|l| fused_training(&l.bn, &y.device()));
    let mut xs = match pre {
        FirstConv::Whole(map) if fused(&map.y) => return vec![fused_mlp_pool(layers, map, ns)],
        FirstConv::Whole(map) => vec![map.y],
        FirstConv::Chunks(mut c) if c.len() == 1 && fused(&c[0]) => return vec![fused_mlp_pool(layers, Normalized::of(c.remove(0)), ns)],
        FirstConv::Chunks(c) => c,
    };
    for (i, l) in layers.iter().enumerate() {
        if i > 0 {
            xs = xs.into_iter().map(|x| l.conv_only(x)).collect();
        }
        if i + 1 == layers.len() && xs.len() == 1 {
            return vec![batch_norm_relu_max_rows(&l.bn, xs.pop().expect("one chunk"), ns)];
        }
        xs = batch_norm_relu_chunks(&l.bn, xs);
    }
    xs.into_iter().map(|y| max_pool_groups(y, ns)).collect()
}

/// A grouped map's first conv output: in row chunks of one map (see [`GROUP_BYTES`]), or whole
/// with its batch statistics where the grouped conv computed them (the CPU backend).
enum FirstConv {
    Chunks(Vec<Tensor<2>>),
    Whole(Normalized),
}

impl FirstConv {
    /// The outputs of consecutive chunks of frustums as one map's chunks (one whole map stays
    /// whole).
    fn merge(mut parts: Vec<FirstConv>) -> FirstConv {
        if parts.len() == 1 {
            return parts.pop().expect("one part");
        }
        FirstConv::Chunks(
            parts
                .into_iter()
                .flat_map(|p| match p {
                    FirstConv::Chunks(c) => c,
                    FirstConv::Whole(map) => vec![map.y],
                })
                .collect(),
        )
    }
}

/// Whether `bn` normalises with batch statistics through the CPU backend's fused ops: training
/// (an autodiff device, the module in training mode) on flex.
fn fused_training(bn: &BatchNorm, device: &Device) -> bool {
    device.is_autodiff() && bn.training.is_enabled() && crate::batch_norm_relu::supported(device)
}

/// [`finish_mlp_pool`] in training on the CPU backend: each inner BatchNorm + ReLU with the
/// conv after it is one op ([`crate::normalized_conv`]) that never writes the rectified map and
/// hands the next BatchNorm its statistics; the last of them also does the last BatchNorm + ReLU
/// and the max-pool, whose backward is made block by block from the pooled gradient
/// ([`Normalized::linear_max`]). A one-layer MLP pools with
/// [`crate::batch_norm_relu::batch_norm_relu_max_given`].
fn fused_mlp_pool(layers: &[ConvBn2d], mut map: Normalized, ns: usize) -> Tensor<2> {
    let Some((last, inner)) = layers.split_last() else { return max_pool_groups(map.y, ns) };
    let Some((before, _)) = inner.split_last() else {
        let [m, c] = map.y.dims();
        let pooled = crate::batch_norm_relu::batch_norm_relu_max_given(map.y, map.mean.clone(), map.var.clone(), last.bn.gamma.val(), last.bn.beta.val(), last.bn.epsilon as f32, ns);
        update_running_stats(&last.bn, map.mean, map.var, m, c);
        return pooled;
    };
    for pair in inner.windows(2) {
        let (bn, (w, b)) = (&pair[0].bn, conv_weights(&pair[1].conv));
        let next = map.linear(bn.gamma.val(), bn.beta.val(), bn.epsilon as f32, w, b);
        let [m, c] = map.y.dims();
        update_running_stats(bn, map.mean, map.var, m, c);
        map = next;
    }
    let ((w, b), [m, c]) = (conv_weights(&last.conv), map.y.dims());
    let (bn, bn2) = (&before.bn, &last.bn);
    let pool = crate::normalized_conv::Pool { group: ns, epsilon: bn2.epsilon as f32 };
    let (pooled, mean2, var2) = map.linear_max(bn.gamma.val(), bn.beta.val(), bn.epsilon as f32, w, b, bn2.gamma.val(), bn2.beta.val(), pool);
    update_running_stats(bn, map.mean, map.var, m, c);
    update_running_stats(bn2, mean2, var2, m, bn2.gamma.dims()[0]);
    pooled
}

/// A 1x1 `Conv2d`'s weight as `[out, in]` and its bias (zeros where it has none: a constant,
/// so it gets no gradient).
fn conv_weights(conv: &Conv2d) -> (Tensor<2>, Tensor<1>) {
    let [o, i, _, _] = conv.weight.dims();
    let w = conv.weight.val().reshape([o, i]);
    let b = conv.bias.as_ref().map(|b| b.val()).unwrap_or_else(|| Tensor::zeros([o], &w.device()));
    (w, b)
}

/// `max_pool_groups(batch_norm_relu_rows(bn, x), ns)`. In training on the CPU backend, one
/// fused operation ([`crate::batch_norm_relu`]) that never writes the rectified map.
pub fn batch_norm_relu_max_rows(bn: &BatchNorm, x: Tensor<2>, ns: usize) -> Tensor<2> {
    let device = x.device();
    if !fused_training(bn, &device) {
        return max_pool_groups(batch_norm_relu_rows(bn, x), ns);
    }
    let [m, c] = x.dims();
    let (pooled, mean, var) = crate::batch_norm_relu::batch_norm_relu_max_train(x, bn.gamma.val(), bn.beta.val(), bn.epsilon as f32, ns);
    update_running_stats(bn, mean, var, m, c);
    pooled
}

/// Row indices on the host (the CPU backend's own memory: no device read).
fn host_indices(t: &Tensor<1, Int>) -> Result<Vec<i64>, Error> {
    let data = t.clone().try_into_data().map_err(|e| Error::Backend(format!("row indices: {e:?}")))?;
    data.convert::<i64>().try_into_vec::<i64>().map_err(|e| Error::Backend(format!("row indices: {e:?}")))
}

fn run_mlp(layers: &[ConvBn2d], mut x: Tensor<2>) -> Tensor<2> {
    for l in layers {
        x = l.forward(x);
    }
    x
}

/// `SA_modules.i`: mmdet3d's `PointSAModuleMSG` / `PointSAModule` (one MLP per scale).
#[derive(Module, Debug)]
pub struct PointSa {
    pub mlps: Vec<Vec<ConvBn2d>>,
}

/// A PointNet++ backbone: its `SA_modules`.
#[derive(Module, Debug)]
pub struct SaBackbone {
    pub SA_modules: Vec<PointSa>,
}

/// `FP_modules.i`: mmdet3d's `PointFPModule`.
#[derive(Module, Debug)]
pub struct PointFp {
    pub mlps: Vec<ConvBn2d>,
}

/// `seg_decode_head`: mmdet3d's `PointNet2Head`.
#[derive(Module, Debug)]
pub struct SegHead {
    pub FP_modules: Vec<PointFp>,
    pub pre_seg_conv: ConvBn1d,
    pub dropout: Dropout,
    pub conv_seg: Conv1d,
}

/// The release's `TNet(3, one_hot)`: the object centre from the segmented points.
#[derive(Module, Debug)]
pub struct TNet {
    pub conv1: Conv1d,
    pub conv2: Conv1d,
    pub conv3: Conv1d,
    pub fc1: Linear,
    pub fc2: Linear,
    pub fc3: Linear,
    pub bn1: BatchNorm,
    pub bn2: BatchNorm,
    pub bn3: BatchNorm,
    pub bn4: BatchNorm,
    pub bn5: BatchNorm,
}

/// The whole localizer, named as the release's `FrustumPointNet`.
#[derive(Module, Debug)]
pub struct FrustumPointNetNet {
    pub seg_backbone: SaBackbone,
    pub seg_decode_head: SegHead,
    pub box_estimation_backbone: SaBackbone,
    pub tnet: TNet,
    pub fc_layers: Vec<Linear>,
    pub bn_layers: Vec<BatchNorm>,
    pub output_fc: Linear,
}

/// The points of one PointNet++ level, batch-major.
#[derive(Debug, Clone)]
pub struct Level {
    /// Points per batch element.
    pub n: usize,
    /// Coordinates (with a host copy for host point ops); `None` after a group-all level
    /// (mmcv's `GroupAll` has no output xyz).
    pub xyz: Option<Xyz>,
    /// `[batch * n, C]`, `None` for a level without features.
    pub feats: Option<Tensor<2>>,
    /// The farthest point sampling indices that chose this level's points (into the previous
    /// level, per batch element), batch-major `[batch * n]`; `None` for an input or group-all
    /// level.
    pub fps: Option<Tensor<1, Int>>,
}

impl Level {
    /// [`Level::fps`] on the host (empty where there is none): a device read.
    pub fn fps_indices(&self) -> Result<Vec<u32>, Error> {
        match &self.fps {
            None => Ok(Vec::new()),
            Some(t) => Ok(crate::engine::to_ints(t.clone())?.into_iter().map(|v| v as u32).collect()),
        }
    }
}

/// Largest grouped map built at once at inference (see [`PointSa::forward`]).
pub const GROUP_BYTES: usize = 64 << 20;


impl PointSa {
    /// One set-abstraction level on `input` (`batch` elements).
    pub fn forward(&self, cfg: &SaLevel, input: &Level, batch: usize, ops: Sampler<'_>) -> Result<Level, Error> {
        let Some(xyz) = &input.xyz else {
            return Err(Error::Config("a set-abstraction level after a group-all level".into()));
        };
        let xyz_t = &xyz.t;
        let device = xyz_t.device();
        let n = input.n;
        let Some(np) = cfg.npoint else {
            // GroupAll: the raw xyz (not centred) before the features, all points in one group.
            let x = match &input.feats {
                Some(f) => Tensor::cat(vec![xyz_t.clone(), f.clone()], 1),
                None => xyz_t.clone(),
            };
            let layers = &self.mlps[0];
            let first = layers.first().ok_or_else(|| Error::Config("a set-abstraction MLP without layers".into()))?;
            let y = finish_mlp_pool(layers, FirstConv::Chunks(vec![first.conv_only(x)]), n).pop().expect("one chunk");
            return Ok(Level { n: 1, xyz: None, feats: Some(y), fps: None });
        };
        let picks = ops.furthest_point_sample(xyz, batch, n, np)?;
        let new_xyz_t = picks.xyz.t.clone();
        let cpu = crate::batch_norm_relu::supported(&device);
        let mut outs = Vec::with_capacity(cfg.scales.len());
        for (scale, layers) in cfg.scales.iter().zip(&self.mlps) {
            let ns = scale.nsample;
            let first = layers.first().ok_or_else(|| Error::Config("a set-abstraction MLP without layers".into()))?;
            let idx = ops.ball_query(xyz, &picks.xyz, batch, n, np, scale.radius, ns)?;
            // The grouped maps are the network's largest tensors (release: 128 centres x 128
            // samples x 128 channels per frustum). They go through in chunks of frustums that
            // keep each map under GROUP_BYTES (lavapipe binds at most 128 MiB). At inference
            // BatchNorm on running statistics makes that exact; in training the chunks share
            // the whole batch's statistics (`batch_norm_relu_chunks`). Training on the CPU
            // backend (no binding limit) takes the whole batch at once, for its fused ops.
            let widest = scale.mlp.iter().copied().max().unwrap_or(1).max(3 + input.feats.as_ref().map_or(0, |f| f.dims()[1]));
            let per_frustum = np * ns * widest * 4;
            let training = device.is_autodiff() && first.bn.training.is_enabled();
            let chunk = if training && cpu { batch } else { (GROUP_BYTES / per_frustum.max(1)).clamp(1, batch) };
            // on the CPU backend the grouping and the first conv are one op, on host indices
            let host_idx = match (&input.feats, cpu) {
                (Some(_), true) => Some(host_indices(&idx)?),
                _ => None,
            };
            // the first layer's conv of chunk b0's grouped map
            let first_conv = |b0: usize| -> FirstConv {
                let nb = chunk.min(batch - b0);
                let centres = new_xyz_t.clone().narrow(0, b0 * np, nb * np);
                if let (Some(all), Some(f)) = (&host_idx, &input.feats) {
                    let rows = all[b0 * np * ns..(b0 + nb) * np * ns].iter().map(|&r| (r as usize - b0 * n) as u32).collect();
                    let groups = crate::grouped_conv::Groups { rows: std::sync::Arc::new(rows), per_centre: ns };
                    let points = |t: &Tensor<2>| t.clone().narrow(0, b0 * n, nb * n);
                    return FirstConv::Whole(first.grouped_conv_only(points(xyz_t), centres, points(f), groups));
                }
                let gather = idx.clone().narrow(0, b0 * np * ns, nb * np * ns);
                // QueryAndGroup: xyz relative to the centre, then the features
                let grouped = xyz_t.clone().select(0, gather.clone()).reshape([nb * np, ns, 3]);
                let diff = (grouped - centres.reshape([nb * np, 1, 3])).reshape([nb * np * ns, 3]);
                FirstConv::Chunks(vec![first.conv_only(match &input.feats {
                    Some(f) => Tensor::cat(vec![diff, f.clone().select(0, gather)], 1),
                    None => diff,
                })])
            };
            let starts = (0..batch).step_by(chunk);
            let mut pooled: Vec<Tensor<2>> = if training {
                finish_mlp_pool(layers, FirstConv::merge(starts.map(first_conv).collect()), ns)
            } else {
                // one chunk's grouped map at a time
                starts.flat_map(|b0| finish_mlp_pool(layers, first_conv(b0), ns)).collect()
            };
            outs.push(if pooled.len() == 1 { pooled.pop().expect("one chunk") } else { Tensor::cat(pooled, 0) });
        }
        Ok(Level { n: np, xyz: Some(picks.xyz), feats: Some(Tensor::cat(outs, 1)), fps: Some(picks.local) })
    }
}

impl PointFp {
    /// Propagate `source_feats` (on `source`'s points) to `target`'s points.
    pub fn forward(
        &self,
        target: &Level,
        source: &Level,
        source_feats: Tensor<2>,
        target_feats: Option<Tensor<2>>,
        batch: usize,
        ops: Sampler<'_>,
    ) -> Result<Tensor<2>, Error> {
        let Some(txyz) = &target.xyz else {
            return Err(Error::Config("feature propagation to a level without xyz".into()));
        };
        let n = target.n;
        let c = source_feats.dims()[1];
        let interpolated = match &source.xyz {
            // after GroupAll: the one feature vector, repeated
            None => source_feats.reshape([batch, 1, c]).repeat_dim(1, n).reshape([batch * n, c]),
            Some(sxyz) => {
                let (w, neighbours) = ops.three_nn(txyz, sxyz, batch, n, source.n)?;
                let mut acc: Option<Tensor<2>> = None;
                for (k, rows) in neighbours.into_iter().enumerate() {
                    let f = source_feats.clone().select(0, rows);
                    let term = f * w.clone().narrow(1, k, 1);
                    acc = Some(match acc {
                        None => term,
                        Some(a) => a + term,
                    });
                }
                acc.expect("three terms")
            }
        };
        let x = match target_feats {
            Some(t) => Tensor::cat(vec![interpolated, t], 1),
            None => interpolated,
        };
        Ok(run_mlp(&self.mlps, x))
    }
}

impl SaBackbone {
    fn init(levels: &[SaLevel], in_features: usize, bias: bool, cfg: &FrustumPointNetConfig, device: &Device) -> Self {
        let mut c = in_features;
        let mut sa = Vec::new();
        for lv in levels {
            sa.push(PointSa { mlps: lv.scales.iter().map(|s| mlp(c + 3, &s.mlp, bias, cfg, device)).collect() });
            c = lv.out_channels();
        }
        SaBackbone { SA_modules: sa }
    }

    /// All levels, the input first.
    pub fn forward(&self, cfg: &[SaLevel], input: Level, batch: usize, ops: Sampler<'_>) -> Result<Vec<Level>, Error> {
        let mut levels = vec![input];
        for (sa, lv) in self.SA_modules.iter().zip(cfg) {
            let next = sa.forward(lv, levels.last().expect("input level"), batch, ops)?;
            levels.push(next);
        }
        Ok(levels)
    }
}

impl TNet {
    /// `[batch * s, 3]` centred object points -> `[batch, 3]` centre residual.
    pub fn forward(&self, x: Tensor<2>, batch: usize, s: usize, one_hot: Tensor<2>) -> Tensor<2> {
        let x = batch_norm_relu_rows(&self.bn1, conv1(&self.conv1, x));
        let x = batch_norm_relu_rows(&self.bn2, conv1(&self.conv2, x));
        let x = batch_norm_relu_rows(&self.bn3, conv1(&self.conv3, x));
        let c = x.dims()[1];
        let x = x.reshape([batch, s, c]).max_dim(1).reshape([batch, c]);
        let x = Tensor::cat(vec![x, one_hot], 1);
        let x = batch_norm_relu_rows(&self.bn4, self.fc1.forward(x));
        let x = batch_norm_relu_rows(&self.bn5, self.fc2.forward(x));
        self.fc3.forward(x)
    }
}

/// Indices drawn at the two random steps of the release's forward (its `np.random.choice`
/// calls). Injectable so that a parity test can replay the reference's draws.
pub trait PointDraws {
    /// `target` indices into a frustum of `n` points: a subset without replacement when
    /// `n > target`, else `0..n` followed by `target - n` draws with replacement.
    fn initial(&mut self, frustum: usize, n: usize, target: usize) -> Vec<u32>;
    /// `s` of the frustum's predicted object points (`positives`, indices into its points),
    /// by the same rule; never called with no positives.
    fn object(&mut self, frustum: usize, positives: &[u32], s: usize) -> Vec<u32>;
}

/// The release's draw rule on a seeded generator: the same input gives the same draws.
pub struct SeededDraws(rand::rngs::StdRng);

impl SeededDraws {
    pub fn new(seed: u64) -> Self {
        use rand::SeedableRng;
        SeededDraws(rand::rngs::StdRng::seed_from_u64(seed))
    }
    fn draw(&mut self, n: usize, target: usize) -> Vec<u32> {
        use rand::Rng;
        if n > target {
            rand::seq::index::sample(&mut self.0, n, target).into_iter().map(|i| i as u32).collect()
        } else {
            (0..n as u32).chain((n..target).map(|_| self.0.random_range(0..n as u32))).collect()
        }
    }
}

impl PointDraws for SeededDraws {
    fn initial(&mut self, _frustum: usize, n: usize, target: usize) -> Vec<u32> {
        self.draw(n, target)
    }
    fn object(&mut self, _frustum: usize, positives: &[u32], s: usize) -> Vec<u32> {
        self.draw(positives.len(), s).into_iter().map(|i| positives[i as usize]).collect()
    }
}

/// The draws of a reference run, replayed.
pub struct ReplayDraws {
    pub initial: Vec<Vec<u32>>,
    pub object: Vec<Vec<u32>>,
}

impl PointDraws for ReplayDraws {
    fn initial(&mut self, frustum: usize, _n: usize, _target: usize) -> Vec<u32> {
        self.initial[frustum].clone()
    }
    fn object(&mut self, frustum: usize, _positives: &[u32], _s: usize) -> Vec<u32> {
        self.object[frustum].clone()
    }
}

/// One batch of frustums, as the network takes it (after the first draw).
#[derive(Debug, Clone)]
pub struct Batch {
    pub batch: usize,
    /// Points per frustum.
    pub n: usize,
    /// `(x, y, z, intensity, L)` per point, batch-major, host copy.
    pub points: Vec<[f32; 5]>,
    /// Class one-hot per frustum.
    pub one_hot: Vec<[f32; 3]>,
}

impl Batch {
    /// The release's first draw: every frustum brought to `min(largest, max_points)` points.
    pub fn draw(frustums: &[&[[f32; 5]]], one_hot: Vec<[f32; 3]>, max_points: usize, draws: &mut dyn PointDraws) -> Result<Batch, Error> {
        let largest = frustums.iter().map(|f| f.len()).max().unwrap_or(0);
        if frustums.is_empty() || frustums.iter().any(|f| f.is_empty()) {
            return Err(Error::Config("every frustum needs at least one point".into()));
        }
        let n = largest.min(max_points);
        let mut points = Vec::with_capacity(frustums.len() * n);
        for (i, f) in frustums.iter().enumerate() {
            let idx = draws.initial(i, f.len(), n);
            if idx.len() != n || idx.iter().any(|&k| k as usize >= f.len()) {
                return Err(Error::Config(format!("frustum {i}: the draw gave {} indices for {n} points of {}", idx.len(), f.len())));
            }
            points.extend(idx.iter().map(|&k| f[k as usize]));
        }
        Ok(Batch { batch: frustums.len(), n, points, one_hot })
    }
}

/// What one forward computes (everything a parity test compares).
#[derive(Debug, Clone)]
pub struct Forward {
    /// Segmentation backbone levels, the input first.
    pub levels: Vec<Level>,
    /// FP outputs, coarsest first.
    pub fp: Vec<Tensor<2>>,
    /// `[batch * n, 2]` background/object logits.
    pub seg_logits: Tensor<2>,
    /// Object mask (argmax of the logits; a tie is background), batch-major.
    pub mask: Vec<bool>,
    /// Points drawn for the box net per frustum (`s` each), indices into the frustum's points.
    pub object_points: Vec<u32>,
    pub s: usize,
    pub seg_center: Tensor<2>,
    pub tnet_center: Tensor<2>,
    /// `[batch * s, 5]`: object points minus both centres, then their features.
    pub box_input: Tensor<2>,
    /// The box net's farthest point sampling per level (indices into the previous level; `None`
    /// for a group-all level).
    pub box_fps: Vec<Option<Tensor<1, Int>>>,
    pub box_features: Tensor<2>,
    /// `[batch, 3 + 4 * clusters + 2 * headings]` raw output of `output_fc`.
    pub outputs: Tensor<2>,
}

fn host_f32(t: Tensor<2>) -> Result<Vec<f32>, Error> {
    crate::to_vec(t)
}

impl FrustumPointNetNet {
    /// A randomly initialised network of the configured shape (weights are loaded over it).
    pub fn init(cfg: &FrustumPointNetConfig, device: &Device) -> Self {
        let nc = cfg.num_classes;
        let seg_backbone = SaBackbone::init(&cfg.seg_sa, cfg.in_features, true, cfg, device);
        let fp_in = cfg.fp_in_channels();
        let fp = cfg.seg_fp.iter().zip(fp_in).map(|(w, cin)| PointFp { mlps: mlp(cin, w, false, cfg, device) }).collect();
        let fp_out = cfg.seg_fp.last().and_then(|w| w.last()).copied().unwrap_or(1);
        let seg_decode_head = SegHead {
            FP_modules: fp,
            pre_seg_conv: ConvBn1d {
                conv: Conv1dConfig::new(fp_out, cfg.seg_channels, 1).init(device),
                bn: bn(cfg.seg_channels, cfg, device),
            },
            dropout: DropoutConfig::new(cfg.seg_dropout).init(),
            conv_seg: Conv1dConfig::new(cfg.seg_channels, 2, 1).init(device),
        };
        let box_estimation_backbone = SaBackbone::init(&cfg.box_sa, cfg.in_features, false, cfg, device);
        let [c1, c2, c3] = cfg.tnet_convs;
        let [f1, f2] = cfg.tnet_fcs;
        let tnet = TNet {
            conv1: Conv1dConfig::new(3, c1, 1).init(device),
            conv2: Conv1dConfig::new(c1, c2, 1).init(device),
            conv3: Conv1dConfig::new(c2, c3, 1).init(device),
            fc1: LinearConfig::new(c3 + nc, f1).init(device),
            fc2: LinearConfig::new(f1, f2).init(device),
            fc3: LinearConfig::new(f2, 3).init(device),
            bn1: bn(c1, cfg, device),
            bn2: bn(c2, cfg, device),
            bn3: bn(c3, cfg, device),
            bn4: bn(f1, cfg, device),
            bn5: bn(f2, cfg, device),
        };
        let mut cin = cfg.box_sa.last().map(SaLevel::out_channels).unwrap_or(0) + nc;
        let (mut fc_layers, mut bn_layers) = (Vec::new(), Vec::new());
        for &w in &cfg.box_fc {
            fc_layers.push(LinearConfig::new(cin, w).init(device));
            bn_layers.push(bn(w, cfg, device));
            cin = w;
        }
        let output_fc = LinearConfig::new(cin, cfg.output_channels()).init(device);
        FrustumPointNetNet { seg_backbone, seg_decode_head, box_estimation_backbone, tnet, fc_layers, bn_layers, output_fc }
    }

    /// The whole forward on one batch (the release's `_forward`).
    pub fn forward(
        &self,
        cfg: &FrustumPointNetConfig,
        input: &Batch,
        draws: &mut dyn PointDraws,
        ops: Sampler<'_>,
        device: &Device,
    ) -> Result<Forward, Error> {
        let (b, n) = (input.batch, input.n);
        if b == 0 || n == 0 || input.points.len() != b * n || input.one_hot.len() != b {
            return Err(Error::Config(format!("a batch of {b} x {n} points needs {} points and {b} one-hot rows", b * n)));
        }
        let nf = cfg.in_features;
        let flat: Vec<f32> = input.points.iter().flat_map(|p| p[..3 + nf].to_vec()).collect();
        let points_t = Tensor::<2>::from_data(TensorData::new(flat, [b * n, 3 + nf]), device);
        let nc = cfg.num_classes;
        let one_hot: Vec<f32> = input.one_hot.iter().flat_map(|o| o[..nc].to_vec()).collect();
        let one_hot = Tensor::<2>::from_data(TensorData::new(one_hot, [b, nc]), device);
        let xyz: Vec<[f32; 3]> = input.points.iter().map(|p| [p[0], p[1], p[2]]).collect();
        let xyz_t = points_t.clone().narrow(1, 0, 3);

        // Segmentation: PointNet2SAMSG, then PointNet2Head with the one-hot on the global feature
        let level0 = Level { n, xyz: Some(Xyz { t: xyz_t.clone(), host: Some(xyz) }), feats: Some(points_t.clone().narrow(1, 3, nf)), fps: None };
        let levels = self.seg_backbone.forward(&cfg.seg_sa, level0, b, ops)?;
        let l = levels.len() - 1;
        let top = levels[l].feats.clone().expect("SA levels have features");
        let mut feature = Tensor::cat(vec![top, one_hot.clone()], 1);
        let mut fp = Vec::with_capacity(l);
        for (i, module) in self.seg_decode_head.FP_modules.iter().enumerate() {
            let target = &levels[l - 1 - i];
            // the head drops the input level's features (PointNet++'s segmentation layout)
            let target_feats = if l - 1 - i == 0 { None } else { target.feats.clone() };
            feature = module.forward(target, &levels[l - i], feature, target_feats, b, ops)?;
            fp.push(feature.clone());
        }
        let head = &self.seg_decode_head;
        let x = head.pre_seg_conv.forward(feature);
        let seg_logits = conv1(&head.conv_seg, crate::dropout::dropout(&head.dropout, x));

        // Mask, its centroid, and the box net's points: the object draw is the host's (the
        // release's np.random.choice), so the logits come back (the forward's one read before
        // its outputs)
        let logits = host_f32(seg_logits.clone())?;
        let mask: Vec<bool> = logits.chunks_exact(2).map(|c| c[1] > c[0]).collect();
        let counts: Vec<usize> = mask.chunks_exact(n).map(|m| m.iter().filter(|&&v| v).count()).collect();
        let mask_t = Tensor::<2>::from_data(TensorData::new(mask.iter().map(|&v| v as u8 as f32).collect::<Vec<_>>(), [b * n, 1]), device);
        let count_t = Tensor::<2>::from_data(TensorData::new(counts.iter().map(|&c| c as f32).collect::<Vec<_>>(), [b, 1]), device);
        let seg_center = (xyz_t.clone() * mask_t).reshape([b, n, 3]).sum_dim(1).reshape([b, 3]) / count_t.add_scalar(1e-4);
        let most = counts.iter().copied().max().unwrap_or(0);
        let s = most.min(cfg.max_points).max(cfg.min_seg_points);
        let mut object_points = Vec::with_capacity(b * s);
        for (i, m) in mask.chunks_exact(n).enumerate() {
            let positives: Vec<u32> = (0..n as u32).filter(|&k| m[k as usize]).collect();
            let chosen = if positives.is_empty() { vec![0; s] } else { draws.object(i, &positives, s) };
            if chosen.len() != s || chosen.iter().any(|&k| k as usize >= n) {
                return Err(Error::Config(format!("frustum {i}: the object draw gave {} indices for {s} of {n} points", chosen.len())));
            }
            object_points.extend(chosen);
        }
        let seg_points = points_t.select(0, host_rows(&object_points, s, n, device));
        let centre_rows = |c: Tensor<2>| c.reshape([b, 1, 3]).repeat_dim(1, s).reshape([b * s, 3]);
        let coords = seg_points.clone().narrow(1, 0, 3) - centre_rows(seg_center.clone());
        let tnet_center = self.tnet.forward(coords.clone(), b, s, one_hot.clone());

        // Box estimation: PointNet2SASSG on the points around the T-Net's centre
        let box_xyz_t = coords - centre_rows(tnet_center.clone());
        let box_input = Tensor::cat(vec![box_xyz_t.clone(), seg_points.narrow(1, 3, nf)], 1);
        // host point ops need the coordinates on the host; the device's stay where they are
        let box_xyz = match ops {
            Sampler::Host(_) => Some(host_f32(box_xyz_t.clone())?.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()),
            Sampler::Device => None,
        };
        let level0 = Level { n: s, xyz: Some(Xyz { t: box_xyz_t, host: box_xyz }), feats: Some(box_input.clone().narrow(1, 3, nf)), fps: None };
        let box_levels = self.box_estimation_backbone.forward(&cfg.box_sa, level0, b, ops)?;
        let box_features = box_levels.last().and_then(|l| l.feats.clone()).expect("SA levels have features");
        let mut x = Tensor::cat(vec![box_features.clone(), one_hot], 1);
        for (fc, norm) in self.fc_layers.iter().zip(&self.bn_layers) {
            x = batch_norm_relu_rows(norm, fc.forward(x));
        }
        let outputs = self.output_fc.forward(x);
        Ok(Forward {
            levels,
            fp,
            seg_logits,
            mask,
            object_points,
            s,
            seg_center,
            tnet_center,
            box_input,
            box_fps: box_levels.iter().skip(1).map(|l| l.fps.clone()).collect(),
            box_features,
            outputs,
        })
    }
}
