//! The Burn modules. Parameter paths are mmdet's state_dict keys: `backbone.layer3.22.conv2.weight`
//! is `backbone.layer3[22].conv2`, a bottleneck's `downsample.0` / `.1` (conv, BN) is a
//! `Vec<Layer>` (empty when the block keeps its input), `neck.lateral_convs.0.conv` is a
//! `Vec<ConvModule>`. BatchNorm runs on its running statistics (mmdet's `norm_eval`).

use super::config::FasterRcnnConfig;
use crate::layers::Layer;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};

fn conv(cin: usize, cout: usize, k: usize, stride: usize, bias: bool, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .with_bias(bias)
        .init(device)
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c).with_epsilon(1e-5).init(device)
}

/// ResNet's `Bottleneck`, pytorch style (the stride is on the 3x3 conv).
#[derive(Module, Debug)]
pub struct Bottleneck {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub conv3: Conv2d,
    pub bn3: BatchNorm,
    /// 1x1 conv (with the block's stride) + BN, or empty (identity).
    pub downsample: Vec<Layer>,
}

impl Bottleneck {
    fn new(cin: usize, planes: usize, stride: usize, device: &Device) -> Self {
        let cout = planes * 4;
        let downsample = if stride != 1 || cin != cout {
            vec![Layer::Conv(conv(cin, cout, 1, stride, false, device)), Layer::Norm(bn(cout, device))]
        } else {
            Vec::new()
        };
        Bottleneck {
            conv1: conv(cin, planes, 1, 1, false, device),
            bn1: bn(planes, device),
            conv2: conv(planes, planes, 3, stride, false, device),
            bn2: bn(planes, device),
            conv3: conv(planes, cout, 1, 1, false, device),
            bn3: bn(cout, device),
            downsample,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let out = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let out = relu(self.bn2.forward(self.conv2.forward(out)));
        let out = self.bn3.forward(self.conv3.forward(out));
        let identity = self.downsample.iter().fold(x, |t, l| l.forward(t));
        relu(out + identity)
    }
}

/// `backbone`: ResNet (stem 7x7 stride 2 + BN + ReLU + 3x3 max-pool stride 2, four stages).
#[derive(Module, Debug)]
pub struct ResNet {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub maxpool: MaxPool2d,
    pub layer1: Vec<Bottleneck>,
    pub layer2: Vec<Bottleneck>,
    pub layer3: Vec<Bottleneck>,
    pub layer4: Vec<Bottleneck>,
}

impl ResNet {
    fn new(cfg: &FasterRcnnConfig, device: &Device) -> Result<Self, String> {
        let blocks = cfg.stage_blocks()?;
        let stem = cfg.base_channels;
        let mut cin = stem;
        let mut stages: Vec<Vec<Bottleneck>> = Vec::new();
        for (i, &n) in blocks.iter().enumerate() {
            let planes = cfg.base_channels << i;
            let stride = if i == 0 { 1 } else { 2 };
            let stage: Vec<Bottleneck> = (0..n)
                .map(|b| {
                    let blk = Bottleneck::new(cin, planes, if b == 0 { stride } else { 1 }, device);
                    cin = planes * 4;
                    blk
                })
                .collect();
            stages.push(stage);
        }
        let mut it = stages.into_iter();
        Ok(ResNet {
            conv1: conv(3, stem, 7, 2, false, device),
            bn1: bn(stem, device),
            maxpool: MaxPool2dConfig::new([3, 3]).with_strides([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(),
            layer1: it.next().unwrap_or_default(),
            layer2: it.next().unwrap_or_default(),
            layer3: it.next().unwrap_or_default(),
            layer4: it.next().unwrap_or_default(),
        })
    }

    /// C2..C5 (strides 4, 8, 16, 32).
    pub fn forward(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut x = self.maxpool.forward(relu(self.bn1.forward(self.conv1.forward(x))));
        let mut outs = Vec::with_capacity(4);
        for stage in [&self.layer1, &self.layer2, &self.layer3, &self.layer4] {
            for b in stage.iter() {
                x = b.forward(x);
            }
            outs.push(x.clone());
        }
        outs
    }
}

/// mmcv's `ConvModule` without norm or activation: its conv sits under `.conv`.
#[derive(Module, Debug)]
pub struct ConvModule {
    pub conv: Conv2d,
}

/// `neck`: FPN, P2..P5 from C2..C5 (1x1 laterals, nearest top-down, 3x3 outputs), and P6 as P5
/// subsampled by 2 (`max_pool2d(kernel 1, stride 2)`: mmdet's `add_extra_convs=False`).
#[derive(Module, Debug)]
pub struct Fpn {
    pub lateral_convs: Vec<ConvModule>,
    pub fpn_convs: Vec<ConvModule>,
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

impl Fpn {
    fn new(cfg: &FasterRcnnConfig, device: &Device) -> Self {
        let c = cfg.fpn_channels;
        Fpn {
            lateral_convs: (0..4).map(|i| ConvModule { conv: conv(cfg.stage_channels(i), c, 1, 1, true, device) }).collect(),
            fpn_convs: (0..4).map(|_| ConvModule { conv: conv(c, c, 3, 1, true, device) }).collect(),
        }
    }

    /// P2..P6.
    pub fn forward(&self, cs: Vec<Tensor<4>>) -> Vec<Tensor<4>> {
        let mut lat: Vec<Tensor<4>> = self.lateral_convs.iter().zip(cs).map(|(l, c)| l.conv.forward(c)).collect();
        for i in (1..lat.len()).rev() {
            let [_, _, h, w] = lat[i - 1].dims();
            let up = upsample_nearest(lat[i].clone(), h, w);
            lat[i - 1] = lat[i - 1].clone() + up;
        }
        let mut outs: Vec<Tensor<4>> = self.fpn_convs.iter().zip(lat).map(|(f, l)| f.conv.forward(l)).collect();
        let p6 = subsample2(outs[outs.len() - 1].clone());
        outs.push(p6);
        outs
    }
}

/// `rpn_head`: a shared 3x3 conv + ReLU, then the objectness (sigmoid) and box-delta 1x1 convs.
#[derive(Module, Debug)]
pub struct RpnHead {
    pub rpn_conv: Conv2d,
    pub rpn_cls: Conv2d,
    pub rpn_reg: Conv2d,
}

impl RpnHead {
    fn new(cfg: &FasterRcnnConfig, device: &Device) -> Self {
        let c = cfg.fpn_channels;
        let a = cfg.num_anchors();
        RpnHead {
            rpn_conv: conv(c, c, 3, 1, true, device),
            rpn_cls: conv(c, a, 1, 1, true, device),
            rpn_reg: conv(c, a * 4, 1, 1, true, device),
        }
    }

    /// Per level: objectness logits [1, A, H, W] and deltas [1, 4A, H, W].
    pub fn forward(&self, feats: &[Tensor<4>]) -> Vec<(Tensor<4>, Tensor<4>)> {
        feats
            .iter()
            .map(|f| {
                let h = relu(self.rpn_conv.forward(f.clone()));
                (self.rpn_cls.forward(h.clone()), self.rpn_reg.forward(h))
            })
            .collect()
    }
}

/// `roi_head.bbox_head`: Shared2FCBBoxHead (two FC + ReLU; class logits with background last,
/// class-specific deltas).
#[derive(Module, Debug)]
pub struct BBoxHead {
    pub shared_fcs: Vec<Linear>,
    pub fc_cls: Linear,
    pub fc_reg: Linear,
}

impl BBoxHead {
    /// RoI features [N, C, 7, 7] -> (logits [N, classes + 1], deltas [N, 4 classes]).
    pub fn forward(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<2>) {
        let [n, c, h, w] = x.dims();
        let mut x: Tensor<2> = x.reshape([n, c * h * w]);
        for fc in &self.shared_fcs {
            x = relu(fc.forward(x));
        }
        (self.fc_cls.forward(x.clone()), self.fc_reg.forward(x))
    }
}

#[derive(Module, Debug)]
pub struct RoiHead {
    pub bbox_head: BBoxHead,
}

/// The whole network under mmdet's top-level names.
#[derive(Module, Debug)]
pub struct FasterRcnnNet {
    pub backbone: ResNet,
    pub neck: Fpn,
    pub rpn_head: RpnHead,
    pub roi_head: RoiHead,
}

impl FasterRcnnNet {
    pub fn init(cfg: &FasterRcnnConfig, device: &Device) -> Result<Self, String> {
        cfg.validate()?;
        let roi = super::config::ROI_SIZE;
        let f = cfg.fc_channels;
        Ok(FasterRcnnNet {
            backbone: ResNet::new(cfg, device)?,
            neck: Fpn::new(cfg, device),
            rpn_head: RpnHead::new(cfg, device),
            roi_head: RoiHead {
                bbox_head: BBoxHead {
                    shared_fcs: vec![
                        LinearConfig::new(cfg.fpn_channels * roi * roi, f).init(device),
                        LinearConfig::new(f, f).init(device),
                    ],
                    fc_cls: LinearConfig::new(f, cfg.num_classes + 1).init(device),
                    fc_reg: LinearConfig::new(f, cfg.num_classes * 4).init(device),
                },
            },
        })
    }

    /// P2..P6 of a normalised, padded image [1, 3, H, W].
    pub fn features(&self, x: Tensor<4>) -> (Vec<Tensor<4>>, Vec<Tensor<4>>) {
        let cs = self.backbone.forward(x);
        let ps = self.neck.forward(cs.clone());
        (cs, ps)
    }
}
