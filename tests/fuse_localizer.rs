//! `hlcf fuse --localizer`: Detection Recovery with the Frustum PointNet, on the CLI's own path
//! (the release's .pth converted in memory, the device it picks), and bad weights refused.

mod common;

use common::stereo_inputs as inputs;
use std::path::Path;
use std::process::Command;

fn fuse(dir: &Path, out: &str, device: &str, localizer: &Path) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(testdata::repo()).args(["fuse", "--data", "data/sample", "--device", device]);
    for (flag, sub) in [("--lidar", "lidar"), ("--rgb-left", "left"), ("--rgb-right", "right"), ("--out", out)] {
        c.arg(flag).arg(dir.join(sub));
    }
    c.arg("--localizer").arg(localizer);
    c.output().unwrap()
}

fn fixture() -> std::path::PathBuf {
    testdata::repo().join("tests/fixtures/frustum_pointnet/release_random.pth")
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// The localizer runs on the frame's frustums and its boxes go through verification; the same
/// run twice gives the same file (seeded point draws). The weights are random, so what is
/// checked is the plumbing: the library's own boxes are checked against the release in
/// crates/models/tests/frustum_pointnet_parity.rs.
#[test]
fn fuse_runs_the_frustum_pointnet_and_is_deterministic() {
    let d = tempfile::tempdir().unwrap();
    inputs(d.path());
    let a = fuse(d.path(), "a", "cpu", &fixture());
    let err = String::from_utf8_lossy(&a.stderr);
    assert!(a.status.success(), "{err}");
    assert!(err.contains("localizer: Frustum PointNet") && err.contains("on the CPU (flex)"), "{err}");
    let s = summary(&d.path().join("a"));
    assert!(s["localizer"].as_str().unwrap().starts_with("frustum_pointnet:"), "{s}");
    assert_eq!(s["failed"].as_array().unwrap().len(), 0, "{s}");
    // Both removed cars reach the localizer (as frustums), whatever random weights make of them.
    assert!(s["total"]["frustums_kept"].as_u64().unwrap() >= 2, "{s}");
    let fused = std::fs::read_to_string(d.path().join("a/000107.txt")).unwrap();
    assert!(fused.lines().count() >= 5, "the 5 LiDAR cars stay: {fused}");
    let b = fuse(d.path(), "b", "cpu", &fixture());
    assert!(b.status.success());
    assert_eq!(std::fs::read_to_string(d.path().join("b/000107.txt")).unwrap(), fused);
}

/// `--device gpu` runs the release-width localizer on the GPU with the WGSL sampling ops and
/// point kernels, none answered by its CPU twin (each would print a notice), and gives the CPU
/// run's fused boxes, one for one (3D IoU > 0.99, score within 1e-4). Maintainer-only (`--
/// --ignored`): on lavapipe the release width's kernels took 234 s to compile in a cold CI run
/// (2026-12-18, 2-core VM), which put CI past its 45 minutes; the tiny localizer runs on the GPU
/// in `gpu_check.rs` and in the models' parity tests, and `hlcf gpu-check` runs the release
/// width on a real GPU.
#[test]
#[ignore]
fn the_localizer_on_the_gpu_gives_the_cpu_boxes() {
    if !common::gpu_expected() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    inputs(d.path());
    let c = fuse(d.path(), "cpu", "cpu", &fixture());
    assert!(c.status.success(), "{}", String::from_utf8_lossy(&c.stderr));
    let g = fuse(d.path(), "gpu", "gpu", &fixture());
    let err = String::from_utf8_lossy(&g.stderr);
    assert!(g.status.success(), "{err}");
    assert!(err.contains("localizer: Frustum PointNet") && err.contains("on the GPU (wgpu)") && !err.contains("notice"), "{err}");
    let s = summary(&d.path().join("gpu"));
    assert_eq!(s["point_kernel_cpu_fallbacks"], 0, "{s}");
    assert!(s["total"]["frustums_kept"].as_u64().unwrap() >= 2, "{s}");
    let calib = kitti::read_calib(&testdata::repo().join("data/sample/training/calib/000107.txt")).unwrap();
    let read = |sub: &str| kitti::read_objects(&d.path().join(sub).join("000107.txt"), kitti::ScoreColumn::Required).unwrap();
    let (cb, gb) = (read("cpu"), read("gpu"));
    assert_eq!(cb.len(), gb.len(), "fused boxes");
    let lost = geometry::unmatched_one_to_one(&cb, &gb, |a, b| {
        let iou = geometry::iou_3d(&a.box3d(&calib), &b.box3d(&calib));
        (a.kind == b.kind && iou > 0.99 && (a.score.unwrap() - b.score.unwrap()).abs() <= 1e-4).then_some(iou)
    });
    assert!(lost.is_empty(), "fused boxes without their GPU twin: {:?}", lost.iter().map(|&i| &cb[i]).collect::<Vec<_>>());
}

/// A truncated or missing checkpoint is one clear error naming the file, before any frame.
#[test]
fn bad_localizer_weights_are_an_error_naming_the_file() {
    let d = tempfile::tempdir().unwrap();
    inputs(d.path());
    let bytes = std::fs::read(fixture()).unwrap();
    let cut = d.path().join("cut.pth");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    for (w, what) in [(cut.clone(), "cut.pth"), (d.path().join("none.safetensors"), "none.safetensors")] {
        let o = fuse(d.path(), "out", "cpu", &w);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{err}");
        assert!(err.contains(what) && !err.contains("panicked"), "{err}");
        assert!(!d.path().join("out/000107.txt").exists());
    }
}
