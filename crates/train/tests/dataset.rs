//! The training frustums of the shared KITTI frames (the release's recipe): enough points, the
//! segmentation label equal to "inside the ground-truth box" in the frustum frame, the object on
//! the frustum's axis, jittered copies that differ, and the same samples on every run.

use point_ops::crop::CpuPointOps;
use geometry::{Box3d, Class};
use train::dataset::{root_samples, DatasetConfig, Sample};

fn samples(cfg: &DatasetConfig) -> Vec<Sample> {
    let root = match testdata::shared("data/kitti") {
        Some(p) => kitti::KittiRoot::new(&p).unwrap(),
        None => kitti::KittiRoot::new(&testdata::sample_root()).unwrap(),
    };
    let set = root_samples(&root, &root.frame_ids().unwrap(), cfg, &CpuPointOps);
    assert!(set.failed.is_empty() && set.absent == 0, "{:?}", set.failed);
    set.samples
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
