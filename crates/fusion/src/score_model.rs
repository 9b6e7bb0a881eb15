//! Fitted score fusion: a small logistic model, fitted on a labelled split, that replaces the
//! rule-based score of Semantic Fusion for the LiDAR boxes the pipeline outputs (matching,
//! recovery and labels stay as they are), and, where the fit saw recovered boxes, the rule-based
//! score of Detection Recovery's boxes on the same scale ([`crate::recovered_model`]). The
//! settings it was fitted under that `fuse-fit` chose by cross-validation (score transform, floor,
//! label policy) are recorded with it ([`crate::selection`]) and applied by
//! [`ScoreModel::apply_settings`].
//!
//! Evidence per LiDAR box ([`BoxEvidence`], what the pipeline already has): its calibrated score,
//! per view whether it is in view and the matched 2D box's class, calibrated score and IoU (or
//! none), the projected height in pixels, the BEV distance and, where the model uses them, the
//! LiDAR points inside the box. [`FEATURES`] turns that into a fixed, named feature vector.
//!
//! The model is one L2-regularised logistic regression per LiDAR class, fitted by Newton's method.
//! It is monotone in the LiDAR score: the three LiDAR-score terms ([`MONOTONE`]) have
//! coefficients constrained to >= 0 and every other term is independent of the LiDAR score, so at
//! fixed 2D evidence a higher LiDAR score never gets a lower fused score; the 2D evidence can
//! only re-rank.
//!
//! Hand-rolled rather than a crate: the fit needs sign constraints on a few coefficients (linfa's
//! and smartcore's logistic regressions have none), the problem is tiny (about 20 features, tens
//! of thousands of rows) and Newton with a Cholesky solve converges in a dozen iterations,
//! deterministically. The constraints are handled exactly: the unconstrained fit is kept when it
//! satisfies them; otherwise every subset of the constrained terms is fixed at 0 in turn and the
//! best feasible fit wins (a convex problem's optimum is the optimum of its own active set, so
//! that is the constrained optimum; 2^3 = 8 fits at most).
//!
//! Target ([`target`]): the mean over the three KITTI metrics (3D, BEV, 2D box) of "this box is a
//! true positive at the KITTI overlap" (Car 0.7, Pedestrian / Cyclist 0.5) against the ground
//! truth of its class; the fusion is scored on all three. Boxes on a neighbouring class (Van for
//! Car, Person_sitting for Pedestrian), which the evaluation ignores, are left out of the fit.
//!
//! File ([`ScoreModel::to_toml_string`], [`ScoreModel::from_file`]): TOML with a format name and
//! version, the feature names (a model for another feature set is refused), the fusion settings
//! the features depend on (checked against the fuse's configuration), the frames it was fitted on
//! (fusing them is refused by default: [`ScoreModel::fit_frames_in`]) and per class a bias and one
//! weight per feature, on the raw features.

use crate::config::{FusionConfig, ScoreMap, Unmatched};
use crate::recovered_model::{fit_recovered, RecoveredEvidence, RecoveredSample, RECOVERED_FEATURES, RECOVERED_MONOTONE};
use crate::selection::{show_thresholds, Selection, FLOOR_KEY, LABEL_KEY};
use geometry::{bev_iou, iou_2d, iou_3d, Box2d, Box3d, Class, Det3d};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const FORMAT: &str = "hlcf-score-model";
/// Version 2 adds the fit's cross-validated choice of settings ([`Selection`]); version 1 files
/// (no choice recorded) are still read.
pub const VERSION: u32 = 2;
const READABLE_VERSIONS: [u32; 2] = [1, 2];

/// The features, in order. `log1p_points` is present only in models fitted with points.
pub const FEATURES: [&str; 18] = [
    "lidar_score",
    "lidar_logit",
    "lidar_logit_x_matched",
    "left_in_view",
    "left_matched",
    "left_iou",
    "left_score",
    "left_class_agrees",
    "right_in_view",
    "right_matched",
    "right_iou",
    "right_score",
    "right_class_agrees",
    "unmatched_in_view",
    "unmatched_x_log_height",
    "log_height",
    "distance",
    "unmatched_x_distance",
];
pub const POINTS_FEATURE: &str = "log1p_points";

/// The LiDAR-score terms, whose coefficients are >= 0 (the first three features).
pub const MONOTONE: [&str; 3] = ["lidar_score", "lidar_logit", "lidar_logit_x_matched"];

