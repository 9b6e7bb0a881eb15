//! KITTI calibration and projection between the LiDAR frame, the rectified camera frame and images.

use crate::{Box2d, Box3d};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

pub type Mat34 = Matrix3x4<f64>;

/// Which camera of the stereo pair: left = image_2 (P2), right = image_3 (P3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Left,
    Right,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

impl ImageSize {
    pub fn new(width: u32, height: u32) -> Self {
        ImageSize { width, height }
    }
    pub fn w(&self) -> f64 {
        self.width as f64
    }
    pub fn h(&self) -> f64 {
        self.height as f64
    }
}

/// Corners closer than this to the image plane (in metres of depth) are clipped away before
/// projection: dividing by a depth near zero or below it would fold them across the image.
const NEAR_DEPTH: f64 = 0.01;

/// One frame's calibration. `lidar_to_rect` and the two `lidar_to_image` matrices are derived
/// once in [`Calib::new`].
#[derive(Debug, Clone, PartialEq)]
pub struct Calib {
    /// P0..P3: rectified camera projection matrices.
    pub p: [Mat34; 4],
    pub r0_rect: Matrix3<f64>,
    pub tr_velo_to_cam: Mat34,
    pub tr_imu_to_velo: Option<Mat34>,
    /// R0_rect * Tr_velo_to_cam as a 4x4 transform.
    lidar_to_rect: Matrix4<f64>,
    rect_to_lidar: Matrix4<f64>,
    /// P2 * lidar_to_rect and P3 * lidar_to_rect.
    lidar_to_image: [Mat34; 2],
}

fn to_4x4(m: &Mat34) -> Matrix4<f64> {
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 4>(0, 0).copy_from(m);
    out
}

impl Calib {
    /// Returns `None` when R0_rect * Tr_velo_to_cam is not invertible.
    pub fn new(p: [Mat34; 4], r0_rect: Matrix3<f64>, tr_velo_to_cam: Mat34, tr_imu_to_velo: Option<Mat34>) -> Option<Calib> {
        let mut r0 = Matrix4::identity();
        r0.fixed_view_mut::<3, 3>(0, 0).copy_from(&r0_rect);
        let lidar_to_rect = r0 * to_4x4(&tr_velo_to_cam);
        let rect_to_lidar = lidar_to_rect.try_inverse()?;
        let lidar_to_image = [p[2] * lidar_to_rect, p[3] * lidar_to_rect];
        Some(Calib { p, r0_rect, tr_velo_to_cam, tr_imu_to_velo, lidar_to_rect, rect_to_lidar, lidar_to_image })
    }

    pub fn p_of(&self, view: View) -> &Mat34 {
        match view {
            View::Left => &self.p[2],
            View::Right => &self.p[3],
        }
    }

    /// P(view) * R0_rect * Tr_velo_to_cam: LiDAR point (homogeneous) to image (homogeneous).
    pub fn lidar_to_image(&self, view: View) -> &Mat34 {
        match view {
            View::Left => &self.lidar_to_image[0],
            View::Right => &self.lidar_to_image[1],
        }
    }

    /// R0_rect * Tr_velo_to_cam as a 4x4 matrix.
    pub fn lidar_to_rect_matrix(&self) -> &Matrix4<f64> {
        &self.lidar_to_rect
    }

    pub fn lidar_to_rect(&self, p: Vector3<f64>) -> Vector3<f64> {
        (self.lidar_to_rect * Vector4::new(p.x, p.y, p.z, 1.0)).xyz()
    }

    pub fn rect_to_lidar(&self, p: Vector3<f64>) -> Vector3<f64> {
        (self.rect_to_lidar * Vector4::new(p.x, p.y, p.z, 1.0)).xyz()
    }

    /// Rotate a direction from the rectified camera frame to the LiDAR frame.
    pub fn rect_dir_to_lidar(&self, d: Vector3<f64>) -> Vector3<f64> {
        self.rect_to_lidar.fixed_view::<3, 3>(0, 0) * d
    }

    /// Project a LiDAR point: (u, v, depth). u, v are meaningful only when depth > 0.
    pub fn project(&self, view: View, p: Vector3<f64>) -> (f64, f64, f64) {
        let q = self.lidar_to_image(view) * Vector4::new(p.x, p.y, p.z, 1.0);
        (q.x / q.z, q.y / q.z, q.z)
    }

    /// KITTI label (camera frame: bottom centre `loc`, dims h, w, l, rotation ry) to a LiDAR box.
    /// yaw = -ry - pi/2, as mmdet3d's `CameraInstance3DBoxes.convert_to(LiDAR)`.
    pub fn box_from_camera(&self, hwl: [f64; 3], loc: Vector3<f64>, ry: f64) -> Box3d {
        let c = self.rect_to_lidar(loc);
        Box3d {
            x: c.x,
            y: c.y,
            z: c.z,
            l: hwl[2],
            w: hwl[1],
            h: hwl[0],
            yaw: crate::wrap_angle(-ry - std::f64::consts::FRAC_PI_2),
        }
    }

    /// LiDAR box to KITTI's camera convention: ([h, w, l], bottom centre, ry).
    pub fn box_to_camera(&self, b: &Box3d) -> ([f64; 3], Vector3<f64>, f64) {
        let loc = self.lidar_to_rect(b.bottom_centre());
        ([b.h, b.w, b.l], loc, crate::wrap_angle(-b.yaw - std::f64::consts::FRAC_PI_2))
    }

    /// The axis-aligned image box of a 3D box's projection, NOT clamped. The parts of the box
    /// closer than a small near depth are clipped off first (an edge crossing the image plane is
    /// cut where it crosses), so a box reaching behind the camera projects correctly; a box wholly
    /// behind the camera gives `None`.
    pub fn project_box_unclamped(&self, view: View, b: &Box3d) -> Option<Box2d> {
        let m = self.lidar_to_image(view);
        let corners = b.corners();
        let img: Vec<Vector3<f64>> = corners.iter().map(|c| m * Vector4::new(c.x, c.y, c.z, 1.0)).collect();
        let mut x1 = f64::INFINITY;
        let mut y1 = f64::INFINITY;
        let mut x2 = f64::NEG_INFINITY;
        let mut y2 = f64::NEG_INFINITY;
        let mut add = |q: &Vector3<f64>| {
            let (u, v) = (q.x / q.z, q.y / q.z);
            x1 = x1.min(u);
            y1 = y1.min(v);
            x2 = x2.max(u);
            y2 = y2.max(v);
        };
        let mut any = false;
        for q in &img {
            if q.z >= NEAR_DEPTH {
                add(q);
                any = true;
            }
        }
        if !any {
            return None;
        }
        if img.iter().any(|q| q.z < NEAR_DEPTH) {
            // Homogeneous image coordinates are linear in the 3D point, so the edge's crossing
            // of the near plane is a linear interpolation of its end points' image vectors.
            for (a, b) in Box3d::EDGES {
                let (qa, qb) = (img[a], img[b]);
                if (qa.z < NEAR_DEPTH) != (qb.z < NEAR_DEPTH) {
                    let t = (NEAR_DEPTH - qa.z) / (qb.z - qa.z);
                    add(&(qa + (qb - qa) * t));
                }
            }
        }
        Some(Box2d::new(x1, y1, x2, y2))
    }

    /// The projected box clamped to the image; `None` when it is wholly behind the camera or
    /// empty after clamping (out of view).
    pub fn project_box(&self, view: View, b: &Box3d, size: ImageSize) -> Option<Box2d> {
        let r = self.project_box_unclamped(view, b)?.clamp(size.w(), size.h());
        r.is_nonempty().then_some(r)
    }
}
