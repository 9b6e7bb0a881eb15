//! The training frustums of the shared KITTI frames (the release's recipe): enough points, the
//! segmentation label equal to "inside the ground-truth box" in the frustum frame, the object on
//! the frustum's axis, jittered copies that differ, and the same samples on every run.

use fusion::point_ops::CpuPointOps;
use geometry::{Box2d, Box3d, Class};
use train::dataset::{frame_samples, DatasetConfig, Sample};

fn samples(cfg: &DatasetConfig) -> Vec<Sample> {
    let root = match testdata::shared("data/kitti") {
        Some(p) => kitti::KittiRoot::new(&p).unwrap(),
        None => kitti::KittiRoot::new(&testdata::sample_root()).unwrap(),
    };
    let mut out = Vec::new();
    for id in root.frame_ids().unwrap() {
        let (Ok(points), Ok(Some(labels))) = (root.points(&id), root.labels(&id)) else { continue };
        let calib = root.calib(&id).unwrap();
        let left = root.left_size(&id).unwrap();
        // KITTI's two colour cameras have the same image size
        let right = root.right_size(&id).unwrap().unwrap_or(left);
        let points = kitti::fov_filter(&kitti::range_filter(&points, &kitti::POINT_CLOUD_RANGE), &calib, left);
        let objects: Vec<(Class, Box2d, Box3d)> =
            labels.iter().filter_map(|o| Some((o.class()?, o.bbox, o.box3d(&calib)))).collect();
        out.extend(frame_samples(&id, &calib, &points, &objects, right, cfg, &CpuPointOps));
    }
    out
}

/// Inside `b` (frustum frame) grown by `eps` metres.
fn inside(b: &Box3d, p: &[f32; 5], eps: f64) -> bool {
    let (s, c) = b.yaw.sin_cos();
    let (dx, dy) = (p[0] as f64 - b.x, p[1] as f64 - b.y);
    let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
    let z = p[2] as f64 - b.z;
    u.abs() <= b.l / 2.0 + eps && v.abs() <= b.w / 2.0 + eps && z >= -eps && z <= b.h + eps
}

#[test]
fn frustums_of_the_shared_frames_follow_the_recipe() {
    let train = samples(&DatasetConfig::train());
    let val = samples(&DatasetConfig::val());
    let count = |s: &[Sample], c: Class| s.iter().filter(|x| x.class == c).count();
    eprintln!(
        "train: {} frustums (Car {}, Pedestrian {}, Cyclist {}); val: {}",
        train.len(),
        count(&train, Class::Car),
        count(&train, Class::Pedestrian),
        count(&train, Class::Cyclist),
        val.len()
    );
    assert!(count(&val, Class::Car) >= 10, "the shared frames hold many cars");
    // about 10 copies per kept object
    assert!(train.len() >= 8 * val.len(), "{} train vs {} val", train.len(), val.len());
    let mut with_object = 0;
    for s in train.iter().chain(&val) {
        assert!(s.points.len() > 10 && s.seg.len() == s.points.len(), "{} #{}", s.frame, s.object);
        // the label is "inside the box", in the frame the network sees
        for (p, &l) in s.points.iter().zip(&s.seg) {
            if l == 1 {
                assert!(inside(&s.target, p, 0.01), "{} #{}: a positive outside the box", s.frame, s.object);
            } else {
                assert!(!inside(&s.target, p, -0.01), "{} #{}: a negative well inside the box", s.frame, s.object);
            }
        }
        with_object += s.seg.contains(&1) as usize;
        // the frustum frame's x axis runs through the object
        assert!(s.target.x > 0.0 && s.target.y.abs() < 0.35 * s.target.x + 2.0, "{} #{}: {:?}", s.frame, s.object, s.target);
    }
    assert!(with_object * 10 >= 9 * (train.len() + val.len()), "{with_object} of {} frustums hold object points", train.len() + val.len());
    // jittered copies differ; the extraction is deterministic
    let first = &train[0];
    assert!(train.iter().filter(|s| s.frame == first.frame && s.object == first.object).any(|s| s.points != first.points));
    assert_eq!(samples(&DatasetConfig::train()), train);
}
