//! hlcf's networks as Burn modules whose paths are the checkpoints' keys, and the executors that
//! run them. Generic over the device: `Device::flex()` (CPU) or `Device::wgpu(..)` (lavapipe in
//! CI). On the CPU, PointPillars and Faster R-CNN run by default on the CPU engine
//! ([`cpu_engine`]) with the same folded weights.
//!
//! - [`pointpillars`]: the LiDAR branch (mmdet3d PointPillars, KITTI 3 classes).
//! - [`faster_rcnn`]: the RGB branch (mmdet Faster R-CNN ResNet-FPN, the release's R101).
//! - [`frustum_pointnet`]: Detection Recovery's learned localizer (the release's Frustum PointNet).
//! - What the networks share (no model imports another): [`engine`] (which executor runs, a
//!   tensor's values on the host), [`fold`] (BatchNorm folding), [`layers`] (the `nn.Sequential`
//!   entry), [`weights`] (checked loading of safetensors with the checkpoint's names),
//!   [`cpu_engine`], [`device`]; the localizer's fused CPU ops [`batch_norm_relu`],
//!   [`pointwise`], [`grouped_conv`], [`normalized_conv`].

pub mod batch_norm_relu;
pub mod cpu_engine;
pub mod device;
pub mod dropout;
pub mod engine;
pub mod faster_rcnn;
mod flex_host;
pub mod fold;
pub mod frustum_pointnet;
pub mod grouped_conv;
pub mod layers;
pub mod point_kernels;
pub mod normalized_conv;
pub mod pointwise;
pub mod pointpillars;
mod simd;
pub mod weights;

pub use device::{burn_device_on, guarded, in_guarded_stage};
pub use engine::{to_ints, to_vec, to_vecs, Engine};
pub use pointpillars::{PointPillars, PointPillarsConfig};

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

    /// The same error with the place it arose in (a layer's path) in front of its message.
    pub(crate) fn within(self, place: &str) -> Self {
        match self {
            Error::Config(m) => Error::Config(format!("{place}: {m}")),
            Error::Weights(m) => Error::Weights(format!("{place}: {m}")),
            Error::Backend(m) => Error::Backend(format!("{place}: {m}")),
            e @ Error::Io { .. } => e,
        }
    }
}
