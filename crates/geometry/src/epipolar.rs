//! Stereo epipolar geometry from two projection matrices (the released code's RQ route).

use crate::Mat34;
use nalgebra::{Matrix3, Vector3};

/// RQ decomposition M = K R with K upper triangular (positive diagonal) and R orthogonal.
pub fn rq3(m: &Matrix3<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    // With J the anti-identity: QR of (J M)^T = Q0 R0 gives M = (J R0^T J)(J Q0^T).
    let j = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
    let qr = (j * m).transpose().qr();
    let (q0, r0) = (qr.q(), qr.r());
    let mut k = j * r0.transpose() * j;
    let mut r = j * q0.transpose();
    for i in 0..3 {
        if k[(i, i)] < 0.0 {
            // K D and D R with D = diag(.., -1, ..) keep the product.
            k.column_mut(i).neg_mut();
            r.row_mut(i).neg_mut();
        }
    }
    (k, r)
}

/// Intrinsics K (K[2,2] = 1), rotation R and translation t with P = K [R | t].
fn decompose(p: &Mat34) -> (Matrix3<f64>, Matrix3<f64>, Vector3<f64>) {
    let m: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
    let (mut k, r) = rq3(&m);
    k /= k[(2, 2)];
    let kinv = k.try_inverse().unwrap_or_else(Matrix3::identity);
    let t = kinv * p.column(3);
    (k, r, t)
}

/// Fundamental matrix F with x_right^T F x_left = 0 (homogeneous pixel coordinates).
pub fn fundamental_matrix(p_left: &Mat34, p_right: &Mat34) -> Matrix3<f64> {
    let (kl, rl, tl) = decompose(p_left);
    let (kr, rr, tr) = decompose(p_right);
    let r = rr * rl.transpose();
    let t = tr - r * tl;
    let tx = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
    let e = tx * r;
    let kl_inv = kl.try_inverse().unwrap_or_else(Matrix3::identity);
    let kr_inv_t = kr.try_inverse().unwrap_or_else(Matrix3::identity).transpose();
    kr_inv_t * e * kl_inv
}

/// Distance in pixels from the right-image point `right` to the epipolar line F * left.
/// Infinite when the line is degenerate.
pub fn epipolar_distance(f: &Matrix3<f64>, left: (f64, f64), right: (f64, f64)) -> f64 {
    let l = f * Vector3::new(left.0, left.1, 1.0);
    let norm = (l.x * l.x + l.y * l.y).sqrt();
    if norm == 0.0 {
        return f64::INFINITY;
    }
    (l.x * right.0 + l.y * right.1 + l.z).abs() / norm
}
