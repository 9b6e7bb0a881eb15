//! KITTI object evaluation, identical to the official devkit (`cpp/evaluate_object.cpp`, the
//! 41-recall-point version used by the KITTI server since 2019).
//!
//! What the devkit does, and so what this module does:
//! * Classes Car, Pedestrian, Cyclist (type strings compared case-insensitively). Van is the
//!   neighbouring class of Car and Person_sitting of Pedestrian: ground truth of those types is
//!   "ignored" (a detection matched to it is neither TP nor FP). DontCare boxes are regions:
//!   an unmatched detection whose 2D box lies in one (overlap relative to the detection's own
//!   area above the class threshold) is not a false positive. DontCare has no 3D box, so in
//!   practice that happens only for the 2D metric.
//! * Difficulty, applied to ground truth: easy / moderate / hard = 2D box height > 40 / 25 / 25
//!   px, occlusion <= 0 / 1 / 2, truncation <= 0.15 / 0.30 / 0.50; other ground truth of the class
//!   is ignored. Detections whose 2D box is shorter than the difficulty's minimum height (the
//!   height truncated to whole pixels, as the devkit's `int32_t`) are never false positives, of
//!   any type, and a ground truth matched only by such a detection is neither TP nor FN.
//! * Overlap thresholds ([`min_overlap`]): strict = 0.7 / 0.5 / 0.5 (Car / Pedestrian / Cyclist)
//!   for every metric, as the devkit; loose = mmdet3d's / OpenPCDet's second table: bbox and aos
//!   keep 0.7 / 0.5 / 0.5, bev and 3d use 0.5 / 0.25 / 0.25.
//! * Metrics: `bbox` (2D image box), `aos` (orientation similarity, computed with the 2D matching),
//!   `bev` and `3d` with the devkit's own overlaps (see [`overlap`]).
//! * Score thresholds: the scores of the true positives of a first matching pass (highest score
//!   wins a ground truth), sampled at 41 recall positions (`getThresholds`); per threshold a
//!   second pass (largest overlap wins) counts TP / FP / FN; precision (and AOS) per threshold,
//!   then each value replaced by the maximum at that or any higher recall position; 0 where a
//!   recall position is never reached. The devkit writes those 41 values with 6 decimals; this
//!   module rounds them the same way, and computes from them
//!   `ap_r40 = mean(v[1..=40])` and `ap_r11 = mean(v[0], v[4], ..., v[40])`, in percent.
//! * A class is evaluated for a metric only if at least one detection of the class is usable for
//!   it (bbox: x1 >= 0; bev: x, z != -1000 and w, l > 0; 3d: additionally y != -1000 and h > 0);
//!   AOS only if no detection in the whole set has alpha == -10. Rows that are not evaluated are
//!   absent (not zero).
//!
//! Differences from the devkit, none of which changes a number: a missing result file means no
//! detections (the devkit aborts and deletes the results); frames are any set of ids, not
//! `000000..N-1`; the devkit's out-of-bounds write when more than 41 thresholds are found cannot
//! happen here (the extra thresholds never reach its 41 output values).
//!
//! [`evaluate`] is the fast path (rayon over evaluation units and frames; rotated overlaps only
//! for pairs whose axis-aligned footprints touch; per-frame results reused across score
//! thresholds that leave the frame's active detections unchanged). [`evaluate_reference`] is a
//! literal single-threaded transcription of the devkit's loops over dense overlap matrices; the
//! two give identical curves, which the tests and `hlcf eval --bench` check.

mod fast;
pub mod overlap;
pub mod plot;
mod reference;
mod report;

pub use overlap::{box3d_iou, ground_iou, image_iou};
pub use report::{compare_expected, format_table, parse_expected_tsv, ExpectedRow};

use crate::{read_objects, read_split, Error, Object, Result, ScoreColumn};
use geometry::Class;
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;

/// Number of recall positions of the curve.
pub const N_SAMPLE_PTS: usize = 41;

/// The evaluated classes, in the devkit's order.
pub const EVAL_CLASSES: [Class; 3] = [Class::Car, Class::Pedestrian, Class::Cyclist];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Metric {
    #[serde(rename = "bbox")]
    Bbox,
    #[serde(rename = "bev")]
    Bev,
    #[serde(rename = "3d")]
    Box3d,
    #[serde(rename = "aos")]
    Aos,
}