/// The feature names of a model with or without the points feature.
pub fn feature_names(points: bool) -> Vec<String> {
    let mut v: Vec<String> = FEATURES.iter().map(|s| s.to_string()).collect();
    if points {
        v.push(POINTS_FEATURE.to_string());
    }
    v
}

/// One view's evidence for a LiDAR box.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ViewEvidence {
    /// The box's projection is in this image.
    pub in_view: bool,
    /// The 2D box matched to it: class, calibrated score, IoU with the projection.
    pub matched: Option<(Class, f64, f64)>,
}

/// What the pipeline knows of one LiDAR box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxEvidence {
    /// The LiDAR label.
    pub class: Class,
    /// Calibrated LiDAR score.
    pub score: f64,
    pub left: ViewEvidence,
    pub right: ViewEvidence,
    /// Height of the clamped projection in pixels (left image, else right; 0 when in neither).
    pub height_px: f64,
    /// BEV distance of the box from the sensor, metres.
    pub distance: f64,
    /// LiDAR points inside the box, where points were given.
    pub points: Option<u32>,
}

/// Logit of a score clamped to [1e-9, 1 - 1e-9]: wide enough to keep Point-GNN's `exp`-mapped
/// scores (up to 1 - 1e-8) apart.
fn logit(s: f64) -> f64 {
    let s = if s.is_finite() { s.clamp(1e-9, 1.0 - 1e-9) } else { 0.5 };
    (s / (1.0 - s)).ln()
}

impl BoxEvidence {
    /// Whether a 2D box is matched to it in some view.
    pub fn matched(&self) -> bool {
        self.left.matched.is_some() || self.right.matched.is_some()
    }

    /// The feature vector ([`feature_names`]`(points)`), written into `out`.
    pub fn features_into(&self, points: bool, out: &mut Vec<f64>) {
        let (f, n) = self.features(points);
        out.clear();
        out.extend_from_slice(&f[..n]);
    }

    /// The feature vector on the stack (no allocation on the fusion's path) and its length.
    pub fn features(&self, points: bool) -> ([f64; FEATURES.len() + 1], usize) {
        let m = self.matched() as u8 as f64;
        let un = (!self.matched() && (self.left.in_view || self.right.in_view)) as u8 as f64;
        let lg = logit(self.score);
        let s = if self.score.is_finite() { self.score.clamp(0.0, 1.0) } else { 0.0 };
        let view = |v: &ViewEvidence| match v.matched {
            Some((c, s2, iou)) => [v.in_view as u8 as f64, 1.0, iou, s2, (c == self.class) as u8 as f64],
            None => [v.in_view as u8 as f64, 0.0, 0.0, 0.0, 0.0],
        };
        let (l, r) = (view(&self.left), view(&self.right));
        let lh = self.height_px.max(1.0).ln();
        let d = self.distance / 10.0;
        let p = if points { (self.points.unwrap_or(0) as f64).ln_1p() } else { 0.0 };
        let f = [
            s, lg, lg * m, l[0], l[1], l[2], l[3], l[4], r[0], r[1], r[2], r[3], r[4], un, un * lh, lh, d, un * d, p,
        ];
        (f, FEATURES.len() + points as usize)
    }
}

/// A ground-truth object for [`target`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtObject {
    /// Its class; `None` for a neighbouring class the evaluation ignores.
    pub class: Option<Class>,
    /// For an ignored neighbour (Van, Person_sitting): the class it neighbours.
    pub neighbour_of: Option<Class>,
    pub box3d: Box3d,
    /// Its 2D box in the left image.
    pub bbox: Box2d,
}

impl GtObject {
    /// From a KITTI type string; `None` for types that play no part (DontCare, Truck, Misc, ...).
    pub fn from_kind(kind: &str, box3d: Box3d, bbox: Box2d) -> Option<GtObject> {
        let (class, neighbour_of) = match kind {
            "Van" => (None, Some(Class::Car)),
            "Person_sitting" => (None, Some(Class::Pedestrian)),
            k => (Some(Class::from_name(k)?), None),
        };
        Some(GtObject { class, neighbour_of, box3d, bbox })
    }
}

/// KITTI's overlap for a true positive.
pub fn min_overlap(c: Class) -> f64 {
    if c == Class::Car {
        0.7
    } else {
        0.5
    }
}

