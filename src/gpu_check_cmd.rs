//! `hlcf gpu-check`: each network on the GPU against the CPU engine on one frame, with seeded
//! random weights (no checkpoint needed), for the first run on a machine with a real GPU
//! (`tools/gpu_check.sh` bundles and runs it there).
//!
//! Per network (PointPillars on the frame's sweep, Faster R-CNN on both views, the Frustum
//! PointNet on the frame's ground-truth frustums): the largest relative error of each output
//! map (relative to that map's largest value), whether the boxes are the same one for one, the
//! first GPU call (cold: cubecl compiles and autotunes every kernel shape), the warm GPU time
//! and the CPU time (medians). The exit status is 1 when a map differs by more than
//! `pipeline::gpu_check::MAP_TOL` or a box has no twin.

use anyhow::{bail, Context, Result};
use pipeline::gpu_check::{faster_rcnn, localizer, pointpillars, CheckSettings, Report, MAP_TOL};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (with image_3 for the right view).
    #[arg(long)]
    data: PathBuf,
    /// The frame to run.
    #[arg(long, default_value = "000107")]
    frame: String,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// PointPillars model config (JSON) and key list; default: the stock KITTI 3-class model.
    #[arg(long)]
    lidar_model_config: Option<PathBuf>,
    #[arg(long)]
    lidar_keys: Option<PathBuf>,
    /// Faster R-CNN model config (JSON) and key list; default: the release's R101-FPN.
    #[arg(long)]
    rgb_model_config: Option<PathBuf>,
    #[arg(long)]
    rgb_keys: Option<PathBuf>,
    /// Frustum PointNet layout: `release` or `tiny`.
    #[arg(long, default_value = "release")]
    localizer_net: String,
    /// Warm runs per network and device (the medians are reported).
    #[arg(long, default_value_t = 3)]
    warm_runs: usize,
    /// Also write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl Args {
    fn settings(&self) -> CheckSettings {
        CheckSettings {
            frame: self.frame.clone(),
            seed: self.seed,
            lidar_model_config: self.lidar_model_config.clone(),
            lidar_keys: self.lidar_keys.clone(),
            rgb_model_config: self.rgb_model_config.clone(),
            rgb_keys: self.rgb_keys.clone(),
            localizer_net: self.localizer_net.clone(),
            warm_runs: self.warm_runs,
        }
    }
}

pub fn run(a: Args) -> Result<()> {
    let root = kitti::KittiRoot::new(&a.data)?;
    if let Some(j) = &a.json {
        kitti::guard_output_file(j, Some(&a.data), &[]).context("--json")?;
    }
    let adapters = gpu::GpuContext::adapters();
    println!("# hlcf gpu-check, frame {} of {}, random weights (seed {})", a.frame, a.data.display(), a.seed);
    for s in &adapters {
        println!("adapter: {} [{:?}]", s.name, s.device_type);
    }
    let ctx = gpu::GpuContext::open(gpu::AdapterPolicy::Any, None).map_err(|e| anyhow::anyhow!("no GPU to check: {e}"))?;
    println!("checking: {}{}", ctx.describe(), if ctx.is_software() { " (a software GPU: slow, for testing the check)" } else { "" });
    let dev = models::burn_device_on(&ctx).map_err(|e| pipeline::panics::with_quiet(e.into()))?;
    let t = Instant::now();
    let check = a.settings();
    let pp = pointpillars(&check, &root, &dev)?;
    eprintln!("PointPillars checked ({:.0} s)", t.elapsed().as_secs_f64());
    let frcnn = faster_rcnn(&check, &root, &dev)?;
    eprintln!("Faster R-CNN checked ({:.0} s)", t.elapsed().as_secs_f64());
    let loc = localizer(&check, &root, &ctx, &dev)?;
    eprintln!("Frustum PointNet checked ({:.0} s)", t.elapsed().as_secs_f64());
    let reports = [pp, frcnn, loc];
    for r in &reports {
        r.print();
    }
    let passed = reports.iter().all(Report::passed);
    if let Some(j) = &a.json {
        let v = json!({
            "adapter": ctx.describe(), "software": ctx.is_software(), "frame": a.frame, "seed": a.seed,
            "map_tolerance": MAP_TOL, "networks": reports.iter().map(Report::json).collect::<Vec<_>>(), "passed": passed,
        });
        kitti::write_atomic(j, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    if !passed {
        bail!("the GPU differs from the CPU (see the tables above)");
    }
    println!("every network: the GPU gives the CPU's outputs");
    Ok(())
}
