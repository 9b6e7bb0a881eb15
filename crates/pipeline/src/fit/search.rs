//! `fuse-fit`'s choice of the settings a fitted fusion depends on (see [`fusion::selection`]):
//! the candidates, their cross-validation over frames and the AP that ranks them.
//!
//! Candidates (each dimension only where the user did not fix its key):
//! - LiDAR score transform: `as_is`; `exp` with its scale fitted so that the fit split's median
//!   LiDAR score maps to 0.5 (`k = median / ln 2`); `min_max` over the fit split's range.
//! - LiDAR floor: the release's per-class thresholds [0.2, 0.3, 0.3], or 0 (every box with a
//!   non-negative calibrated score reaches the fusion).
//! - Label policy: relabel (the paper) or keep the LiDAR label; tried only when the two inputs
//!   hold more than one class between them (else relabelling cannot happen).
//!
//! Each candidate: the folds of [`cv_folds`] (frames, fixed seed), per fold a model fitted on the
//! other folds' rows and the held-out frames fused with it as `hlcf fuse --score-model` would,
//! then KITTI AP R40 (strict overlaps) over the union of the held-out frames. Candidates run in
//! parallel (rayon).

use super::{FitFrame, FrameRows};
use fusion::config::{FusionConfig, LidarScores, ScoreMap};
use fusion::score_model::{cv_folds, FitOptions};
use fusion::selection::{CandidateRecord, Selection, CRITERION, ENTRIES, FLOOR_KEY, LABEL_KEY, TRANSFORM_KEYS};
use geometry::Class;
use kitti::eval::{evaluate, Difficulty, EvalFrame, EvalOptions, Metric, OverlapSet};
use kitti::Object;
use rayon::prelude::*;

/// How the search runs.
#[derive(Debug, Clone)]
pub struct SearchOptions {
    pub folds: usize,
    pub seed: u64,
    pub fit: FitOptions,
}

/// Which dimensions the user fixed (gave a key of explicitly).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Pins {
    pub transform: bool,
    pub floor: bool,
    pub labels: bool,
}

impl Pins {
    /// From the keys the user gave (`--config`, `--set`).
    pub fn from_keys(explicit: &[String]) -> Pins {
        let has = |k: &str| explicit.iter().any(|e| e == k);
        Pins { transform: TRANSFORM_KEYS.iter().any(|k| has(k)), floor: has(FLOOR_KEY), labels: has(LABEL_KEY) }
    }

    /// The keys of the pinned dimensions (for the record).
    pub fn keys(&self) -> Vec<String> {
        let mut v = Vec::new();
        if self.transform {
            v.push("lidar.score_map / exp_k / score_min / score_max".to_string());
        }
        if self.floor {
            v.push(FLOOR_KEY.to_string());
        }
        if self.labels {
            v.push(LABEL_KEY.to_string());
        }
        v
    }
}

/// A LiDAR score transform: (name, map, exp_k, min, max).
type Transform = (String, ScoreMap, f64, Option<f64>, Option<f64>);

/// The transforms to try, and the ones not tried with why.
fn transforms(base: &FusionConfig, frames: &[FitFrame], pinned: bool) -> (Vec<Transform>, Vec<String>) {
    let l = &base.lidar;
    if pinned {
        let name = match l.score_map {
            ScoreMap::AsIs => "as_is".to_string(),
            ScoreMap::Exp => format!("exp (k {})", l.exp_k),
            ScoreMap::MinMax => "min_max".to_string(),
        };
        return (vec![(name, l.score_map, l.exp_k, l.score_min, l.score_max)], Vec::new());
    }
    let mut scores: Vec<f64> = frames.iter().flat_map(|f| f.lidar.lidar.iter().map(|d| d.score)).filter(|s| s.is_finite()).collect();
    scores.sort_by(f64::total_cmp);
    let mut out = vec![("as_is".to_string(), ScoreMap::AsIs, l.exp_k, None, None)];
    let mut skipped = Vec::new();
    match scores.get(scores.len() / 2) {
        Some(&m) if m > 0.0 => {
            let k = m / std::f64::consts::LN_2;
            out.push((format!("exp (k {k:.4})"), ScoreMap::Exp, k, None, None));
        }
        _ => skipped.push("exp: the fit split's median LiDAR score is not positive (or there are no scores)".to_string()),
    }
    match (scores.first(), scores.last()) {
        (Some(&lo), Some(&hi)) if hi > lo => out.push((format!("min_max [{lo:.4}, {hi:.4}]"), ScoreMap::MinMax, l.exp_k, Some(lo), Some(hi))),
        _ => skipped.push("min_max: the fit split's LiDAR scores do not span a range".to_string()),
    }
    (out, skipped)
}

/// The candidates of a search, and the ones not tried with why.
pub fn candidates(base: &FusionConfig, frames: &[FitFrame], pins: &Pins) -> (Vec<CandidateRecord>, Vec<String>) {
    let (transforms, mut skipped) = transforms(base, frames, pins.transform);
    let release = LidarScores::default().score_thresholds;
    let floors: Vec<(String, [f64; 3])> = if pins.floor {
        vec![(format!("floor {}", fusion::selection::show_thresholds(&base.lidar.score_thresholds)), base.lidar.score_thresholds)]
    } else {
        vec![("release floor".to_string(), release), ("floor 0".to_string(), [0.0; 3])]
    };
    let mut classes = std::collections::BTreeSet::new();
    for f in frames {
        classes.extend(f.lidar.lidar.iter().map(|d| d.class.index()));
        classes.extend(f.left.iter().chain(f.right.iter().flatten()).map(|d| d.class.index()));
    }
    let labels: Vec<bool> = if pins.labels {
        vec![base.semantic.relabel]
    } else if classes.len() > 1 {
        vec![true, false]
    } else {
        skipped.push(format!("{LABEL_KEY} = false: both inputs hold one class between them, so relabelling cannot happen"));
        vec![base.semantic.relabel]
    };
    let mut out = Vec::new();
    for (tname, map, k, lo, hi) in &transforms {
        for (fname, floor) in &floors {
            for &relabel in &labels {
                out.push(CandidateRecord {
                    name: format!("{tname}, {fname}, {}", if relabel { "relabel" } else { "keep labels" }),
                    score_map: *map,
                    exp_k: *k,
                    score_min: *lo,
                    score_max: *hi,
                    score_thresholds: *floor,
                    relabel,
                    ap: Vec::new(),
                    mean: f64::NAN,
                    worst_vs_input: f64::NAN,
                    holds: false,
                });
            }
        }
    }
    (out, skipped)
}

