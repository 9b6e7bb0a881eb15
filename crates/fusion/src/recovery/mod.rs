//! Detection Recovery: 3D boxes for the objects the LiDAR branch missed, from the stereo frustums
//! of the 2D boxes that Bbox Matching left unassigned (the paper's Algorithm 1, with the released
//! code's values: see ../shared/reference/RELEASED_CODE_FACTS.md, "Detection Recovery").
//!
//! 1. Epipolar pairing ([`pairing`]): cost = sum over the 4 corners of the distance of the right
//!    corner to the epipolar line of the left one; Car pairs only with Car (gated entries cost
//!    max + 1); linear sum assignment, all min(N, M) pairs kept (an optional distance gate).
//! 2. Frustum proposal: both boxes enlarged by `enlarge` (half on each side), the points inside
//!    both frustums ([`point_ops::PointOps::frustum_crop`]); kept with more than `p_min`.
//! 3. Points become (x, y, z, intensity, L) in the frustum frame ([`frustum`]); the
//!    [`crate::localizer::Localizer`] regresses a box.
//! 4. Verification ([`score`]): the box's unclamped projections must overlap an ORIGINAL 2D box
//!    with IoU > `tau_r` in at least one view; label from the two views, score
//!    s_RGB * IoU_left * IoU_right.

pub mod frustum;
pub mod pairing;
pub mod score;

use crate::localizer::{Frustum, Localizer};
use point_ops::PointOps;
use geometry::{fundamental_matrix, Box2d, Calib, Det2d, Det3d, ImageSize};

/// Every number of Detection Recovery; defaults are the paper's / the released code's.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RecoveryConfig {
    /// Enlargement of both 2D boxes before the frustum crop: this fraction of the width and of
    /// the height in total (half on each side), centre fixed. Release: 0.05.
    pub enlarge: f64,
    /// A proposal is localized only with MORE than this many points. Release: 10.
    pub p_min: usize,
    /// A recovered box is kept when max(IoU_left, IoU_right) > tau_r. Release: 0.3.
    pub tau_r: f64,
    /// Class prior of the probabilistic ensemble (s_l * s_r / prior when the views agree).
    /// Release: 1/3. Not a key of its own in the TOML: the pipeline sets it from
    /// `semantic.prior`, so that one prior serves both ensembles.
    #[serde(skip)]
    pub prior: f64,
    /// Car boxes pair only with Car boxes (gated entries cost max + 1). Release: true.
    pub class_gate: bool,
    /// Optional distance gate: drop pairs whose epipolar cost (pixels, summed over the four
    /// corners) exceeds this. Release: none (all min(N, M) pairs are kept).
    pub max_pair_cost: Option<f64>,
    /// Clamp the recovered box's projections to the image before the IoUs of verification and
    /// score. Release: false (unclamped), which rejects truncated objects: the 2D detections are
    /// clamped to the image, so even the ground-truth box of a car cut by the image border
    /// overlaps its own 2D box by less than tau_r (KITTI 000107's nearest car: 0.19 / 0.25).
    /// hlcf's default: true, so that truncated objects can be recovered; `FusionConfig::paper()`
    /// sets the release's false.
    pub clamp_projection: bool,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        RecoveryConfig {
            enlarge: 0.05,
            p_min: 10,
            tau_r: 0.3,
            prior: 1.0 / 3.0,
            class_gate: true,
            max_pair_cost: None,
            clamp_projection: true,
        }
    }
}

/// One frame's input to Detection Recovery.
pub struct RecoveryInput<'a> {
    pub calib: &'a Calib,
    pub left_size: ImageSize,
    pub right_size: ImageSize,
    /// Range- and FOV-filtered LiDAR points (x, y, z, intensity).
    pub points: &'a [[f32; 4]],
    /// The 2D boxes of each view that Bbox Matching left unassigned.
    pub left: &'a [Det2d],
    pub right: &'a [Det2d],
}

#[derive(Debug, Clone, Default)]
pub struct RecoveryStats {
    /// Left-right pairs formed by the epipolar assignment.
    pub pairs: usize,
    /// Proposals with more than p_min points (sent to the localizer).
    pub frustums_kept: usize,
    /// Boxes that passed verification.
    pub recovered: usize,
    /// The localizer's error, if it failed (then nothing is recovered, and the frame must be
    /// reported as failed, not as one without recoveries).
    pub localizer_error: Option<String>,
}

/// Where a recovered box came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecoveryLink {
    /// Indices into `RecoveryInput::left` / `right`.
    pub left: usize,
    pub right: usize,
    /// IoU of the box's unclamped projection with the original 2D box of each view.
    pub iou_left: f64,
    pub iou_right: f64,
    /// Points in the stereo frustum the box was localized from.
    pub frustum_points: usize,
}

pub struct RecoveryOutput {
    /// Recovered boxes, LiDAR frame, with the recovered label and final score.
    pub dets: Vec<Det3d>,
    pub stats: RecoveryStats,
    /// One per entry of `dets`, same order.
    pub links: Vec<RecoveryLink>,
}

