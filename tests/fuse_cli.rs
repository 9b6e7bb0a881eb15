//! `hlcf fuse` end to end on small self-made inputs (real KITTI calibration text): batch
//! behaviour (bad frames reported, others fused, non-zero exit), missing and extra ids, image size
//! from the focal length, input formats, configuration errors.

use std::path::Path;
use std::process::{Command, Output};

/// KITTI training calib 000001 (P2 focal 721.5377: 1242 x 375).
const CALIB: &str = "P0: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.72854e+02 0 0 0 1 0
P1: 7.215377e+02 0 6.095593e+02 -3.875744e+02 0 7.215377e+02 1.72854e+02 0 0 0 1 0
P2: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.72854e+02 2.163791e-01 0 0 1 2.745884e-03
P3: 7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.72854e+02 2.199936e+00 0 0 1 2.729905e-03
R0_rect: 9.999239e-01 9.83776e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.16602e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.52379e-03 1.480755e-02 -2.717806e-01
";

/// The GT Car of frame 000001 as a result line (score 0.9), and one unmatched Car (score 0.8).
const CAR: &str = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57 0.9";
const LONELY: &str = "Car 0.00 0 1.85 700.00 170.00 760.00 210.00 1.6 1.7 3.9 3.0 1.6 30.0 1.57 0.8";
/// A 2D detection on the GT Car's box.
const BOX2D: &str = "Car -1 -1 -10 387.97 181.29 425.20 202.74 -1 -1 -1 -1000 -1000 -1000 -10 0.95";

fn write(p: &Path, s: &str) {
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, s).unwrap();
}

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

fn setup() -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    for id in ["000001", "000002", "000004"] {
        write(&root.join(format!("kitti/training/calib/{id}.txt")), CALIB);
    }
    // Frame 000003: a calibration whose focal length is no KITTI camera's.
    write(&root.join("kitti/training/calib/000003.txt"), &CALIB.replace("P2: 7.215377e+02", "P2: 7.0e+02"));
    write(&root.join("split.txt"), "000001\n000002\n000003\n000004\n");
    write(&root.join("lidar/000001.txt"), &format!("{CAR}\n{LONELY}\n"));
    write(&root.join("lidar/000002.txt"), "Car 0 0\n");
    write(&root.join("lidar/000003.txt"), &format!("{CAR}\n"));
    // 000004: no LiDAR file (no detections); 000009: not in the split.
    write(&root.join("lidar/000009.txt"), &format!("{CAR}\n"));
    write(&root.join("rgb/000001.txt"), &format!("{BOX2D}\n"));
    write(&root.join("rgb/000003.txt"), &format!("{BOX2D}\n"));
    write(&root.join("rgb/000004.txt"), "");
    Setup { _dir: dir, root }
}

fn base<'a>(s: &'a Setup, out: &'a str) -> Vec<String> {
    ["fuse", "--data", &s.p("kitti"), "--lidar", &s.p("lidar"), "--rgb-left", &s.p("rgb"), "--out", out, "--split", &s.p("split.txt")]
        .iter()
        .map(|x| x.to_string())
        .collect()
}

fn run(args: &[String]) -> Output {
    hlcf(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>())
}

#[test]
fn batch_reports_bad_frames_and_goes_on() {
    let s = setup();
    let out = s.p("out");
    let o = run(&base(&s, &out));
    let stderr = String::from_utf8_lossy(&o.stderr);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(!o.status.success(), "a failed frame must make the exit status non-zero");
    assert!(stderr.contains("lidar/000002.txt:1"), "{stderr}");
    assert!(stderr.contains("calib/000003.txt") && stderr.contains("focal"), "{stderr}");
    assert!(stderr.contains("2 of 4 frames failed"), "{stderr}");
    assert!(stdout.contains("fused 2 of 4 frames"), "{stdout}");
    // Frame 1: the matched car fused (0.9 * 0.95 * 3), the unmatched one kept down-weighted
    // (0.8 * 0.5) by default; its input line otherwise unchanged.
    let f1 = std::fs::read_to_string(Path::new(&out).join("000001.txt")).unwrap();
    let lines: Vec<&str> = f1.lines().collect();
    assert_eq!(lines.len(), 2, "{f1}");
    let score = |l: &str| l.split_whitespace().last().unwrap().parse::<f64>().unwrap();
    assert!((score(lines[0]) - 0.9 * 0.95 * 3.0).abs() < 1e-9, "{f1}");
    assert!(lines[0].starts_with("Car 0.00 0 1.8500 387.6300 181.5400 423.8100 203.1200"), "{f1}");
    assert!((score(lines[1]) - 0.4).abs() < 1e-9, "{f1}");
    // Frame 4: no LiDAR file: an empty result. Failed frames: no file.
    assert_eq!(std::fs::read_to_string(Path::new(&out).join("000004.txt")).unwrap(), "");
    assert!(!Path::new(&out).join("000002.txt").exists() && !Path::new(&out).join("000003.txt").exists());
    let sum: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(Path::new(&out).join("summary.json")).unwrap()).unwrap();
    assert_eq!(sum["frames"], 4);
    assert_eq!(sum["failed"].as_array().unwrap().len(), 2);
    assert_eq!(sum["missing_in_input"]["lidar"], 1);
    assert_eq!(sum["ignored_ids_not_in_split"]["lidar"], 1);
    assert_eq!(sum["total"]["lidar_matched"], 1);
    assert_eq!(sum["total"]["lidar_kept_unmatched"], 1);
    assert_eq!(sum["recovery_frames"]["no_right_detections"], 2);
    assert!(sum["notices"][0].as_str().unwrap().contains("focal length"));
}

