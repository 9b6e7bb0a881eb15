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

/// `hlcf lidar` on its default device (`auto`: the GPU when there is one) gives the CPU's boxes:
/// the CLI's own path, the shared `GpuContext` handed to Burn. In CI (lavapipe) it must run on
/// the GPU, so a silent CPU fallback fails this test.
#[test]
fn lidar_on_the_default_device_gives_the_cpu_result() {
    let fx = "tests/fixtures/pointpillars";
    let run = |device: Option<&str>, out: &std::path::Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
        c.current_dir(testdata::repo())
            .args(["lidar", "--data", "data/sample", "--split", "data/sample/ImageSets/sample.txt"])
            .args(["--weights", &format!("{fx}/tiny.pth"), "--model-config", &format!("{fx}/tiny_config.json")])
            .args(["--keys", &format!("{fx}/tiny_keys.tsv"), "--score-thresholds", "0,0,0", "--out"])
            .arg(out);
        if let Some(d) = device {
            c.args(["--device", d]);
        }
        let o = c.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "device {device:?}: {err}");
        assert!(!err.contains("panicked"), "device {device:?}: {err}");
        err
    };
    let d = tempfile::tempdir().unwrap();
    let (gpu_dir, cpu_dir) = (d.path().join("auto"), d.path().join("cpu"));
    let stderr = run(None, &gpu_dir);
    if !stderr.contains("PointPillars: Burn on the GPU (wgpu)") {
        assert!(!testdata::in_ci(), "CI must run PointPillars on the GPU (lavapipe); the CLI said:\n{stderr}");
        eprintln!("SKIPPED the GPU comparison (no usable GPU here): {stderr}");
        return;
    }
    assert!(!stderr.contains("notice"), "the GPU path fell back: {stderr}");
    run(Some("cpu"), &cpu_dir);
    let calib = kitti::read_calib(std::path::Path::new(&testdata::repo().join("data/sample/training/calib/000107.txt"))).unwrap();
    let read = |dir: &std::path::Path| kitti::read_objects(&dir.join("000107.txt"), kitti::ScoreColumn::Required).unwrap();
    let (g, c) = (read(&gpu_dir), read(&cpu_dir));
    assert!(!c.is_empty());
    assert_eq!(g.len(), c.len(), "GPU and CPU keep different numbers of boxes");
    // The models tests' parity tolerances (3D IoU > 0.99, score within 1e-4; the file keeps
    // geometry to 4 decimals and the score in full).
    for (i, a) in c.iter().enumerate() {
        let ba = a.box3d(&calib);
        let best = g
            .iter()
            .filter(|b| b.kind == a.kind)
            .map(|b| (geometry::iou_3d(&ba, &b.box3d(&calib)), (a.score.unwrap() - b.score.unwrap()).abs()))
            .max_by(|x, y| x.0.total_cmp(&y.0))
            .unwrap_or((0.0, 1.0));
        assert!(best.0 > 0.99 && best.1 <= 1e-4, "CPU box {i} ({:?}, score {:?}): best GPU match IoU {:.5}, score diff {:.1e}", a.kind, a.score, best.0, best.1);
    }
}
