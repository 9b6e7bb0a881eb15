//! `hlcf detect`: from raw sensors to fused boxes in one pass.
//!
//! Per frame of the split: PointPillars on the FOV- and range-cropped sweep, Faster R-CNN on
//! image_2 and image_3, then the fusion of `hlcf fuse` (`pipeline::detect`): the results are the
//! files that `hlcf lidar` + `hlcf rgb` + `hlcf fuse` give.
//!
//! - `--keep-branches`: the branches' files under `<out>/branches/{lidar,image_2,image_3}/`.
//! - `--resume`: frames whose result file exists are skipped (results are written atomically and
//!   last, so an existing file is complete).
//! - `--shard K/N`: the frames at positions K-1, K-1+N, ... of the split: N runs cover it
//!   without coordination and their outputs merge by copying.
//! - A frame that fails (unreadable calibration or point cloud, a network error) is reported, no
//!   result is written for it, the others go on. A view whose image is missing or unreadable is
//!   reported and the frame is fused without it (as `hlcf rgb` then `hlcf fuse` would). The exit
//!   status says if anything failed.
//! - Monocular data (no image_3/ folder at all): the left view alone, without Detection
//!   Recovery, with one notice (`--views left` says so explicitly).

use anyhow::{bail, Context, Result};
use kitti::KittiRoot;
use pipeline::detect::{run_detect, DetectOutputs, Detector, Views};
use pipeline::networks::{NetSettings, Networks};
use pipeline::weights::WeightSource;
use pipeline::DeviceChoice;
use serde_json::json;
use std::path::{Path, PathBuf};

/// The networks' weights and settings (`hlcf detect` and `hlcf bench`), the fusion's and the
/// device.
#[derive(clap::Args)]
pub struct NetArgs {
    #[command(flatten)]
    pub nets: NetSettings,
    /// Fusion configuration (TOML), as `hlcf fuse --config`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a fusion configuration key (repeatable), as `hlcf fuse --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// `auto` (a hardware GPU when a working one is found, else the CPU; a software Vulkan such
    /// as lavapipe is skipped), `gpu` (any adapter) or `cpu`: one device for the networks and
    /// the point kernels.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
}

impl NetArgs {
    /// Every file the run reads (no output may overwrite one).
    pub fn inputs(&self) -> Vec<&Path> {
        let mut v = self.nets.inputs();
        v.extend(self.config.as_deref());
        v
    }

    /// The fusion configuration: the defaults, then --config, then --set.
    pub fn fusion_config(&self) -> Result<fusion::config::FusionConfig> {
        pipeline::inputs::fusion_config(self.config.as_deref(), false, &self.set)
    }
}

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (the folder holding training/, or training/ itself).
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    nets: NetArgs,
    /// Output folder: <id>.txt fused KITTI results and summary.json.
    #[arg(long)]
    out: PathBuf,
    /// ImageSets file of the frames to run; default: every frame of calib/.
    #[arg(long)]
    split: Option<PathBuf>,
    /// Also write the branches' own files (LiDAR 3D, both 2D views) under <out>/branches/.
    #[arg(long)]
    keep_branches: bool,
    /// Skip frames whose result file exists.
    #[arg(long)]
    resume: bool,
    /// Run the K-th of N deterministic shares of the split (K in 1..=N).
    #[arg(long, value_parser = pipeline::batch::parse_shard)]
    shard: Option<(usize, usize)>,
    /// Also draw each frame (as `hlcf viz`: ground truth where labelled, the fused boxes with a
    /// score of at least --viz-min-score) into DIR/<id>.png.
    #[arg(long, value_name = "DIR")]
    viz: Option<PathBuf>,
    #[arg(long, default_value_t = 0.3)]
    viz_min_score: f64,
    /// The images the RGB branch sees: `left` (image_2 only: no matching in image_3, no
    /// Detection Recovery) or `both`; default: both where the root has image_3/, else the left
    /// view alone with a notice.
    #[arg(long, value_enum)]
    views: Option<Views>,
}

pub fn run(args: Args) -> Result<()> {
    let root = KittiRoot::new(&args.data)?;
    let all = pipeline::batch::split_ids(&root, args.split.as_deref())?;
    let ids = pipeline::batch::shard_ids(&all, args.shard);
    let mut inputs = args.nets.inputs();
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    if let Some(v) = &args.viz {
        kitti::guard_output_dir(v, Some(&args.data), &inputs).context("--viz")?;
    }
    let cfg = args.nets.fusion_config()?;
    let (views, notice) = Views::resolve(args.views, &root);
    if let Some(n) = &notice {
        eprintln!("notice: {n}");
    }
    let nets = Networks::load(&args.nets.nets, args.nets.device, WeightSource::Files)?;
    let draw = |id: &str, result: &Path| -> Result<()> {
        let v = args.viz.as_ref().expect("drawing only with --viz");
        let (png, _) = pipeline::draw::frame_png(&root, id, &[result.to_path_buf()], args.viz_min_score, true)?;
        Ok(kitti::write_atomic(&v.join(format!("{id}.png")), &png)?)
    };
    let outs = DetectOutputs {
        out: &args.out,
        resume: args.resume,
        keep_branches: args.keep_branches,
        after_frame: args.viz.as_ref().map(|_| &draw as &dyn Fn(&str, &Path) -> Result<()>),
    };
    outs.create()?;
    if let Some(v) = &args.viz {
        std::fs::create_dir_all(v).with_context(|| format!("creating {}", v.display()))?;
    }
    let det = Detector::new(&root, &cfg, &nets, views);
    let run = run_detect(&det, &ids, &outs);
    let summary = json!({
        "frames": ids.len(),
        "split_frames": all.len(),
        "shard": args.shard.map(|(k, n)| format!("{k}/{n}")),
        "views": match views { Views::Left => "left", Views::Both => "both" },
        "notices": notice.into_iter().collect::<Vec<_>>(),
        "detected": run.done,
        "skipped_existing": run.skipped,
        "failed": run.failed,
        "failed_views": run.failed_views,
        "timings": run.times.json(),
        "rss_mb": {
            "after_10_frames": run.rss_every_10.first().copied().flatten(),
            "after_100_frames": run.rss_every_10.get(9).copied().flatten(),
            "every_10_frames": run.rss_every_10,
            "at_end": pipeline::stats::rss_mb(),
            "peak_after_10_frames": run.peak_every_10.first().copied().flatten(),
            "peak_after_100_frames": run.peak_every_10.get(9).copied().flatten(),
            "peak_every_10_frames": run.peak_every_10,
        },
        "device": if nets.on_gpu() { "gpu" } else { "cpu" },
        // a GPU that failed at run time under --device auto: the rest of the run on the CPU
        "networks_fell_back_to_cpu": nets.fell_back(),
        // calls of the GPU point kernels that their CPU twin answered (0 on a working GPU)
        "point_kernel_cpu_fallbacks": nets.ops.fallbacks(),
        "localizer": args.nets.nets.localizer.as_ref().map_or("geometric_baseline".to_string(), |p| format!("frustum_pointnet:{}", p.display())),
        "config": cfg.to_toml_string(),
    });
    let summary_path = args.out.join("summary.json");
    kitti::write_atomic(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    let (nf, nv) = (run.failed.len(), run.failed_views.len());
    println!("{} of {} frames into {} ({} skipped as done, {nf} failed, {nv} views without their image)", run.done, ids.len(), args.out.display(), run.skipped);
    if nf > 0 || nv > 0 {
        bail!("{nf} frames and {nv} views failed (listed above and in {})", summary_path.display());
    }
    Ok(())
}
