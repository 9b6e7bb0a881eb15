//! The two branches on one frame's sensors, as `hlcf lidar`, `hlcf rgb` and `hlcf detect` all run
//! them: PointPillars on the sweep cropped to image_2's field of view and the model's range (as
//! mmdet3d's test pipeline), with the release's score thresholds; Faster R-CNN on an image, its
//! detections of our classes as KITTI objects with the 3D fields at the devkit's "none" values.

use crate::panics::with_quiet;
use anyhow::Result;
use geometry::{Box2d, Calib, Class, Det3d, ImageSize};
use kitti::Object;
use models::faster_rcnn::{Detection, ImageU8};
use models::PointPillars;
use std::path::Path;

/// The release's LiDAR score thresholds (Pedestrian, Cyclist, Car).
pub const LIDAR_SCORE_THRESHOLDS: [f64; 3] = [0.2, 0.3, 0.3];

/// Score thresholds from a command line's list: exactly three (Pedestrian, Cyclist, Car).
pub fn score_thresholds(values: &[f64], flag: &str) -> Result<[f64; 3]> {
    values.try_into().map_err(|_| anyhow::anyhow!("{flag} takes three values (Pedestrian, Cyclist, Car)"))
}

/// The points PointPillars sees: the sweep in image_2's field of view and the model's range.
pub fn lidar_input(points: &[[f32; 4]], calib: &Calib, size: ImageSize, range: &[f32; 6]) -> Vec<[f32; 4]> {
    kitti::range_filter(&kitti::fov_filter(points, calib, size), range)
}

/// PointPillars' boxes of the frame at or above `thresholds`, as KITTI result lines.
pub fn lidar_objects(pp: &PointPillars, input: &[[f32; 4]], thresholds: &[f64; 3], calib: &Calib, size: ImageSize) -> Result<Vec<Object>> {
    let dets = pp.detect(input).map_err(|e| with_quiet(e.into()))?;
    Ok(lidar_kept(&dets, thresholds, calib, size))
}

/// Boxes at or above `thresholds` (Pedestrian, Cyclist, Car), as KITTI result lines.
pub fn lidar_kept(dets: &[Det3d], thresholds: &[f64; 3], calib: &Calib, size: ImageSize) -> Vec<Object> {
    dets.iter().filter(|d| d.score >= thresholds[d.class.index()]).map(|d| kitti::object_from_det3d(d, calib, size)).collect()
}

/// A 2D detection as a KITTI result line with the 3D fields set to the devkit's "none" values.
pub fn rgb_object(d: &Detection, class: Class) -> Object {
    let b = d.bbox;
    Object {
        kind: class.name().to_string(),
        truncated: -1.0,
        occluded: -1,
        alpha: -10.0,
        bbox: Box2d::new(b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64),
        hwl: [-1.0, -1.0, -1.0],
        loc: [-1000.0, -1000.0, -1000.0],
        ry: -10.0,
        score: Some(d.score as f64),
    }
}

/// The detections of our classes (`classes[label]`) as KITTI result lines.
pub fn rgb_objects(dets: &[Detection], classes: &[Class]) -> Vec<Object> {
    dets.iter().filter_map(|d| classes.get(d.label).map(|&c| rgb_object(d, c))).collect()
}

/// An image file as the network's 8-bit RGB input.
pub fn read_rgb(path: &Path) -> Result<ImageU8> {
    if !path.is_file() {
        anyhow::bail!("{}: no such image", path.display());
    }
    let img = kitti::read_image(path)?;
    Ok(ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() })
}
