//! The released Frustum PointNet localizer (PointNet++ MSG segmentation, mask centroid, T-Net,
//! PointNet++ SSG box net) as Burn modules, and its use as Detection Recovery's localizer.
//!
//! ```no_run
//! use models::frustum_pointnet::{FrustumPointNet, FrustumPointNetConfig};
//! use std::sync::Arc;
//! let device = burn::tensor::Device::flex();
//! let ops = Arc::new(point_ops::sampling::CpuSamplingOps);
//! let loc = FrustumPointNet::load(FrustumPointNetConfig::release(), "localizer.safetensors".as_ref(), &device, ops)?;
//! // `loc` implements fusion::localizer::Localizer: `hlcf fuse --localizer localizer.safetensors`
//! # Ok::<(), models::Error>(())
//! ```
//!
//! Host: the two random point draws (seeded, [`network::SeededDraws`]; replayable for parity
//! tests), the point ops with [`PointOps::Host`] (through [`point_ops::sampling::SamplingOps`]),
//! and the decoding of the box net's output, in f32 as the release. With [`PointOps::Device`]
//! (wgpu) the point ops run on the device and a batch's boxes read device memory twice: the
//! segmentation logits in [`FrustumPointNet::forward`] (the object draw needs the mask) and the
//! outputs in [`predictions`].

pub mod config;
pub mod network;
pub mod sampler;
pub mod weights;

pub use config::{FrustumPointNetConfig, SaLevel, SaScale};
pub use network::{Batch, Forward, FrustumPointNetNet, PointDraws, ReplayDraws, SeededDraws};
pub use sampler::{PointOps, Sampler};

use crate::Error;
use burn::tensor::Device;
use fusion::localizer::{Frustum, Localizer};
use geometry::Box3d;
use std::path::Path;

/// A box decoded from the box net, in the frustum frame, with the bins it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// Bottom centre, size (l, w, h) and heading, in the frustum frame.
    pub bbox: Box3d,
    pub size_class: usize,
    pub heading_class: usize,
}

fn argmax(v: &[f32]) -> usize {
    // first index of the maximum, as torch.argmax
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// The release's `predict` on one frustum's outputs (f32, its order of operations): centre =
/// mask centroid + T-Net residual + box residual; size = cluster * (1 + residual) of the best
/// cluster; heading = bin + residual * pi / bins of the best bin, wrapped to [-pi, pi).
pub fn decode(cfg: &FrustumPointNetConfig, seg_center: [f32; 3], tnet_center: [f32; 3], out: &[f32]) -> Prediction {
    let a = cfg.anchors.len();
    let h = cfg.headings.len();
    let c: [f32; 3] = std::array::from_fn(|k| seg_center[k] + tnet_center[k] + out[k]);
    let size_class = argmax(&out[3 + 3 * a..3 + 4 * a]);
    let anchor = cfg.anchors[size_class];
    let size: [f32; 3] = std::array::from_fn(|k| out[3 + 3 * size_class + k] * anchor[k] + anchor[k]);
    let heading_class = argmax(&out[3 + 4 * a + h..3 + 4 * a + 2 * h]);
    let bin = std::f32::consts::PI / h as f32;
    let yaw = out[3 + 4 * a + heading_class] * bin + cfg.headings[heading_class];
    // mmdet3d's limit_period(offset 0.5, period 2 pi)
    let two_pi = 2.0 * std::f32::consts::PI;
    let yaw = yaw - (yaw / two_pi + 0.5).floor() * two_pi;
    Prediction {
        bbox: Box3d::from_f32([c[0], c[1], c[2], size[0], size[1], size[2], yaw]),
        size_class,
        heading_class,
    }
}

/// The localizer on one device, with the point ops it uses: `Arc<impl SamplingOps>` (host
/// coordinates) or [`PointOps::Device`] (the kernels on the network's wgpu device).
pub struct FrustumPointNet {
    pub config: FrustumPointNetConfig,
    net: FrustumPointNetNet,
    device: Device,
    ops: PointOps,
}

impl std::fmt::Debug for FrustumPointNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrustumPointNet").field("config", &self.config).field("device", &self.device).field("ops", &self.ops).finish_non_exhaustive()
    }
}

impl FrustumPointNet {
    /// Random weights (tests of shapes, benchmarks, the start of training).
    pub fn new_random(config: FrustumPointNetConfig, device: &Device, ops: impl Into<PointOps>) -> Result<Self, Error> {
        let ops = ops.into();
        config.validate()?;
        ops.check(device)?;
        let net = FrustumPointNetNet::init(&config, device);
        Ok(FrustumPointNet { config, net, device: device.clone(), ops })
    }

