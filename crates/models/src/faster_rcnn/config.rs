//! Every number of a Faster R-CNN ResNet-FPN model (mmdet's `faster-rcnn_r101_fpn` layout), so the
//! release's model, mmdet's stock 3-anchor one and the tiny fixture model are the same code.
//!
//! The JSON form is what `tools/mmdet_reference/make_faster_rcnn_fixtures.py` writes
//! (`tiny_config.json`): mmdet's own key names, absent keys taking the release's values.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// An NMS setting of mmdet's test config (`dict(type='nms', iou_threshold=0.7)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NmsConfig {
    /// `nms` (greedy, suppress at IoU > threshold) or `soft_nms` (mmcv's linear soft-NMS).
    #[serde(rename = "type")]
    pub kind: String,
    pub iou_threshold: f32,
    /// soft-NMS only (mmcv's defaults).
    #[serde(default = "default_sigma")]
    pub sigma: f32,
    #[serde(default = "default_min_score")]
    pub min_score: f32,
    /// soft-NMS only: `linear` (the release's), `gaussian` or `naive`.
    #[serde(default = "default_method")]
    pub method: String,
}

fn default_sigma() -> f32 {
    0.5
}
fn default_min_score() -> f32 {
    1e-3
}
fn default_method() -> String {
    "linear".into()
}

impl NmsConfig {
    fn new(kind: &str, iou_threshold: f32) -> Self {
        NmsConfig { kind: kind.into(), iou_threshold, sigma: 0.5, min_score: 1e-3, method: "linear".into() }
    }
}

/// `test_cfg.rpn`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RpnTestConfig {
    /// Top scores kept per level before decoding.
    pub nms_pre: usize,
    /// Proposals kept after the NMS over all levels.
    pub max_per_img: usize,
    pub nms: NmsConfig,
    /// Boxes with a side not above this are dropped (0: empty boxes only; negative: none).
    pub min_bbox_size: f32,
}

/// `test_cfg.rcnn`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RcnnTestConfig {
    /// Class scores kept above this (strict `>`).
    pub score_thr: f32,
    pub nms: NmsConfig,
    /// Detections kept after the suppression.
    pub max_per_img: usize,
}

/// Configuration of a Faster R-CNN network, its pre-processing and its test-time post-processing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FasterRcnnConfig {
    /// ResNet depth: 50 or 101 (bottleneck counts 3-4-6-3 or 3-4-23-3).
    pub depth: usize,
    /// ResNet `base_channels` (64): stem width, and stage i's bottleneck width is base * 2^i.
    pub base_channels: usize,
    /// FPN output width (256); the RPN and the RoI head take it.
    pub fpn_channels: usize,
    /// Shared2FC width (1024).
    pub fc_channels: usize,
    /// Object classes (background is one more, LAST, as mmdet's).
    pub num_classes: usize,
    /// The KITTI name of each of the model's labels, in its order (the release's: Car,
    /// Pedestrian, Cyclist, its `img_label_mapping` [2, 0, 1] to hlcf's class indices).
    pub classes: Vec<String>,
    /// Anchor aspect ratios h/w; anchors per location = ratios x scales.
    pub anchor_ratios: Vec<f32>,
    /// Anchor scales (in units of the level's stride).
    pub anchor_scales: Vec<f32>,
    /// Stride of P2..P6.
    pub anchor_strides: Vec<usize>,
    /// mmdet `Resize(scale=(long, short), keep_ratio=True)`.
    pub resize_scale: [usize; 2],
    pub rpn: RpnTestConfig,
    pub rcnn: RcnnTestConfig,
    /// Written by the fixture generator (seed, frame); not used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub generator: Option<serde_json::Value>,
}

impl Default for FasterRcnnConfig {
    fn default() -> Self {
        Self::release()
    }
}

/// `DetDataPreprocessor` of the release (RGB order, after the BGR -> RGB swap).
pub const PIXEL_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
pub const PIXEL_STD: [f32; 3] = [58.395, 57.12, 57.375];
/// The padded input's sides are multiples of this.
pub const PAD_DIVISOR: usize = 32;
/// RoIAlign output side (7x7) and mmdet's `finest_scale` of the level mapping.
pub const ROI_SIZE: usize = 7;
pub const FINEST_SCALE: f32 = 56.0;
/// DeltaXYWHBBoxCoder target stds: RPN and RoI head.
pub const RPN_STDS: [f32; 4] = [1.0, 1.0, 1.0, 1.0];
pub const RCNN_STDS: [f32; 4] = [0.1, 0.1, 0.2, 0.2];
/// The coder's `wh_ratio_clip` (16 / 1000): |dw|, |dh| at most |log(16/1000)|.
pub const WH_RATIO_CLIP: f64 = 16.0 / 1000.0;

