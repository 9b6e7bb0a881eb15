//! BatchNorm folding, shared by every network: a conv (or deconv, or linear) followed by an
//! eval-mode BatchNorm is one layer with scaled weights and a bias. The fold is computed in f64 on
//! the host, so every executor (Burn on wgpu or flex, the CPU engine) runs the same f32 weights.

use crate::engine::to_vec;
use crate::Error;
use burn::module::Param;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::{BatchNorm, Linear};
use burn::tensor::{Device, Tensor, TensorData};


/// BatchNorm (eval) as y = x * scale + shift, in f64.
pub fn bn_affine(bn: &BatchNorm) -> Result<(Vec<f64>, Vec<f64>), Error> {
    let g = to_vec(bn.gamma.val())?;
    let b = to_vec(bn.beta.val())?;
    let m = to_vec(bn.running_mean.value())?;
    let v = to_vec(bn.running_var.value())?;
    let scale: Vec<f64> = g.iter().zip(&v).map(|(&g, &v)| g as f64 / (v as f64 + bn.epsilon).sqrt()).collect();
    let shift = b.iter().zip(&m).zip(&scale).map(|((&b, &m), &s)| b as f64 - m as f64 * s).collect();
    Ok((scale, shift))
}

/// Multiply the weight values along the output-channel axis `axis` of `shape` by `scale`.
pub fn scale_out_channels(w: &mut [f32], shape: &[usize], axis: usize, scale: &[f64]) {
    let inner: usize = shape[axis + 1..].iter().product();
    let c = shape[axis];
    for (i, x) in w.iter_mut().enumerate() {
        *x = (*x as f64 * scale[(i / inner) % c]) as f32;
    }
}

/// A conv (or deconv) with its BatchNorm folded in, weights on the host in the module's layout
/// (conv [Co, Ci, kh, kw], deconv [Ci, Co, kh, kw]); ReLU follows.
#[derive(Debug, Clone)]
pub struct FoldedLayer<M> {
    pub weight: Vec<f32>,
    pub shape: [usize; 4],
    pub bias: Vec<f32>,
    /// The module itself (stride, padding, ...): the template for the folded Burn layer.
    pub module: M,
}

/// Fold `bn` into a 4-D weight whose output channels lie on `axis`, and its optional bias.
fn fold<M>(module: M, weight: &Param<Tensor<4>>, bias: Option<&Param<Tensor<1>>>, axis: usize, bn: &BatchNorm) -> Result<FoldedLayer<M>, Error> {
    let (scale, shift) = bn_affine(bn)?;
    let shape = weight.dims();
    let mut w = to_vec(weight.val())?;
    scale_out_channels(&mut w, &shape, axis, &scale);
    let bias = match bias {
        Some(b) => to_vec(b.val())?.iter().zip(&scale).zip(&shift).map(|((&b, &s), &t)| (b as f64 * s + t) as f32).collect(),
        None => shift.iter().map(|&t| t as f32).collect(),
    };
    Ok(FoldedLayer { weight: w, shape, bias, module })
}

pub fn fold_conv(conv: &Conv2d, bn: &BatchNorm) -> Result<FoldedLayer<Conv2d>, Error> {
    fold(conv.clone(), &conv.weight, conv.bias.as_ref(), 0, bn)
}

pub fn fold_deconv(deconv: &ConvTranspose2d, bn: &BatchNorm) -> Result<FoldedLayer<ConvTranspose2d>, Error> {
    if deconv.groups != 1 {
        // the weight's axis 1 would hold Co / groups channels (mmdet3d's SECONDFPN has none)
        return Err(Error::Config(format!("grouped deconvolution (groups {}) is not supported", deconv.groups)));
    }
    fold(deconv.clone(), &deconv.weight, deconv.bias.as_ref(), 1, bn)
}

impl FoldedLayer<ConvTranspose2d> {
    /// The stride when kernel == stride with no padding, dilation or groups (each output pixel
    /// comes from one input pixel), else None.
    pub fn pixel_shuffle_stride(&self) -> Option<usize> {
        let d = &self.module;
        let [_, _, kh, kw] = self.shape;
        let [s, sw] = d.stride;
        let plain = kh == s && kw == sw && s == sw && d.padding == [0, 0] && d.padding_out == [0, 0]
            && d.dilation == [1, 1] && d.groups == 1;
        plain.then_some(s)
    }

    /// Weights as [Cout * s * s, Cin], rows (co, i, j) (see [`Self::pixel_shuffle_stride`]).
    pub fn as_matrix(&self, s: usize) -> Vec<f32> {
        let [cin, cout, _, _] = self.shape;
        let k2 = s * s;
        let mut m = vec![0f32; cout * k2 * cin];
        for ci in 0..cin {
            for co in 0..cout {
                for ij in 0..k2 {
                    m[(co * k2 + ij) * cin + ci] = self.weight[(ci * cout + co) * k2 + ij];
                }
            }
        }
        m
    }
}

/// A conv without BatchNorm, as the folded form: its weights and its bias (zeros without one).
pub fn plain_conv(conv: &Conv2d) -> Result<FoldedLayer<Conv2d>, Error> {
    let shape = conv.weight.dims();
    let bias = match &conv.bias {
        Some(b) => to_vec(b.val())?,
        None => vec![0.0; shape[0]],
    };
    Ok(FoldedLayer { weight: to_vec(conv.weight.val())?, shape, bias, module: conv.clone() })
}

impl FoldedLayer<Conv2d> {
    /// The folded conv as a Burn layer on `device` (stride, padding, dilation of the module).
    pub fn to_burn(&self, device: &Device) -> Conv2d {
        Conv2d {
            weight: Param::from_tensor(Tensor::from_data(TensorData::new(self.weight.clone(), self.shape), device)),
            bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(self.bias.clone(), [self.bias.len()]), device))),
            ..self.module.clone()
        }
    }
}

/// A linear layer's weights on the host: weight [cin, cout] (Burn's layout), bias [cout]; in the
/// folded form where a BatchNorm followed it.
#[derive(Debug, Clone)]
pub struct FoldedLinear {
    pub weight: Vec<f32>,
    pub cin: usize,
    pub cout: usize,
    pub bias: Vec<f32>,
}

impl FoldedLinear {
    /// A linear layer without BatchNorm as it is (its bias, or zeros without one).
    pub fn plain(l: &Linear) -> Result<Self, Error> {
        let [cin, cout] = l.weight.dims();
        let bias = match &l.bias {
            Some(b) => to_vec(b.val())?,
            None => vec![0.0; cout],
        };
        Ok(FoldedLinear { weight: to_vec(l.weight.val())?, cin, cout, bias })
    }

    /// A linear layer without bias followed by `bn`, folded.
    pub fn with_norm(l: &Linear, bn: &BatchNorm) -> Result<Self, Error> {
        let (scale, shift) = bn_affine(bn)?;
        let [cin, cout] = l.weight.dims();
        let mut weight = to_vec(l.weight.val())?;
        scale_out_channels(&mut weight, &[cin, cout], 1, &scale);
        Ok(FoldedLinear { weight, cin, cout, bias: shift.iter().map(|&t| t as f32).collect() })
    }

    /// The layer as a Burn `Linear` on `device`.
    pub fn to_burn(&self, device: &Device) -> Linear {
        Linear {
            weight: Param::from_tensor(Tensor::from_data(TensorData::new(self.weight.clone(), [self.cin, self.cout]), device)),
            bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(self.bias.clone(), [self.cout]), device))),
        }
    }
}
