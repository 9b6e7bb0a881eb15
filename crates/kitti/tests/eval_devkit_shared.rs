//! The evaluator against the official devkit's numbers on the 1500 DEV frames of ../shared:
//! every row of `expected_ap/*.tsv` within 0.01 AP, and the same set of rows.
//!
//! The data live outside the repository (`$HLCF_SHARED`, else `<repo>/../shared`). Where they
//! are absent the test says so and passes, except in CI, where it fails.

use kitti::eval::{self, EvalOptions, Metric, OverlapSet};
use std::path::PathBuf;

fn shared() -> Option<PathBuf> {
    testdata::shared("data/expected_ap")?.parent()?.parent().map(PathBuf::from)
}

fn check(set: &str) {
    let Some(root) = shared() else { return };
    let data = root.join("data");
    let gt = data.join("kitti_val_dev/training/label_2");
    let split = data.join("kitti_val_dev/ImageSets/dev.txt");
    let pred = data.join("detections_dev").join(set);
    let frames = eval::load_frames(&gt, &pred, Some(&split), false).expect("load");
    assert_eq!(frames.len(), 1500);
    let rows = eval::evaluate(&frames, &EvalOptions::default());
    let path = data.join(format!("expected_ap/{set}__DEV.tsv"));
    let expected = eval::parse_expected_tsv(&std::fs::read_to_string(&path).unwrap(), &path).unwrap();
    assert!(!expected.is_empty());
    match eval::compare_expected(&rows, &expected, 0.01) {
        Ok(worst) => println!("{set}: {} rows match the devkit, largest difference {worst:.6} AP", expected.len()),
        Err(msg) => panic!("{set} differs from the devkit:\n{msg}"),
    }
    // The 41-point curves too, to the devkit's 6 decimals (one unit of the last place allowed).
    let cpath = data.join(format!("expected_ap/curves/{set}__DEV.curves.tsv"));
    let text = std::fs::read_to_string(&cpath).unwrap();
    let mut n = 0;
    for line in text.lines().skip(1) {
        let t: Vec<&str> = line.split('\t').collect();
        let r = rows
            .iter()
            .find(|r| {
                r.overlap == OverlapSet::Strict
                    && r.class.name() == t[0]
                    && r.metric == Metric::from_name(t[1]).unwrap()
                    && r.difficulty.name() == t[2]
            })
            .unwrap_or_else(|| panic!("{set}: curve row {} {} {} not evaluated", t[0], t[1], t[2]));
        for k in 0..41 {
            let want: f64 = t[3 + k].parse().unwrap();
            assert!(
                (r.curve[k] - want).abs() <= 1.5e-6,
                "{set} {} {} {} p{k:02}: got {:.6}, devkit {want:.6}",
                t[0],
                t[1],
                t[2],
                r.curve[k]
            );
        }
        n += 1;
    }
    assert_eq!(n, expected.len());
}

#[test]
fn fpointnet_v1_3d_matches_devkit() {
    check("fpointnet_v1_3d");
}

#[test]
fn pointgnn_car_3d_matches_devkit() {
    check("pointgnn_car_3d");
}

#[test]
fn hxb_car_3d_matches_devkit() {
    check("hxb_car_3d");
}

/// The fast path and the literal single-threaded transcription agree exactly on real data.
#[test]
fn fast_equals_reference_on_real_data() {
    let Some(root) = shared() else { return };
    let data = root.join("data");
    let gt = data.join("kitti_val_dev/training/label_2");
    let split = data.join("kitti_val_dev/ImageSets/dev.txt");
    for set in ["fpointnet_v1_3d", "pointgnn_car_3d"] {
        let frames = eval::load_frames(&gt, &data.join("detections_dev").join(set), Some(&split), false).unwrap();
        let frames = &frames[..500];
        let fast = eval::evaluate(frames, &EvalOptions::default());
        let reference = eval::evaluate_reference(frames, &EvalOptions::default());
        assert!(!fast.is_empty());
        assert_eq!(fast, reference, "{set}");
    }
}
