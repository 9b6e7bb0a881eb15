//! Module types that several networks' checkpoints share.
//!
//! mmdet3d and mmdet write `nn.Sequential` blocks whose indices are part of the parameter keys
//! (`backbone.blocks.0.1.weight`); a `Vec<Layer>` keeps that numbering, parameterless ReLUs
//! included, and Burn's store skips the enum's variant names when loading. What runs is the
//! folded description each model builds from these entries.

use burn::module::Module;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::{BatchNorm, Relu};

/// One entry of an `nn.Sequential`.
#[derive(Module, Debug)]
pub enum Layer {
    Conv(Conv2d),
    Deconv(ConvTranspose2d),
    Norm(BatchNorm),
    Relu(Relu),
}