/// The fit's target for a detection (its 3D box and the 2D box the evaluation will see): the mean
/// of the 3D, BEV and 2D true-positive indicators against the ground truth of its class; `None`
/// (left out) for a box that is no true positive but lies on an ignored neighbouring object.
pub fn target(det: &Det3d, det_bbox: &Box2d, gt: &[GtObject]) -> Option<f64> {
    let thr = min_overlap(det.class);
    let (mut a, mut b, mut c) = (false, false, false);
    let mut on_neighbour = false;
    for g in gt {
        if g.class == Some(det.class) {
            a |= iou_3d(&det.bbox, &g.box3d) >= thr;
            b |= bev_iou(&det.bbox, &g.box3d) >= thr;
            c |= iou_2d(det_bbox, &g.bbox) >= thr;
        } else if g.neighbour_of == Some(det.class) {
            on_neighbour |= bev_iou(&det.bbox, &g.box3d) >= thr || iou_2d(det_bbox, &g.bbox) >= thr;
        }
    }
    let y = (a as u8 + b as u8 + c as u8) as f64 / 3.0;
    if y == 0.0 && on_neighbour {
        None
    } else {
        Some(y)
    }
}

/// One row of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub evidence: BoxEvidence,
    /// In [0, 1].
    pub target: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// L2 penalty on the standardised coefficients (not the bias).
    pub l2: f64,
    /// Use the points-inside-the-box feature.
    pub points: bool,
    /// A class gets a model only with at least this many samples and this much positive target
    /// mass; other classes keep the rule-based score.
    pub min_samples: usize,
    pub min_positive: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions { l2: 1.0, points: false, min_samples: 50, min_positive: 10.0 }
    }
}

/// The fusion settings the features depend on; a model is used only under the same ones.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelInputs {
    pub tau_b: f64,
    pub use_right: bool,
    pub unmatched: Unmatched,
    pub lidar_score_map: ScoreMap,
    pub lidar_exp_k: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_score_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_score_max: Option<f64>,
    pub rgb_score_map: ScoreMap,
    pub rgb_exp_k: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rgb_score_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rgb_score_max: Option<f64>,
    pub rgb_score_thresholds: [f64; 3],
}

impl ModelInputs {
    pub fn of(cfg: &FusionConfig) -> ModelInputs {
        ModelInputs {
            tau_b: cfg.matching.tau_b,
            use_right: cfg.matching.use_right,
            unmatched: cfg.matching.unmatched,
            lidar_score_map: cfg.lidar.score_map,
            lidar_exp_k: cfg.lidar.exp_k,
            lidar_score_min: cfg.lidar.score_min,
            lidar_score_max: cfg.lidar.score_max,
            rgb_score_map: cfg.rgb.score_map,
            rgb_exp_k: cfg.rgb.exp_k,
            rgb_score_min: cfg.rgb.score_min,
            rgb_score_max: cfg.rgb.score_max,
            rgb_score_thresholds: cfg.rgb.score_thresholds,
        }
    }
}

/// One class's logistic model on the raw features.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ClassModel {
    pub class: String,
    pub bias: f64,
    pub weights: Vec<f64>,
    /// What it was fitted on (for the record).
    pub samples: usize,
    pub positive: f64,
    pub mean_log_loss: f64,
}

/// A fitted score model (see the module documentation).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScoreModel {
    pub format: String,
    pub version: u32,
    pub target: String,
    pub features: Vec<String>,
    pub monotone: Vec<String>,
    pub inputs: ModelInputs,
    pub fit_frames: Vec<String>,
    pub classes: Vec<ClassModel>,
    /// The recovered boxes' features and per class their model (version 2; empty where the fit
    /// had no recovered boxes: they keep the rule-based score).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recovered_features: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recovered: Vec<ClassModel>,
    /// The settings the fit chose by cross-validation and its figures (version 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<Selection>,
    /// Per class index, the recovered boxes' model (not in the file).
    #[serde(skip)]
    by_class_recovered: [Option<usize>; 3],
    /// Per class index: the model, for scoring (not in the file).
    #[serde(skip)]
    by_class: [Option<usize>; 3],
    #[serde(skip)]
    points: bool,
}

/// An error of fitting, loading or checking a model; names the file where there is one.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelError(pub String);

impl std::fmt::Display for ModelError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ModelError {}

const TARGET: &str = "mean of the 3D, BEV and 2D true-positive indicators at the KITTI overlap";

