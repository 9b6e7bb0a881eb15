//! `tools/gpu_check.sh --tiny`: the GPU check a machine with a real GPU runs (there with the
//! full-size networks), here with the tiny networks on whatever adapter there is (lavapipe in
//! CI), so that the script, `hlcf gpu-check` and `hlcf bench --device gpu` cannot rot.

mod common;

use std::process::Command;

#[test]
fn the_gpu_check_passes_with_the_tiny_networks() {
    if !common::gpu_expected() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("check.md");
    let o = Command::new("bash")
        .current_dir(testdata::repo())
        .args(["tools/gpu_check.sh", "--tiny", "--bin", env!("CARGO_BIN_EXE_hlcf"), "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let table = std::fs::read_to_string(&out).unwrap_or_default();
    assert!(o.status.success(), "{}\n{table}", String::from_utf8_lossy(&o.stderr));
    for net in ["## PointPillars", "## Faster R-CNN (both views)", "## Frustum PointNet localizer"] {
        assert!(table.contains(net), "no {net:?} in\n{table}");
    }
    assert_eq!(table.matches(": PASS").count(), 3, "{table}");
    assert!(table.contains("every network: the GPU gives the CPU's outputs"), "{table}");
    for step in ["### gpu-check (exit 0", "### bench-gpu (exit 0", "### bench-cpu (exit 0"] {
        assert!(table.contains(step), "no {step:?} in\n{table}");
    }
    assert!(table.contains("on the GPU (wgpu)") && table.contains("on the CPU (warm-up excluded)"), "{table}");
    assert!(table.contains("random (seed 1)"), "{table}");
}

/// Without any Vulkan driver the check is one error saying so, not a panic or a CPU run.
#[test]
fn without_a_driver_the_check_says_so() {
    let o = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["gpu-check", "--data", "data/sample"])
        .env("VK_ICD_FILENAMES", "/nonexistent.json")
        .env("VK_DRIVER_FILES", "/nonexistent.json")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("no GPU to check: no GPU adapter") && !err.contains("panicked"), "{err}");
}
