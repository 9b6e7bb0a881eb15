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
