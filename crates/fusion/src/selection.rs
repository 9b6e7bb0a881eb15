//! What `hlcf fuse-fit` chose by cross-validation, as recorded in a score model
//! ([`crate::score_model::ScoreModel::selection`]), and how `hlcf fuse --score-model` applies it.
//!
//! Three settings decide what the fitted fusion sees before any weight is fitted, and the right
//! value depends on the detector pair: the LiDAR score transform (Point-GNN's scores run to about
//! 187, so as they are every box saturates the logit), the LiDAR floor (the per-class score
//! thresholds) and the label policy (whether a matched 2D box of another class relabels the 3D
//! box). The fit split is labelled, so the fit measures them: each candidate is scored by k-fold
//! cross-validation over frames (fit on k - 1 folds, fuse the held-out one, AP over the union of
//! the held-out folds), and the candidate with the best mean AP among those that lose nowhere
//! against the LiDAR input is kept ([`Selection::choose`]).
//!
//! The transform is recorded where the features' meaning is ([`crate::score_model::ModelInputs`]);
//! the floor and the label policy here ([`Selection::score_thresholds`],
//! [`Selection::relabel`]). A key the user gave `fuse-fit` explicitly is pinned: it is not
//! searched, and is listed in [`Selection::pinned`].

use crate::config::{FusionConfig, ScoreMap};
use serde::{Deserialize, Serialize};

/// How far below the LiDAR input's AP a candidate's entry may fall and still "hold": the
/// figures are rounded to 0.01 AP and one frame more or less moves an entry by that much.
pub const HOLD_TOLERANCE: f64 = 0.05;

/// The entries of one class, in order: KITTI's three metrics at its three difficulties (R40).
pub const ENTRIES: [&str; 9] =
    ["3d_easy", "3d_moderate", "3d_hard", "bev_easy", "bev_moderate", "bev_hard", "2d_easy", "2d_moderate", "2d_hard"];

/// The configuration keys a selection can decide.
pub const TRANSFORM_KEYS: [&str; 4] = ["lidar.score_map", "lidar.exp_k", "lidar.score_min", "lidar.score_max"];
pub const FLOOR_KEY: &str = "lidar.score_thresholds";
pub const LABEL_KEY: &str = "semantic.relabel";

/// One candidate's settings and its cross-validated figures.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CandidateRecord {
    /// Readable name, e.g. `exp (k 13.2), floor 0, keep labels`.
    pub name: String,
    pub score_map: ScoreMap,
    pub exp_k: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_max: Option<f64>,
    pub score_thresholds: [f64; 3],
    pub relabel: bool,
    /// AP R40 per class of [`Selection::classes`], [`ENTRIES`] each (classes x 9 values).
    pub ap: Vec<f64>,
    /// Mean of `ap`.
    pub mean: f64,
    /// The smallest `ap - lidar_input` over the entries (negative: it loses somewhere).
    pub worst_vs_input: f64,
    /// `worst_vs_input >= -HOLD_TOLERANCE`.
    pub holds: bool,
}

impl CandidateRecord {
    /// Its settings applied to `cfg` (the rest of `cfg` unchanged).
    pub fn apply_to(&self, cfg: &mut FusionConfig) {
        cfg.lidar.score_map = self.score_map;
        cfg.lidar.exp_k = self.exp_k;
        cfg.lidar.score_min = self.score_min;
        cfg.lidar.score_max = self.score_max;
        cfg.lidar.score_thresholds = self.score_thresholds;
        cfg.semantic.relabel = self.relabel;
    }

    /// The figures against the LiDAR input's, filling `mean`, `worst_vs_input` and `holds`.
    pub fn score_against(&mut self, lidar_input: &[f64]) {
        self.mean = self.ap.iter().sum::<f64>() / self.ap.len().max(1) as f64;
        self.worst_vs_input = self.ap.iter().zip(lidar_input).map(|(a, b)| a - b).fold(f64::INFINITY, f64::min);
        self.holds = self.worst_vs_input >= -HOLD_TOLERANCE;
    }
}

/// The record of a fit's choice.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Selection {
    pub folds: usize,
    pub seed: u64,
    /// Frames of the fit split (each held out once).
    pub frames: usize,
    /// What the candidates are ranked by.
    pub criterion: String,
    /// The classes whose AP counts (those the LiDAR set detects on the fit split).
    pub classes: Vec<String>,
    /// The LiDAR input's AP on the fit split, laid out as [`CandidateRecord::ap`].
    pub lidar_input: Vec<f64>,
    pub candidates: Vec<CandidateRecord>,
    /// Index into `candidates`.
    pub chosen: usize,
    /// Why it was chosen, in words.
    pub reason: String,
    /// Keys the user fixed (not searched).
    pub pinned: Vec<String>,
    /// Candidates not tried, and why (e.g. `exp` for a set with no positive score).
    pub skipped: Vec<String>,
    /// The chosen floor and label policy (the transform is in the model's `inputs`).
    pub score_thresholds: [f64; 3],
    pub relabel: bool,
}

