//! `hlcf fuse-fit`: fit a score fusion ([`fusion::score_model`]) on a labelled split, for
//! `hlcf fuse --score-model`.
//!
//! Reads the same inputs as `hlcf fuse` (and the same `--config` / `--set` / `--paper`), plus
//! `label_2/` of every frame of `--split`; per LiDAR box the pipeline outputs, its evidence
//! (scores, matched 2D boxes and IoUs per view, in-view flags, projected height, distance and,
//! where `velodyne/` exists for every frame, the points inside the box) and its target (true
//! positive at the KITTI overlap, 3D / BEV / 2D box). Writes the model file atomically.

use crate::fuse_cmd::{size_from_focal, Rgb};
use anyhow::{bail, Context, Result};
use fusion::config::FusionConfig;
use fusion::pipeline::{lidar_evidence, FrameInput};
use fusion::point_ops::CpuPointOps;
use fusion::score_model::{target, FitOptions, GtObject, Sample, ScoreModel};
use kitti::KittiRoot;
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
    if !args.inputs.lidar.is_dir() {
        bail!("{}: --lidar must be a folder of <id>.txt result files", args.inputs.lidar.display());
    }
    let left = Rgb::open(&args.inputs.rgb_left)?;
    let right = args.inputs.rgb_right.as_deref().map(Rgb::open).transpose()?;
    let ids = kitti::read_split(&args.split)?;
    if ids.is_empty() {
        bail!("{}: no frames in the split", args.split.display());
    }
    let notes = crate::fuse_cmd::fill_min_max(&mut cfg, &ids, &args.inputs.lidar, &left, right.as_ref())?;
    for n in &notes {
        eprintln!("notice: {n}");
    }
    let points = !args.no_points && ids.iter().all(|id| root.path("velodyne", id, "bin").exists());
    if !points && !args.no_points {
        eprintln!("notice: velodyne/ is missing for some frames of the split: the model has no points-in-box feature");
    }

    let t0 = Instant::now();
    let mut samples: Vec<Sample> = Vec::new();
    let mut left_out = 0usize;
    for id in &ids {
        let calib = root.calib(id)?;
        let left_size = if root.path("image_2", id, "png").exists() {
            root.left_size(id)?
        } else {
            size_from_focal(&calib).ok_or_else(|| {
                anyhow::anyhow!("{}: no image_2 and P2's focal length is not one of KITTI's: cannot tell the image size", root.path("calib", id, "txt").display())
            })?
        };
        let right_size = root.right_size(id)?;
        let labels = root
            .labels(id)?
            .with_context(|| format!("{}: no label file: fuse-fit needs a labelled split", root.path("label_2", id, "txt").display()))?;
        let gt: Vec<GtObject> = labels.iter().filter_map(|o| GtObject::from_kind(&o.kind, o.box3d(&calib), o.bbox)).collect();
        let crate::fuse_cmd::LidarFrame { objects, lidar, det_obj, .. } = crate::fuse_cmd::read_lidar(&args.inputs.lidar, id, &calib)?;
        let l = left.frame(id)?.unwrap_or_default();
        let r = match &right {
            Some(r) => Some(r.frame(id)?.unwrap_or_default()),
            None => None,
        };
        let pts = if points {
            Some(crate::fuse_cmd::fusion_points(&root.points(id)?, &calib, left_size))
        } else {
            None
        };
        let input = FrameInput {
            calib: &calib,
            left_size,
            right_size,
            lidar: &lidar,
            left: &l,
            right: r.as_deref(),
            points: pts.as_deref(),
        };
        let ops = CpuPointOps;
        for (i, e) in lidar_evidence(&input, &cfg, points.then_some(&ops as &dyn fusion::point_ops::PointOps)) {
            // The 2D box the evaluation sees: the result line's own (`hlcf fuse --bbox input`).
            match target(&lidar[i], &objects[det_obj[i]].bbox, &gt) {
                Some(t) => samples.push(Sample { evidence: e, target: t }),
                None => left_out += 1,
            }
        }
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
