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
}
