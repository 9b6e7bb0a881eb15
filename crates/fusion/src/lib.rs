//! Hybrid late-cascade fusion on any detector's outputs (no network weights needed).
//!
//! - [`matching`]: Bbox Matching of projected 3D boxes with 2D boxes of each view.
//! - [`recovery`]: Detection Recovery from stereo frustums of unmatched 2D boxes.
//! - [`semantic`]: Semantic Fusion, the probabilistic ensemble of labels and scores.
//! - [`pipeline`]: the three steps on one frame, switchable one by one (the paper's ablations):
//!   [`pipeline::fuse_frame`], and [`pipeline::match_and_fuse`] without recovery.
//! - [`score_model`]: a fitted score fusion (logistic, monotone in the LiDAR score) that can
//!   replace Semantic Fusion's rule-based score.
//! - [`recovered_model`]: the score model's part for Detection Recovery's boxes.
//! - [`selection`]: the settings `fuse-fit` chose by cross-validation (score transform, floor,
//!   label policy), as a model records them.
//! - [`assign`]: rectangular linear sum assignment (Jonker-Volgenant / SciPy's algorithm).
//!
//! Every threshold lives in [`config::FusionConfig`]. Fusion knows nothing of Burn: points go
//! through the [`point_ops::PointOps`] trait (the CPU twin in the point_ops crate, the WGSL one in
//! the gpu crate) and boxes are regressed by a [`localizer::Localizer`]: the geometric baseline
//! here, or the models crate's Frustum PointNet.

pub mod assign;
pub mod config;
pub mod localizer;
pub mod matching;
pub mod pipeline;
pub mod recovered_model;
pub mod recovery;
pub mod score_model;
pub mod selection;
pub mod semantic;
