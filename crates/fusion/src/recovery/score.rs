//! Label, score and geometric verification of a recovered box.

use geometry::{iou_2d, Box2d, Box3d, Calib, Class, Det2d, ImageSize, View};

/// The label and RGB score of a stereo pair: both views agree -> that label and
/// `s_l * s_r / prior`; they disagree -> the label and score of the more confident view
/// (the left one on a tie).
pub fn label_and_score(left: &Det2d, right: &Det2d, prior: f64) -> (Class, f64) {
    use crate::semantic::{fuse_views, Labelled};
    let f = fuse_views(Labelled::new(left.class, left.score), Labelled::new(right.class, right.score), prior);
    (f.class, f.score)
}

/// IoU of the box's projection into each view with that view's ORIGINAL image box: unclamped
/// (the release), or clamped to the images when `clamp_to` gives their sizes (left, right).
/// A view the box is wholly behind (or, clamped, out of), or a non-finite IoU, gives 0.
pub fn projection_ious(
    calib: &Calib,
    b: &Box3d,
    left: &Box2d,
    right: &Box2d,
    clamp_to: Option<(ImageSize, ImageSize)>,
) -> (f64, f64) {
    let iou = |view: View, target: &Box2d| {
        let proj = match (clamp_to, view) {
            (None, _) => calib.project_box_unclamped(view, b),
            (Some((s, _)), View::Left) => calib.project_box(view, b, s),
            (Some((_, s)), View::Right) => calib.project_box(view, b, s),
        };
        proj.map(|p| iou_2d(&p, target)).filter(|v| v.is_finite()).unwrap_or(0.0)
    };
    (iou(View::Left, left), iou(View::Right, right))
}

/// The geometric consistency check: keep when max(IoU_left, IoU_right) > tau_r (strict).
pub fn verified(iou_left: f64, iou_right: f64, tau_r: f64) -> bool {
    iou_left.max(iou_right) > tau_r
}

/// The final score of a recovered box: s_RGB * IoU_left * IoU_right.
pub fn final_score(s_rgb: f64, iou_left: f64, iou_right: f64) -> f64 {
    s_rgb * iou_left * iou_right
}