impl ScoreModel {
    /// Fit on `samples`, drawn from the frames `fit_frames` under the configuration `cfg`.
    pub fn fit(samples: &[Sample], fit_frames: &[String], cfg: &FusionConfig, opts: &FitOptions) -> Result<ScoreModel, ModelError> {
        let names = feature_names(opts.points);
        let rows: Vec<(Class, f64, Vec<f64>)> = samples
            .iter()
            .map(|s| {
                let mut row = Vec::with_capacity(names.len());
                s.evidence.features_into(opts.points, &mut row);
                (s.evidence.class, s.target, row)
            })
            .collect();
        let classes = fit_per_class(&rows, names.len(), MONOTONE.len(), opts)?;
        if classes.is_empty() {
            return Err(ModelError(format!(
                "fit: no class has {} boxes and {} true positives to fit on",
                opts.min_samples, opts.min_positive
            )));
        }
        let mut fit_frames = fit_frames.to_vec();
        fit_frames.sort();
        fit_frames.dedup();
        let mut m = ScoreModel {
            format: FORMAT.to_string(),
            version: VERSION,
            target: TARGET.to_string(),
            features: names,
            monotone: MONOTONE.iter().map(|s| s.to_string()).collect(),
            inputs: ModelInputs::of(cfg),
            fit_frames,
            classes,
            recovered_features: Vec::new(),
            recovered: Vec::new(),
            selection: None,
            by_class_recovered: [None; 3],
            by_class: [None; 3],
            points: opts.points,
        };
        m.index().expect("a fitted model is valid");
        Ok(m)
    }

