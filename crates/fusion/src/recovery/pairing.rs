//! Epipolar pairing of left and right image boxes.

use geometry::{epipolar_distance, Box2d, Class, Det2d};
use nalgebra::Matrix3;

/// Cost of pairing a left box with a right box: the sum, over the four corners in the same order
/// ([`Box2d::corners`]), of the distance in pixels from the right corner to the epipolar line
/// `F x_left_corner` (F with x_right^T F x_left = 0).
pub fn epipolar_cost(f: &Matrix3<f64>, left: &Box2d, right: &Box2d) -> f64 {
    left.corners().iter().zip(right.corners().iter()).map(|(&l, &r)| epipolar_distance(f, l, r)).sum()
}

/// Row-major `left.len() x right.len()` matrix of [`epipolar_cost`].
pub fn cost_matrix(f: &Matrix3<f64>, left: &[Det2d], right: &[Det2d]) -> Vec<f64> {
    let mut out = Vec::with_capacity(left.len() * right.len());
    for l in left {
        for r in right {
            out.push(epipolar_cost(f, &l.bbox, &r.bbox));
        }
    }
    out
}

/// Must these two labels not pair? Cars pair only with cars; pedestrians and cyclists may pair
/// with each other.
pub fn class_gated(a: Class, b: Class) -> bool {
    a != b && (a == Class::Car || b == Class::Car)
}

/// The released class gate, in place: every gated entry becomes max(cost) + 1, the max over the
/// finite entries of the whole ungated matrix (0 when there are none).
pub fn apply_class_gate(cost: &mut [f64], left: &[Det2d], right: &[Det2d]) {
    let cols = right.len();
    let max = cost.iter().copied().filter(|v| v.is_finite()).fold(f64::NEG_INFINITY, f64::max);
    let max = if max.is_finite() { max } else { 0.0 };
    for (n, l) in left.iter().enumerate() {
        for (m, r) in right.iter().enumerate() {
            if class_gated(l.class, r.class) {
                cost[n * cols + m] = max + 1.0;
            }
        }
    }
}
