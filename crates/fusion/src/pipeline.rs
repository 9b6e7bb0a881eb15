//! The fusion of one frame: score calibration and thresholds -> Bbox Matching -> Detection
//! Recovery (when right-image detections and points exist) -> Semantic Fusion, each step switchable
//! ([`crate::config::Modules`]).

use crate::config::{FusionConfig, Unmatched};
use crate::localizer::Localizer;
use crate::matching::{match_boxes, LidarStatus, ViewInput};
use point_ops::PointOps;
use crate::recovery::{recover, RecoveryInput};
use crate::recovered_model::RecoveredEvidence;
use crate::score_model::{BoxEvidence, ScoreModel, ViewEvidence};
use crate::semantic::{self, Labelled};
use geometry::{Calib, Det2d, Det3d, ImageSize, View};
use serde::Serialize;

/// One frame's inputs. Scores are the detectors' own; the configuration calibrates them.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a> {
    pub calib: &'a Calib,
    pub left_size: ImageSize,
    /// Size of image_3; `None`: taken equal to the left size.
    pub right_size: Option<ImageSize>,
    pub lidar: &'a [Det3d],
    pub left: &'a [Det2d],
    /// Right-image detections; `None` when the RGB detector did not run on image_3.
    pub right: Option<&'a [Det2d]>,
    /// Range- and FOV-filtered LiDAR points; `None` when the frame has none (no recovery).
    pub points: Option<&'a [[f32; 4]]>,
}

/// Where a fused detection comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Origin {
    /// The LiDAR detection of this index in [`FrameInput::lidar`]; `left` / `right`: the index in
    /// [`FrameInput::left`] / [`FrameInput::right`] of the 2D box matched to it, if any.
    Lidar { index: usize, left: Option<usize>, right: Option<usize> },
    /// Recovered from a stereo pair of unmatched 2D boxes.
    Recovered,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedDet {
    pub det: Det3d,
    pub origin: Origin,
}

/// What happened in one frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FrameStats {
    /// LiDAR boxes given.
    pub lidar_in: usize,
    /// ... discarded by the per-class LiDAR score threshold, or not finite.
    pub lidar_below_threshold: usize,
    /// ... matched in at least one view.
    pub lidar_matched: usize,
    /// ... in view but matched in none, and removed.
    pub lidar_removed: usize,
    /// ... in view but matched in none, and kept down-weighted (`unmatched = "keep_downweighted"`).
    pub lidar_kept_unmatched: usize,
    /// ... in view of no image (dropped).
    pub lidar_out_of_view: usize,
    /// ... output (matched, kept, or everything that passed the threshold when matching is off).
    pub lidar_out: usize,
    /// Matched boxes whose label Semantic Fusion changed.
    pub relabelled: usize,
    /// 2D boxes given, left and right.
    pub left_in: usize,
    pub right_in: usize,
    /// ... discarded by the per-class RGB score threshold.
    pub rgb_below_threshold: usize,
    /// ... not finite, or empty once clamped to the image.
    pub rgb_invalid: usize,
    /// ... matched to a LiDAR box, per view.
    pub left_matched: usize,
    pub right_matched: usize,
    /// ... left unassigned (input of Detection Recovery), per view.
    pub left_unassigned: usize,
    pub right_unassigned: usize,
    /// Whether Detection Recovery ran, and if not, why.
    pub recovery: RecoveryRun,
    /// Stereo pairs formed, frustums kept (> p_min points), boxes recovered.
    pub pairs: usize,
    pub frustums_kept: usize,
    pub recovered: usize,
    /// Detections output.
    pub out: usize,
    /// Set when the localizer failed: the frame has failed (see `RecoveryStats`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub localizer_error: Option<String>,
}

/// Whether Detection Recovery ran on a frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RecoveryRun {
    Ran,
    /// `modules.recovery = false`.
    #[default]
    Off,
    /// No right-image detections (none exist for the published 2D sets).
    NoRightDetections,
    /// No point cloud for the frame.
    NoPoints,
}

