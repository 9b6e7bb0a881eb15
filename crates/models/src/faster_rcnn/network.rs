//! The Burn modules: what a checkpoint loads into, not what runs (both executors run the folded
//! description built from them, [`super::folded::Folded`]). Parameter paths are mmdet's state_dict keys: `backbone.layer3.22.conv2.weight`
//! is `backbone.layer3[22].conv2`, a bottleneck's `downsample.0` / `.1` (conv, BN) is a
//! `Vec<Layer>` (empty when the block keeps its input), `neck.lateral_convs.0.conv` is a
//! `Vec<ConvModule>`. BatchNorm is folded with its running statistics (mmdet's `norm_eval`).

use super::config::FasterRcnnConfig;
use crate::layers::Layer;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::Device;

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

impl Fpn {
    fn new(cfg: &FasterRcnnConfig, device: &Device) -> Self {
        let c = cfg.fpn_channels;
        Fpn {
            lateral_convs: (0..4).map(|i| ConvModule { conv: conv(cfg.stage_channels(i), c, 1, 1, true, device) }).collect(),
            fpn_convs: (0..4).map(|_| ConvModule { conv: conv(c, c, 3, 1, true, device) }).collect(),
        }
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

}

/// `roi_head.bbox_head`: Shared2FCBBoxHead (two FC + ReLU; class logits with background last,
/// class-specific deltas).
#[derive(Module, Debug)]
pub struct BBoxHead {
    pub shared_fcs: Vec<Linear>,
    pub fc_cls: Linear,
    pub fc_reg: Linear,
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
}