pub const CRITERION: &str = "mean AP R40 over 3D, BEV and 2D at easy, moderate and hard of the classes the LiDAR set detects, \
among the candidates none of whose entries falls more than 0.05 AP below the LiDAR input's; if none holds, the one that loses least";

impl Selection {
    /// The index of the candidate to keep (see [`CRITERION`]) and why; `None` without
    /// candidates. Ties go to the earlier candidate.
    pub fn choose(candidates: &[CandidateRecord]) -> Option<(usize, String)> {
        let better = |a: f64, b: f64| a > b + 1e-12;
        let mut best: Option<usize> = None;
        for (i, c) in candidates.iter().enumerate() {
            if c.holds && best.is_none_or(|b| better(c.mean, candidates[b].mean)) {
                best = Some(i);
            }
        }
        if let Some(b) = best {
            let held = candidates.iter().filter(|c| c.holds).count();
            let c = &candidates[b];
            return Some((
                b,
                format!(
                    "the best mean CV AP ({:.2}) of the {held} of {} candidates that hold against the LiDAR input (worst entry {:+.2})",
                    c.mean,
                    candidates.len(),
                    c.worst_vs_input
                ),
            ));
        }
        let mut least = None;
        for (i, c) in candidates.iter().enumerate() {
            if least.is_none_or(|b: usize| better(c.worst_vs_input, candidates[b].worst_vs_input)) {
                least = Some(i);
            }
        }
        least.map(|b| {
            let c = &candidates[b];
            (b, format!("no candidate holds against the LiDAR input: the one that loses least (worst entry {:+.2}, mean {:.2})", c.worst_vs_input, c.mean))
        })
    }

    pub fn chosen(&self) -> &CandidateRecord {
        &self.candidates[self.chosen]
    }

    /// Checks of a record read from a file.
    pub fn check(&self) -> Result<(), String> {
        let n = self.classes.len() * ENTRIES.len();
        if self.chosen >= self.candidates.len() {
            return Err(format!("selection.chosen = {} but {} candidates", self.chosen, self.candidates.len()));
        }
        if self.lidar_input.len() != n || self.candidates.iter().any(|c| c.ap.len() != n) {
            return Err(format!("selection: {n} AP values expected per row ({} classes x {})", self.classes.len(), ENTRIES.len()));
        }
        if self.score_thresholds.iter().any(|t| t.is_nan()) {
            return Err("selection.score_thresholds must be numbers".to_string());
        }
        Ok(())
    }

    /// The table `fuse-fit --print` shows: the LiDAR input and every candidate, per class.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{}-fold cross-validation over the {} frames of the fit split (seed {}); AP R40, 3D | BEV | 2D, easy / moderate / hard\n",
            self.folds, self.frames, self.seed
        );
        let row = |ap: &[f64]| {
            ap.chunks(3).map(|c| c.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(" / ")).collect::<Vec<_>>().join(" | ")
        };
        let width = self.candidates.iter().map(|c| c.name.len()).max().unwrap_or(0).max(11);
        for (k, class) in self.classes.iter().enumerate() {
            let part = |ap: &[f64]| ap[k * ENTRIES.len()..(k + 1) * ENTRIES.len()].to_vec();
            s += &format!("  {class}\n    {:width$}  {}\n", "LiDAR input", row(&part(&self.lidar_input)));
            for (i, c) in self.candidates.iter().enumerate() {
                let mark = if i == self.chosen { "*" } else { " " };
                s += &format!("  {mark} {:width$}  {}\n", c.name, row(&part(&c.ap)));
            }
        }
        s += "  candidate: mean AP, worst entry against the LiDAR input\n";
        for (i, c) in self.candidates.iter().enumerate() {
            let mark = if i == self.chosen { "*" } else { " " };
            let holds = if c.holds { "holds" } else { "loses" };
            s += &format!("  {mark} {:width$}  {:.2}  {:+.2}  {holds}\n", c.name, c.mean, c.worst_vs_input);
        }
        for k in &self.skipped {
            s += &format!("  not tried: {k}\n");
        }
        if !self.pinned.is_empty() {
            s += &format!("  fixed by the user: {}\n", self.pinned.join(", "));
        }
        s += &format!("  chosen: {} ({})\n", self.chosen().name, self.reason);
        s
    }
}

/// A readable value of a configuration key, for messages.
pub fn show_thresholds(t: &[f64; 3]) -> String {
    format!("[{}]", t.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", "))
}
