//! `hlcf eval` end to end on the shipped frame's labels and detections: a prediction folder that
//! misses most frames warns (or fails with --strict) instead of silently scoring AP 0, and --json
//! never writes into the inputs.

use std::path::Path;
use std::process::{Command, Output};

fn hlcf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hlcf")).args(args).output().unwrap()
}

struct Setup {
    _dir: tempfile::TempDir,
    root: std::path::PathBuf,
}

impl Setup {
    fn p(&self, rel: &str) -> String {
        self.root.join(rel).to_string_lossy().into_owned()
    }
}

/// gt/: four frames, each the labels of 000107; pred/: the LiDAR detections of 000107 for
/// `with_pred` of them; split.txt lists the four.
fn setup(with_pred: &[&str]) -> Setup {
    let sample = testdata::sample_root();
    let label = std::fs::read_to_string(sample.join("training/label_2/000107.txt")).unwrap();
    let dets = std::fs::read_to_string(sample.join("detections/hxb_car_3d/000107.txt")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    std::fs::create_dir_all(root.join("gt")).unwrap();
    std::fs::create_dir_all(root.join("pred")).unwrap();
    for id in ["000001", "000002", "000003", "000004"] {
        std::fs::write(root.join(format!("gt/{id}.txt")), &label).unwrap();
    }
    for id in with_pred {
        std::fs::write(root.join(format!("pred/{id}.txt")), &dets).unwrap();
    }
    std::fs::write(root.join("split.txt"), "1\n2\n3\n4\n").unwrap();
    Setup { _dir: dir, root }
}

fn eval(s: &Setup, extra: &[&str]) -> Output {
    let (gt, pred, split) = (s.p("gt"), s.p("pred"), s.p("split.txt"));
    let mut a = vec!["eval", "--gt", &gt, "--pred", &pred, "--split", &split];
    a.extend_from_slice(extra);
    hlcf(&a)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn an_empty_prediction_folder_warns_and_fails_with_strict() {
    let s = setup(&[]);
    let o = eval(&s, &[]);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    let want = format!("warning: 4 of 4 frames have no result file in {}", s.p("pred"));
    assert!(e.contains(&want) && e.contains("000001.txt"), "{e}");

    let o = eval(&s, &["--strict"]);
    let e = stderr(&o);
    assert!(!o.status.success(), "{e}");
    assert!(e.contains(&format!("error: 4 of 4 frames have no result file in {}", s.p("pred"))) && e.contains("(--strict)"), "{e}");
    assert!(o.stdout.is_empty(), "no table with --strict: {}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn a_mismatched_prediction_folder_warns() {
    // Files named without the zero padding match no frame.
    let s = setup(&[]);
    let dets = std::fs::read_to_string(testdata::sample_root().join("detections/hxb_car_3d/000107.txt")).unwrap();
    for id in ["1", "2", "3"] {
        std::fs::write(s.root.join(format!("pred/{id}.txt")), &dets).unwrap();
    }
    std::fs::write(s.root.join("pred/000004.txt"), &dets).unwrap();
    let o = eval(&s, &[]);
    let e = stderr(&o);
    assert!(o.status.success() && e.contains("warning: 3 of 4 frames have no result file"), "{e}");
    let o = eval(&s, &["--strict"]);
    assert!(!o.status.success() && stderr(&o).contains("3 of 4 frames"), "{}", stderr(&o));
}

#[test]
fn half_the_frames_with_results_is_no_warning() {
    let s = setup(&["000001", "000003"]);
    let o = eval(&s, &["--strict"]);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(!e.contains("warning") && !e.contains("no result file"), "{e}");
    // The table is there: two of four frames detected.
    assert!(String::from_utf8_lossy(&o.stdout).contains("Car"), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn json_is_never_written_into_the_inputs() {
    let s = setup(&["000001", "000002", "000003", "000004"]);
    let split_before = std::fs::read(s.root.join("split.txt")).unwrap();
    for (json, what) in [("pred/ap.json", "is inside the input"), ("gt/000001.txt", "is inside the input"), ("split.txt", "is the input")] {
        let target = s.p(json);
        let o = eval(&s, &["--json", &target]);
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(&target) && e.contains(what), "{json}: {e}");
    }
    assert!(!Path::new(&s.p("pred/ap.json")).exists());
    assert_eq!(std::fs::read(s.root.join("split.txt")).unwrap(), split_before);
    let label = std::fs::read_to_string(testdata::sample_root().join("training/label_2/000107.txt")).unwrap();
    assert_eq!(std::fs::read_to_string(s.root.join("gt/000001.txt")).unwrap(), label);

    // Beside the inputs: written.
    let ok = s.p("out/ap.json");
    std::fs::create_dir_all(s.root.join("out")).unwrap();
    let o = eval(&s, &["--json", &ok]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&ok).unwrap();
    assert!(text.contains("\"class\": \"Car\"") && text.contains("ap_r40"), "{text}");
}

/// `--plot DIR` on the 1500 DEV frames (the shipped frame without ../shared): a 640x480 PNG per
/// class and metric of the table (2D, BEV, 3D), drawn (not blank), and the AP its legend shows is
/// the --json row's (the same curve); `--compare` adds one picture per difficulty with both sets.
#[test]
fn plot_draws_the_curves_of_the_table() {
    let (gt, pred, other, split, _tmp) = match testdata::shared("data") {
        Some(d) => (
            d.join("kitti_val_dev/training/label_2"),
            d.join("detections_dev/hxb_car_3d"),
            d.join("detections_dev/pointgnn_car_3d"),
            Some(d.join("kitti_val_dev/ImageSets/dev.txt")),
            None,
        ),
        None => {
            let s = setup(&["000001", "000002", "000003", "000004"]);
            let (g, p) = (s.root.join("gt"), s.root.join("pred"));
            (g, p.clone(), p, Some(s.root.join("split.txt")), Some(s))
        }
    };
    let out = tempfile::tempdir().unwrap();
    let (plots, json) = (out.path().join("plots"), out.path().join("ap.json"));
    let mut a: Vec<String> = vec!["eval".into(), "--gt".into(), gt.display().to_string(), "--pred".into(), pred.display().to_string()];
    if let Some(s) = &split {
        a.extend(["--split".into(), s.display().to_string()]);
    }
    a.extend(["--json".into(), json.display().to_string(), "--plot".into(), plots.display().to_string()]);
    a.extend(["--compare".into(), other.display().to_string()]);
    let o = Command::new(env!("CARGO_BIN_EXE_hlcf")).args(&a).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let strict: Vec<&serde_json::Value> = rows.iter().filter(|r| r["overlap"] == "strict" && r["metric"] != "aos").collect();
    assert!(!strict.is_empty());
    let title = |m: &str| match m {
        "bbox" => "2d",
        "bev" => "bev",
        _ => "3d",
    };
    for r in &strict {
        let stem = format!("{}_{}", r["class"].as_str().unwrap().to_lowercase(), title(r["metric"].as_str().unwrap()));
        for name in [stem.clone(), format!("compare_{stem}_{}", r["difficulty"].as_str().unwrap())] {
            let p = plots.join(format!("{name}.png"));
            let img = image::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).to_rgb8();
            assert_eq!(img.dimensions(), (640, 480), "{}", p.display());
            let colours: std::collections::BTreeSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
            assert!(colours.len() > 20, "{}: {} colours, nothing drawn", p.display(), colours.len());
        }
    }
    // the legend's AP is computed from the curve the picture draws: the library's rows, the same
    // numbers as --json (4 decimals there, 2 in the legend)
    let frames = kitti::eval::load_frames(&gt, &pred, split.as_deref(), false).unwrap();
    for row in kitti::eval::evaluate(&frames, &kitti::eval::EvalOptions::default()) {
        let from_curve: f64 = row.curve[1..].iter().sum::<f64>() / 40.0 * 100.0;
        assert!((from_curve - row.ap_r40).abs() < 1e-9, "{row:?}");
        let rec = row.record();
        let j = rows.iter().find(|r| r["class"] == rec.class && r["metric"] == serde_json::json!(rec.metric) && r["difficulty"] == serde_json::json!(rec.difficulty) && r["overlap"] == serde_json::json!(rec.overlap));
        if let Some(j) = j {
            assert!((j["ap_r40"].as_f64().unwrap() - row.ap_r40).abs() <= 5e-5, "{j} vs {}", row.ap_r40);
        }
    }
}
