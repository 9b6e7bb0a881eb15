//! `hlcf fuse --device`: the GPU and CPU kernels give identical fused files; `auto` skips a
//! software GPU, and without a Vulkan driver falls back to the CPU, each with a one-line notice.

mod common;

use common::stereo_inputs as inputs;
use std::path::Path;
use std::process::Command;

fn fuse(dir: &Path, out: &str, device: &str, env: &[(&str, &str)]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(testdata::repo()).args(["fuse", "--data", "data/sample", "--device", device]);
    for (flag, sub) in [("--lidar", "lidar"), ("--rgb-left", "left"), ("--rgb-right", "right"), ("--out", out)] {
        c.arg(flag).arg(dir.join(sub));
    }
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

#[test]
fn gpu_and_cpu_kernels_give_identical_fused_results() {
    let d = tempfile::tempdir().unwrap();
    inputs(d.path());
    let cpu = fuse(d.path(), "out_cpu", "cpu", &[]);
    assert!(cpu.status.success(), "{}", String::from_utf8_lossy(&cpu.stderr));
    let fused = std::fs::read_to_string(d.path().join("out_cpu/000107.txt")).unwrap();
    // 5 LiDAR cars kept and the 2 removed ones recovered.
    assert_eq!(fused.lines().count(), 7, "{fused}");
    if !common::gpu_expected() {
        return;
    }
    // `--device gpu` takes any adapter (lavapipe in CI): on the GPU, and no call answered by the
    // CPU twin.
    let g = fuse(d.path(), "out_gpu", "gpu", &[]);
    let err = String::from_utf8_lossy(&g.stderr);
    assert!(g.status.success(), "{err}");
    assert!(err.contains("point kernels on") && !err.contains("notice"), "{err}");
    assert_eq!(std::fs::read_to_string(d.path().join("out_gpu/000107.txt")).unwrap(), fused);
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("out_gpu/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["point_kernel_cpu_fallbacks"], 0, "the GPU kernels fell back to the CPU");
}

/// The default device takes hardware only: where the only adapter is a software one (lavapipe
/// in CI) the kernels run on the CPU with one notice that names it and how to force it; where
/// there is a hardware GPU they run on it.
#[test]
fn auto_takes_a_hardware_gpu_and_skips_a_software_one() {
    let d = tempfile::tempdir().unwrap();
    inputs(d.path());
    let o = fuse(d.path(), "out", "auto", &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(std::fs::read_to_string(d.path().join("out/000107.txt")).unwrap().lines().count(), 7);
    let adapters = gpu::GpuContext::adapters();
    match gpu::choose_adapter(gpu::AdapterPolicy::HardwareOnly, &adapters) {
        gpu::AdapterChoice::OnlySoftware(names) => {
            let notices: Vec<&str> = err.lines().filter(|l| l.starts_with("notice:")).collect();
            assert_eq!(notices.len(), 1, "{err}");
            assert!(notices[0].contains("only a software GPU was found") && notices[0].contains(&names[0]), "{err}");
            assert!(notices[0].contains("point kernels run on the CPU") && notices[0].contains("--device gpu"), "{err}");
            assert!(!err.contains("point kernels on"), "{err}");
        }
        gpu::AdapterChoice::Use(i) => assert!(err.contains("point kernels on"), "{:?}: {err}", adapters[i]),
        gpu::AdapterChoice::NoAdapter => assert!(!testdata::in_ci(), "CI needs lavapipe"),
    }
    if testdata::in_ci() {
        assert!(err.contains("only a software GPU was found"), "CI's only adapter is lavapipe: {err}");
    }
}

#[test]
fn without_a_vulkan_driver_auto_falls_back_to_the_cpu() {
    let d = tempfile::tempdir().unwrap();
    inputs(d.path());
    // The Vulkan loader finds no driver when pointed at none.
    let no_driver = [("VK_ICD_FILENAMES", "/nonexistent.json"), ("VK_DRIVER_FILES", "/nonexistent.json")];
    let o = fuse(d.path(), "out", "auto", &no_driver);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    let notices: Vec<&str> = err.lines().filter(|l| l.starts_with("notice: no usable GPU")).collect();
    assert_eq!(notices.len(), 1, "{err}");
    assert_eq!(std::fs::read_to_string(d.path().join("out/000107.txt")).unwrap().lines().count(), 7);
    // Asking for the GPU explicitly is an error, not a silent fallback.
    let o = fuse(d.path(), "out2", "gpu", &no_driver);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--device gpu: no GPU adapter"), "{}", String::from_utf8_lossy(&o.stderr));
}