    /// Modules already holding their weights (trained in Rust, say).
    pub fn from_modules(
        config: FrustumPointNetConfig,
        net: FrustumPointNetNet,
        device: &Device,
        ops: impl Into<PointOps>,
    ) -> Result<Self, Error> {
        let ops = ops.into();
        config.validate()?;
        ops.check(device)?;
        Ok(FrustumPointNet { config, net, device: device.clone(), ops })
    }

    /// Weights from a safetensors file (`weights_convert --model frustum-pointnet-release`).
    pub fn load(config: FrustumPointNetConfig, path: &Path, device: &Device, ops: impl Into<PointOps>) -> Result<Self, Error> {
        let ops = ops.into();
        crate::guarded("Frustum PointNet loading", device, || {
            let mut me = Self::new_random(config, device, ops)?;
            weights::load_safetensors(&mut me.net, path)?;
            Ok(me)
        })
    }

    /// Weights from safetensors bytes (`what` names them in errors).
    pub fn load_bytes(
        config: FrustumPointNetConfig,
        bytes: Vec<u8>,
        what: &str,
        device: &Device,
        ops: impl Into<PointOps>,
    ) -> Result<Self, Error> {
        let ops = ops.into();
        crate::guarded("Frustum PointNet loading", device, || {
            let mut me = Self::new_random(config, device, ops)?;
            weights::load_safetensors_bytes(&mut me.net, bytes, what)?;
            Ok(me)
        })
    }

    pub fn net(&self) -> &FrustumPointNetNet {
        &self.net
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn point_ops(&self) -> &PointOps {
        &self.ops
    }

    /// The forward on raw frustums (`(x, y, z, intensity, L)` in the frustum frame) with their
    /// one-hot vectors, drawing points with `draws`.
    pub fn forward(&self, frustums: &[&[[f32; 5]]], one_hot: Vec<[f32; 3]>, draws: &mut dyn PointDraws) -> Result<Forward, Error> {
        crate::guarded("Frustum PointNet forward", &self.device, || {
            let batch = Batch::draw(frustums, one_hot, self.config.max_points, draws)?;
            self.net.forward(&self.config, &batch, draws, self.ops.sampler(), &self.device)
        })
    }

    /// Boxes for a batch of frustums (one each, in order), frustum frame.
    pub fn predict(&self, frustums: &[&[[f32; 5]]], one_hot: Vec<[f32; 3]>, draws: &mut dyn PointDraws) -> Result<Vec<Prediction>, Error> {
        let f = self.forward(frustums, one_hot, draws)?;
        crate::guarded("Frustum PointNet output", &self.device, || predictions(&self.config, f, frustums.len()))
    }
}

/// The boxes of a forward's `batch` frustums: its centres and outputs read back and [`decode`]d.
pub fn predictions(cfg: &FrustumPointNetConfig, f: Forward, batch: usize) -> Result<Vec<Prediction>, Error> {
    // the three in one read
    let [seg, tnet, out]: [Vec<f32>; 3] = crate::to_vecs(vec![f.seg_center, f.tnet_center, f.outputs])
        .map_err(|e| e.within("the localizer's output"))?
        .try_into()
        .map_err(|_| Error::Backend("the localizer's output: not three tensors".into()))?;
    let oc = cfg.output_channels();
    Ok((0..batch)
        .map(|i| {
            let c3 = |v: &[f32]| [v[3 * i], v[3 * i + 1], v[3 * i + 2]];
            decode(cfg, c3(&seg), c3(&tnet), &out[i * oc..(i + 1) * oc])
        })
        .collect())
}

impl Localizer for FrustumPointNet {
    fn localize(&self, frustum: &Frustum) -> Result<Option<Box3d>, String> {
        Ok(self.localize_batch(std::slice::from_ref(frustum))?.pop().flatten())
    }

    /// All frustums of the frame in one batch, each with its own one-hot; draws seeded by the
    /// config's seed, so a frame always gives the same boxes.
    fn localize_batch(&self, frustums: &[Frustum]) -> Result<Vec<Option<Box3d>>, String> {
        if frustums.is_empty() {
            return Ok(Vec::new());
        }
        let points: Vec<&[[f32; 5]]> = frustums.iter().map(|f| f.points.as_slice()).collect();
        if let Some(i) = points.iter().position(|p| p.is_empty()) {
            return Err(format!("frustum {i} has no points"));
        }
        let one_hot = frustums.iter().map(|f| f.one_hot()).collect();
        let mut draws = SeededDraws::new(self.config.seed);
        let preds = self.predict(&points, one_hot, &mut draws).map_err(|e| e.to_string())?;
        preds
            .into_iter()
            .enumerate()
            .map(|(i, p)| match p.bbox.is_finite() {
                true => Ok(Some(p.bbox)),
                false => Err(format!("the Frustum PointNet's box for frustum {i} is not finite: {:?}", p.bbox)),
            })
            .collect()
    }
}
