//! Every number of the fusion, in one struct with the release's defaults; TOML and `key=value`
//! overrides.
//!
//! ```toml
//! [modules]            # the paper's ablation rows
//! matching = true
//! semantic = true
//! recovery = true
//!
//! [matching]
//! tau_b = 0.5          # a pair counts if IoU > tau_b (strict)
//! use_right = true     # match in image_3 too, when right-image detections are given
//! unmatched = "keep_downweighted"   # or "remove" (the paper)
//! unmatched_min_score = 0.0         # kept only if the (calibrated) LiDAR score is >= this
//! unmatched_weight = 0.5            # kept boxes' score = weight * calibrated LiDAR score
//!
//! [lidar]
//! score_thresholds = [0.2, 0.3, 0.3]   # Pedestrian, Cyclist, Car; on the calibrated score
//! score_map = "as_is"                  # "as_is" | "exp" | "min_max"
//! exp_k = 10.0                         # for "exp": 1 - exp(-s / k)
//! # score_min = 0.0, score_max = 187.0 # for "min_max"; hlcf fuse fills them from the set
//!
//! [rgb]
//! score_thresholds = [0.4, 0.4, 0.5]
//! score_map = "as_is"
//!
//! [semantic]
//! prior = 0.3333333333333333
//! relabel = true       # a 2D box of another class relabels the 3D box (the paper)
//!
//! [recovery]           # Detection Recovery's own keys: see recovery::RecoveryConfig
//! ```

use crate::recovery::RecoveryConfig;
use geometry::Class;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which modules run: the paper's ablation rows. Semantic Fusion needs Bbox Matching (it fuses
/// matched pairs); with matching off, every LiDAR box passes through and every 2D box is
/// "unassigned" (recovery then runs on all of them).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Modules {
    pub matching: bool,
    pub semantic: bool,
    pub recovery: bool,
}

impl Default for Modules {
    fn default() -> Self {
        Modules { matching: true, semantic: true, recovery: true }
    }
}

/// What happens to a LiDAR box that is in view of an image but matched in none.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Unmatched {
    /// Removed as a LiDAR false positive: the paper and the release.
    Remove,
    /// Kept when its calibrated score is >= `unmatched_min_score`, with the score multiplied by
    /// `unmatched_weight` (so it ranks behind the confirmed boxes, whose fused score is
    /// s3d * s2d / p >= 1.5 s3d); removed otherwise. A 2D detector misses occluded, truncated and
    /// far objects that the LiDAR sees: removing them is what costs the paper's rules 2-10 AP on
    /// hard cars.
    ///
    /// The default (this, min score 0, weight 0.5) was chosen on the 1500 DEV frames with the
    /// four real LiDAR x 2D detection pairs: against `remove` it gains up to +10 AP hard and
    /// +2 moderate; a min score of 0.5 or 0.7 loses BEV hard again; the weight is flat between
    /// 0.01 and 1.5 (within 0.03 AP on average).
    KeepDownweighted,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MatchingConfig {
    /// IoU threshold: a pair counts if IoU > tau_b (strict).
    pub tau_b: f64,
    /// Match in the right image too when right-image detections are given. Without right
    /// detections only the left view counts for the in-view test and the matching.
    pub use_right: bool,
    pub unmatched: Unmatched,
    /// For `keep_downweighted`: the least calibrated LiDAR score of a kept unmatched box.
    pub unmatched_min_score: f64,
    /// For `keep_downweighted`: kept unmatched boxes score `unmatched_weight * s3d`.
    pub unmatched_weight: f64,
}

impl Default for MatchingConfig {
    fn default() -> Self {
        MatchingConfig {
            tau_b: 0.5,
            use_right: true,
            unmatched: Unmatched::KeepDownweighted,
            unmatched_min_score: 0.0,
            unmatched_weight: 0.5,
        }
    }
}

