//! One full-size PointPillars forward (KITTI 3-class config) on frame 000107 of data/sample,
//! FOV- and range-cropped: the host engine (CPU, the default there), Burn on flex (CPU) and
//! Burn on wgpu; median of a few runs, ms per frame, and the ratios to the host engine.
//!
//! Weights: `HLCF_PP_WEIGHTS=<file.safetensors>` (mmdet3d names), else random ones (the time of
//! the network does not depend on its values; post-processing sees at most nms_pre boxes).
//! `HLCF_PP_BENCH_RUNS` sets the timed runs (default 5), after one warm-up run;
//! `HLCF_PP_BENCH_ENGINES` which to run (default `host,flex,wgpu`).
//!
//!     CARGO_TARGET_DIR=/var/cache/hlcf/target cargo bench -p hlcf-models --bench pointpillars

use burn::tensor::Device;
use models::pointpillars::{PointPillars, PointPillarsConfig};
use models::Engine;
use std::path::PathBuf;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn model(device: &Device, engine: Engine) -> PointPillars {
    let cfg = PointPillarsConfig::kitti_3class();
    let m = match std::env::var_os("HLCF_PP_WEIGHTS") {
        Some(p) => PointPillars::load(cfg, PathBuf::from(p).as_path(), device).expect("load weights"),
        None => PointPillars::new_random(cfg, device).expect("model"),
    };
    m.with_engine(engine).expect("engine")
}

fn bench(name: &str, device: &Device, engine: Engine, points: &[[f32; 4]], runs: usize) -> Option<f64> {
    let m = model(device, engine);
    let t0 = Instant::now();
    let first = m.detect_raw(points).expect("detect");
    let cold = t0.elapsed().as_secs_f64() * 1e3;
    let vox = m.voxelize(points);
    let mut times = Vec::new();
    let mut stage = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..runs {
        let t = Instant::now();
        let v = m.voxelize(points);
        let t_vox = t.elapsed().as_secs_f64() * 1e3;
        let maps = m.run(&v).expect("forward");
        let t_net = t.elapsed().as_secs_f64() * 1e3 - t_vox;
        let dets = m.postprocess(&maps);
        let total = t.elapsed().as_secs_f64() * 1e3;
        assert_eq!(dets.len(), first.len());
        stage.0.push(t_vox);
        stage.1.push(t_net);
        stage.2.push(total - t_vox - t_net);
        times.push(total);
    }
    let med = median(times);
    println!(
        "{name:5}: {med:9.1} ms/frame median of {runs} (voxelize {:.1}, network+readback {:.1}, post {:.1}); first run {cold:.0} ms; {} pillars, {} boxes",
        median(stage.0),
        median(stage.1),
        median(stage.2),
        vox.len(),
        first.len()
    );
    Some(med)
}

fn main() {
    let root = testdata::sample_root();
    let kitti = kitti::KittiRoot::new(&root).expect("data/sample");
    let id = "000107";
    let raw = kitti.points(id).expect("points");
    let calib = kitti.calib(id).expect("calib");
    let size = kitti.left_size(id).expect("image size");
    let cfg = PointPillarsConfig::kitti_3class();
    let points = kitti::range_filter(&kitti::fov_filter(&raw, &calib, size), &cfg.point_cloud_range);
    let runs: usize = std::env::var("HLCF_PP_BENCH_RUNS").ok().and_then(|s| s.parse().ok()).unwrap_or(5);
    println!(
        "PointPillars KITTI 3-class, frame {id}: {} points -> {} after FOV + range crop; weights: {}",
        raw.len(),
        points.len(),
        std::env::var("HLCF_PP_WEIGHTS").unwrap_or_else(|_| "random".into())
    );
    let engines = std::env::var("HLCF_PP_BENCH_ENGINES").unwrap_or_else(|_| "host,flex,wgpu".into());
    let mut host = None;
    for e in engines.split(',') {
        let t = match e.trim() {
            "host" => bench("host", &Device::flex(), Engine::Host, &points, runs),
            "flex" => bench("flex", &Device::flex(), Engine::Burn, &points, runs),
            "wgpu" => match Device::wgpu_options().init() {
                Ok(d) => bench("wgpu", &d, Engine::Burn, &points, runs),
                Err(err) => {
                    println!("wgpu : SKIPPED (no device: {err})");
                    None
                }
            },
            other => panic!("HLCF_PP_BENCH_ENGINES: unknown engine {other:?} (host, flex, wgpu)"),
        };
        match (e.trim(), t, host) {
            ("host", Some(t), _) => host = Some(t),
            (name, Some(t), Some(h)) => println!("ratio {name} / host: {:.2}", t / h),
            _ => {}
        }
    }
}
