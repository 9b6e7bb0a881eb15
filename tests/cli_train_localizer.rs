//! `hlcf train-localizer` on the CLI's own path (its flags, its CPU device): the files it writes,
//! a run killed mid-way and resumed ending as the uninterrupted one, a bad frame reported with the
//! others going on, and a checkpoint that `hlcf fuse --localizer` takes.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A KITTI root with the shipped frame as 000107 and a copy of it as 000108 whose point cloud is
/// cut in the middle of a point.
fn root_with_a_bad_frame(dir: &Path) -> PathBuf {
    let root = dir.join("kitti/training");
    for (folder, ext) in [("calib", "txt"), ("label_2", "txt"), ("image_2", "png"), ("image_3", "png"), ("velodyne", "bin")] {
        std::fs::create_dir_all(root.join(folder)).unwrap();
        let src = testdata::sample_root().join(format!("training/{folder}/000107.{ext}"));
        std::fs::copy(&src, root.join(format!("{folder}/000107.{ext}"))).unwrap();
        std::fs::copy(&src, root.join(format!("{folder}/000108.{ext}"))).unwrap();
    }
    let bin = std::fs::read(root.join("velodyne/000108.bin")).unwrap();
    std::fs::write(root.join("velodyne/000108.bin"), &bin[..bin.len() / 2 + 6]).unwrap();
    std::fs::write(dir.join("train.txt"), "000107\n000108\n000109\n").unwrap();
    std::fs::write(dir.join("val.txt"), "000107\n").unwrap();
    dir.join("kitti")
}

fn train_net(dir: &Path, out: &str, net: &str, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(dir).args(["train-localizer", "--data", "kitti", "--split", "train.txt", "--val-split", "val.txt", "--out", out]);
    c.args(["--device", "cpu", "--net", net, "--batch", "32", "--warmup", "3"]).args(extra);
    c
}

fn train(dir: &Path, out: &str, extra: &[&str]) -> Command {
    train_net(dir, out, "tiny", extra)
}

fn ok(o: Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    err
}

/// metrics.jsonl without the timings (which differ from run to run).
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            for k in ["seconds", "frustums_per_s"] {
                v.as_object_mut().unwrap().remove(k);
            }
            v
        })
        .collect()
}

