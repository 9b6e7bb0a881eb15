//! The README's quick start: `hlcf demo` fuses the shipped published detections of 000107.

use std::process::Command;

#[test]
fn demo_fuses_the_shipped_detections_and_draws_them() {
    let d = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["demo", "--out"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let fused = kitti::read_objects(&d.path().join("fused/000107.txt"), kitti::ScoreColumn::Required).unwrap();
    let gt: Vec<kitti::Object> =
        kitti::read_objects(&testdata::sample_root().join("training/label_2/000107.txt"), kitti::ScoreColumn::Label)
            .unwrap()
            .into_iter()
            .filter(|o| o.kind == "Car")
            .collect();
    // Every labelled car is among the fused boxes (2D IoU > 0.7 with its label box), ranked above
    // the LiDAR's unmatched (down-weighted) boxes.
    let min_matched = gt
        .iter()
        .map(|g| fused.iter().filter(|f| geometry::iou_2d(&f.bbox, &g.bbox) > 0.7).map(|f| f.score.unwrap()).fold(0.0, f64::max))
        .fold(f64::INFINITY, f64::min);
    assert!(min_matched > 0.0, "a labelled car is missing from the fused output");
    let max_false = fused
        .iter()
        .filter(|f| gt.iter().all(|g| geometry::iou_2d(&f.bbox, &g.bbox) < 0.3))
        .map(|f| f.score.unwrap())
        .fold(0.0, f64::max);
    assert!(max_false < min_matched, "a box on no labelled car ({max_false}) outranks a labelled one ({min_matched})");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("fused/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["fused"], 1, "{summary}");
    assert!(image::open(d.path().join("000107.png")).unwrap().width() == 1242);
}