    /// Check the model and build the class index.
    fn index(&mut self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("not an {FORMAT} file (format = {:?})", self.format));
        }
        if !READABLE_VERSIONS.contains(&self.version) {
            return Err(format!("model version {} is not a version this hlcf reads ({READABLE_VERSIONS:?})", self.version));
        }
        if let Some(s) = &self.selection {
            s.check()?;
        }
        let points = self.features.last().is_some_and(|f| f == POINTS_FEATURE);
        let want = feature_names(points);
        if self.features != want {
            return Err(format!("its feature set {:?} is not the one this hlcf computes {:?}", self.features, want));
        }
        if self.monotone != MONOTONE {
            return Err(format!("monotone terms {:?}, expected {:?}", self.monotone, MONOTONE));
        }
        self.points = points;
        self.by_class_recovered = [None; 3];
        if !self.recovered.is_empty() && self.recovered_features != RECOVERED_FEATURES {
            return Err(format!("its recovered-box features {:?} are not the ones this hlcf computes {:?}", self.recovered_features, RECOVERED_FEATURES));
        }
        for (k, c) in self.recovered.iter().enumerate() {
            let class = Class::from_name(&c.class).ok_or_else(|| format!("recovered: unknown class {:?}", c.class))?;
            if self.by_class_recovered[class.index()].replace(k).is_some() {
                return Err(format!("recovered: class {} given twice", c.class));
            }
            if c.weights.len() != RECOVERED_FEATURES.len() || !c.bias.is_finite() || c.weights.iter().any(|w| !w.is_finite()) {
                return Err(format!("recovered {}: {} finite weights expected", c.class, RECOVERED_FEATURES.len()));
            }
            if c.weights[..RECOVERED_MONOTONE].iter().any(|&w| w < 0.0) {
                return Err(format!("recovered {}: the 2D-score weight must be >= 0 (monotone)", c.class));
            }
        }
        self.by_class = [None; 3];
        for (k, c) in self.classes.iter().enumerate() {
            let class = Class::from_name(&c.class).ok_or_else(|| format!("unknown class {:?}", c.class))?;
            if self.by_class[class.index()].replace(k).is_some() {
                return Err(format!("class {} given twice", c.class));
            }
            if c.weights.len() != self.features.len() {
                return Err(format!("{}: {} weights for {} features", c.class, c.weights.len(), self.features.len()));
            }
            if !c.bias.is_finite() || c.weights.iter().any(|w| !w.is_finite()) {
                return Err(format!("{}: weights must be finite", c.class));
            }
            if c.weights[..MONOTONE.len()].iter().any(|&w| w < 0.0) {
                return Err(format!("{}: the LiDAR-score weights must be >= 0 (monotone)", c.class));
            }
        }
        Ok(())
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("ScoreModel serialises to TOML")
    }

    /// Parse a model; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<ScoreModel, ModelError> {
        let err = |why: String| ModelError(format!("{origin}: {why}"));
        // Format and version first, so an old or foreign file says so rather than which field
        // it lacks.
        let table: toml::Table = toml::from_str(text).map_err(|e| err(format!("not TOML: {}", e.to_string().trim_end())))?;
        match table.get("format").and_then(|v| v.as_str()) {
            Some(FORMAT) => {}
            other => return Err(err(format!("not an {FORMAT} file (format = {other:?})"))),
        }
        match table.get("version").and_then(|v| v.as_integer()) {
            Some(v) if READABLE_VERSIONS.iter().any(|&r| r as i64 == v) => {}
            other => return Err(err(format!("model version {other:?} is not a version this hlcf reads ({READABLE_VERSIONS:?})"))),
        }
        let mut m: ScoreModel = toml::from_str(text).map_err(|e| err(e.to_string().trim_end().to_string()))?;
        m.index().map_err(err)?;
        Ok(m)
    }

    pub fn from_file(path: &Path) -> Result<ScoreModel, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError(format!("{}: cannot read: {e}", path.display())))?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Whether the model uses the points-inside-the-box feature.
    pub fn uses_points(&self) -> bool {
        self.points
    }

    /// Whether the model was fitted on a frame.
    pub fn was_fitted_on(&self, id: &str) -> bool {
        self.fit_frames.binary_search_by(|f| f.as_str().cmp(id)).is_ok()
    }

    /// The ids among `ids` that the model was fitted on.
    pub fn fit_frames_in<'a>(&self, ids: &'a [String]) -> Vec<&'a str> {
        ids.iter().map(|s| s.as_str()).filter(|id| self.was_fitted_on(id)).collect()
    }

    /// Refuse to score frames the model was fitted on (an evaluation on them would be optimistic).
    pub fn check_disjoint(&self, ids: &[String]) -> Result<(), ModelError> {
        let both = self.fit_frames_in(ids);
        if both.is_empty() {
            return Ok(());
        }
        Err(ModelError(format!(
            "{} of the {} frames to score were in the model's fit set (first: {}): the fit must not see the frames it is scored on",
            both.len(),
            ids.len(),
            both.iter().take(5).copied().collect::<Vec<_>>().join(", ")
        )))
    }

    /// Put the model's settings into `cfg`: its LiDAR score transform and, where the fit chose
    /// them ([`Selection`]), its LiDAR floor and label policy. A key in `explicit` (one the user
    /// gave) whose value differs from the model's is refused, naming both values; keys the user
    /// left to their defaults take the model's.
    pub fn apply_settings(&self, cfg: &mut FusionConfig, explicit: &[String]) -> Result<(), ModelError> {
        let i = &self.inputs;
        let mut want = cfg.clone();
        want.lidar.score_map = i.lidar_score_map;
        want.lidar.exp_k = i.lidar_exp_k;
        want.lidar.score_min = i.lidar_score_min;
        want.lidar.score_max = i.lidar_score_max;
        if let Some(s) = &self.selection {
            want.lidar.score_thresholds = s.score_thresholds;
            want.semantic.relabel = s.relabel;
        }
        let opt = |v: Option<f64>| v.map_or("unset".to_string(), |v| v.to_string());
        let map = |m: ScoreMap| toml::Value::try_from(m).map_or(format!("{m:?}"), |v| v.to_string());
        let mut keys = vec![("lidar.score_map", map(cfg.lidar.score_map), map(want.lidar.score_map))];
        if want.lidar.score_map == ScoreMap::Exp {
            keys.push(("lidar.exp_k", cfg.lidar.exp_k.to_string(), want.lidar.exp_k.to_string()));
        }
        if want.lidar.score_map == ScoreMap::MinMax {
            keys.push(("lidar.score_min", opt(cfg.lidar.score_min), opt(want.lidar.score_min)));
            keys.push(("lidar.score_max", opt(cfg.lidar.score_max), opt(want.lidar.score_max)));
        }
        keys.push((FLOOR_KEY, show_thresholds(&cfg.lidar.score_thresholds), show_thresholds(&want.lidar.score_thresholds)));
        keys.push((LABEL_KEY, cfg.semantic.relabel.to_string(), want.semantic.relabel.to_string()));
        let conflicts: Vec<String> = keys
            .iter()
            .filter(|(key, given, model)| given != model && explicit.iter().any(|k| k == key))
            .map(|(key, given, model)| format!("{key} = {given} was given, the model was fitted with {model}"))
            .collect();
        if !conflicts.is_empty() {
            return Err(ModelError(format!("the settings contradict the model's: {}", conflicts.join("; "))));
        }
        // exp_k means nothing to the other transforms: the user's value stays.
        if want.lidar.score_map != ScoreMap::Exp {
            want.lidar.exp_k = cfg.lidar.exp_k;
        }
        *cfg = want;
        Ok(())
    }

    /// The configuration keys whose values differ from the fit's (the features would mean
    /// something else); empty when the model may be used.
    pub fn config_mismatch(&self, cfg: &FusionConfig) -> Vec<String> {
        let (a, b) = (&self.inputs, &ModelInputs::of(cfg));
        let mut out = Vec::new();
        let mut cmp = |key: &str, x: String, y: String| {
            if x != y {
                out.push(format!("{key} = {y} (the model was fitted with {x})"));
            }
        };
        cmp("matching.tau_b", a.tau_b.to_string(), b.tau_b.to_string());
        cmp("matching.use_right", a.use_right.to_string(), b.use_right.to_string());
        cmp("matching.unmatched", format!("{:?}", a.unmatched), format!("{:?}", b.unmatched));
        cmp("lidar.score_map", format!("{:?}", a.lidar_score_map), format!("{:?}", b.lidar_score_map));
        if a.lidar_score_map == ScoreMap::Exp {
            cmp("lidar.exp_k", a.lidar_exp_k.to_string(), b.lidar_exp_k.to_string());
        }
        if a.lidar_score_map == ScoreMap::MinMax {
            cmp("lidar.score_min/max", format!("{:?}", (a.lidar_score_min, a.lidar_score_max)), format!("{:?}", (b.lidar_score_min, b.lidar_score_max)));
        }
        cmp("rgb.score_map", format!("{:?}", a.rgb_score_map), format!("{:?}", b.rgb_score_map));
        if a.rgb_score_map == ScoreMap::Exp {
            cmp("rgb.exp_k", a.rgb_exp_k.to_string(), b.rgb_exp_k.to_string());
        }
        if a.rgb_score_map == ScoreMap::MinMax {
            cmp("rgb.score_min/max", format!("{:?}", (a.rgb_score_min, a.rgb_score_max)), format!("{:?}", (b.rgb_score_min, b.rgb_score_max)));
        }
        cmp("rgb.score_thresholds", format!("{:?}", a.rgb_score_thresholds), format!("{:?}", b.rgb_score_thresholds));
        if let Some(s) = &self.selection {
            cmp(FLOOR_KEY, show_thresholds(&s.score_thresholds), show_thresholds(&cfg.lidar.score_thresholds));
            cmp(LABEL_KEY, s.relabel.to_string(), cfg.semantic.relabel.to_string());
        }
        if !cfg.modules.matching {
            out.push("modules.matching = false (the model scores matched evidence)".to_string());
        }
        out
    }

    /// Fit the recovered boxes' part on `samples` (replacing any); classes with too few rows keep
    /// the rule-based score.
    pub fn fit_recovered(&mut self, samples: &[RecoveredSample], opts: &FitOptions) -> Result<(), ModelError> {
        self.recovered = fit_recovered(samples, opts)?;
        self.recovered_features = if self.recovered.is_empty() { Vec::new() } else { RECOVERED_FEATURES.iter().map(|s| s.to_string()).collect() };
        self.index().map_err(ModelError)
    }

    /// Whether the model scores recovered boxes of some class.
    pub fn scores_recovered(&self) -> bool {
        !self.recovered.is_empty()
    }

    /// The model's score of a recovered box (on the LiDAR boxes' scale), or `None` without a
    /// model for its class (the rule-based score stays).
    pub fn score_recovered(&self, e: &RecoveredEvidence) -> Option<f64> {
        let c = &self.recovered[self.by_class_recovered[e.class.index()]?];
        let z = c.bias + e.features().iter().zip(&c.weights).map(|(x, w)| x * w).sum::<f64>();
        Some(1.0 / (1.0 + (-z).exp()))
    }

    /// The fused score of a box (a probability-like value in (0, 1)), or `None` when the model
    /// has no model for its class (the rule-based score stays).
    pub fn score(&self, e: &BoxEvidence) -> Option<f64> {
        let k = self.by_class[e.class.index()]?;
        let c = &self.classes[k];
        let (f, n) = e.features(self.points);
        let z = c.bias + f[..n].iter().zip(&c.weights).map(|(x, w)| x * w).sum::<f64>();
        Some(1.0 / (1.0 + (-z).exp()))
    }
}

