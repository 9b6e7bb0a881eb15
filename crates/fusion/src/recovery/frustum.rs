//! The frustum frame, the Gaussian mask channel and camera rays.
//!
//! Frustum frame: the LiDAR frame turned about z by the yaw of the ray through the left box's
//! centre, so that the frustum's axis points along +x. Points go in by Rz(-yaw); a box predicted
//! in that frame comes back with centre Rz(yaw) c and heading + yaw.

use geometry::{wrap_angle, Box2d, Box3d, Calib, View};
use nalgebra::{Matrix3, Vector3};

/// Yaw (about the LiDAR z axis) of the ray through the centre of the left image box:
/// d = inv(P2[:, :3]) [uc, vc, 1], taken to the LiDAR frame as a direction, yaw = atan2(dy, dx).
/// 0 when P2 is singular or the box is not finite.
pub fn frustum_yaw(calib: &Calib, left: &Box2d) -> f64 {
    let (uc, vc) = left.centre();
    match pixel_ray(calib, View::Left, uc, vc) {
        Some((_, d)) => {
            let y = d.y.atan2(d.x);
            if y.is_finite() {
                y
            } else {
                0.0
            }
        }
        None => 0.0,
    }
}

/// The ray through pixel (u, v) of a view, in the LiDAR frame: (camera centre, direction).
/// The direction is inv(P[:, :3]) [u, v, 1] rotated to the LiDAR frame (not normalised; it points
/// away from the camera, into the scene). `None` when P[:, :3] is singular or the result is not
/// finite.
pub fn pixel_ray(calib: &Calib, view: View, u: f64, v: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let p = calib.p_of(view);
    let m: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
    let minv = m.try_inverse()?;
    let centre_rect = -(minv * p.column(3));
    let d_rect = minv * Vector3::new(u, v, 1.0);
    let o = calib.rect_to_lidar(centre_rect);
    let d = calib.rect_dir_to_lidar(d_rect);
    (o.iter().chain(d.iter()).all(|x| x.is_finite())).then_some((o, d))
}

/// A LiDAR-frame point into the frustum frame: Rz(-yaw) p.
pub fn point_to_frustum_frame(p: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2]]
}

/// A frustum-frame point back to the LiDAR frame: Rz(yaw) p.
pub fn point_from_frustum_frame(p: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]
}

/// A LiDAR-frame box into the frustum frame (what a localizer is trained to predict).
pub fn to_frustum_frame(b: &Box3d, yaw: f64) -> Box3d {
    let [x, y, z] = point_to_frustum_frame([b.x, b.y, b.z], yaw);
    Box3d { x, y, z, yaw: wrap_angle(b.yaw - yaw), ..*b }
}

/// A box predicted in the frustum frame back to the LiDAR frame: centre Rz(yaw) c, heading + yaw
/// (wrapped to [-pi, pi)).
pub fn from_frustum_frame(b: &Box3d, yaw: f64) -> Box3d {
    let [x, y, z] = point_from_frustum_frame([b.x, b.y, b.z], yaw);
    Box3d { x, y, z, yaw: wrap_angle(b.yaw + yaw), ..*b }
}

/// Frustum-PointPillars' Gaussian mask of an image point (u, v) for the ORIGINAL (not enlarged)
/// box with centre (xc, yc) and size (w, h):
/// L = exp(-(u - xc)^2 / (2 w^2) - (v - yc)^2 / (2 h^2)).
/// 0 when the box has no area or the result is not finite.
pub fn gaussian_mask(u: f64, v: f64, b: &Box2d) -> f64 {
    let (xc, yc) = b.centre();
    let (w, h) = (b.width(), b.height());
    if !(w > 0.0 && h > 0.0) {
        return 0.0;
    }
    let du = u - xc;
    let dv = v - yc;
    let l = (-(du * du) / (2.0 * w * w) - (dv * dv) / (2.0 * h * h)).exp();
    if l.is_finite() {
        l
    } else {
        0.0
    }
}

/// The mask channel of a LiDAR point: the max of [`gaussian_mask`] over the two views (a view
/// where the point is behind the camera contributes 0).
pub fn mask_channel(calib: &Calib, p: [f64; 3], left: &Box2d, right: &Box2d) -> f64 {
    let pt = Vector3::new(p[0], p[1], p[2]);
    let mut best = 0.0f64;
    for (view, b) in [(View::Left, left), (View::Right, right)] {
        let (u, v, d) = calib.project(view, pt);
        if d > 0.0 {
            best = best.max(gaussian_mask(u, v, b));
        }
    }
    best
}

/// The exponent of [`gaussian_mask`] for one view's box, with the divisions hoisted.
struct MaskTerm {
    m: [[f64; 4]; 3],
    xc: f64,
    yc: f64,
    /// 1 / (2 w^2), 1 / (2 h^2); `None` when the box has no area.
    k: Option<(f64, f64)>,
}

impl MaskTerm {
    fn new(calib: &Calib, view: View, b: &Box2d) -> Self {
        let p = calib.lidar_to_image(view);
        let m = [0, 1, 2].map(|r| [p[(r, 0)], p[(r, 1)], p[(r, 2)], p[(r, 3)]]);
        let (xc, yc) = b.centre();
        let (w, h) = (b.width(), b.height());
        let k = (w > 0.0 && h > 0.0).then(|| (1.0 / (2.0 * w * w), 1.0 / (2.0 * h * h)));
        MaskTerm { m, xc, yc, k }
    }
    /// ln L of the point in this view; -inf behind the camera or for a box without area.
    #[inline]
    #[allow(clippy::neg_cmp_op_on_partial_ord)] // deliberate: true for NaN
    fn exponent(&self, x: f64, y: f64, z: f64) -> f64 {
        let Some((ku, kv)) = self.k else { return f64::NEG_INFINITY };
        let q = |r: &[f64; 4]| r[0] * x + r[1] * y + r[2] * z + r[3];
        let d = q(&self.m[2]);
        if !(d > 0.0) {
            return f64::NEG_INFINITY;
        }
        let du = q(&self.m[0]) / d - self.xc;
        let dv = q(&self.m[1]) / d - self.yc;
        -(du * du) * ku - (dv * dv) * kv
    }
}

/// The frustum's points as the localizer sees them: `(x, y, z, intensity, L)` in the frustum frame,
/// for the given point indices (L = [`mask_channel`], computed with one `exp` per point:
/// max(exp a, exp b) = exp(max(a, b))).
pub fn frustum_points(
    calib: &Calib,
    points: &[[f32; 4]],
    indices: &[u32],
    left: &Box2d,
    right: &Box2d,
    yaw: f64,
) -> Vec<[f32; 5]> {
    let (tl, tr) = (MaskTerm::new(calib, View::Left, left), MaskTerm::new(calib, View::Right, right));
    let (s, c) = yaw.sin_cos();
    let mut out = Vec::with_capacity(indices.len());
    for &i in indices {
        let Some(p) = points.get(i as usize) else { continue };
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        let e = tl.exponent(x, y, z).max(tr.exponent(x, y, z));
        let l = if e.is_nan() { 0.0 } else { e.exp() };
        out.push([(c * x + s * y) as f32, (-s * x + c * y) as f32, z as f32, p[3], l as f32]);
    }
    out
}