impl Metric {
    pub const ALL: [Metric; 4] = [Metric::Bbox, Metric::Bev, Metric::Box3d, Metric::Aos];
    pub fn name(self) -> &'static str {
        match self {
            Metric::Bbox => "bbox",
            Metric::Bev => "bev",
            Metric::Box3d => "3d",
            Metric::Aos => "aos",
        }
    }
    pub fn from_name(s: &str) -> Option<Metric> {
        Metric::ALL.into_iter().find(|m| m.name() == s)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Difficulty {
    Easy,
    Moderate,
    Hard,
}

impl Difficulty {
    pub const ALL: [Difficulty; 3] = [Difficulty::Easy, Difficulty::Moderate, Difficulty::Hard];
    pub fn name(self) -> &'static str {
        match self {
            Difficulty::Easy => "easy",
            Difficulty::Moderate => "moderate",
            Difficulty::Hard => "hard",
        }
    }
    pub fn from_name(s: &str) -> Option<Difficulty> {
        Difficulty::ALL.into_iter().find(|d| d.name() == s)
    }
    /// Minimum 2D box height in pixels (ground truth must be taller; detections at least this tall).
    pub fn min_height(self) -> i32 {
        [40, 25, 25][self as usize]
    }
    pub fn max_occlusion(self) -> i32 {
        [0, 1, 2][self as usize]
    }
    pub fn max_truncation(self) -> f64 {
        [0.15, 0.3, 0.5][self as usize]
    }
}

/// Which table of overlap thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OverlapSet {
    /// The devkit's: 0.7 / 0.5 / 0.5 for every metric.
    Strict,
    /// mmdet3d's second table: bev and 3d at 0.5 / 0.25 / 0.25 (bbox and aos unchanged).
    Loose,
}

impl OverlapSet {
    pub const ALL: [OverlapSet; 2] = [OverlapSet::Strict, OverlapSet::Loose];
    pub fn name(self) -> &'static str {
        match self {
            OverlapSet::Strict => "strict",
            OverlapSet::Loose => "loose",
        }
    }
}

/// The minimum overlap for a true positive.
pub fn min_overlap(set: OverlapSet, metric: Metric, class: Class) -> f64 {
    let strict = match class {
        Class::Car => 0.7,
        Class::Pedestrian | Class::Cyclist => 0.5,
    };
    match (set, metric) {
        (OverlapSet::Loose, Metric::Bev | Metric::Box3d) => match class {
            Class::Car => 0.5,
            Class::Pedestrian | Class::Cyclist => 0.25,
        },
        _ => strict,
    }
}

/// One frame: its ground truth (a `label_2` file) and its detections (a result file).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvalFrame {
    pub id: String,
    pub gt: Vec<Object>,
    pub det: Vec<Object>,
}

/// One evaluated row: class x metric x difficulty x overlap set.
#[derive(Debug, Clone, PartialEq)]
pub struct ApRow {
    pub class: Class,
    pub metric: Metric,
    pub difficulty: Difficulty,
    pub overlap: OverlapSet,
    pub min_overlap: f64,
    /// The 41 interpolated precision (or orientation-similarity) values as the devkit writes
    /// them (6 decimals), at recall 0, 1/40, ..., 1.
    pub curve: [f64; N_SAMPLE_PTS],
    /// AP in percent over recall positions 0, 4, ..., 40.
    pub ap_r11: f64,
    /// AP in percent over recall positions 1..=40.
    pub ap_r40: f64,
}

/// The JSON record of a row (AP in percent, 4 decimals).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ApRecord {
    pub class: &'static str,
    pub metric: Metric,
    pub difficulty: Difficulty,
    pub overlap: OverlapSet,
    pub ap_r11: f64,
    pub ap_r40: f64,
}

impl ApRow {
    pub fn record(&self) -> ApRecord {
        let r4 = |v: f64| (v * 1e4).round() / 1e4;
        ApRecord {
            class: self.class.name(),
            metric: self.metric,
            difficulty: self.difficulty,
            overlap: self.overlap,
            ap_r11: r4(self.ap_r11),
            ap_r40: r4(self.ap_r40),
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Subset of [`EVAL_CLASSES`]; rows come out in the devkit's class order regardless.
    pub classes: Vec<Class>,
    pub overlaps: Vec<OverlapSet>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions { classes: EVAL_CLASSES.to_vec(), overlaps: OverlapSet::ALL.to_vec() }
    }
}

/// Which class x metric combinations the devkit evaluates for a set of detections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Coverage {
    /// Indexed by position in [`EVAL_CLASSES`].
    pub bbox: [bool; 3],
    pub bev: [bool; 3],
    pub box3d: [bool; 3],
    /// No detection (of any type) has alpha == -10.
    pub aos: bool,
}