/// Is a 2D detection usable: finite box and score, positive area, overlapping the image?
fn usable(d: &Det2d, size: ImageSize) -> bool {
    d.bbox.is_finite() && d.score.is_finite() && d.bbox.is_nonempty() && d.bbox.clamp(size.w(), size.h()).is_nonempty()
}

/// Epipolar pairing of the usable boxes: (left index, right index) into the given slices, by left
/// index. Boxes that are not finite, have no area or lie wholly outside their image take no part.
pub fn pair_boxes(
    calib: &Calib,
    left_size: ImageSize,
    right_size: ImageSize,
    left: &[Det2d],
    right: &[Det2d],
    cfg: &RecoveryConfig,
) -> Vec<(usize, usize)> {
    let li: Vec<usize> = (0..left.len()).filter(|&i| usable(&left[i], left_size)).collect();
    let ri: Vec<usize> = (0..right.len()).filter(|&i| usable(&right[i], right_size)).collect();
    if li.is_empty() || ri.is_empty() {
        return Vec::new();
    }
    let l: Vec<Det2d> = li.iter().map(|&i| left[i]).collect();
    let r: Vec<Det2d> = ri.iter().map(|&i| right[i]).collect();
    let f = fundamental_matrix(calib.p_of(geometry::View::Left), calib.p_of(geometry::View::Right));
    let raw = pairing::cost_matrix(&f, &l, &r);
    let mut cost = raw.clone();
    if cfg.class_gate {
        pairing::apply_class_gate(&mut cost, &l, &r);
    }
    let cols = r.len();
    crate::assign::linear_sum_assignment(&cost, l.len(), cols, false)
        .into_iter()
        // A pair on a non-finite cost (degenerate calibration) is no pair.
        .filter(|&(n, m)| raw[n * cols + m].is_finite())
        .filter(|&(n, m)| cfg.max_pair_cost.is_none_or(|g| raw[n * cols + m] <= g))
        .map(|(n, m)| (li[n], ri[m]))
        .collect()
}

/// Detection Recovery on one frame.
pub fn recover(input: &RecoveryInput, cfg: &RecoveryConfig, ops: &dyn PointOps, loc: &dyn Localizer) -> RecoveryOutput {
    let mut stats = RecoveryStats::default();
    let pairs = pair_boxes(input.calib, input.left_size, input.right_size, input.left, input.right, cfg);
    stats.pairs = pairs.len();
    if pairs.is_empty() {
        return RecoveryOutput { dets: Vec::new(), stats, links: Vec::new() };
    }

    let enlarged: Vec<(Box2d, Box2d)> = pairs
        .iter()
        .map(|&(n, m)| (input.left[n].bbox.enlarge(cfg.enlarge), input.right[m].bbox.enlarge(cfg.enlarge)))
        .collect();
    let crops = ops.frustum_crop(input.points, input.calib, &enlarged);

    let mut frustums = Vec::new();
    let mut meta = Vec::new();
    for (k, &(n, m)) in pairs.iter().enumerate() {
        let idx = crops.get(k).map(Vec::as_slice).unwrap_or(&[]);
        if idx.len() <= cfg.p_min {
            continue;
        }
        let (l, r) = (&input.left[n], &input.right[m]);
        let (class, s_rgb) = score::label_and_score(l, r, cfg.prior);
        let yaw = frustum::frustum_yaw(input.calib, &l.bbox);
        let points = frustum::frustum_points(input.calib, input.points, idx, &l.bbox, &r.bbox, yaw);
        frustums.push(Frustum {
            points,
            class,
            left: l.bbox,
            right: r.bbox,
            left_size: input.left_size,
            right_size: input.right_size,
            yaw,
            calib: input.calib,
        });
        meta.push((n, m, class, s_rgb, idx.len()));
    }
    stats.frustums_kept = frustums.len();

    let boxes = if frustums.is_empty() {
        Vec::new()
    } else {
        match loc.localize_batch(&frustums) {
            Ok(b) if b.len() == frustums.len() => b,
            Ok(b) => {
                stats.localizer_error = Some(format!("the localizer gave {} answers for {} frustums", b.len(), frustums.len()));
                return RecoveryOutput { dets: Vec::new(), stats, links: Vec::new() };
            }
            Err(e) => {
                stats.localizer_error = Some(e);
                return RecoveryOutput { dets: Vec::new(), stats, links: Vec::new() };
            }
        }
    };
    let mut dets = Vec::new();
    let mut links = Vec::new();
    for ((fr, b), &(n, m, class, s_rgb, frustum_points)) in frustums.iter().zip(boxes).zip(&meta) {
        let Some(b) = b.filter(|b| b.is_finite()) else { continue };
        let b = frustum::from_frustum_frame(&b, fr.yaw);
        let sizes = cfg.clamp_projection.then_some((input.left_size, input.right_size));
        let (iou_left, iou_right) = score::projection_ious(input.calib, &b, &fr.left, &fr.right, sizes);
        if !score::verified(iou_left, iou_right, cfg.tau_r) {
            continue;
        }
        dets.push(Det3d { bbox: b, class, score: score::final_score(s_rgb, iou_left, iou_right) });
        links.push(RecoveryLink { left: n, right: m, iou_left, iou_right, frustum_points });
    }
    stats.recovered = dets.len();
    RecoveryOutput { dets, stats, links }
}
