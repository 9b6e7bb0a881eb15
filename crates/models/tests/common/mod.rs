//! Test helpers: fixtures (safetensors), tolerances, devices.
#![allow(dead_code, unused_imports)]

pub use testdata::rel_err;
pub use testdata::safetensors::{parse_safetensors, read_safetensors, safetensors_bytes, St};

/// The process's GPU context and the Burn device on it, or: in CI a loud failure, elsewhere a
/// printed skip. Built as the CLI builds it under `--device gpu`: a `gpu::GpuContext` on any
/// adapter (lavapipe in CI) handed to Burn (`models::burn_device_on`), so these tests run the
/// path users take, not Burn's own device.
pub fn wgpu_context() -> Option<(std::sync::Arc<gpu::GpuContext>, burn::tensor::Device)> {
    use std::sync::OnceLock;
    static DEV: OnceLock<Option<(std::sync::Arc<gpu::GpuContext>, burn::tensor::Device)>> = OnceLock::new();
    let open = || -> Result<(std::sync::Arc<gpu::GpuContext>, burn::tensor::Device), String> {
        let ctx = gpu::GpuContext::new().map_err(|e| e.to_string())?;
        let dev = models::burn_device_on(&ctx).map_err(|e| e.to_string())?;
        Ok((ctx, dev))
    };
    DEV.get_or_init(|| match open() {
        Ok(d) => Some(d),
        Err(e) if std::env::var_os("CI").is_some() => panic!("CI must run the GPU tests on a Vulkan driver: {e}"),
        Err(e) => {
            eprintln!("SKIPPED wgpu (no usable GPU here, and not CI): {e}");
            None
        }
    })
    .clone()
}

/// The Burn device of [`wgpu_context`].
pub fn wgpu_device() -> Option<burn::tensor::Device> {
    wgpu_context().map(|(_, d)| d)
}

/// The stock key list (name, shape) of mmdet3d's KITTI 3-class PointPillars.
pub fn stock_keys() -> Vec<(String, Vec<usize>)> {
    let text = std::fs::read_to_string(testdata::package_dir().join("tests/data/mmdet3d_pointpillars_kitti3class_keys.tsv")).unwrap();
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (k, s) = l.split_once('\t').unwrap();
            let s = s.trim().trim_start_matches('[').trim_end_matches(']');
            let shape = if s.is_empty() { vec![] } else { s.split(',').map(|x| x.trim().parse().unwrap()).collect() };
            (k.to_string(), shape)
        })
        .collect()
}
