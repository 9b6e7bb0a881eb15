//! Faster R-CNN described once, from the loaded modules: every conv with its BatchNorm folded in
//! (computed in f64 on the host, [`crate::fold`]), the plain convs and linear layers as they are.
//! Both executors run this description: Burn ([`super::inference`], wgpu or flex) and the CPU
//! engine ([`super::host`]).

use super::network::{Bottleneck, FasterRcnnNet};
use crate::fold::{fold_conv, plain_conv, FoldedLayer, FoldedLinear};
use crate::layers::Layer;
use crate::Error;
use burn::nn::conv::Conv2d;

/// A ResNet bottleneck: 1x1, 3x3 (the block's stride), 1x1, each BatchNorm folded; the last
/// adds the identity (or the folded 1x1 downsample) before its ReLU.
#[derive(Debug, Clone)]
pub struct FoldedBottleneck {
    pub conv1: FoldedLayer<Conv2d>,
    pub conv2: FoldedLayer<Conv2d>,
    pub conv3: FoldedLayer<Conv2d>,
    pub down: Option<FoldedLayer<Conv2d>>,
}

impl FoldedBottleneck {
    fn new(b: &Bottleneck, at: &str) -> Result<Self, Error> {
        let down = match b.downsample.as_slice() {
            [] => None,
            [Layer::Conv(c), Layer::Norm(n)] => Some(fold_conv(c, n)?),
            _ => return Err(Error::Config(format!("{at}: a bottleneck's downsample is not (conv, BatchNorm)"))),
        };
        Ok(FoldedBottleneck { conv1: fold_conv(&b.conv1, &b.bn1)?, conv2: fold_conv(&b.conv2, &b.bn2)?, conv3: fold_conv(&b.conv3, &b.bn3)?, down })
    }
}

/// Every layer of the network, in the order it runs.
#[derive(Debug, Clone)]
pub struct Folded {
    /// 7x7 stride-2 conv + BatchNorm, ReLU (a 3x3 stride-2 max-pool follows).
    pub stem: FoldedLayer<Conv2d>,
    /// ResNet's four stages (C2..C5).
    pub stages: Vec<Vec<FoldedBottleneck>>,
    /// The FPN: 1x1 laterals, nearest top-down sums, 3x3 outputs (P2..P5; P6 subsamples P5).
    pub lateral: Vec<FoldedLayer<Conv2d>>,
    pub fpn: Vec<FoldedLayer<Conv2d>>,
    /// The RPN: a shared 3x3 conv + ReLU, then the objectness and delta 1x1 convs.
    pub rpn_conv: FoldedLayer<Conv2d>,
    pub rpn_cls: FoldedLayer<Conv2d>,
    pub rpn_reg: FoldedLayer<Conv2d>,
    /// The RoI head: two shared FC + ReLU, then the class and box layers.
    pub fcs: Vec<FoldedLinear>,
    pub fc_cls: FoldedLinear,
    pub fc_reg: FoldedLinear,
}

impl Folded {
    pub fn new(net: &FasterRcnnNet) -> Result<Self, Error> {
        let bb = &net.backbone;
        let mut stages = Vec::with_capacity(4);
        for (si, stage) in [&bb.layer1, &bb.layer2, &bb.layer3, &bb.layer4].into_iter().enumerate() {
            let blocks = stage.iter().enumerate().map(|(bi, b)| FoldedBottleneck::new(b, &format!("backbone.layer{}.{bi}", si + 1)));
            stages.push(blocks.collect::<Result<Vec<_>, _>>()?);
        }
        let head = &net.roi_head.bbox_head;
        Ok(Folded {
            stem: fold_conv(&bb.conv1, &bb.bn1)?,
            stages,
            lateral: net.neck.lateral_convs.iter().map(|c| plain_conv(&c.conv)).collect::<Result<_, _>>()?,
            fpn: net.neck.fpn_convs.iter().map(|c| plain_conv(&c.conv)).collect::<Result<_, _>>()?,
            rpn_conv: plain_conv(&net.rpn_head.rpn_conv)?,
            rpn_cls: plain_conv(&net.rpn_head.rpn_cls)?,
            rpn_reg: plain_conv(&net.rpn_head.rpn_reg)?,
            fcs: head.shared_fcs.iter().map(FoldedLinear::plain).collect::<Result<_, _>>()?,
            fc_cls: FoldedLinear::plain(&head.fc_cls)?,
            fc_reg: FoldedLinear::plain(&head.fc_reg)?,
        })
    }
}