/// One model per class of `rows` (class, target in [0, 1], features of length `d`) with at least
/// `opts.min_samples` rows and `opts.min_positive` target mass, the first `n_mono` coefficients
/// >= 0; classes with fewer get none.
pub(crate) fn fit_per_class(rows: &[(Class, f64, Vec<f64>)], d: usize, n_mono: usize, opts: &FitOptions) -> Result<Vec<ClassModel>, ModelError> {
    let mut classes = Vec::new();
    for class in Class::ALL {
        let mine: Vec<&(Class, f64, Vec<f64>)> = rows.iter().filter(|r| r.0 == class).collect();
        let positive: f64 = mine.iter().map(|r| r.1).sum();
        if mine.len() < opts.min_samples || positive < opts.min_positive {
            continue;
        }
        let mut x = Vec::with_capacity(mine.len() * d);
        let mut y = Vec::with_capacity(mine.len());
        for (_, t, row) in &mine {
            if !(0.0..=1.0).contains(t) {
                return Err(ModelError(format!("fit: target {t} outside [0, 1]")));
            }
            if row.len() != d || row.iter().any(|v| !v.is_finite()) {
                return Err(ModelError(format!("fit: a {class} box has non-finite features {row:?}")));
            }
            x.extend_from_slice(row);
            y.push(*t);
        }
        let (bias, weights, loss) = fit_monotone(&x, &y, d, n_mono, opts.l2);
        classes.push(ClassModel { class: class.name().to_string(), bias, weights, samples: mine.len(), positive, mean_log_loss: loss });
    }
    Ok(classes)
}