impl Coverage {
    pub fn of(frames: &[EvalFrame]) -> Coverage {
        let mut c = Coverage { aos: true, ..Default::default() };
        for d in frames.iter().flat_map(|f| f.det.iter()) {
            if d.alpha == -10.0 {
                c.aos = false;
            }
            if let Some(k) = det_class_index(&d.kind) {
                let [h, w, l] = d.hwl;
                let [x, y, z] = d.loc;
                c.bbox[k] |= d.bbox.x1 >= 0.0;
                c.bev[k] |= x != -1000.0 && z != -1000.0 && w > 0.0 && l > 0.0;
                c.box3d[k] |= x != -1000.0 && y != -1000.0 && z != -1000.0 && h > 0.0 && w > 0.0 && l > 0.0;
            }
        }
        c
    }
    /// Whether `metric` is evaluated for the class.
    pub fn evaluates(&self, class: Class, metric: Metric) -> bool {
        let k = class_index(class);
        match metric {
            Metric::Bbox => self.bbox[k],
            Metric::Aos => self.bbox[k] && self.aos,
            Metric::Bev => self.bev[k],
            Metric::Box3d => self.box3d[k],
        }
    }
}

/// The evaluated rows, in the order class (devkit order), overlap set, metric (bbox, bev, 3d,
/// aos), difficulty. Uses rayon's global pool.
pub fn evaluate(frames: &[EvalFrame], opts: &EvalOptions) -> Vec<ApRow> {
    let cov = Coverage::of(frames);
    let units = plan(&cov, opts);
    if units.is_empty() {
        return Vec::new();
    }
    let prepared = fast::prepare(frames);
    let curves: Vec<UnitCurves> = units.par_iter().map(|u| fast::eval_unit(&prepared, u)).collect();
    assemble(&cov, opts, &units, &curves)
}

/// The same rows by a literal single-threaded transcription of the devkit's loops with dense
/// overlap matrices: the baseline of the benchmark and a cross-check of [`evaluate`].
pub fn evaluate_reference(frames: &[EvalFrame], opts: &EvalOptions) -> Vec<ApRow> {
    let cov = Coverage::of(frames);
    let units = plan(&cov, opts);
    if units.is_empty() {
        return Vec::new();
    }
    let dense = reference::prepare(frames);
    let curves: Vec<UnitCurves> = units.iter().map(|u| reference::eval_unit(frames, &dense, u)).collect();
    assemble(&cov, opts, &units, &curves)
}

/// Read ground truth and detections. `split`: the frames to evaluate (each must have a ground-truth
/// file); without it, every `*.txt` in `gt_dir`. A missing result file is a frame without
/// detections. Result files must have the score column unless `no_score`, in which case it is
/// optional and ignored (every detection ranks equally, as with the devkit's commented-out
/// `d.thresh = 1`).
pub fn load_frames(gt_dir: &Path, pred_dir: &Path, split: Option<&Path>, no_score: bool) -> Result<Vec<EvalFrame>> {
    load_frames_and_missing(gt_dir, pred_dir, split, no_score).map(|(frames, _)| frames)
}

/// [`load_frames`], and the ids of the frames that have no result file in `pred_dir` (sorted as
/// the frames): an empty or mismatched prediction folder would otherwise just score AP 0.
pub fn load_frames_and_missing(
    gt_dir: &Path,
    pred_dir: &Path,
    split: Option<&Path>,
    no_score: bool,
) -> Result<(Vec<EvalFrame>, Vec<String>)> {
    if !gt_dir.is_dir() {
        return Err(Error::file(gt_dir, "ground-truth folder not found"));
    }
    if !pred_dir.is_dir() {
        return Err(Error::file(pred_dir, "prediction folder not found"));
    }
    let ids = match split {
        Some(s) => {
            let ids = read_split(s)?;
            let missing: Vec<&String> = ids.iter().filter(|id| !gt_dir.join(format!("{id}.txt")).is_file()).collect();
            if let Some(first) = missing.first() {
                let list: Vec<&str> = missing.iter().take(5).map(|s| s.as_str()).collect();
                return Err(Error::file(
                    s,
                    format!(
                        "{} frame(s) of the split have no ground-truth file in {} (first: {}; e.g. {})",
                        missing.len(),
                        gt_dir.display(),
                        gt_dir.join(format!("{first}.txt")).display(),
                        list.join(", ")
                    ),
                ));
            }
            ids
        }
        None => crate::list_ids(gt_dir)?,
    };
    let score = if no_score { ScoreColumn::Optional } else { ScoreColumn::Required };
    let loaded: Vec<Result<(EvalFrame, bool)>> = ids
        .par_iter()
        .map(|id| {
            let gt = read_objects(&gt_dir.join(format!("{id}.txt")), ScoreColumn::Label)?;
            let p = pred_dir.join(format!("{id}.txt"));
            let present = p.exists();
            let mut det = if present { read_objects(&p, score)? } else { Vec::new() };
            if no_score {
                for d in &mut det {
                    d.score = Some(1.0);
                }
            }
            Ok((EvalFrame { id: id.clone(), gt, det }, present))
        })
        .collect();
    let mut frames = Vec::with_capacity(loaded.len());
    let mut missing = Vec::new();
    for r in loaded {
        let (f, present) = r?;
        if !present {
            missing.push(f.id.clone());
        }
        frames.push(f);
    }
    Ok((frames, missing))
}

