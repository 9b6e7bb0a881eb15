//! The Burn modules. Parameter paths mirror mmdet3d's state_dict keys: `nn.Sequential` indices
//! are a `Vec<Layer>` whose parameterless ReLUs keep the numbering, and the enum's variant names
//! are skipped when loading (`skip_enum_variants`), so `backbone.blocks.0.1.weight` lands in
//! `backbone.blocks[0][1]` (a BatchNorm, whose `gamma` the PyTorch adapter finds as `weight`).

use super::config::PointPillarsConfig;
use crate::layers::{sequential, Layer};
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d, Relu};
use burn::tensor::activation::relu;
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor};

/// `voxel_encoder.pfn_layers.i`: Linear (no bias) + BN1d + ReLU, then max over the points.
#[derive(Module, Debug)]
pub struct PfnLayer {
    pub linear: Linear,
    pub norm: BatchNorm,
}

impl PfnLayer {
    /// [V, M, Cin] -> [V, M, Cout] point features (before the max).
    pub fn pointwise(&self, x: Tensor<3>) -> Tensor<3> {
        let x = self.linear.forward(x); // [V, M, C]
        let x = self.norm.forward(x.swap_dims(1, 2)); // BN over C: [V, C, M]
        relu(x).swap_dims(1, 2)
    }
}

/// `voxel_encoder`: mmdet3d's `PillarFeatureNet` (its input decoration is done on the host).
#[derive(Module, Debug)]
pub struct PillarFeatureNet {
    pub pfn_layers: Vec<PfnLayer>,
}

impl PillarFeatureNet {
    /// [V, M, 10] decorated, zero-padded points -> [V, C] pillar features.
    pub fn forward(&self, mut x: Tensor<3>) -> Tensor<2> {
        let n = self.pfn_layers.len();
        for (i, layer) in self.pfn_layers.iter().enumerate() {
            let p = layer.pointwise(x);
            let [v, m, c] = p.dims();
            let max = p.clone().max_dim(1); // [V, 1, C]
            if i + 1 == n {
                return max.reshape([v, c]);
            }
            // not last: concat the point features with the repeated max (mmdet3d PFNLayer)
            x = Tensor::cat(vec![p, max.repeat_dim(1, m)], 2);
        }
        unreachable!("PillarFeatureNet without layers")
    }
}

/// `backbone`: SECOND.
#[derive(Module, Debug)]
pub struct Second {
    pub blocks: Vec<Vec<Layer>>,
}

impl Second {
    pub fn forward(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut outs = Vec::with_capacity(self.blocks.len());
        let mut x = x;
        for b in &self.blocks {
            x = sequential(b, x);
            outs.push(x.clone());
        }
        outs
    }
}

/// `neck`: SECONDFPN.
#[derive(Module, Debug)]
pub struct SecondFpn {
    pub deblocks: Vec<Vec<Layer>>,
}

impl SecondFpn {
    pub fn forward(&self, xs: Vec<Tensor<4>>) -> Tensor<4> {
        let ups: Vec<Tensor<4>> = self.deblocks.iter().zip(xs).map(|(d, x)| sequential(d, x)).collect();
        Tensor::cat(ups, 1)
    }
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

impl Anchor3DHead {
    pub fn forward(&self, x: Tensor<4>) -> HeadOutput {
        HeadOutput {
            cls_score: self.conv_cls.forward(x.clone()),
            bbox_pred: self.conv_reg.forward(x.clone()),
            dir_cls_pred: self.conv_dir_cls.forward(x),
        }
    }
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

    /// `middle_encoder` (PointPillarsScatter): pillar features [V, C] to the canvas [1, C, ny, nx]
    /// at flat index y * nx + x.
    pub fn scatter(pfn_out: Tensor<2>, flat_index: Tensor<1, Int>, nx: usize, ny: usize) -> Tensor<4> {
        let [_, c] = pfn_out.dims();
        let device = pfn_out.device();
        let canvas = Tensor::<2>::zeros([ny * nx, c], &device);
        let canvas = canvas.select_assign(0, flat_index, pfn_out, IndexingUpdateOp::Add);
        canvas.swap_dims(0, 1).reshape([1, c, ny, nx])
    }

    /// The modules' own forward pass (BatchNorm as such), from decorated pillars to the head
    /// outputs, keeping every stage: the reference the folded engines are tested against.
    pub fn forward_all(&self, pillars: Tensor<3>, flat_index: Tensor<1, Int>, nx: usize, ny: usize) -> Intermediates {
        let pfn_out = self.voxel_encoder.forward(pillars);
        let canvas = Self::scatter(pfn_out.clone(), flat_index, nx, ny);
        let backbone_out = self.backbone.forward(canvas.clone());
        let neck_out = self.neck.forward(backbone_out.clone());
        let head = self.bbox_head.forward(neck_out.clone());
        Intermediates { pfn_out, canvas, backbone_out, neck_out, head }
    }
}