impl std::ops::AddAssign<&FrameStats> for FrameStats {
    fn add_assign(&mut self, o: &FrameStats) {
        self.lidar_in += o.lidar_in;
        self.lidar_below_threshold += o.lidar_below_threshold;
        self.lidar_matched += o.lidar_matched;
        self.lidar_removed += o.lidar_removed;
        self.lidar_kept_unmatched += o.lidar_kept_unmatched;
        self.lidar_out_of_view += o.lidar_out_of_view;
        self.lidar_out += o.lidar_out;
        self.relabelled += o.relabelled;
        self.left_in += o.left_in;
        self.right_in += o.right_in;
        self.rgb_below_threshold += o.rgb_below_threshold;
        self.rgb_invalid += o.rgb_invalid;
        self.left_matched += o.left_matched;
        self.right_matched += o.right_matched;
        self.left_unassigned += o.left_unassigned;
        self.right_unassigned += o.right_unassigned;
        self.pairs += o.pairs;
        self.frustums_kept += o.frustums_kept;
        self.recovered += o.recovered;
        self.out += o.out;
    }
}

/// Wall time of each module on one frame (`hlcf detect` and `hlcf bench` report them).
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    /// Bbox Matching: projections and the assignment in each view.
    pub matching: std::time::Duration,
    /// Semantic Fusion of the matched boxes' labels and scores.
    pub semantic: std::time::Duration,
    /// Detection Recovery: stereo pairing, frustums, the localizer, verification.
    pub recovery: std::time::Duration,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameOutput {
    pub dets: Vec<FusedDet>,
    pub stats: FrameStats,
}

/// Calibrate scores and apply the per-class thresholds; returns the kept detections (with
/// calibrated scores) and their indices in the input.
fn prepare_lidar(dets: &[Det3d], cfg: &FusionConfig) -> (Vec<Det3d>, Vec<usize>) {
    let mut kept = Vec::with_capacity(dets.len());
    let mut idx = Vec::with_capacity(dets.len());
    for (i, d) in dets.iter().enumerate() {
        let s = cfg.lidar.calibrate(d.score);
        if d.bbox.is_finite() && s.is_finite() && cfg.lidar.passes(d.class, s) {
            kept.push(Det3d { score: s, ..*d });
            idx.push(i);
        }
    }
    (kept, idx)
}

fn prepare_2d(dets: &[Det2d], cfg: &FusionConfig) -> (Vec<Det2d>, Vec<usize>) {
    let mut kept = Vec::with_capacity(dets.len());
    let mut idx = Vec::with_capacity(dets.len());
    for (i, d) in dets.iter().enumerate() {
        let s = cfg.rgb.calibrate(d.score);
        if s.is_finite() && cfg.rgb.passes(d.class, s) {
            kept.push(Det2d { score: s, ..*d });
            idx.push(i);
        }
    }
    (kept, idx)
}

/// Fuse one frame. `ops` and `loc` are used by Detection Recovery only.
pub fn fuse_frame(input: &FrameInput, cfg: &FusionConfig, ops: &dyn PointOps, loc: &dyn Localizer) -> FrameOutput {
    fuse_frame_with(input, cfg, Some((ops, loc)), None, Evidence::None).0
}

/// [`fuse_frame`] (or [`fuse_frame_scored`] with a model), with each module's wall time.
pub fn fuse_frame_timed(
    input: &FrameInput,
    cfg: &FusionConfig,
    model: Option<&ScoreModel>,
    ops: &dyn PointOps,
    loc: &dyn Localizer,
) -> (FrameOutput, StageTimes) {
    let ev = match model {
        Some(m) if m.uses_points() => Evidence::WithPoints(ops),
        Some(_) => Evidence::Plain,
        None => Evidence::None,
    };
    let (out, _, times) = fuse_frame_with(input, cfg, Some((ops, loc)), model, ev);
    (out, times)
}

/// Bbox Matching + Semantic Fusion only (Detection Recovery off whatever the configuration says):
/// what the benchmark times.
pub fn match_and_fuse(input: &FrameInput, cfg: &FusionConfig) -> FrameOutput {
    fuse_frame_with(input, cfg, None, None, Evidence::None).0
}

/// [`fuse_frame`] with a fitted score model: it replaces the rule-based score of every LiDAR box
/// the pipeline outputs whose class it has a model for, and of every recovered box whose class
/// its recovered-box part has a model for (matching, recovery and labels unchanged). `ops` also counts the points inside the boxes
/// when the model uses them (`input.points` must then be given).
pub fn fuse_frame_scored(input: &FrameInput, cfg: &FusionConfig, model: &ScoreModel, ops: &dyn PointOps, loc: &dyn Localizer) -> FrameOutput {
    let ev = if model.uses_points() { Evidence::WithPoints(ops) } else { Evidence::Plain };
    fuse_frame_with(input, cfg, Some((ops, loc)), Some(model), ev).0
}