#[test]
fn paper_rules_remove_unmatched_and_lines_format_reads() {
    let s = setup();
    // The one-line format, with a box for a frame outside the split.
    write(
        &s.root.join("rgb_lines.txt"),
        "img/000001.png 2 0.95 387.97 181.29 425.20 202.74\nimg/000007.png 2 0.9 1 1 20 20\n",
    );
    write(&s.root.join("split1.txt"), "000001\n");
    let out = s.p("out_paper");
    let mut a = base(&s, &out);
    let i = a.iter().position(|x| x == "--rgb-left").unwrap();
    a[i + 1] = s.p("rgb_lines.txt");
    let j = a.iter().position(|x| x == "--split").unwrap();
    a[j + 1] = s.p("split1.txt");
    a.push("--paper".into());
    let o = run(&a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f1 = std::fs::read_to_string(Path::new(&out).join("000001.txt")).unwrap();
    assert_eq!(f1.lines().count(), 1, "{f1}");
    let sum: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(Path::new(&out).join("summary.json")).unwrap()).unwrap();
    assert_eq!(sum["total"]["lidar_removed"], 1);
    assert_eq!(sum["ignored_ids_not_in_split"]["rgb_left"], 1);
    assert_eq!(sum["ignored_ids_not_in_split"]["lidar"], 3);
}

#[test]
fn configuration_file_set_and_errors() {
    let s = setup();
    let out = s.p("out_cfg");
    // --print-config shows the effective configuration, which parses back.
    let mut a = base(&s, &out);
    write(&s.root.join("fuse.toml"), "[matching]\ntau_b = 0.6\n[rgb]\nscore_thresholds = [0.4, 0.4, 0.7]\n");
    a.extend(["--config".into(), s.p("fuse.toml"), "--set".into(), "matching.unmatched=remove".into(), "--print-config".into()]);
    let o = run(&a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cfg = fusion::config::FusionConfig::from_toml_str(&String::from_utf8_lossy(&o.stdout)).unwrap();
    assert_eq!(cfg.matching.tau_b, 0.6);
    assert_eq!(cfg.rgb.score_thresholds, [0.4, 0.4, 0.7]);
    assert_eq!(cfg.matching.unmatched, fusion::config::Unmatched::Remove);
    // Errors name the file and the key.
    write(&s.root.join("bad.toml"), "[matching]\ntaub = 0.6\n");
    let mut a = base(&s, &out);
    a.extend(["--config".into(), s.p("bad.toml")]);
    let o = run(&a);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("bad.toml") && e.contains("taub"), "{e}");
    let mut a = base(&s, &out);
    a.extend(["--set".into(), "matching.tau_b=2".into()]);
    let o = run(&a);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("matching.tau_b"), "{e}");
    // Refuses to write into an input folder.
    let a = base(&s, &s.p("lidar"));
    let o = run(&a);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("refusing"));
}

#[test]
fn output_never_goes_into_the_dataset_or_around_the_inputs() {
    let s = setup();
    let calib_before = std::fs::read(s.root.join("kitti/training/calib/000001.txt")).unwrap();
    for (out, what) in [
        ("kitti/training/calib", "refusing to write into the dataset"),
        ("kitti/training/label_2", "refusing to write into the dataset"),
        ("kitti", "is the dataset root"),
        ("lidar/fused", "is inside the input"),
        ("", "contains the input"),
    ] {
        let target = s.p(out);
        let o = run(&base(&s, &target));
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("--out") && e.contains(what), "{out}: {e}");
    }
    // Nothing was written or created.
    assert_eq!(std::fs::read(s.root.join("kitti/training/calib/000001.txt")).unwrap(), calib_before);
    assert!(!s.root.join("kitti/training/label_2").exists() && !s.root.join("lidar/fused").exists());
    assert!(!s.root.join("summary.json").exists());
    // Beside the dataset's folders, under its root: allowed.
    let o = run(&base(&s, &s.p("kitti/results")));
    assert!(s.root.join("kitti/results/summary.json").is_file(), "{}", String::from_utf8_lossy(&o.stderr));
}