/// How a detector's scores become probability-like scores in [0, 1] before thresholds and
/// Semantic Fusion (which multiplies scores, so their scale matters; ranking within one set is
/// unchanged by any of these maps).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ScoreMap {
    /// Use the scores as they are: right for detectors whose scores are probabilities
    /// (PointPillars, SECOND, Faster R-CNN, ...).
    AsIs,
    /// `1 - exp(-s / exp_k)`: unbounded positive scores (Point-GNN's run to 187; k = 10 puts its
    /// usual 5-50 range at 0.4-0.99).
    Exp,
    /// `(s - score_min) / (score_max - score_min)`, clamped to [0, 1]: min-max over the whole set
    /// (`hlcf fuse` fills `score_min` / `score_max` from all frames of the input when unset).
    MinMax,
}

/// Score handling for one detector; [`LidarScores`] and [`RgbScores`] differ only in their default
/// thresholds (two types so that a partial `[lidar]` / `[rgb]` table keeps the right defaults).
macro_rules! score_config {
    ($(#[$doc:meta])* $name:ident, $thresholds:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
        #[serde(default, deny_unknown_fields)]
        pub struct $name {
            /// Per class [Pedestrian, Cyclist, Car]: boxes whose calibrated score is below are
            /// discarded before matching.
            pub score_thresholds: [f64; 3],
            pub score_map: ScoreMap,
            /// Scale k of `exp`.
            pub exp_k: f64,
            /// Range of `min_max`.
            #[serde(skip_serializing_if = "Option::is_none")]
            pub score_min: Option<f64>,
            #[serde(skip_serializing_if = "Option::is_none")]
            pub score_max: Option<f64>,
        }

        impl Default for $name {
            fn default() -> Self {
                $name { score_thresholds: $thresholds, score_map: ScoreMap::AsIs, exp_k: 10.0, score_min: None, score_max: None }
            }
        }

        impl $name {
            /// No thresholds (every box passes), scores as they are.
            pub fn unfiltered() -> Self {
                $name { score_thresholds: [f64::NEG_INFINITY; 3], ..Default::default() }
            }

            /// The calibrated score (see [`ScoreMap`]). `min_max` without `score_min` /
            /// `score_max` leaves scores as they are (callers fill them from the set first).
            pub fn calibrate(&self, s: f64) -> f64 {
                calibrate(self.score_map, self.exp_k, self.score_min, self.score_max, s)
            }

            /// Whether a box of `class` with calibrated score `s` passes its threshold.
            pub fn passes(&self, class: Class, s: f64) -> bool {
                s >= self.score_thresholds[class.index()]
            }

            fn check(&self, name: &str) -> Result<(), ConfigError> {
                let bad = |key: &str, why: &str| Err(ConfigError(format!("{name}.{key}: {why}")));
                if self.score_thresholds.iter().any(|t| t.is_nan()) {
                    return bad("score_thresholds", "must be numbers");
                }
                // Checked whatever the map: a later `--set ..score_map=exp` must not find a bad k.
                if !(self.exp_k.is_finite() && self.exp_k > 0.0) {
                    return bad("exp_k", "must be finite and > 0");
                }
                // Each alone too: `hlcf fuse` fills only the missing one from the set.
                for (key, v) in [("score_min", self.score_min), ("score_max", self.score_max)] {
                    if v.is_some_and(|v| !v.is_finite()) {
                        return bad(key, "must be finite");
                    }
                }
                if let (Some(lo), Some(hi)) = (self.score_min, self.score_max) {
                    if hi < lo {
                        return bad("score_min", "score_min and score_max must be finite, score_max >= score_min");
                    }
                }
                Ok(())
            }
        }
    };
}

score_config!(
    /// The LiDAR detector's scores; default thresholds [Ped 0.2, Cyc 0.3, Car 0.3] (the release).
    LidarScores,
    [0.2, 0.3, 0.3]
);
score_config!(
    /// The RGB detector's scores; default thresholds [Ped 0.4, Cyc 0.4, Car 0.5] (the release).
    RgbScores,
    [0.4, 0.4, 0.5]
);

fn calibrate(map: ScoreMap, k: f64, lo: Option<f64>, hi: Option<f64>, s: f64) -> f64 {
    match map {
        ScoreMap::AsIs => s,
        ScoreMap::Exp => 1.0 - (-s / k).exp(),
        ScoreMap::MinMax => match (lo, hi) {
            (Some(lo), Some(hi)) if hi > lo => ((s - lo) / (hi - lo)).clamp(0.0, 1.0),
            (Some(_), Some(_)) => 1.0,
            _ => s,
        },
    }
}

/// Semantic Fusion.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SemanticConfig {
    /// Class prior p (uniform over the three classes).
    pub prior: f64,
    /// The paper's rule: a matched 2D box whose class differs takes over the label (and its
    /// score). `false`: a 2D box of another class neither relabels nor confirms the 3D box (as if
    /// unmatched in that view), so a one-class LiDAR detector keeps its label; measured on DEV,
    /// Frustum PointNets' 2D set turns true Cars into Pedestrians / Cyclists otherwise.
    pub relabel: bool,
}