/// Logistic regression with the first `n_mono` coefficients >= 0 (see the module
/// documentation). `x` is n x d row-major raw features. Returns (bias, weights on the raw
/// features, mean log loss).
fn fit_monotone(x: &[f64], y: &[f64], d: usize, n_mono: usize, l2: f64) -> (f64, Vec<f64>, f64) {
    let n = y.len();
    // Standardise so that the penalty and the Newton steps see comparable scales; constant
    // columns (e.g. right-view features without right detections) get weight 0.
    let mut mean = vec![0.0; d];
    let mut sd = vec![0.0; d];
    for r in x.chunks_exact(d) {
        for j in 0..d {
            mean[j] += r[j];
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    for r in x.chunks_exact(d) {
        for j in 0..d {
            sd[j] += (r[j] - mean[j]).powi(2);
        }
    }
    sd.iter_mut().for_each(|s| *s = (*s / n as f64).sqrt());
    let live: Vec<usize> = (0..d).filter(|&j| sd[j] > 1e-12).collect();
    let z: Vec<f64> = x.chunks_exact(d).flat_map(|r| live.iter().map(|&j| (r[j] - mean[j]) / sd[j]).collect::<Vec<_>>()).collect();
    let mono_live: Vec<usize> = (0..live.len()).filter(|&k| live[k] < n_mono).collect();

    let solve = |fixed: &[usize]| newton(&z, y, live.len(), fixed, l2);
    let mut best = solve(&[]);
    if mono_live.iter().any(|&k| best.1[k] < 0.0) {
        best = (f64::NAN, Vec::new(), f64::INFINITY);
        // Every subset of the monotone terms fixed at 0, in a fixed order: deterministic.
        for mask in 1u32..(1 << mono_live.len()) {
            let fixed: Vec<usize> = (0..mono_live.len()).filter(|b| mask >> b & 1 == 1).map(|b| mono_live[b]).collect();
            let cand = solve(&fixed);
            let feasible = mono_live.iter().all(|&k| cand.1[k] >= 0.0);
            if feasible && cand.2 < best.2 {
                best = cand;
            }
        }
    }
    let (b, w, loss) = best;
    // Back to raw features.
    let mut weights = vec![0.0; d];
    let mut bias = b;
    for (k, &j) in live.iter().enumerate() {
        weights[j] = w[k] / sd[j];
        bias -= w[k] * mean[j] / sd[j];
    }
    // A constrained weight at exactly 0 may come back as -0.0 or -1e-300 from the division:
    // keep the sign constraint exact.
    for w in weights.iter_mut().take(n_mono) {
        *w = w.max(0.0);
    }
    (bias, weights, loss / n as f64)
}

/// Newton's method on the penalised log loss over standardised columns `z` (n x d), with the
/// columns in `fixed` held at 0. Returns (bias, weights, unpenalised total log loss).
fn newton(z: &[f64], y: &[f64], d: usize, fixed: &[usize], l2: f64) -> (f64, Vec<f64>, f64) {
    let n = y.len();
    let free: Vec<usize> = (0..d).filter(|j| !fixed.contains(j)).collect();
    let p = free.len() + 1; // + bias (index 0)
    let ybar = (y.iter().sum::<f64>() / n as f64).clamp(1e-6, 1.0 - 1e-6);
    let mut theta = DVector::<f64>::zeros(p);
    theta[0] = (ybar / (1.0 - ybar)).ln();
    let eta = |t: &DVector<f64>, i: usize| -> f64 {
        let r = &z[i * d..(i + 1) * d];
        t[0] + free.iter().enumerate().map(|(k, &j)| t[k + 1] * r[j]).sum::<f64>()
    };
    // log(1 + e^x) without overflow.
    let softplus = |x: f64| if x > 0.0 { x + (-x).exp().ln_1p() } else { x.exp().ln_1p() };
    let objective = |t: &DVector<f64>| -> (f64, f64) {
        let mut ll = 0.0;
        for (i, yi) in y.iter().enumerate() {
            let e = eta(t, i);
            ll += softplus(e) - yi * e;
        }
        let pen = 0.5 * l2 * t.rows(1, p - 1).norm_squared();
        (ll + pen, ll)
    };
    let mut obj = objective(&theta);
    for _ in 0..100 {
        let mut g = DVector::<f64>::zeros(p);
        let mut h = DMatrix::<f64>::zeros(p, p);
        let mut v = vec![0.0; p];
        for i in 0..n {
            let e = eta(&theta, i);
            let mu = 1.0 / (1.0 + (-e).exp());
            let r = &z[i * d..(i + 1) * d];
            v[0] = 1.0;
            for (k, &j) in free.iter().enumerate() {
                v[k + 1] = r[j];
            }
            let wgt = (mu * (1.0 - mu)).max(1e-12);
            let res = mu - y[i];
            for a in 0..p {
                g[a] += res * v[a];
                let va = wgt * v[a];
                for b in 0..=a {
                    h[(a, b)] += va * v[b];
                }
            }
        }
        for a in 1..p {
            g[a] += l2 * theta[a];
            h[(a, a)] += l2;
        }
        for a in 0..p {
            for b in a + 1..p {
                h[(a, b)] = h[(b, a)];
            }
        }
        let step = match h.clone().cholesky() {
            Some(c) => c.solve(&g),
            // Not positive definite (only with l2 = 0 and collinear columns): a gradient step.
            None => g.clone() * 1e-3,
        };
        // Backtracking: Newton's full step is almost always taken; halve until the objective drops.
        let mut t = 1.0;
        let mut next = &theta - &step * t;
        let mut next_obj = objective(&next);
        while next_obj.0 > obj.0 && t > 1e-10 {
            t *= 0.5;
            next = &theta - &step * t;
            next_obj = objective(&next);
        }
        if next_obj.0 > obj.0 {
            break;
        }
        let done = (obj.0 - next_obj.0).abs() <= 1e-10 * obj.0.abs().max(1.0) || step.amax() * t < 1e-10;
        theta = next;
        obj = next_obj;
        if done {
            break;
        }
    }
    let mut w = vec![0.0; d];
    for (k, &j) in free.iter().enumerate() {
        w[j] = theta[k + 1];
    }
    (theta[0], w, obj.1)
}

/// Assign frames to `k` cross-validation folds: a seeded shuffle (splitmix64 + Fisher-Yates, so
/// the folds depend on nothing but the ids' order and the seed), then round-robin. Returns the
/// fold of each id.
pub fn cv_folds(n: usize, k: usize, seed: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    for i in (1..n).rev() {
        let j = (next() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    let mut fold = vec![0; n];
    for (pos, &i) in order.iter().enumerate() {
        fold[i] = pos % k.max(1);
    }
    fold
}
