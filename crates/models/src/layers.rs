//! Module types that several networks' checkpoints share.
//!
//! mmdet3d and mmdet write `nn.Sequential` blocks whose indices are part of the parameter keys
//! (`backbone.blocks.0.1.weight`); a `Vec<Layer>` keeps that numbering, parameterless ReLUs
//! included, and Burn's store skips the enum's variant names when loading.

use burn::module::Module;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::{BatchNorm, Relu};
use burn::tensor::activation::relu;
use burn::tensor::Tensor;

/// One entry of an `nn.Sequential`.
#[derive(Module, Debug)]
pub enum Layer {
    Conv(Conv2d),
    Deconv(ConvTranspose2d),
    Norm(BatchNorm),
    Relu(Relu),
}

impl Layer {
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Layer::Conv(m) => m.forward(x),
            Layer::Deconv(m) => m.forward(x),
            Layer::Norm(m) => m.forward(x),
            Layer::Relu(_) => relu(x),
        }
    }
}

pub fn sequential(layers: &[Layer], mut x: Tensor<4>) -> Tensor<4> {
    for l in layers {
        x = l.forward(x);
    }
    x
}
