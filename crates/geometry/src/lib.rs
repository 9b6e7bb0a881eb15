//! One box convention for the whole project (the README's "Conventions"; docs/ARCHITECTURE.md).
//!
//! - LiDAR frame: x forward, y left, z up.
//! - [`Box3d`]: centre of the BOTTOM face, size (l, w, h), yaw around z (mmdet3d's
//!   `LiDARInstance3DBoxes`). KITTI's camera-frame labels are converted at the kitti crate's edge
//!   with [`Calib::box_from_camera`] / [`Calib::box_to_camera`].
//! - [`Box2d`]: (x1, y1, x2, y2) in pixels, IoU without the "+1".
//! - Classes: 0 Pedestrian, 1 Cyclist, 2 Car (mmdet3d order).

mod boxes;
mod calib;
mod epipolar;
mod iou;
mod pairing;

pub use boxes::{Box2d, Box3d, Class, Det2d, Det3d};
pub use calib::{Calib, ImageSize, Mat34, View};
pub use epipolar::{epipolar_distance, fundamental_matrix, rq3};
pub use iou::{bev_intersection_area, bev_iou, convex_polygon_area, iou_2d, iou_3d, rotated_rect};
pub use pairing::unmatched_one_to_one;

/// Wrap an angle to [-pi, pi).
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r >= std::f64::consts::PI {
        r -= two_pi;
    }
    r
}
