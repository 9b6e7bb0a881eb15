//! Velodyne point clouds: float32 (x, y, z, reflectance) records.

use crate::{Error, Result};
use geometry::{Calib, ImageSize, View};
use nalgebra::Vector4;
use std::path::Path;

/// mmdet3d's KITTI point cloud range [x_min, y_min, z_min, x_max, y_max, z_max].
pub const POINT_CLOUD_RANGE: [f32; 6] = [0.0, -39.68, -3.0, 69.12, 39.68, 1.0];

/// Largest coordinate a point may have, in metres.
pub const MAX_COORD: f32 = 10_000.0;

/// Read a velodyne `.bin`. Errors name the file: a size that is not a multiple of 16 bytes
/// (truncated), or a non-finite value (with the point's index).
pub fn read_points(path: &Path) -> Result<Vec<[f32; 4]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read point cloud: {e}")))?;
    parse_points(&bytes, path)
}

pub fn parse_points(bytes: &[u8], path: &Path) -> Result<Vec<[f32; 4]>> {
    if bytes.len() % 16 != 0 {
        return Err(Error::file(
            path,
            format!("size {} bytes is not a multiple of 16 (4 float32 per point): truncated or not a velodyne file", bytes.len()),
        ));
    }
    let mut out = Vec::with_capacity(bytes.len() / 16);
    for (i, rec) in bytes.chunks_exact(16).enumerate() {
        let f = |k: usize| f32::from_le_bytes([rec[4 * k], rec[4 * k + 1], rec[4 * k + 2], rec[4 * k + 3]]);
        let p = [f(0), f(1), f(2), f(3)];
        if let Some(k) = p.iter().position(|v| !v.is_finite()) {
            let name = ["x", "y", "z", "reflectance"][k];
            return Err(Error::file(path, format!("point {i} has a non-finite {name} ({})", p[k])));
        }
        // A LiDAR sees a few hundred metres at most; values this large are a corrupt or
        // misread file (and would overflow f32 products in the point kernels).
        if let Some(k) = p[..3].iter().position(|v| v.abs() > MAX_COORD) {
            let name = ["x", "y", "z"][k];
            return Err(Error::file(path, format!("point {i} has an implausible {name} ({} m; at most {MAX_COORD} m)", p[k])));
        }
        out.push(p);
    }
    Ok(out)
}

/// Keep points strictly inside `range` (mmdet3d's `PointsRangeFilter`).
pub fn range_filter(points: &[[f32; 4]], range: &[f32; 6]) -> Vec<[f32; 4]> {
    points
        .iter()
        .filter(|p| {
            p[0] > range[0] && p[1] > range[1] && p[2] > range[2] && p[0] < range[3] && p[1] < range[4] && p[2] < range[5]
        })
        .copied()
        .collect()
}

/// `velodyne_reduced`: points in front of the left camera (depth > 0) whose projection falls in
/// image_2, bounds inclusive.
pub fn fov_filter(points: &[[f32; 4]], calib: &Calib, size: ImageSize) -> Vec<[f32; 4]> {
    let m = calib.lidar_to_image(View::Left);
    let (w, h) = (size.w(), size.h());
    points
        .iter()
        .filter(|p| {
            let q = m * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
            if q.z <= 0.0 {
                return false;
            }
            let (u, v) = (q.x / q.z, q.y / q.z);
            (0.0..=w).contains(&u) && (0.0..=h).contains(&v)
        })
        .copied()
        .collect()
}
