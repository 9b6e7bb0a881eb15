//! `hlcf fuse-fit`: fit a score fusion ([`fusion::score_model`]) on a labelled split, for
//! `hlcf fuse --score-model`.
//!
//! Reads the same inputs as `hlcf fuse` (and the same `--config` / `--set` / `--paper`), plus
//! `label_2/` of every frame of `--split`; per LiDAR box the pipeline outputs, its evidence
//! (scores, matched 2D boxes and IoUs per view, in-view flags, projected height, distance and,
//! where `velodyne/` exists for every frame, the points inside the box) and its target (true
//! positive at the KITTI overlap, 3D / BEV / 2D box). Writes the model file atomically.

use anyhow::{bail, Context, Result};
use fusion::config::FusionConfig;
use fusion::score_model::{FitOptions, ScoreModel};
use kitti::KittiRoot;
use pipeline::fuse::FuseInputs;
use pipeline::inputs::Rgb;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// The inputs and fusion settings, as for `hlcf fuse` (the root needs label_2/ here); the
    /// model records the settings its features depend on and `hlcf fuse --score-model` refuses
    /// other ones.
    #[command(flatten)]
    inputs: crate::fuse_cmd::FusionInputs,
    /// ImageSets file of the labelled frames to fit on.
    #[arg(long)]
    split: PathBuf,
    /// The model file to write (TOML).
    #[arg(long)]
    out: PathBuf,
    /// Leave out the points-inside-the-box feature even where velodyne/ exists.
    #[arg(long)]
    no_points: bool,
}

/// `hlcf fuse --score-model`: load the model, fill the score ranges it was fitted with, and
/// refuse it for other fusion settings or (unless `allow_fit_frames`) for frames it was fitted
/// on. Errors name the model file.
pub fn open_model(path: &Path, cfg: &mut FusionConfig, ids: &[String], allow_fit_frames: bool) -> Result<ScoreModel> {
    let model = ScoreModel::from_file(path)?;
    model.fill_score_ranges(cfg);
    let diff = model.config_mismatch(cfg);
    if !diff.is_empty() {
        bail!("{}: fitted under other fusion settings: {}", path.display(), diff.join("; "));
    }
    if !allow_fit_frames {
        model
            .check_disjoint(ids)
            .map_err(|e| anyhow::anyhow!("{}: {e} (--allow-fit-frames to fuse them anyway)", path.display()))?;
    }
    Ok(model)
}

pub fn run(args: Args) -> Result<()> {
    let mut cfg = args.inputs.config()?;
    if !cfg.modules.matching {
        bail!("fuse-fit: the score model scores matched evidence: modules.matching must be true");
    }
    let root = KittiRoot::new(&args.inputs.data)?;
    pipeline::fuse::check_lidar_dir(&args.inputs.lidar)?;
    let left = Rgb::open(&args.inputs.rgb_left)?;
    let right = args.inputs.rgb_right.as_deref().map(Rgb::open).transpose()?;
    let ids = kitti::read_split(&args.split)?;
    if ids.is_empty() {
        bail!("{}: no frames in the split", args.split.display());
    }
    let notes = pipeline::inputs::fill_min_max(&mut cfg, &ids, &args.inputs.lidar, &left, right.as_ref())?;
    for n in &notes {
        eprintln!("notice: {n}");
    }
    let points = !args.no_points && ids.iter().all(|id| root.path("velodyne", id, "bin").exists());
    if !points && !args.no_points {
        eprintln!("notice: velodyne/ is missing for some frames of the split: the model has no points-in-box feature");
    }

    let t0 = Instant::now();
    let files = FuseInputs { lidar: &args.inputs.lidar, left: &left, right: right.as_ref() };
    let (mut samples, mut left_out) = (Vec::new(), 0usize);
    for id in &ids {
        let (s, out) = pipeline::fit::frame_samples(&root, id, &files, &cfg, points)?;
        samples.extend(s);
        left_out += out;
    }
    let t_rows = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let opts = FitOptions { points, ..FitOptions::default() };
    let model = ScoreModel::fit(&samples, &ids, &cfg, &opts).with_context(|| format!("fitting on {}", args.split.display()))?;
    let t_fit = t1.elapsed().as_secs_f64();
    kitti::write_atomic(&args.out, model.to_toml_string().as_bytes())?;

    println!("fitted {} on {} frames: {} boxes ({left_out} on ignored neighbour objects left out)", args.out.display(), ids.len(), samples.len());
    for c in &model.classes {
        println!("  {}: {} boxes, target mass {:.1}, mean log loss {:.4}", c.class, c.samples, c.positive, c.mean_log_loss);
    }
    let missing: Vec<&str> =
        ["Pedestrian", "Cyclist", "Car"].into_iter().filter(|n| !model.classes.iter().any(|c| c.class == *n)).collect();
    if !missing.is_empty() {
        println!("  no model (too few boxes; rule-based score kept): {}", missing.join(", "));
    }
    let n = ids.len() as f64;
    println!(
        "  features {} ({}), {:.3} ms a frame to gather, {:.3} ms a frame to fit",
        model.features.len(),
        if points { "with points in boxes" } else { "no points" },
        t_rows / n * 1e3,
        t_fit / n * 1e3
    );
    Ok(())
}
