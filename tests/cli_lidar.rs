//! `hlcf lidar` end to end with the tiny mmdet3d PointPillars fixture (its own config and key
//! list) on the shipped frame, on the CPU backend: the .pth is converted in memory, run, and the
//! boxes written as KITTI result files. Numerical parity with mmdet3d is the models crate's test.

use std::process::Command;

#[test]
fn lidar_branch_writes_kitti_results_from_an_mmdet3d_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let fx = "tests/fixtures/pointpillars";
    let out = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["lidar", "--data", "data/sample", "--split", "data/sample/ImageSets/sample.txt", "--device", "cpu"])
        .args(["--weights", &format!("{fx}/tiny.pth"), "--model-config", &format!("{fx}/tiny_config.json")])
        .args(["--keys", &format!("{fx}/tiny_keys.tsv"), "--score-thresholds", "0,0,0", "--out"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let objs = kitti::read_objects(&d.path().join("000107.txt"), kitti::ScoreColumn::Required).unwrap();
    // mmdet3d keeps 83 boxes on this input (score > 0.1); the FOV crops differ only at the image
    // border, so nearly the same number comes back, all within the tiny model's 10 m range.
    assert!((70..=90).contains(&objs.len()), "{} boxes", objs.len());
    let calib = kitti::read_calib(std::path::Path::new("data/sample/training/calib/000107.txt")).unwrap();
    for o in &objs {
        let b = o.box3d(&calib);
        assert!(b.x > -1.0 && b.x < 11.5 && b.y.abs() < 6.5, "{b:?}");
        assert!(o.score.unwrap() > 0.1 && o.score.unwrap() < 1.0);
    }
    // The stock key list refuses the tiny checkpoint, naming what does not fit.
    let bad = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["lidar", "--data", "data/sample", "--device", "cpu", "--weights", &format!("{fx}/tiny.pth"), "--out"])
        .arg(d.path().join("x"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("shape"), "{}", String::from_utf8_lossy(&bad.stderr));
    // Results never go into the dataset's own folders: refused before anything is read or written.
    let label_dir = testdata::repo().join("data/sample/training/label_2");
    let before = std::fs::read_dir(&label_dir).unwrap().count();
    let into = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["lidar", "--data", "data/sample", "--device", "cpu", "--weights", &format!("{fx}/tiny.pth")])
        .args(["--model-config", &format!("{fx}/tiny_config.json"), "--keys", &format!("{fx}/tiny_keys.tsv")])
        .args(["--out", "data/sample/training/label_2"])
        .output()
        .unwrap();
    assert!(!into.status.success());
    assert!(String::from_utf8_lossy(&into.stderr).contains("--out"), "{}", String::from_utf8_lossy(&into.stderr));
    assert_eq!(std::fs::read_dir(&label_dir).unwrap().count(), before);
}

const FX: &str = "tests/fixtures/pointpillars";

/// `hlcf lidar` with the tiny fixture on the shipped frame, `device` as given (`None`: the
/// default); the stderr.
fn lidar_run(device: Option<&str>, out: &std::path::Path) -> String {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(testdata::repo())
        .args(["lidar", "--data", "data/sample", "--split", "data/sample/ImageSets/sample.txt"])
        .args(["--weights", &format!("{FX}/tiny.pth"), "--model-config", &format!("{FX}/tiny_config.json")])
        .args(["--keys", &format!("{FX}/tiny_keys.tsv"), "--score-thresholds", "0,0,0", "--out"])
        .arg(out);
    if let Some(d) = device {
        c.args(["--device", d]);
    }
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "device {device:?}: {err}");
    assert!(!err.contains("panicked"), "device {device:?}: {err}");
    err
}