#[test]
fn trains_writes_its_files_and_reports_the_bad_frame() {
    let d = tempfile::tempdir().unwrap();
    root_with_a_bad_frame(d.path());
    let err = ok(train(d.path(), "out", &["--epochs", "2"]).output().unwrap());
    // the truncated cloud is named, the absent frame counted, the good frame trained on
    assert!(err.contains("000108") && err.contains("000108.bin"), "{err}");
    assert!(err.contains("1 frames of train.txt have no point cloud"), "{err}");
    assert!(err.contains("on the CPU (flex)"), "{err}");
    let out = d.path().join("out");
    let m = metrics(&out);
    assert_eq!(m.len(), 2);
    assert!(m[1]["iters"].as_u64() > m[0]["iters"].as_u64(), "{m:?}");
    assert_eq!(m[0]["val"]["objects"].as_u64(), Some(7), "the frame's seven cars");
    assert!(m.iter().all(|r| r["loss"].as_f64().unwrap().is_finite()));
    let png = image::open(out.join("curve.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1000, 420));
    // the best weights against the geometric baseline on the jittered val objects
    assert!(err.contains("geometric baseline"), "{err}");
    let cmp: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("comparison.json")).unwrap()).unwrap();
    assert_eq!(cmp["trained"]["class_objects"][2].as_u64(), Some(7), "{cmp}");
    assert_eq!(cmp["geometric_baseline"]["class_objects"][2].as_u64(), Some(7), "{cmp}");
    for f in ["last.safetensors", "best.safetensors"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    // a second run into the same folder is refused without --resume
    let o = train(d.path(), "out", &["--epochs", "2"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    // resuming with other settings is refused
    let o = train(d.path(), "out", &["--epochs", "3", "--resume", "--seed", "3"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("started with"));
}

/// `--device gpu`: one epoch of the tiny network trains on the GPU (Burn's autodiff on wgpu, the
/// WGSL sampling ops) to a finite loss and a checkpoint. (Its dropout draws come from the GPU's
/// generator, so its losses are not the CPU's.) Maintainer-only (`cargo test --release
/// --workspace --test cli_train_localizer -- --ignored`): on lavapipe the backward's kernels take
/// 412 s to compile on a cold cache after the rest of the suite (2026-12-18, 2-core VM): more
/// than half of all other tests together.
#[test]
#[ignore]
fn trains_on_the_gpu() {
    if !common::gpu_expected() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    root_with_a_bad_frame(d.path());
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(d.path()).args(["train-localizer", "--data", "kitti", "--split", "val.txt", "--val-split", "val.txt", "--out", "gpu"]);
    c.args(["--device", "gpu", "--net", "tiny", "--batch", "32", "--warmup", "3", "--epochs", "1"]);
    let err = ok(c.output().unwrap());
    assert!(!err.contains("on the CPU (flex)") && !err.contains("notice"), "{err}");
    let m = metrics(&d.path().join("gpu"));
    assert_eq!(m.len(), 1);
    assert!(m[0]["loss"].as_f64().unwrap().is_finite(), "{m:?}");
    assert!(d.path().join("gpu/last.safetensors").is_file());
}

/// SIGKILL as soon as the first epoch's checkpoint is there, then `--resume`: the run ends with
/// the same metrics and the same final weights as an uninterrupted run.
#[test]
fn a_killed_run_resumes_to_the_uninterrupted_result() {
    let d = tempfile::tempdir().unwrap();
    root_with_a_bad_frame(d.path());
    ok(train(d.path(), "whole", &["--epochs", "4"]).output().unwrap());

    let mut child = train(d.path(), "cut", &["--epochs", "4"]).stderr(std::process::Stdio::null()).spawn().unwrap();
    let metrics_file = d.path().join("cut/metrics.jsonl");
    let t0 = std::time::Instant::now();
    while !metrics_file.exists() && t0.elapsed().as_secs() < 300 {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let _ = child.kill();
    child.wait().unwrap();
    let done = metrics(&d.path().join("cut")).len();
    assert!((1..=4).contains(&done), "{done} epochs before the kill");
    eprintln!("killed after {done} epoch(s)");
    ok(train(d.path(), "cut", &["--epochs", "4", "--resume"]).output().unwrap());
    assert_eq!(metrics(&d.path().join("cut")), metrics(&d.path().join("whole")));
    let tensors = |p: PathBuf| {
        let b = std::fs::read(p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&b).unwrap();
        let mut v: Vec<(String, Vec<u8>)> = st.tensors().into_iter().map(|(n, t)| (n, t.data().to_vec())).collect();
        v.sort();
        v
    };
    assert_eq!(tensors(d.path().join("cut/last.safetensors")), tensors(d.path().join("whole/last.safetensors")));
}

/// A release-width training checkpoint (with its optimizer state) is a localizer for `hlcf fuse`.
#[test]
fn fuse_takes_a_trained_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    root_with_a_bad_frame(d.path());
    ok(train_net(d.path(), "rel", "release", &["--epochs", "1"]).output().unwrap());
    common::stereo_inputs(d.path());
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(testdata::repo()).args(["fuse", "--data", "data/sample", "--device", "cpu"]);
    for (flag, sub) in [("--lidar", "lidar"), ("--rgb-left", "left"), ("--rgb-right", "right"), ("--out", "fused")] {
        c.arg(flag).arg(d.path().join(sub));
    }
    c.arg("--localizer").arg(d.path().join("rel/last.safetensors"));
    let err = ok(c.output().unwrap());
    assert!(err.contains("localizer: Frustum PointNet"), "{err}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("fused/summary.json")).unwrap()).unwrap();
    assert!(s["localizer"].as_str().unwrap().starts_with("frustum_pointnet:"), "{s}");
    assert_eq!(s["failed"].as_array().unwrap().len(), 0, "{s}");
}
