//! Detection Recovery's learned localizer (the Frustum PointNet) from a file or seeded random
//! weights, on the process's device with the matching point ops.

use crate::device::{burn_device_on, is_gpu, DeviceChoice};
use crate::weights::weights_bytes;
use anyhow::Result;
use models::frustum_pointnet::FrustumPointNet;
use std::path::Path;
use std::sync::Arc;

/// The Frustum PointNet localizer from `path` (safetensors, or the release's `.pth` converted in
/// memory), on `ctx`'s GPU with the point kernels on its device, or on the CPU with their CPU twin.
pub fn frustum_localizer(
    path: &Path,
    ctx: Option<&Arc<gpu::GpuContext>>,
    choice: DeviceChoice,
) -> Result<models::frustum_pointnet::FrustumPointNet> {
    let bytes = weights_bytes(path, weights_convert::Model::FrustumPointNetRelease, None)?;
    // a training checkpoint (`hlcf train-localizer`'s last.safetensors) also holds AdamW's state
    let bytes = train::checkpoint::strip_optimizer(bytes, &path.display().to_string())?;
    let cfg = models::frustum_pointnet::FrustumPointNetConfig::release();
    frustum_localizer_from_bytes(cfg, bytes, &path.display().to_string(), ctx, choice)
}

/// A Frustum PointNet localizer of layout `cfg` from safetensors bytes (`what` names them), on
/// `ctx`'s GPU with the point kernels on its device, or on the CPU with their CPU twin.
pub fn frustum_localizer_from_bytes(
    cfg: models::frustum_pointnet::FrustumPointNetConfig,
    bytes: Vec<u8>,
    what: &str,
    ctx: Option<&Arc<gpu::GpuContext>>,
    choice: DeviceChoice,
) -> Result<models::frustum_pointnet::FrustumPointNet> {
    let device = burn_device_on(ctx, choice)?;
    // on a GPU the point kernels run on the network's own device: a forward reads back twice
    let ops = match is_gpu(&device) {
        true => models::frustum_pointnet::PointOps::Device,
        false => Arc::new(point_ops::sampling::CpuSamplingOps).into(),
    };
    let loc = FrustumPointNet::load_bytes(cfg, bytes, what, &device, ops)
        .map_err(|e| crate::panics::with_quiet(e.into()))?;
    eprintln!("localizer: Frustum PointNet ({what}) on {}", if is_gpu(&device) { "the GPU (wgpu)" } else { "the CPU (flex)" });
    Ok(loc)
}

/// The Frustum PointNet layout of a name: `release` (the release's widths) or `tiny`.
pub fn localizer_config(name: &str) -> Result<models::frustum_pointnet::FrustumPointNetConfig> {
    use models::frustum_pointnet::FrustumPointNetConfig;
    match name {
        "release" => Ok(FrustumPointNetConfig::release()),
        "tiny" => Ok(FrustumPointNetConfig::tiny()),
        other => anyhow::bail!("unknown localizer layout {other:?} (release or tiny)"),
    }
}

/// Seeded random localizer weights of layout `cfg` (Burn's initialisers on the CPU backend,
/// BatchNorm the identity) as the safetensors bytes `FrustumPointNet::load_bytes` takes: for
/// timing and device checks without a trained checkpoint.
pub fn random_localizer_bytes(cfg: &models::frustum_pointnet::FrustumPointNetConfig, seed: u64) -> Result<Vec<u8>> {
    let flex = burn::tensor::Device::flex();
    flex.seed(seed);
    let net = models::frustum_pointnet::FrustumPointNetNet::init(cfg, &flex);
    Ok(train::checkpoint::to_bytes(&net, None, &serde_json::json!({ "random_weights_seed": seed }))?)
}