/// Every frame fused by the model fitted on the other folds under `cfg` (in `frames` order).
pub fn cross_validate(frames: &[FitFrame], cfg: &FusionConfig, opts: &SearchOptions) -> Result<Vec<Vec<Object>>, String> {
    let fold = cv_folds(frames.len(), opts.folds, opts.seed);
    let rows: Vec<FrameRows> = frames.iter().map(|f| f.samples(cfg, opts.fit.points)).collect();
    let mut fused: Vec<Vec<Object>> = vec![Vec::new(); frames.len()];
    for k in 0..opts.folds {
        let fit: Vec<usize> = (0..frames.len()).filter(|&i| fold[i] != k).collect();
        let ids: Vec<String> = fit.iter().map(|&i| frames[i].id.clone()).collect();
        let mut samples = FrameRows::default();
        fit.iter().for_each(|&i| samples.extend(&rows[i]));
        let model = samples.fit(&ids, cfg, &opts.fit).map_err(|e| format!("fold {}: {e}", k + 1))?;
        for i in (0..frames.len()).filter(|&i| fold[i] == k) {
            fused[i] = frames[i].fused(cfg, &model);
        }
    }
    Ok(fused)
}

/// The classes the LiDAR set detects on `frames`, in [`Class::ALL`] order.
pub fn lidar_classes(frames: &[FitFrame]) -> Vec<Class> {
    Class::ALL.into_iter().filter(|c| frames.iter().any(|f| f.lidar.lidar.iter().any(|d| d.class == *c))).collect()
}

/// AP R40 (strict overlaps) of `dets` (one list per frame of `frames`) per class of `classes`,
/// [`ENTRIES`] each; an entry the evaluation has no row for (no box of that kind) is 0.
pub fn ap_entries(frames: &[FitFrame], dets: Vec<Vec<Object>>, classes: &[Class]) -> Vec<f64> {
    let eval: Vec<EvalFrame> = frames.iter().zip(dets).map(|(f, det)| EvalFrame { id: f.id.clone(), gt: f.labels.clone(), det }).collect();
    let rows = evaluate(&eval, &EvalOptions { classes: classes.to_vec(), overlaps: vec![OverlapSet::Strict] });
    let mut out = Vec::with_capacity(classes.len() * ENTRIES.len());
    for &class in classes {
        for metric in [Metric::Box3d, Metric::Bev, Metric::Bbox] {
            for difficulty in [Difficulty::Easy, Difficulty::Moderate, Difficulty::Hard] {
                let r = rows.iter().find(|r| r.class == class && r.metric == metric && r.difficulty == difficulty);
                out.push(r.map_or(0.0, |r| r.ap_r40));
            }
        }
    }
    out
}

/// Score every candidate, choose one, and return the configuration it gives `base` with the
/// record of the choice. Errors when no candidate could be fitted.
pub fn select(frames: &[FitFrame], base: &FusionConfig, pins: &Pins, opts: &SearchOptions) -> Result<(FusionConfig, Selection), String> {
    let (cands, mut skipped) = candidates(base, frames, pins);
    let classes = lidar_classes(frames);
    if classes.is_empty() {
        return Err("the LiDAR set has no box of Car, Pedestrian or Cyclist on the fit split".to_string());
    }
    let lidar_input = ap_entries(frames, frames.iter().map(|f| f.lidar.objects.clone()).collect(), &classes);
    let scored: Vec<Result<CandidateRecord, String>> = cands
        .into_par_iter()
        .map(|mut c| {
            let mut cfg = base.clone();
            c.apply_to(&mut cfg);
            let fused = cross_validate(frames, &cfg, opts).map_err(|e| format!("{}: {e}", c.name))?;
            c.ap = ap_entries(frames, fused, &classes);
            c.score_against(&lidar_input);
            Ok(c)
        })
        .collect();
    let mut candidates = Vec::new();
    for r in scored {
        match r {
            Ok(c) => candidates.push(c),
            Err(e) => skipped.push(e),
        }
    }
    let (chosen, reason) = Selection::choose(&candidates).ok_or_else(|| format!("no candidate could be fitted: {}", skipped.join("; ")))?;
    let mut cfg = base.clone();
    candidates[chosen].apply_to(&mut cfg);
    let selection = Selection {
        folds: opts.folds,
        seed: opts.seed,
        frames: frames.len(),
        criterion: CRITERION.to_string(),
        classes: classes.iter().map(|c| c.name().to_string()).collect(),
        lidar_input,
        score_thresholds: candidates[chosen].score_thresholds,
        relabel: candidates[chosen].relabel,
        candidates,
        chosen,
        reason,
        pinned: pins.keys(),
        skipped,
    };
    Ok((cfg, selection))
}
