//! hlcf's networks as Burn modules. Generic over the device: `Device::flex()` (CPU) or
//! `Device::wgpu(..)` (lavapipe in CI). On the CPU, PointPillars runs by default on a host engine
//! (`pointpillars::host`) with the same folded weights.
//!
//! - [`pointpillars`]: the LiDAR branch (mmdet3d PointPillars, KITTI 3 classes).
//! - [`faster_rcnn`]: the RGB branch (mmdet Faster R-CNN ResNet-FPN, the release's R101).
//! - [`frustum_pointnet`]: Detection Recovery's learned localizer (the release's Frustum PointNet).

pub mod batch_norm_relu;
pub mod cpu_engine;
pub mod device;
pub mod faster_rcnn;
pub mod frustum_pointnet;
pub mod pointpillars;
mod simd;

pub use device::{burn_device_on, guarded, in_guarded_stage};
pub use pointpillars::{Engine, PointPillars, PointPillarsConfig};

use std::path::Path;

/// Errors of the models crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("config: {0}")]
    Config(String),
    #[error("weights: {0}")]
    Weights(String),
    #[error("backend: {0}")]
    Backend(String),
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io { path: path.display().to_string(), source }
    }
}
