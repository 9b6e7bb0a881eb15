//! Bbox Matching: LiDAR 3D boxes against the 2D boxes of each image (paper Sec. 3.1, Alg. 1).
//!
//! Per view: the 8 corners of every 3D box go through `P * R0_rect * Tr_velo_to_cam`
//! ([`Calib::project_box`], which clips the box at a near plane, so a box reaching behind the camera
//! still projects correctly and one wholly behind it is out of view: the fix to the release); the
//! axis-aligned hull is clamped to the image; a box is in view if the clamped hull is non-empty.
//! Then plain IoU (no +1) between in-view projections and 2D boxes, a linear sum assignment that
//! maximises the total IoU, and a pair counts if IoU > `tau_b` (strict). Class is ignored.
//!
//! 3D boxes matched in at least one view go on to Semantic Fusion; in-view boxes matched in no view
//! are LiDAR false positives ([`LidarStatus::Unmatched`], removed by the paper); boxes in view of no
//! image are [`LidarStatus::OutOfView`] (dropped); 2D boxes left unassigned go to Detection
//! Recovery.
//!
//! 2D boxes are clamped to their image before matching; a 2D box that is not finite or empty after
//! clamping (degenerate, wholly outside the image) takes part in nothing and is counted in
//! [`ViewMatch::invalid`].

use crate::assign::linear_sum_assignment;
use geometry::{iou_2d, Box2d, Calib, Det2d, Det3d, ImageSize, View};

/// One image's detections for matching.
#[derive(Debug, Clone, Copy)]
pub struct ViewInput<'a> {
    pub view: View,
    pub size: ImageSize,
    pub dets: &'a [Det2d],
}

/// The outcome for one view.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ViewMatch {
    /// Per 3D box: its clamped projection into this image, `None` when out of view.
    pub projected: Vec<Option<Box2d>>,
    /// Per 3D box: the 2D box it is matched to (index into the view's detections) and the IoU.
    pub lidar_to_2d: Vec<Option<(usize, f64)>>,
    /// Per 2D box: the 3D box it is matched to.
    pub det2d_to_lidar: Vec<Option<usize>>,
    /// Indices of the valid 2D boxes that no 3D box was matched to (input of Detection Recovery).
    pub unassigned: Vec<usize>,
    /// Indices of the 2D boxes that are not finite or empty once clamped to the image.
    pub invalid: Vec<usize>,
    /// The 2D boxes clamped to the image (the valid ones are what was matched).
    pub clamped: Vec<Box2d>,
}

/// What Bbox Matching decided for one 3D box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LidarStatus {
    /// Matched (IoU > tau_b) in at least one view.
    Matched,
    /// In view of at least one image, matched in none: a LiDAR false positive to the paper.
    Unmatched,
    /// In view of no image (or wholly behind the camera, or not finite).
    OutOfView,
}

/// The outcome for all views.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchResult {
    /// One entry per view given, in the order given.
    pub views: Vec<ViewMatch>,
    /// Per 3D box.
    pub status: Vec<LidarStatus>,
}

impl MatchResult {
    /// Per view, the 2D detection matched to 3D box `i` (its index in that view's input) and the IoU.
    pub fn matches_of(&self, i: usize) -> impl Iterator<Item = Option<(usize, f64)>> + '_ {
        self.views.iter().map(move |v| v.lidar_to_2d[i])
    }
}

/// Match one view: projections of `lidar` into `view` against its 2D detections.
pub fn match_view(lidar: &[Det3d], calib: &Calib, input: &ViewInput, tau_b: f64) -> ViewMatch {
    let (w, h) = (input.size.w(), input.size.h());
    let projected: Vec<Option<Box2d>> = lidar
        .iter()
        .map(|d| if d.bbox.is_finite() { calib.project_box(input.view, &d.bbox, input.size) } else { None })
        .collect();
    let clamped: Vec<Box2d> = input.dets.iter().map(|d| d.bbox.clamp(w, h)).collect();
    let mut invalid = Vec::new();
    let mut valid2d = Vec::with_capacity(clamped.len());
    for (k, b) in clamped.iter().enumerate() {
        if b.is_finite() && b.is_nonempty() && input.dets[k].score.is_finite() {
            valid2d.push(k);
        } else {
            invalid.push(k);
        }
    }
    let rows: Vec<usize> = (0..lidar.len()).filter(|&i| projected[i].is_some()).collect();
    let mut lidar_to_2d = vec![None; lidar.len()];
    let mut det2d_to_lidar = vec![None; input.dets.len()];
    if !rows.is_empty() && !valid2d.is_empty() {
        let nc = valid2d.len();
        let mut cost = Vec::with_capacity(rows.len() * nc);
        for &i in &rows {
            let p = projected[i].as_ref().expect("in-view rows only");
            for &k in &valid2d {
                cost.push(iou_2d(p, &clamped[k]));
            }
        }
        for (r, c) in linear_sum_assignment(&cost, rows.len(), nc, true) {
            let iou = cost[r * nc + c];
            // Strict, as the release: IoU == tau_b does not count. NaN never passes.
            if iou > tau_b {
                let (i, k) = (rows[r], valid2d[c]);
                lidar_to_2d[i] = Some((k, iou));
                det2d_to_lidar[k] = Some(i);
            }
        }
    }
    let unassigned = valid2d.iter().copied().filter(|&k| det2d_to_lidar[k].is_none()).collect();
    ViewMatch { projected, lidar_to_2d, det2d_to_lidar, unassigned, invalid, clamped }
}

/// Bbox Matching over all given views (left, and right when right detections exist).
pub fn match_boxes(lidar: &[Det3d], calib: &Calib, views: &[ViewInput], tau_b: f64) -> MatchResult {
    let views: Vec<ViewMatch> = views.iter().map(|v| match_view(lidar, calib, v, tau_b)).collect();
    let status = (0..lidar.len())
        .map(|i| {
            if views.iter().any(|v| v.lidar_to_2d[i].is_some()) {
                LidarStatus::Matched
            } else if views.iter().any(|v| v.projected[i].is_some()) {
                LidarStatus::Unmatched
            } else {
                LidarStatus::OutOfView
            }
        })
        .collect();
    MatchResult { views, status }
}