impl Default for SemanticConfig {
    fn default() -> Self {
        SemanticConfig { prior: 1.0 / 3.0, relabel: true }
    }
}

/// The whole fusion configuration. `Default` is the release's configuration, except
/// `matching.unmatched` (see [`Unmatched`]; `"remove"` is the paper's).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FusionConfig {
    pub modules: Modules,
    pub matching: MatchingConfig,
    /// LiDAR detector: release thresholds [Ped 0.2, Cyc 0.3, Car 0.3].
    pub lidar: LidarScores,
    /// RGB detector: release thresholds [Ped 0.4, Cyc 0.4, Car 0.5].
    pub rgb: RgbScores,
    pub semantic: SemanticConfig,
    pub recovery: RecoveryConfig,
}


/// A configuration error, naming the file (when there is one) and the key.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError(pub String);

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ConfigError {}

impl FusionConfig {
    /// The paper's rules: unmatched in-view LiDAR boxes are removed.
    pub fn paper() -> Self {
        let mut c = FusionConfig::default();
        c.matching.unmatched = Unmatched::Remove;
        c.recovery.clamp_projection = false;
        c
    }

    /// Parse TOML; keys not given keep their defaults, unknown keys are errors.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let cfg: FusionConfig = toml::from_str(text).map_err(|e| ConfigError(format!("fusion config: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Read a TOML file; errors name the file, the line and the key.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError(format!("{}: cannot read: {e}", path.display())))?;
        let cfg: FusionConfig =
            toml::from_str(&text).map_err(|e| ConfigError(format!("{}: {}", path.display(), e.to_string().trim_end())))?;
        cfg.validate().map_err(|e| ConfigError(format!("{}: {}", path.display(), e.0)))?;
        Ok(cfg)
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("FusionConfig serialises to TOML")
    }

    /// Override one key, `section.key=value` (value in TOML syntax; a bare word is a string), e.g.
    /// `matching.tau_b=0.6`, `matching.unmatched=remove`, `rgb.score_thresholds=[0.4,0.4,0.7]`.
    pub fn set(&mut self, assignment: &str) -> Result<(), ConfigError> {
        let (key, value) = assignment
            .split_once('=')
            .ok_or_else(|| ConfigError(format!("--set '{assignment}': expected key=value")))?;
        let key = key.trim();
        let value = value.trim();
        let parsed: toml::Value = parse_value(value);
        let mut root = toml::Value::try_from(&*self).map_err(|e| ConfigError(format!("fusion config: {e}")))?;
        let mut node = &mut root;
        let parts: Vec<&str> = key.split('.').collect();
        for (i, part) in parts.iter().enumerate() {
            let table = node
                .as_table_mut()
                .ok_or_else(|| ConfigError(format!("--set {key}: '{}' is not a section", parts[..i].join("."))))?;
            if i + 1 == parts.len() {
                let v = match table.get(*part) {
                    Some(old) => coerce(old, parsed.clone()),
                    None => parsed.clone(),
                };
                table.insert(part.to_string(), v);
                break;
            }
            // Sections are always present when serialised; optional keys may be absent.
            node = table.entry(part.to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
        }
        let cfg: FusionConfig = root.try_into().map_err(|e: toml::de::Error| {
            ConfigError(format!("--set {key}={value}: {}", e.to_string().trim_end()))
        })?;
        cfg.validate().map_err(|e| ConfigError(format!("--set {key}={value}: {}", e.0)))?;
        *self = cfg;
        Ok(())
    }

    /// Range checks that serde cannot express.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, why: &str| Err(ConfigError(format!("{key}: {why}")));
        let m = &self.matching;
        if !(m.tau_b.is_finite() && (0.0..1.0).contains(&m.tau_b)) {
            return bad("matching.tau_b", "must be in [0, 1)");
        }
        if !m.unmatched_weight.is_finite() || m.unmatched_weight < 0.0 {
            return bad("matching.unmatched_weight", "must be finite and >= 0");
        }
        if m.unmatched_min_score.is_nan() {
            return bad("matching.unmatched_min_score", "must be a number");
        }
        if !(self.semantic.prior > 0.0 && self.semantic.prior <= 1.0) {
            return bad("semantic.prior", "must be in (0, 1]");
        }
        let r = &self.recovery;
        if !(r.enlarge.is_finite() && r.enlarge >= 0.0) {
            return bad("recovery.enlarge", "must be finite and >= 0");
        }
        if !(r.tau_r.is_finite() && (0.0..1.0).contains(&r.tau_r)) {
            return bad("recovery.tau_r", "must be in [0, 1)");
        }
        if r.max_pair_cost.is_some_and(|c| !(c.is_finite() && c >= 0.0)) {
            return bad("recovery.max_pair_cost", "must be finite and >= 0");
        }
        self.lidar.check("lidar")?;
        self.rgb.check("rgb")?;
        Ok(())
    }
}