/// The CLI's file holds exactly the library's boxes: the same frame through
/// `models::PointPillars` on the CPU, cropped as the command crops (image field of view, then
/// the model's range), written as KITTI results.
#[test]
fn the_cli_writes_the_library_boxes() {
    let d = tempfile::tempdir().unwrap();
    lidar_run(Some("cpu"), d.path());
    let repo = testdata::repo();
    let contract = weights_convert::Model::PointPillarsKitti3Class.contract_from_file(repo.join(FX).join("tiny_keys.tsv")).unwrap();
    let (bytes, _) = weights_convert::convert_to_bytes(&repo.join(FX).join("tiny.pth"), &contract).unwrap();
    let cfg = models::PointPillarsConfig::from_json_file(&repo.join(FX).join("tiny_config.json")).unwrap();
    let range = cfg.point_cloud_range;
    let m = models::PointPillars::load_bytes(cfg, bytes, &burn::tensor::Device::flex()).unwrap();
    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let (calib, size) = (root.calib("000107").unwrap(), root.left_size("000107").unwrap());
    let input = kitti::range_filter(&kitti::fov_filter(&root.points("000107").unwrap(), &calib, size), &range);
    let objects: Vec<kitti::Object> = m.detect(&input).unwrap().iter().map(|det| kitti::object_from_det3d(det, &calib, size)).collect();
    assert!(!objects.is_empty());
    assert_eq!(std::fs::read_to_string(d.path().join("000107.txt")).unwrap(), kitti::format_objects(&objects));
}

/// `--device gpu` takes any adapter (lavapipe in CI) and gives the CPU's boxes, one GPU box per
/// CPU box; the default device (`auto`) skips a software GPU with one notice and gives the CPU's
/// file exactly. In CI a GPU run that fell back to the CPU fails this test.
#[test]
fn lidar_on_the_gpu_and_on_the_default_device() {
    let d = tempfile::tempdir().unwrap();
    let (gpu_dir, auto_dir, cpu_dir) = (d.path().join("gpu"), d.path().join("auto"), d.path().join("cpu"));
    lidar_run(Some("cpu"), &cpu_dir);
    let cpu_file = std::fs::read_to_string(cpu_dir.join("000107.txt")).unwrap();
    let auto_err = lidar_run(None, &auto_dir);
    let hardware = gpu::choose_adapter(gpu::AdapterPolicy::HardwareOnly, &gpu::GpuContext::adapters());
    if let gpu::AdapterChoice::OnlySoftware(_) = hardware {
        assert!(auto_err.contains("notice: only a software GPU was found"), "{auto_err}");
        assert!(auto_err.contains("PointPillars: the CPU's host engine"), "{auto_err}");
        assert_eq!(std::fs::read_to_string(auto_dir.join("000107.txt")).unwrap(), cpu_file, "auto on a software GPU is the CPU");
    }
    if testdata::in_ci() {
        assert!(matches!(hardware, gpu::AdapterChoice::OnlySoftware(_)), "CI runs on lavapipe alone: {hardware:?}");
    } else if gpu::GpuContext::new().is_err() {
        eprintln!("SKIPPED the GPU comparison (no GPU adapter here)");
        return;
    }
    let stderr = lidar_run(Some("gpu"), &gpu_dir);
    assert!(stderr.contains("PointPillars: Burn on the GPU (wgpu)"), "{stderr}");
    assert!(!stderr.contains("notice"), "the GPU path fell back: {stderr}");
    let calib = kitti::read_calib(std::path::Path::new(&testdata::repo().join("data/sample/training/calib/000107.txt"))).unwrap();
    let read = |dir: &std::path::Path| kitti::read_objects(&dir.join("000107.txt"), kitti::ScoreColumn::Required).unwrap();
    let (g, c) = (read(&gpu_dir), read(&cpu_dir));
    assert!(!c.is_empty());
    assert_eq!(g.len(), c.len(), "GPU and CPU keep different numbers of boxes");
    // The models tests' parity tolerances (3D IoU > 0.99, score within 1e-4; the file keeps
    // geometry to 4 decimals and the score in full), one GPU box for each CPU box.
    let lost = geometry::unmatched_one_to_one(&c, &g, |a, b| {
        let iou = geometry::iou_3d(&a.box3d(&calib), &b.box3d(&calib));
        (a.kind == b.kind && iou > 0.99 && (a.score.unwrap() - b.score.unwrap()).abs() <= 1e-4).then_some(iou)
    });
    assert!(lost.is_empty(), "CPU boxes without their own GPU box: {:?}", lost.iter().map(|&i| &c[i]).collect::<Vec<_>>());
}
