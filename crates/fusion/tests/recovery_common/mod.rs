//! Shared by the Detection Recovery tests and benchmark: loading real KITTI frames and building
//! the 000107-style inputs (left boxes from label_2, right boxes = GT 3D boxes projected into P3).
#![allow(dead_code)]

use geometry::{Box3d, Calib, Class, Det2d, ImageSize, View};
use std::path::PathBuf;

/// A KITTI root holding frame `id`: the committed sample (data/sample), else the shared
/// development data (../shared/data/kitti); `None` (with a note) when neither has it, outside CI.
pub fn kitti_root_with(id: &str) -> Option<kitti::KittiRoot> {
    let mut cands: Vec<PathBuf> = vec![testdata::sample_root()];
    cands.extend(testdata::shared("data/kitti"));
    for c in &cands {
        if let Ok(r) = kitti::KittiRoot::new(c) {
            if r.path("velodyne", id, "bin").exists() {
                return Some(r);
            }
        }
    }
    assert!(!testdata::in_ci(), "no KITTI root with frame {id} among {cands:?}");
    eprintln!("NOTE: frame {id} is not available here: skipped");
    None
}

/// One ground-truth object of the three classes, with its two image boxes.
#[derive(Debug, Clone)]
pub struct GtObject {
    pub class: Class,
    pub box3d: Box3d,
    /// label_2's 2D box (image_2).
    pub left: geometry::Box2d,
    /// The GT 3D box projected into image_3 (P3), clamped; `None` when out of view.
    pub right: Option<geometry::Box2d>,
}

pub struct FrameData {
    pub id: String,
    pub calib: Calib,
    pub left_size: ImageSize,
    pub right_size: ImageSize,
    /// The raw velodyne cloud.
    pub raw: Vec<[f32; 4]>,
    /// Range- and FOV-filtered (what the LiDAR branch and Detection Recovery see).
    pub points: Vec<[f32; 4]>,
    pub objects: Vec<GtObject>,
}

pub fn load(root: &kitti::KittiRoot, id: &str) -> FrameData {
    let calib = root.calib(id).unwrap();
    let left_size = root.left_size(id).unwrap();
    let right_size = root.right_size(id).unwrap().unwrap_or(left_size);
    let raw = root.points(id).unwrap();
    let points = kitti::fov_filter(&kitti::range_filter(&raw, &kitti::POINT_CLOUD_RANGE), &calib, left_size);
    let objects = root
        .labels(id)
        .unwrap()
        .unwrap_or_default()
        .iter()
        .filter_map(|o| {
            let class = o.class()?;
            let box3d = o.box3d(&calib);
            Some(GtObject { class, box3d, left: o.bbox, right: calib.project_box(View::Right, &box3d, right_size) })
        })
        .collect();
    FrameData { id: id.to_string(), calib, left_size, right_size, raw, points, objects }
}

/// The 2D detections (score 1) of the chosen objects, left and right, skipping objects out of
/// view of image_3. Returns (left, right, object index of each).
pub fn dets_of(objects: &[GtObject], chosen: &[usize]) -> (Vec<Det2d>, Vec<Det2d>, Vec<usize>) {
    let (mut l, mut r, mut idx) = (Vec::new(), Vec::new(), Vec::new());
    for &i in chosen {
        let o = &objects[i];
        if let Some(rb) = o.right {
            l.push(Det2d { bbox: o.left, class: o.class, score: 1.0 });
            r.push(Det2d { bbox: rb, class: o.class, score: 1.0 });
            idx.push(i);
        }
    }
    (l, r, idx)
}