/// Bounds on what a config (an untrusted file) may ask for: every map and weight is allocated
/// from these numbers. The release's model: base 64, FPN 256, FC 1024, 3 classes, 4 anchors,
/// (1333, 800), 1000 proposals, 100 detections.
const MAX_BASE_CHANNELS: usize = 256;
const MAX_FPN_CHANNELS: usize = 1024;
const MAX_FC_CHANNELS: usize = 4096;
const MAX_CLASSES: usize = 1000;
const MAX_ANCHORS: usize = 64;
const MAX_RESIZE_SIDE: usize = 4096;
const MAX_BOXES: usize = 100_000;

impl FasterRcnnConfig {
    /// The HybridLateCascadeFusion release (`src/model_configs/faster_rcnn.py`): ResNet-101-FPN,
    /// 4 anchors per location (ratios 0.5, 1, 2, 3, scale 4), 3 classes, soft-NMS 0.7.
    pub fn release() -> Self {
        FasterRcnnConfig {
            depth: 101,
            base_channels: 64,
            fpn_channels: 256,
            fc_channels: 1024,
            num_classes: 3,
            classes: vec!["Car".into(), "Pedestrian".into(), "Cyclist".into()],
            anchor_ratios: vec![0.5, 1.0, 2.0, 3.0],
            anchor_scales: vec![4.0],
            anchor_strides: vec![4, 8, 16, 32, 64],
            resize_scale: [1333, 800],
            rpn: RpnTestConfig { nms_pre: 1000, max_per_img: 1000, nms: NmsConfig::new("nms", 0.7), min_bbox_size: 0.0 },
            rcnn: RcnnTestConfig { score_thr: 0.05, nms: NmsConfig::new("soft_nms", 0.7), max_per_img: 100 },
            generator: None,
        }
    }

    /// mmdet's stock Faster R-CNN R101-FPN with 3 classes: 3 anchors per location (ratios 0.5, 1,
    /// 2, scale 8), plain NMS 0.5 in the RoI head.
    pub fn stock_3class() -> Self {
        let mut c = Self::release();
        c.anchor_ratios = vec![0.5, 1.0, 2.0];
        c.anchor_scales = vec![8.0];
        c.rcnn.nms = NmsConfig::new("nms", 0.5);
        c
    }

