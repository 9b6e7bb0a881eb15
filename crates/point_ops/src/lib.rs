//! The point-cloud operations that both Detection Recovery and the Frustum PointNet localizer
//! need, each behind a trait with its CPU implementation here, so that the gpu crate's WGSL twins
//! can replace them and give identical results.
//!
//! - [`crop`]: frustum cropping and points-in-boxes ([`PointOps`], [`CpuPointOps`]) under an exact
//!   f32 arithmetic contract that a shader can reproduce bit for bit.
//! - [`sampling`]: PointNet++'s farthest point sampling, ball query and three nearest neighbours
//!   with mmcv's semantics ([`SamplingOps`], [`CpuSamplingOps`]).
//!
//! This crate sits below `fusion` and `gpu` (geometry -> point ops -> {fusion, gpu}); it knows
//! nothing of Burn or wgpu.

pub mod crop;
pub mod sampling;

pub use crop::{CpuPointOps, PointOps};
pub use sampling::{CpuSamplingOps, SamplingError, SamplingOps};