/// The dotted keys a configuration text sets (`matching.tau_b`, `lidar.score_thresholds`, ...)
/// and those of `--set` assignments: what the user gave rather than left to the defaults. A text
/// that is not TOML gives none (reading it reports the error).
pub fn given_keys(text: Option<&str>, set: &[String]) -> Vec<String> {
    fn walk(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(inner) => walk(&key, inner, out),
                _ => out.push(key),
            }
        }
    }
    let mut out = Vec::new();
    if let Some(t) = text.and_then(|t| toml::from_str::<toml::Table>(t).ok()) {
        walk("", &t, &mut out);
    }
    out.extend(set.iter().filter_map(|a| a.split_once('=')).map(|(k, _)| k.trim().to_string()));
    out.sort();
    out.dedup();
    out
}

/// `1` where the key holds a float becomes `1.0` (also inside arrays); anything else unchanged.
fn coerce(old: &toml::Value, new: toml::Value) -> toml::Value {
    match (old, new) {
        (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
        (toml::Value::Array(o), toml::Value::Array(n)) if o.iter().all(|x| x.is_float()) && !o.is_empty() => {
            toml::Value::Array(n.into_iter().map(|x| coerce(&o[0], x)).collect())
        }
        (_, n) => n,
    }
}

/// A `--set` value: TOML syntax when it parses as such, else a bare string.
fn parse_value(s: &str) -> toml::Value {
    let doc = format!("v = {s}");
    match toml::from_str::<toml::Table>(&doc) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(s.to_string())),
        Err(_) => toml::Value::String(s.to_string()),
    }
}
