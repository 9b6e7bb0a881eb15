//! The Burn modules: what a checkpoint loads into, not what runs (the executors run the folded
//! description built from them, [`super::inference::Folded`]). Parameter paths mirror mmdet3d's
//! state_dict keys: `nn.Sequential` indices are a `Vec<Layer>` whose parameterless ReLUs keep the
//! numbering, and the enum's variant names are skipped when loading (`skip_enum_variants`), so
//! `backbone.blocks.0.1.weight` lands in `backbone.blocks[0][1]` (a BatchNorm, whose `gamma` the
//! PyTorch adapter finds as `weight`).

use super::config::PointPillarsConfig;
use crate::layers::Layer;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d, Relu};
use burn::tensor::{Device, Tensor};

/// `voxel_encoder.pfn_layers.i`: Linear (no bias) + BN1d + ReLU, then max over the points.
#[derive(Module, Debug)]
pub struct PfnLayer {
    pub linear: Linear,
    pub norm: BatchNorm,
}

/// `voxel_encoder`: mmdet3d's `PillarFeatureNet` (its input decoration is done on the host).
#[derive(Module, Debug)]
pub struct PillarFeatureNet {
    pub pfn_layers: Vec<PfnLayer>,
}

/// `backbone`: SECOND.
#[derive(Module, Debug)]
pub struct Second {
    pub blocks: Vec<Vec<Layer>>,
}

/// `neck`: SECONDFPN.
#[derive(Module, Debug)]
pub struct SecondFpn {
    pub deblocks: Vec<Vec<Layer>>,
}

/// `bbox_head`: Anchor3DHead's three 1x1 convs.
#[derive(Module, Debug)]
pub struct Anchor3DHead {
    pub conv_cls: Conv2d,
    pub conv_reg: Conv2d,
    pub conv_dir_cls: Conv2d,
}

/// The head's raw outputs, [1, A*K, H, W], [1, A*7, H, W], [1, A*2, H, W].
#[derive(Debug, Clone)]
pub struct HeadOutput {
    pub cls_score: Tensor<4>,
    pub bbox_pred: Tensor<4>,
    pub dir_cls_pred: Tensor<4>,
}

/// The whole network: `voxel_encoder`, (`middle_encoder` has no parameters), `backbone`, `neck`,
/// `bbox_head`.
#[derive(Module, Debug)]
pub struct PointPillarsNet {
    pub voxel_encoder: PillarFeatureNet,
    pub backbone: Second,
    pub neck: SecondFpn,
    pub bbox_head: Anchor3DHead,
}

/// Every intermediate of one forward, for parity checks.
#[derive(Debug, Clone)]
pub struct Intermediates {
    pub pfn_out: Tensor<2>,
    pub canvas: Tensor<4>,
    pub backbone_out: Vec<Tensor<4>>,
    pub neck_out: Tensor<4>,
    pub head: HeadOutput,
}

fn bn(c: usize, eps: f64, device: &Device) -> BatchNorm {
    // momentum is irrelevant at inference; mmdet3d's 0.01 for the record
    BatchNormConfig::new(c).with_epsilon(eps).with_momentum(0.01).init(device)
}

impl PointPillarsNet {
    /// A randomly initialised network of the configured shape (weights are loaded over it).
    pub fn init(cfg: &PointPillarsConfig, device: &Device) -> Self {
        let eps = cfg.norm_eps;
        let mut pfn_layers = Vec::new();
        let mut cin = cfg.pfn_in_channels();
        let n = cfg.feat_channels.len();
        for (i, &c) in cfg.feat_channels.iter().enumerate() {
            // mmdet3d's PFNLayer halves the width of non-last layers (they concat the max)
            let out = if i + 1 < n { c / 2 } else { c };
            pfn_layers.push(PfnLayer {
                linear: LinearConfig::new(cin, out).with_bias(false).init(device),
                norm: bn(out, eps, device),
            });
            cin = c;
        }

        let mut blocks = Vec::new();
        let mut cin = cfg.pillar_channels();
        for i in 0..cfg.layer_nums.len() {
            let c = cfg.out_channels[i];
            let s = cfg.layer_strides[i];
            let conv = |ci: usize, stride: usize| {
                Layer::Conv(
                    Conv2dConfig::new([ci, c], [3, 3])
                        .with_stride([stride, stride])
                        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                        .with_bias(false)
                        .init(device),
                )
            };
            let mut block = vec![conv(cin, s), Layer::Norm(bn(c, eps, device)), Layer::Relu(Relu::new())];
            for _ in 0..cfg.layer_nums[i] {
                block.push(conv(c, 1));
                block.push(Layer::Norm(bn(c, eps, device)));
                block.push(Layer::Relu(Relu::new()));
            }
            blocks.push(block);
            cin = c;
        }

        let mut deblocks = Vec::new();
        for i in 0..cfg.upsample_strides.len() {
            let u = cfg.upsample_strides[i];
            let (ci, co) = (cfg.out_channels[i], cfg.neck_out_channels[i]);
            deblocks.push(vec![
                Layer::Deconv(ConvTranspose2dConfig::new([ci, co], [u, u]).with_stride([u, u]).with_bias(false).init(device)),
                Layer::Norm(bn(co, eps, device)),
                Layer::Relu(Relu::new()),
            ]);
        }

        let feat: usize = cfg.neck_out_channels.iter().sum();
        let a = cfg.anchors_per_cell();
        let head_conv = |co: usize| Conv2dConfig::new([feat, co], [1, 1]).init(device);
        PointPillarsNet {
            voxel_encoder: PillarFeatureNet { pfn_layers },
            backbone: Second { blocks },
            neck: SecondFpn { deblocks },
            bbox_head: Anchor3DHead {
                conv_cls: head_conv(a * cfg.num_classes),
                conv_reg: head_conv(a * 7),
                conv_dir_cls: head_conv(a * 2),
            },
        }
    }
}
