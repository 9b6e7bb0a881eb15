//! `hlcf fuse-fit` and `hlcf fuse --score-model` end to end on the DEV frames: fit on half the
//! frames, fuse the other half (it gains over the LiDAR input at Car 3D moderate), and the
//! refusals: frames the model was fitted on, a `--set` that contradicts a setting the fit chose,
//! other fusion settings, a file of another version or not a model at all, each naming the model
//! file.
//!
//! Needs ../shared (the testdata locator; a failure in CI when absent).

use kitti::eval::{evaluate, load_frames, Difficulty, EvalOptions, Metric, OverlapSet};
use std::path::Path;
use std::process::{Command, Output};

fn hlcf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hlcf")).args(args).output().unwrap()
}

fn car_3d_moderate(gt: &Path, pred: &Path, split: &Path) -> f64 {
    let frames = load_frames(gt, pred, Some(split), false).unwrap();
    let opts = EvalOptions { classes: vec![geometry::Class::Car], overlaps: vec![OverlapSet::Strict] };
    evaluate(&frames, &opts)
        .into_iter()
        .find(|r| r.metric == Metric::Box3d && r.difficulty == Difficulty::Moderate)
        .unwrap()
        .ap_r40
}

#[test]
fn fit_on_half_of_dev_fuse_the_other_half_and_refuse_what_does_not_fit() {
    let Some(det) = testdata::shared("data/detections_dev") else { return };
    let data = det.parent().unwrap().join("kitti_val_dev");
    let ids = kitti::read_split(&data.join("ImageSets/dev.txt")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let t = |p: &str| tmp.path().join(p);
    let (a, b): (Vec<_>, Vec<_>) = ids.iter().enumerate().partition(|(i, _)| i % 2 == 0);
    let lines = |v: &[(usize, &String)]| v.iter().map(|(_, s)| format!("{s}\n")).collect::<String>();
    std::fs::write(t("fit.txt"), lines(&a)).unwrap();
    std::fs::write(t("held.txt"), lines(&b)).unwrap();
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let (data_s, lidar, rgb) = (s(&data), s(&det.join("hxb_car_3d")), s(&det.join("cascade_rcnn_car_2d")));
    let model = s(&t("model.toml"));
    let common = ["--data", &data_s, "--lidar", &lidar, "--rgb-left", &rgb];

    let o = hlcf(&[&["fuse-fit"][..], &common, &["--split", &s(&t("fit.txt")), "--out", &model]].concat());
    assert!(o.status.success(), "fuse-fit: {}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&model).unwrap();
    assert!(text.contains("format = \"hlcf-score-model\""), "{text}");

    let fuse = |split: &str, out: &str, extra: &[&str]| {
        hlcf(&[&["fuse"][..], &common, &["--split", &s(&t(split)), "--out", &s(&t(out)), "--score-model", &model], extra].concat())
    };
    let o = fuse("held.txt", "held_out", &[]);
    assert!(o.status.success(), "fuse: {}", String::from_utf8_lossy(&o.stderr));
    let summary = std::fs::read_to_string(t("held_out/summary.json")).unwrap();
    assert!(summary.contains("model.toml"), "summary names the model");
    let gt = data.join("training/label_2");
    let fitted = car_3d_moderate(&gt, &t("held_out"), &t("held.txt"));
    let input = car_3d_moderate(&gt, &det.join("hxb_car_3d"), &t("held.txt"));
    eprintln!("held-out half, Car 3D moderate R40: LiDAR input {input:.2}, fitted {fitted:.2}");
    assert!(fitted > input, "fitted {fitted:.2} vs LiDAR input {input:.2}");

    // The frames it was fitted on: refused, unless asked for.
    let o = fuse("fit.txt", "fit_out", &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(&model) && err.contains("fit set"), "{err}");
    assert!(fuse("fit.txt", "fit_out", &["--allow-fit-frames"]).status.success());

    // A given key that contradicts a setting the fit chose: refused, both values named.
    let o = fuse("held.txt", "contra", &["--set", "lidar.score_thresholds=[0.5,0.5,0.5]"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains(&model) && err.contains("lidar.score_thresholds = [0.5, 0.5, 0.5] was given, the model was fitted with ["),
        "{err}"
    );

    // Other fusion settings than the fit's.
    let o = fuse("held.txt", "other", &["--set", "matching.tau_b=0.6"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(&model) && err.contains("matching.tau_b"), "{err}");

    // Not a model of this version, not a model at all.
    for (bad, what) in [(text.replace("version = 2", "version = 7"), "version"), ("[x]\ny = 1\n".to_string(), "not an hlcf-score-model")] {
        std::fs::write(&model, bad).unwrap();
        let o = fuse("held.txt", "bad", &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(&model) && err.contains(what), "{err}");
    }
}