/// [`match_and_fuse`] with a fitted score model (no recovery, no points): what the benchmark times.
pub fn match_and_fuse_scored(input: &FrameInput, cfg: &FusionConfig, model: &ScoreModel) -> FrameOutput {
    fuse_frame_with(input, cfg, None, Some(model), Evidence::Plain).0
}

/// The evidence of every LiDAR box the pipeline outputs (Bbox Matching only, rule-based scores):
/// the rows a score model is fitted on, as (index in `input.lidar`, evidence). `points`: count the
/// points inside the boxes with it (needs `input.points`).
pub fn lidar_evidence(input: &FrameInput, cfg: &FusionConfig, points: Option<&dyn PointOps>) -> Vec<(usize, BoxEvidence)> {
    fit_evidence(input, cfg, None, points).lidar
}

/// A frame's rows for a score model's fit.
#[derive(Debug, Clone, Default)]
pub struct FitEvidence {
    /// Per LiDAR box output: its index in `input.lidar` and its evidence.
    pub lidar: Vec<(usize, BoxEvidence)>,
    /// Per recovered box (with `rec` given and recovery running): the box and its evidence.
    pub recovered: Vec<(Det3d, RecoveredEvidence)>,
}

/// The evidence of the LiDAR boxes (see [`lidar_evidence`]) and, with `rec`, of the boxes
/// Detection Recovery adds (rule-based scores throughout).
pub fn fit_evidence(
    input: &FrameInput,
    cfg: &FusionConfig,
    rec: Option<(&dyn PointOps, &dyn Localizer)>,
    points: Option<&dyn PointOps>,
) -> FitEvidence {
    let ev = match points {
        Some(ops) => Evidence::WithPoints(ops),
        None => Evidence::Plain,
    };
    let (out, ev, _) = fuse_frame_with(input, cfg, rec, None, ev);
    let mut lidar = Vec::new();
    let mut rec_dets = Vec::new();
    for d in &out.dets {
        match d.origin {
            Origin::Lidar { index, .. } => lidar.push(index),
            Origin::Recovered => rec_dets.push(d.det),
        }
    }
    FitEvidence { lidar: lidar.into_iter().zip(ev.lidar).collect(), recovered: rec_dets.into_iter().zip(ev.recovered).collect() }
}

/// The evidence gathered while fusing a frame.
#[derive(Default)]
struct Gathered {
    lidar: Vec<BoxEvidence>,
    recovered: Vec<RecoveredEvidence>,
}

/// Whether (and how) the evidence of the LiDAR boxes is gathered.
#[derive(Clone, Copy)]
enum Evidence<'a> {
    None,
    Plain,
    WithPoints(&'a dyn PointOps),
}

fn evidence_of(m: &crate::matching::MatchResult, i: usize, d: &Det3d, views: &[ViewInput]) -> BoxEvidence {
    let view = |k: usize| -> ViewEvidence {
        match m.views.get(k) {
            Some(v) => ViewEvidence {
                in_view: v.projected[i].is_some(),
                matched: v.lidar_to_2d[i].map(|(j, iou)| (views[k].dets[j].class, views[k].dets[j].score, iou)),
            },
            None => ViewEvidence::default(),
        }
    };
    let height_px = m.views.iter().find_map(|v| v.projected[i]).map_or(0.0, |b| b.height());
    BoxEvidence {
        class: d.class,
        score: d.score,
        left: view(0),
        right: view(1),
        height_px,
        distance: d.bbox.x.hypot(d.bbox.y),
        points: None,
    }
}