    pub fn from_json_file(path: &Path) -> Result<Self, crate::Error> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::Error::io(path, e))?;
        let c: Self = serde_json::from_str(&text)
            .map_err(|e| crate::Error::Config(format!("{}: {e}", path.display())))?;
        c.validate().map_err(|e| crate::Error::Config(format!("{}: {e}", path.display())))?;
        Ok(c)
    }

    /// Anchors per feature-map location.
    pub fn num_anchors(&self) -> usize {
        self.anchor_ratios.len() * self.anchor_scales.len()
    }

    /// Bottlenecks per ResNet stage.
    pub fn stage_blocks(&self) -> Result<[usize; 4], String> {
        match self.depth {
            50 => Ok([3, 4, 6, 3]),
            101 => Ok([3, 4, 23, 3]),
            152 => Ok([3, 8, 36, 3]),
            d => Err(format!("ResNet depth {d} is not one of 50, 101, 152")),
        }
    }

    /// Output width of ResNet stage `i` (bottleneck expansion 4).
    pub fn stage_channels(&self, i: usize) -> usize {
        self.base_channels * (1 << i) * 4
    }

    pub fn validate(&self) -> Result<(), String> {
        self.stage_blocks()?;
        let pos = [
            ("base_channels", self.base_channels),
            ("fpn_channels", self.fpn_channels),
            ("fc_channels", self.fc_channels),
            ("num_classes", self.num_classes),
            ("rpn.nms_pre", self.rpn.nms_pre),
            ("rpn.max_per_img", self.rpn.max_per_img),
            ("rcnn.max_per_img", self.rcnn.max_per_img),
        ];
        for (k, v) in pos {
            if v == 0 {
                return Err(format!("{k} must be positive"));
            }
        }
        let bounds = [
            ("base_channels", self.base_channels, MAX_BASE_CHANNELS),
            ("fpn_channels", self.fpn_channels, MAX_FPN_CHANNELS),
            ("fc_channels", self.fc_channels, MAX_FC_CHANNELS),
            ("num_classes", self.num_classes, MAX_CLASSES),
            ("anchors per location", self.num_anchors(), MAX_ANCHORS),
            ("resize_scale", self.resize_scale[0].max(self.resize_scale[1]), MAX_RESIZE_SIDE),
            ("rpn.nms_pre", self.rpn.nms_pre, MAX_BOXES),
            ("rpn.max_per_img", self.rpn.max_per_img, MAX_BOXES),
            ("rcnn.max_per_img", self.rcnn.max_per_img, MAX_BOXES),
        ];
        for (k, v, max) in bounds {
            if v > max {
                return Err(format!("{k} is {v}: at most {max} is accepted"));
            }
        }
        if self.anchor_strides.iter().any(|&s| s == 0 || s > 1024) {
            return Err(format!("anchor_strides {:?}: each in 1..=1024", self.anchor_strides));
        }
        let finite = |v: f32| v.is_finite();
        if !self.anchor_ratios.iter().chain(&self.anchor_scales).all(|&v| finite(v) && v > 0.0) {
            return Err(format!("anchor_ratios {:?} and anchor_scales {:?} must be positive", self.anchor_ratios, self.anchor_scales));
        }
        for (what, n) in [("rpn.nms", &self.rpn.nms), ("rcnn.nms", &self.rcnn.nms)] {
            if !(finite(n.iou_threshold) && finite(n.sigma) && n.sigma > 0.0 && finite(n.min_score)) {
                return Err(format!("{what}: iou_threshold, sigma (> 0) and min_score must be finite numbers"));
            }
        }
        if !finite(self.rcnn.score_thr) || !finite(self.rpn.min_bbox_size) {
            return Err("rcnn.score_thr and rpn.min_bbox_size must be finite".into());
        }
        if self.classes.len() != self.num_classes {
            return Err(format!("classes names {} labels, num_classes is {}", self.classes.len(), self.num_classes));
        }
        if self.num_anchors() == 0 {
            return Err("no anchors: anchor_ratios and anchor_scales must not be empty".into());
        }
        if self.anchor_strides.len() != 5 {
            return Err(format!("anchor_strides: {} levels, the FPN has 5 (P2-P6)", self.anchor_strides.len()));
        }
        if self.resize_scale.iter().any(|&s| s == 0) {
            return Err("resize_scale must be positive".into());
        }
        for (what, n) in [("rpn.nms", &self.rpn.nms), ("rcnn.nms", &self.rcnn.nms)] {
            if n.kind != "nms" && n.kind != "soft_nms" {
                return Err(format!("{what}.type {:?}: expected nms or soft_nms", n.kind));
            }
            if !["linear", "gaussian", "naive"].contains(&n.method.as_str()) {
                return Err(format!("{what}.method {:?}: expected linear, gaussian or naive", n.method));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_layouts_are_valid_and_oversized_ones_are_refused() {
        FasterRcnnConfig::release().validate().unwrap();
        FasterRcnnConfig::stock_3class().validate().unwrap();
        let mut c = FasterRcnnConfig::release();
        c.base_channels = 1 << 20;
        assert!(c.validate().unwrap_err().contains("base_channels"));
        let mut c = FasterRcnnConfig::release();
        c.resize_scale = [100_000, 800];
        assert!(c.validate().unwrap_err().contains("resize_scale"));
        let mut c = FasterRcnnConfig::release();
        c.anchor_ratios = vec![f32::NAN];
        assert!(c.validate().unwrap_err().contains("anchor_ratios"));
        let mut c = FasterRcnnConfig::release();
        c.classes.pop();
        assert!(c.validate().unwrap_err().contains("classes"));
        let bad: Result<FasterRcnnConfig, _> = serde_json::from_str(r#"{"depth": 101, "base_channel": 8}"#);
        assert!(bad.is_err(), "unknown keys are refused");
    }
}
