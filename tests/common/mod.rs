//! Helpers shared by the binary's integration tests.
#![allow(dead_code)]

use std::path::Path;

/// LiDAR input: the GT of 000107 without cars 1 and 4; 2D input: every car, left = label box,
/// right = the GT box projected into image_3.
pub fn stereo_inputs(dir: &Path) {
    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let calib = root.calib("000107").unwrap();
    let size = root.left_size("000107").unwrap();
    let cars: Vec<kitti::Object> = root.labels("000107").unwrap().unwrap().into_iter().filter(|o| o.kind == "Car").collect();
    let scored = |o: &kitti::Object| kitti::Object { score: Some(0.9), ..o.clone() };
    let lidar: Vec<_> = cars.iter().enumerate().filter(|(i, _)| *i != 1 && *i != 4).map(|(_, o)| scored(o)).collect();
    let left: Vec<_> = cars.iter().map(scored).collect();
    let right: Vec<_> = cars
        .iter()
        .map(|o| kitti::Object { bbox: calib.project_box(geometry::View::Right, &o.box3d(&calib), size).unwrap(), ..scored(o) })
        .collect();
    for (name, objs) in [("lidar", lidar), ("left", left), ("right", right)] {
        std::fs::create_dir_all(dir.join(name)).unwrap();
        kitti::write_objects_atomic(&dir.join(name).join("000107.txt"), &objs).unwrap();
    }
}



/// Whether the GPU half of a test runs: in CI always (lavapipe must be there), elsewhere when a
/// GPU adapter, software ones included, opens; otherwise it prints a skip.
pub fn gpu_expected() -> bool {
    if testdata::in_ci() || gpu::GpuContext::new().is_ok() {
        return true;
    }
    eprintln!("SKIPPED the GPU half: no GPU adapter here (and not CI)");
    false
}