fn fuse_frame_with(
    input: &FrameInput,
    cfg: &FusionConfig,
    rec: Option<(&dyn PointOps, &dyn Localizer)>,
    model: Option<&ScoreModel>,
    evidence: Evidence,
) -> (FrameOutput, Gathered, StageTimes) {
    let mut times = StageTimes::default();
    let mut ev_out: Vec<BoxEvidence> = Vec::new();
    let mut st = FrameStats {
        lidar_in: input.lidar.len(),
        left_in: input.left.len(),
        right_in: input.right.map_or(0, |r| r.len()),
        ..Default::default()
    };
    let (lidar, lidar_idx) = prepare_lidar(input.lidar, cfg);
    st.lidar_below_threshold = input.lidar.len() - lidar.len();
    let (left, left_idx) = prepare_2d(input.left, cfg);
    let (right, right_idx) = match input.right {
        Some(r) if cfg.matching.use_right => {
            let (d, i) = prepare_2d(r, cfg);
            (Some(d), i)
        }
        _ => (None, Vec::new()),
    };
    st.rgb_below_threshold = (input.left.len() - left.len())
        + match (input.right, &right) {
            (Some(r), Some(rr)) => r.len() - rr.len(),
            _ => 0,
        };
    let right_size = input.right_size.unwrap_or(input.left_size);

    let mut out: Vec<FusedDet> = Vec::with_capacity(lidar.len());
    // 2D boxes that go to recovery (valid, unassigned).
    let (left_un, right_un): (Vec<Det2d>, Vec<Det2d>);

    if cfg.modules.matching {
        let mut views = vec![ViewInput { view: View::Left, size: input.left_size, dets: &left }];
        if let Some(r) = &right {
            views.push(ViewInput { view: View::Right, size: right_size, dets: r });
        }
        let t = std::time::Instant::now();
        let m = match_boxes(&lidar, input.calib, &views, cfg.matching.tau_b);
        times.matching += t.elapsed();
        for (i, d) in lidar.iter().enumerate() {
            let index = lidar_idx[i];
            match m.status[i] {
                LidarStatus::Matched => {
                    st.lidar_matched += 1;
                    let mut det = *d;
                    if cfg.modules.semantic {
                        let relabel = cfg.semantic.relabel;
                        let mut got = m.matches_of(i).zip(views.iter()).map(|(mk, v)| {
                            mk.map(|(k, _)| Labelled::new(v.dets[k].class, v.dets[k].score))
                                .filter(|l| relabel || l.class == d.class)
                        });
                        let l = got.next().flatten();
                        let r = got.next().flatten();
                        let t = std::time::Instant::now();
                        let f = semantic::fuse(Labelled::new(d.class, d.score), l, r, cfg.semantic.prior);
                        times.semantic += t.elapsed();
                        if f.class != d.class {
                            st.relabelled += 1;
                        }
                        det.class = f.class;
                        det.score = f.score;
                    }
                    if !matches!(evidence, Evidence::None) {
                        ev_out.push(evidence_of(&m, i, d, &views));
                    }
                    let l = m.views[0].lidar_to_2d[i].map(|(k, _)| left_idx[k]);
                    let r = m.views.get(1).and_then(|v| v.lidar_to_2d[i]).map(|(k, _)| right_idx[k]);
                    out.push(FusedDet { det, origin: Origin::Lidar { index, left: l, right: r } });
                }
                LidarStatus::Unmatched => match cfg.matching.unmatched {
                    Unmatched::KeepDownweighted if d.score >= cfg.matching.unmatched_min_score => {
                        st.lidar_kept_unmatched += 1;
                        let det = Det3d { score: d.score * cfg.matching.unmatched_weight, ..*d };
                        if !matches!(evidence, Evidence::None) {
                            ev_out.push(evidence_of(&m, i, d, &views));
                        }
                        out.push(FusedDet { det, origin: Origin::Lidar { index, left: None, right: None } });
                    }
                    _ => st.lidar_removed += 1,
                },
                LidarStatus::OutOfView => st.lidar_out_of_view += 1,
            }
        }
        st.rgb_invalid = m.views.iter().map(|v| v.invalid.len()).sum();
        st.left_matched = m.views[0].det2d_to_lidar.iter().filter(|x| x.is_some()).count();
        st.left_unassigned = m.views[0].unassigned.len();
        left_un = m.views[0].unassigned.iter().map(|&k| Det2d { bbox: m.views[0].clamped[k], ..left[k] }).collect();
        if let (Some(v), Some(r)) = (m.views.get(1), &right) {
            st.right_matched = v.det2d_to_lidar.iter().filter(|x| x.is_some()).count();
            st.right_unassigned = v.unassigned.len();
            right_un = v.unassigned.iter().map(|&k| Det2d { bbox: v.clamped[k], ..r[k] }).collect();
        } else {
            right_un = Vec::new();
        }
    } else {
        for (i, d) in lidar.iter().enumerate() {
            out.push(FusedDet { det: *d, origin: Origin::Lidar { index: lidar_idx[i], left: None, right: None } });
        }
        let valid = |dets: &[Det2d], size: ImageSize| -> Vec<Det2d> {
            dets.iter()
                .filter_map(|d| {
                    let b = d.bbox.clamp(size.w(), size.h());
                    (b.is_finite() && b.is_nonempty()).then_some(Det2d { bbox: b, ..*d })
                })
                .collect()
        };
        left_un = valid(&left, input.left_size);
        right_un = right.as_deref().map(|r| valid(r, right_size)).unwrap_or_default();
        st.rgb_invalid = left.len() - left_un.len() + right.as_ref().map_or(0, |r| r.len() - right_un.len());
        st.left_unassigned = left_un.len();
        st.right_unassigned = right_un.len();
    }
    st.lidar_out = out.len();
    // The score model, on the LiDAR boxes output so far (with matching on, each has its evidence).
    if ev_out.len() == out.len() && !ev_out.is_empty() {
        if let (Evidence::WithPoints(ops), Some(pts)) = (evidence, input.points) {
            let boxes: Vec<geometry::Box3d> = out.iter().map(|f| f.det.bbox).collect();
            let (counts, _) = ops.points_in_boxes(pts, &boxes);
            for (e, c) in ev_out.iter_mut().zip(counts) {
                e.points = Some(c);
            }
        }
        if let Some(md) = model {
            for (f, e) in out.iter_mut().zip(&ev_out) {
                if let Some(s) = md.score(e) {
                    f.det.score = s;
                }
            }
        }
    }

    let mut recovered_ev: Vec<RecoveredEvidence> = Vec::new();
    st.recovery = if !cfg.modules.recovery || rec.is_none() {
        RecoveryRun::Off
    } else if right.is_none() {
        RecoveryRun::NoRightDetections
    } else if input.points.is_none() {
        RecoveryRun::NoPoints
    } else {
        RecoveryRun::Ran
    };
    if let (RecoveryRun::Ran, Some((ops, loc)), false) = (st.recovery, rec, left_un.is_empty() || right_un.is_empty()) {
        let rin = RecoveryInput {
            calib: input.calib,
            left_size: input.left_size,
            right_size,
            points: input.points.unwrap_or(&[]),
            left: &left_un,
            right: &right_un,
        };
        let rcfg = crate::recovery::RecoveryConfig { prior: cfg.semantic.prior, ..cfg.recovery.clone() };
        let t = std::time::Instant::now();
        let mut r = recover(&rin, &rcfg, ops, loc);
        times.recovery += t.elapsed();
        st.pairs = r.stats.pairs;
        st.frustums_kept = r.stats.frustums_kept;
        st.recovered = r.dets.len();
        st.localizer_error = r.stats.localizer_error.take();
        let scores = model.filter(|m| m.scores_recovered());
        if !r.dets.is_empty() && (scores.is_some() || !matches!(evidence, Evidence::None)) {
            recovered_ev = recovered_evidence(&rin, &r, cfg.semantic.prior, ops);
            if let Some(md) = scores {
                for (d, e) in r.dets.iter_mut().zip(&recovered_ev) {
                    if let Some(s) = md.score_recovered(e) {
                        d.score = s;
                    }
                }
            }
        }
        out.extend(r.dets.into_iter().map(|det| FusedDet { det, origin: Origin::Recovered }));
    }
    st.out = out.len();
    (FrameOutput { dets: out, stats: st }, Gathered { lidar: ev_out, recovered: recovered_ev }, times)
}


/// The evidence of each recovered box of `r` (same order): its pair's 2D scores and classes, the
/// verification IoUs, the frustum's points and the points inside the box.
fn recovered_evidence(rin: &RecoveryInput, r: &crate::recovery::RecoveryOutput, prior: f64, ops: &dyn PointOps) -> Vec<RecoveredEvidence> {
    let boxes: Vec<geometry::Box3d> = r.dets.iter().map(|d| d.bbox).collect();
    let (counts, _) = ops.points_in_boxes(rin.points, &boxes);
    r.dets
        .iter()
        .zip(&r.links)
        .zip(counts)
        .map(|((d, link), box_points)| {
            let (l, rr) = (&rin.left[link.left], &rin.right[link.right]);
            let (_, rgb_score) = crate::recovery::score::label_and_score(l, rr, prior);
            RecoveredEvidence {
                class: d.class,
                rgb_score,
                views_agree: l.class == rr.class,
                iou_left: link.iou_left,
                iou_right: link.iou_right,
                frustum_points: link.frustum_points as u32,
                box_points,
                height_px: l.bbox.height(),
                distance: d.bbox.x.hypot(d.bbox.y),
            }
        })
        .collect()
}
