//! The score model's part for the boxes Detection Recovery adds: one logistic regression per
//! class, on the same target as the LiDAR boxes' ([`crate::score_model::target`]), so that a
//! recovered box and a fused LiDAR box are ranked on one scale (the rule-based recovered score,
//! `s_RGB * IoU_left * IoU_right`, is on another one than the model's probabilities).
//!
//! Evidence per recovered box ([`RecoveredEvidence`]): the two views' fused 2D score and whether
//! their classes agree, the IoUs of the box's projections with the two 2D boxes (the
//! verification's), the points in the frustum, the points inside the localized box (how well the
//! localizer's box explains the frustum), the left 2D box's height and the distance. The first
//! term (the fused 2D score) has a coefficient >= 0, as the LiDAR score's does for LiDAR boxes.

use crate::score_model::{fit_per_class, ClassModel, FitOptions, ModelError};
use geometry::Class;

/// The features, in order.
pub const RECOVERED_FEATURES: [&str; 8] =
    ["rgb_log_score", "views_agree", "iou_left", "iou_right", "log1p_frustum_points", "log1p_box_points", "log_height", "distance"];

/// Leading features whose coefficients are >= 0.
pub const RECOVERED_MONOTONE: usize = 1;

/// What Detection Recovery knows of one recovered box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecoveredEvidence {
    /// The recovered label.
    pub class: Class,
    /// The two views' fused score (`s_l * s_r / prior` when they agree, else the larger).
    pub rgb_score: f64,
    pub views_agree: bool,
    pub iou_left: f64,
    pub iou_right: f64,
    /// Points in the stereo frustum (more than `p_min`).
    pub frustum_points: u32,
    /// Points inside the localized box.
    pub box_points: u32,
    /// Height of the left 2D box, pixels.
    pub height_px: f64,
    /// BEV distance of the box from the sensor, metres.
    pub distance: f64,
}

impl RecoveredEvidence {
    pub fn features(&self) -> [f64; RECOVERED_FEATURES.len()] {
        let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
        [
            finite(self.rgb_score.max(1e-9).ln()),
            self.views_agree as u8 as f64,
            finite(self.iou_left),
            finite(self.iou_right),
            (self.frustum_points as f64).ln_1p(),
            (self.box_points as f64).ln_1p(),
            finite(self.height_px.max(1.0).ln()),
            finite(self.distance / 10.0),
        ]
    }
}

/// One row of the recovered boxes' fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecoveredSample {
    pub evidence: RecoveredEvidence,
    /// In [0, 1].
    pub target: f64,
}

/// Per class with enough rows (`opts.min_samples`, `opts.min_positive`), its model; classes with
/// fewer keep the rule-based score. No class may be fitted (then the list is empty).
pub fn fit_recovered(samples: &[RecoveredSample], opts: &FitOptions) -> Result<Vec<ClassModel>, ModelError> {
    let rows: Vec<(Class, f64, Vec<f64>)> = samples.iter().map(|s| (s.evidence.class, s.target, s.evidence.features().to_vec())).collect();
    fit_per_class(&rows, RECOVERED_FEATURES.len(), RECOVERED_MONOTONE, opts)
}