// ---------------------------------------------------------------------------------------------
// Shared pieces of the two implementations.

/// The overlap a unit matches with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Geo {
    Image = 0,
    Ground = 1,
    Box3d = 2,
}

/// One `eval_class` call of the devkit: class, overlap, difficulty, threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Unit {
    pub class: Class,
    pub geo: Geo,
    pub difficulty: Difficulty,
    pub thr: f64,
    pub aos: bool,
}

pub(crate) struct UnitCurves {
    pub precision: [f64; N_SAMPLE_PTS],
    pub aos: Option<[f64; N_SAMPLE_PTS]>,
}

fn geo_of(m: Metric) -> Geo {
    match m {
        Metric::Bbox | Metric::Aos => Geo::Image,
        Metric::Bev => Geo::Ground,
        Metric::Box3d => Geo::Box3d,
    }
}

fn wanted_classes(opts: &EvalOptions) -> impl Iterator<Item = Class> + '_ {
    EVAL_CLASSES.into_iter().filter(|c| opts.classes.contains(c))
}

/// The distinct units the rows need (loose bbox is strict bbox).
fn plan(cov: &Coverage, opts: &EvalOptions) -> Vec<Unit> {
    let mut units: Vec<Unit> = Vec::new();
    for class in wanted_classes(opts) {
        for &set in &opts.overlaps {
            for metric in [Metric::Bbox, Metric::Bev, Metric::Box3d] {
                if !cov.evaluates(class, metric) {
                    continue;
                }
                for difficulty in Difficulty::ALL {
                    let u = Unit {
                        class,
                        geo: geo_of(metric),
                        difficulty,
                        thr: min_overlap(set, metric, class),
                        aos: metric == Metric::Bbox && cov.aos,
                    };
                    if !units.contains(&u) {
                        units.push(u);
                    }
                }
            }
        }
    }
    units
}

fn assemble(cov: &Coverage, opts: &EvalOptions, units: &[Unit], curves: &[UnitCurves]) -> Vec<ApRow> {
    let mut rows = Vec::new();
    for class in wanted_classes(opts) {
        for &set in &opts.overlaps {
            for metric in Metric::ALL {
                if !cov.evaluates(class, metric) {
                    continue;
                }
                for difficulty in Difficulty::ALL {
                    let thr = min_overlap(set, metric, class);
                    let k = units
                        .iter()
                        .position(|u| {
                            u.class == class && u.geo == geo_of(metric) && u.difficulty == difficulty && u.thr == thr
                        })
                        .expect("planned unit");
                    let raw =
                        if metric == Metric::Aos { curves[k].aos.expect("aos planned") } else { curves[k].precision };
                    rows.push(row(class, metric, difficulty, set, thr, &raw));
                }
            }
        }
    }
    rows
}

fn row(
    class: Class,
    metric: Metric,
    difficulty: Difficulty,
    overlap: OverlapSet,
    thr: f64,
    raw: &[f64; N_SAMPLE_PTS],
) -> ApRow {
    // The devkit's stats files hold "%f" of each value; every AP is computed from those.
    let curve = raw.map(|v| format!("{v:.6}").parse::<f64>().unwrap_or(f64::NAN));
    let ap_r40 = curve[1..].iter().sum::<f64>() / 40.0 * 100.0;
    let ap_r11 = curve.iter().step_by(4).sum::<f64>() / 11.0 * 100.0;
    ApRow { class, metric, difficulty, overlap, min_overlap: thr, curve, ap_r11, ap_r40 }
}

