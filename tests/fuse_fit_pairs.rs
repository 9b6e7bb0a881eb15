//! `hlcf fuse-fit` with DEFAULT settings on the four real detector pairs of the DEV frames: only
//! `--data --lidar --rgb-left --split` are given, so the LiDAR score transform (Point-GNN's
//! scores run to about 187), the floor and the label policy are the fit's own choice.
//!
//! 5-fold cross-validation over the 1500 frames, through the CLI: per fold `fuse-fit` on four
//! fifths (which cross-validates its candidates inside them), `fuse --score-model` on the held-out
//! fifth with no other flag; the union of the held-out folds is evaluated. Every Car R40 entry
//! (3D, BEV, 2D at easy, moderate, hard) must be at or above the LiDAR input's, within 0.05 AP,
//! and the hxb pairs must gain at least 1 AP at 3D moderate.
//!
//! Needs ../shared (the testdata locator; a failure in CI when absent).

use fusion::score_model::cv_folds;
use kitti::eval::{evaluate, load_frames, Difficulty, EvalFrame, EvalOptions, Metric, OverlapSet};
use std::path::Path;
use std::process::Command;

const FOLDS: usize = 5;
/// Not fuse-fit's own seed (15), so the outer folds are not its inner ones.
const SEED: u64 = 7;

fn car_r40(frames: &[EvalFrame]) -> Vec<(String, f64)> {
    let opts = EvalOptions { classes: vec![geometry::Class::Car], overlaps: vec![OverlapSet::Strict] };
    let rows = evaluate(frames, &opts);
    let mut out = Vec::new();
    for (metric, m) in [(Metric::Box3d, "3d"), (Metric::Bev, "bev"), (Metric::Bbox, "2d")] {
        for (difficulty, d) in [(Difficulty::Easy, "easy"), (Difficulty::Moderate, "moderate"), (Difficulty::Hard, "hard")] {
            let r = rows.iter().find(|r| r.metric == metric && r.difficulty == difficulty).expect("a Car row");
            out.push((format!("{m}_{d}"), r.ap_r40));
        }
    }
    out
}

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_hlcf")).args(args).output().unwrap();
    assert!(o.status.success(), "hlcf {}: {}", args.join(" "), String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn pair(lidar_set: &str, rgb_set: &str) {
    let Some(det) = testdata::shared("data/detections_dev") else { return };
    let data = det.parent().unwrap().join("kitti_val_dev");
    let split = data.join("ImageSets/dev.txt");
    let ids = kitti::read_split(&split).unwrap();
    let gt = data.join("training/label_2");
    let lidar = det.join(lidar_set);
    let rgb = if rgb_set == "fpointnet_2d" { det.join("fpointnet_2d/rgb_detection_dev.txt") } else { det.join(rgb_set) };
    let tmp = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let (data_s, lidar_s, rgb_s) = (s(&data), s(&lidar), s(&rgb));
    let fold = cv_folds(ids.len(), FOLDS, SEED);
    let mut fused: Vec<EvalFrame> = Vec::new();
    let mut chosen = Vec::new();
    for k in 0..FOLDS {
        let part = |held: bool| ids.iter().zip(&fold).filter(|(_, &f)| (f == k) == held).map(|(id, _)| format!("{id}\n")).collect::<String>();
        let (fit, held) = (tmp.path().join(format!("fit{k}.txt")), tmp.path().join(format!("held{k}.txt")));
        std::fs::write(&fit, part(false)).unwrap();
        std::fs::write(&held, part(true)).unwrap();
        let model = tmp.path().join(format!("model{k}.toml"));
        let out = tmp.path().join(format!("out{k}"));
        let printed = run(&["fuse-fit", "--data", &data_s, "--lidar", &lidar_s, "--rgb-left", &rgb_s, "--split", &s(&fit), "--out", &s(&model)]);
        chosen.push(printed.lines().find(|l| l.contains("settings:")).unwrap_or("?").trim().to_string());
        run(&["fuse", "--data", &data_s, "--lidar", &lidar_s, "--rgb-left", &rgb_s, "--split", &s(&held), "--out", &s(&out), "--score-model", &s(&model)]);
        fused.extend(load_frames(&gt, &out, Some(&held), false).unwrap());
    }
    assert_eq!(fused.len(), ids.len(), "every frame held out once");
    let input = car_r40(&load_frames(&gt, &lidar, Some(&split), false).unwrap());
    let got = car_r40(&fused);
    let show = |v: &[(String, f64)]| v.iter().map(|(_, a)| format!("{a:.2}")).collect::<Vec<_>>().join(" ");
    eprintln!("{lidar_set} + {rgb_set}, Car R40 3D / BEV / 2D x easy, moderate, hard\n  LiDAR input {}\n  fitted (CV) {}\n  chosen per fold:\n    {}", show(&input), show(&got), chosen.join("\n    "));
    let mut failures = Vec::new();
    for ((key, a_in), (_, a)) in input.iter().zip(&got) {
        if *a < a_in - 0.05 {
            failures.push(format!("{key}: fitted {a:.2} < LiDAR input {a_in:.2}"));
        }
        if lidar_set == "hxb_car_3d" && key == "3d_moderate" && *a < a_in + 1.0 {
            failures.push(format!("{key}: fitted {a:.2} gains less than 1 AP over {a_in:.2}"));
        }
    }
    assert!(failures.is_empty(), "{lidar_set} + {rgb_set}:\n{}", failures.join("\n"));
}

#[test]
fn hxb_with_cascade_rcnn() {
    pair("hxb_car_3d", "cascade_rcnn_car_2d");
}

#[test]
fn hxb_with_frustum_pointnets_2d() {
    pair("hxb_car_3d", "fpointnet_2d");
}

#[test]
fn point_gnn_with_cascade_rcnn() {
    pair("pointgnn_car_3d", "cascade_rcnn_car_2d");
}

#[test]
fn point_gnn_with_frustum_pointnets_2d() {
    pair("pointgnn_car_3d", "fpointnet_2d");
}
