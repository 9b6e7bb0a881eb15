//! Faster R-CNN's Burn executor (wgpu, or flex when asked): the folded description
//! ([`super::folded::Folded`]) as Burn layers on the model's device, run as mmdet runs the
//! network (ResNet, FPN with nearest top-down sums and P6 as P5 subsampled by 2, the RPN head,
//! the RoI head's FC layers).

use super::folded::{Folded, FoldedBottleneck};
use burn::nn::conv::Conv2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{Linear, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};

#[derive(Debug)]
struct Block {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    down: Option<Conv2d>,
}

impl Block {
    fn new(b: &FoldedBottleneck, device: &Device) -> Self {
        Block {
            conv1: b.conv1.to_burn(device),
            conv2: b.conv2.to_burn(device),
            conv3: b.conv3.to_burn(device),
            down: b.down.as_ref().map(|d| d.to_burn(device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let out = relu(self.conv1.forward(x.clone()));
        let out = relu(self.conv2.forward(out));
        let out = self.conv3.forward(out);
        let identity = match &self.down {
            Some(d) => d.forward(x),
            None => x,
        };
        relu(out + identity)
    }
}

/// PyTorch's `interpolate(mode='nearest', size=(h, w))`: source index floor(dst * in / out).
fn upsample_nearest(x: Tensor<4>, h: usize, w: usize) -> Tensor<4> {
    let [_, _, hi, wi] = x.dims();
    let device = x.device();
    let idx = |n_out: usize, n_in: usize| {
        let v: Vec<i64> = (0..n_out).map(|o| ((o * n_in) / n_out) as i64).collect();
        Tensor::<1, Int>::from_data(TensorData::new(v, [n_out]), &device)
    };
    x.select(2, idx(h, hi)).select(3, idx(w, wi))
}

/// Every second row and column, from the first (`max_pool2d(x, 1, stride=2)`).
fn subsample2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let device = x.device();
    let idx = |n: usize| {
        let v: Vec<i64> = (0..n.div_ceil(2)).map(|o| (2 * o) as i64).collect();
        Tensor::<1, Int>::from_data(TensorData::new(v, [n.div_ceil(2)]), &device)
    };
    x.select(2, idx(h)).select(3, idx(w))
}

/// The folded network as Burn layers on one device.
#[derive(Debug)]
pub struct InferenceFrcnn {
    stem: Conv2d,
    maxpool: MaxPool2d,
    stages: Vec<Vec<Block>>,
    lateral: Vec<Conv2d>,
    fpn: Vec<Conv2d>,
    rpn_conv: Conv2d,
    rpn_cls: Conv2d,
    rpn_reg: Conv2d,
    fcs: Vec<Linear>,
    fc_cls: Linear,
    fc_reg: Linear,
}

impl InferenceFrcnn {
    pub fn new(f: &Folded, device: &Device) -> Self {
        let convs = |v: &[crate::fold::FoldedLayer<Conv2d>]| -> Vec<Conv2d> { v.iter().map(|c| c.to_burn(device)).collect() };
        InferenceFrcnn {
            stem: f.stem.to_burn(device),
            maxpool: MaxPool2dConfig::new([3, 3]).with_strides([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(),
            stages: f.stages.iter().map(|s| s.iter().map(|b| Block::new(b, device)).collect()).collect(),
            lateral: convs(&f.lateral),
            fpn: convs(&f.fpn),
            rpn_conv: f.rpn_conv.to_burn(device),
            rpn_cls: f.rpn_cls.to_burn(device),
            rpn_reg: f.rpn_reg.to_burn(device),
            fcs: f.fcs.iter().map(|l| l.to_burn(device)).collect(),
            fc_cls: f.fc_cls.to_burn(device),
            fc_reg: f.fc_reg.to_burn(device),
        }
    }

    /// C2..C5 and P2..P6 of a normalised, padded batch [N, 3, H, W].
    pub fn features(&self, x: Tensor<4>) -> (Vec<Tensor<4>>, Vec<Tensor<4>>) {
        let mut x = self.maxpool.forward(relu(self.stem.forward(x)));
        let mut cs = Vec::with_capacity(4);
        for stage in &self.stages {
            for b in stage {
                x = b.forward(x);
            }
            cs.push(x.clone());
        }
        let mut lat: Vec<Tensor<4>> = self.lateral.iter().zip(cs.iter().cloned()).map(|(l, c)| l.forward(c)).collect();
        for i in (1..lat.len()).rev() {
            let [_, _, h, w] = lat[i - 1].dims();
            let up = upsample_nearest(lat[i].clone(), h, w);
            lat[i - 1] = lat[i - 1].clone() + up;
        }
        let mut ps: Vec<Tensor<4>> = self.fpn.iter().zip(lat).map(|(f, l)| f.forward(l)).collect();
        let p6 = subsample2(ps[ps.len() - 1].clone());
        ps.push(p6);
        (cs, ps)
    }

    /// Per level: objectness logits [N, A, H, W] and deltas [N, 4A, H, W].
    pub fn rpn(&self, feats: &[Tensor<4>]) -> Vec<(Tensor<4>, Tensor<4>)> {
        feats
            .iter()
            .map(|f| {
                let h = relu(self.rpn_conv.forward(f.clone()));
                (self.rpn_cls.forward(h.clone()), self.rpn_reg.forward(h))
            })
            .collect()
    }

    /// RoI features [N, C, 7, 7] -> (logits [N, classes + 1], deltas [N, 4 classes]).
    pub fn bbox_head(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<2>) {
        let [n, c, h, w] = x.dims();
        let mut x: Tensor<2> = x.reshape([n, c * h * w]);
        for fc in &self.fcs {
            x = relu(fc.forward(x));
        }
        (self.fc_cls.forward(x.clone()), self.fc_reg.forward(x))
    }
}