pub(crate) fn class_index(c: Class) -> usize {
    match c {
        Class::Car => 0,
        Class::Pedestrian => 1,
        Class::Cyclist => 2,
    }
}

/// The evaluated class a detection's type names (case-insensitive), as its index in [`EVAL_CLASSES`].
pub(crate) fn det_class_index(kind: &str) -> Option<usize> {
    EVAL_CLASSES.iter().position(|c| kind.eq_ignore_ascii_case(c.name()))
}

/// The devkit's `valid_class` of a ground-truth type for a class: 1 the class, 0 its neighbour,
/// -1 other.
pub(crate) fn gt_valid_class(kind: &str, class: Class) -> i32 {
    if kind.eq_ignore_ascii_case(class.name()) {
        1
    } else if (class == Class::Pedestrian && kind.eq_ignore_ascii_case("Person_sitting"))
        || (class == Class::Car && kind.eq_ignore_ascii_case("Van"))
    {
        0
    } else {
        -1
    }
}

/// The devkit's `ignored_gt`: 0 counted, 1 ignored (neighbour, or too hard), -1 other class.
#[inline]
pub(crate) fn ignored_gt(valid_class: i32, height: f64, occ: i32, trunc: f64, d: Difficulty) -> i32 {
    let ignore = occ > d.max_occlusion() || trunc > d.max_truncation() || height <= d.min_height() as f64;
    if valid_class == 1 && !ignore {
        0
    } else if valid_class == 0 || (ignore && valid_class == 1) {
        1
    } else {
        -1
    }
}

/// The devkit's detection height: `int32_t height = fabs(y1 - y2)`.
#[inline]
pub(crate) fn det_height(o: &Object) -> i32 {
    (o.bbox.y1 - o.bbox.y2).abs() as i32
}

/// The devkit's `ignored_det`: 1 too short (any type), 0 the class, -1 other.
#[inline]
pub(crate) fn ignored_det(is_class: bool, height: i32, d: Difficulty) -> i32 {
    if height < d.min_height() {
        1
    } else if is_class {
        0
    } else {
        -1
    }
}

/// The devkit's `getThresholds`: sorts `v` descending and picks the scores closest to the 41
/// recall positions.
#[allow(clippy::needless_range_loop)] // as the devkit's loop
pub(crate) fn get_thresholds(v: &mut [f64], n_gt: f64) -> Vec<f64> {
    v.sort_unstable_by(|a, b| b.total_cmp(a));
    let mut t = Vec::new();
    let mut current = 0.0f64;
    let n = v.len();
    for i in 0..n {
        let l = (i + 1) as f64 / n_gt;
        let r = if i + 1 < n { (i + 2) as f64 / n_gt } else { l };
        if (r - current) < (current - l) && i + 1 < n {
            continue;
        }
        t.push(v[i]);
        current += 1.0 / (N_SAMPLE_PTS as f64 - 1.0);
    }
    // More than 41 would be written out of bounds by the devkit and never reach its output.
    t.truncate(N_SAMPLE_PTS);
    t
}

/// TP / FP / FN and the orientation-similarity sum at one threshold.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Pr {
    pub tp: i64,
    pub fp: i64,
    pub fn_: i64,
    pub similarity: f64,
}

/// The devkit's `std::max_element` from `i` to the end (first maximum by `<`).
fn max_from(v: &[f64]) -> f64 {
    let mut best = v[0];
    for &x in &v[1..] {
        if best < x {
            best = x;
        }
    }
    best
}

/// Precision and AOS per threshold, then the max-to-the-right filter over all 41 positions.
pub(crate) fn curves(pr: &[Pr], aos: bool) -> UnitCurves {
    let mut precision = [0.0; N_SAMPLE_PTS];
    let mut a = [0.0; N_SAMPLE_PTS];
    for (i, p) in pr.iter().enumerate().take(N_SAMPLE_PTS) {
        precision[i] = p.tp as f64 / (p.tp + p.fp) as f64;
        a[i] = p.similarity / (p.tp + p.fp) as f64;
    }
    for i in 0..pr.len().min(N_SAMPLE_PTS) {
        precision[i] = max_from(&precision[i..]);
        a[i] = max_from(&a[i..]);
    }
    UnitCurves { precision, aos: aos.then_some(a) }
}

/// Threads [`evaluate`] uses (rayon's global pool).
pub fn thread_count() -> usize {
    rayon::current_num_threads()
}
