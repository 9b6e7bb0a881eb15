//! `hlcf bench`: the paper's speed table, the whole pipeline of `hlcf detect` on real frames, per
//! stage mean and p95 and frames/s, warm-up excluded. Nothing is written but `--json`.

use anyhow::{bail, Context, Result};
use kitti::KittiRoot;
use pipeline::detect::{Detector, Views};
use pipeline::networks::Networks;
use pipeline::stats::Timings;
use pipeline::weights::WeightSource;
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// KITTI object root.
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    nets: crate::detect_cmd::NetArgs,
    /// ImageSets file of the frames to cycle through; default: every frame of calib/.
    #[arg(long)]
    split: Option<PathBuf>,
    /// Timed frames (cycling through the split), after one warm-up frame.
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Also write the table as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Time the full-size networks (or those of the model configs given) with seeded random
    /// weights instead of checkpoints: PointPillars, Faster R-CNN and the release-width Frustum
    /// PointNet localizer. The arithmetic is the trained networks'; the detections are
    /// meaningless.
    #[arg(long, value_name = "SEED")]
    random_weights: Option<u64>,
    /// With --random-weights, the localizer's layout: `release`, `tiny`, or `none` (the
    /// geometric baseline).
    #[arg(long, default_value = "release", value_name = "LAYOUT")]
    random_localizer: String,
}

/// The paper's speed table rows: (stage key, what it is).
const STAGES: [(&str, &str); 9] = [
    ("io", "I/O (calib, points, both PNGs)"),
    ("lidar", "voxelization + PointPillars"),
    ("rgb_both_views", "Faster R-CNN x2 (image_2, image_3)"),
    ("rgb_left_view", "Faster R-CNN (image_2)"),
    ("bbox_matching", "Bbox Matching"),
    ("detection_recovery", "Detection Recovery"),
    // per batch (a frame's frustums are one batch); a frame without frustums has none
    ("localizer", "of which the localizer (per batch)"),
    ("semantic_fusion", "Semantic Fusion"),
    ("fusion_other", "fusion: the rest (inputs, outputs)"),
];

/// `hlcf bench`: the whole pipeline on real frames, per stage mean and p95, and frames/s,
/// warm-up excluded. Nothing is written but `--json`.
pub fn bench(args: BenchArgs) -> Result<()> {
    if args.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let root = KittiRoot::new(&args.data)?;
    let ids = pipeline::batch::split_ids(&root, args.split.as_deref())?;
    if ids.is_empty() {
        bail!("no frames to run");
    }
    if let Some(j) = &args.json {
        kitti::guard_output_file(j, Some(&args.data), &args.nets.inputs()).context("--json")?;
    }
    let cfg = args.nets.fusion_config()?;
    let layout = (args.random_localizer != "none").then_some(args.random_localizer.as_str());
    let source = args.random_weights.map_or(WeightSource::Files, |seed| WeightSource::Random(seed, layout));
    let nets = Networks::load(&args.nets.nets, args.nets.device, source)?;
    let (views, notice) = Views::resolve(None, &root);
    if let Some(n) = notice {
        eprintln!("notice: {n}");
    }
    let pipe = Detector::new(&root, &cfg, &nets, views);
    let (times, missing_views, fps) = time_frames(&pipe, &ids, args.frames)?;
    let device = if nets.on_gpu() { "GPU (wgpu)" } else { "CPU" };
    println!("hlcf bench: {} frames on the {device} (warm-up excluded), {fps:.2} frames/s", args.frames);
    let weights = match args.random_weights {
        Some(seed) => {
            println!("weights: random (seed {seed}): the times are the networks', the detections are meaningless");
            format!("random (seed {seed})")
        }
        None => "checkpoints".to_string(),
    };
    let rows = print_table(&times, fps, nets.on_gpu());
    if nets.fell_back() {
        println!("note: the GPU failed during the run; the frames after it ran on the CPU (the table mixes both)");
    }
    if missing_views > 0 {
        println!("note: {missing_views} views had no image (their Faster R-CNN time is not in the table)");
    }
    if let Some(j) = &args.json {
        let v =
            json!({ "device": device, "networks_fell_back_to_cpu": nets.fell_back(), "weights": weights, "frames": args.frames, "frames_per_s": fps, "stages": rows, "views_without_image": missing_views });
        kitti::write_atomic(j, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}

/// One warm-up frame, then `frames` timed ones cycling through `ids`: the stage times, the
/// views without an image, and frames/s.
fn time_frames(pipe: &Detector<'_>, ids: &[String], frames: usize) -> Result<(Timings, usize, f64)> {
    let t = Instant::now();
    let warm = pipe.frame(&ids[0], &mut Timings::default()).with_context(|| format!("warm-up frame {}", ids[0]))?;
    eprintln!("warm-up frame {}: {:.0} ms", ids[0], t.elapsed().as_secs_f64() * 1e3);
    drop(warm);
    let mut times = Timings::default();
    let mut missing_views = 0usize;
    let t0 = Instant::now();
    for k in 0..frames {
        let id = &ids[k % ids.len()];
        let f = pipe.frame(id, &mut times).with_context(|| format!("frame {id}"))?;
        missing_views += f.view_errors.len();
    }
    Ok((times, missing_views, frames as f64 / t0.elapsed().as_secs_f64()))
}

/// The speed table on the terminal (with each stage's device reads per frame on a GPU); its rows
/// for the JSON.
fn print_table(times: &Timings, fps: f64, gpu: bool) -> serde_json::Map<String, serde_json::Value> {
    println!("| stage | mean ms | p95 ms |{}", if gpu { " device reads / frame |" } else { "" });
    println!("| --- | --- | --- |{}", if gpu { " --- |" } else { "" });
    let mut rows = serde_json::Map::new();
    for (key, what) in STAGES {
        if let Some(v) = times.get(key) {
            let (mean, p95) = Timings::stats(v);
            let reads = times.reads_per_run(key);
            let cell = match (gpu, reads) {
                (true, Some(r)) => format!(" {r:.1} |"),
                (true, None) => " |".to_string(),
                (false, _) => String::new(),
            };
            println!("| {what} | {mean:.1} | {p95:.1} |{cell}");
            rows.insert(key.to_string(), json!({ "what": what, "mean_ms": mean, "p95_ms": p95, "n": v.len(), "device_reads_per_frame": reads }));
        }
    }
    println!("| whole pipeline | {:.1} | |{}", 1e3 / fps, if gpu { " |" } else { "" });
    rows
}
