//! `hlcf fuse-fit`: fit a score fusion ([`fusion::score_model`]) on a labelled split, for
//! `hlcf fuse --score-model`.
//!
//! Reads the same inputs as `hlcf fuse` (and the same `--config` / `--set` / `--paper`), plus
//! `label_2/` of every frame of `--split`. First it chooses, by cross-validation over the split's
//! frames, the LiDAR score transform, the LiDAR floor and the label policy that the fitted fusion
//! does best with ([`pipeline::fit::search`]; a key given explicitly is kept as given). Then it
//! fits the model on every frame under the chosen settings: per LiDAR box the pipeline outputs,
//! its evidence (scores, matched 2D boxes and IoUs per view, in-view flags, projected height,
//! distance and, where `velodyne/` exists for every frame, the points inside the box) and its
//! target (true positive at the KITTI overlap, 3D / BEV / 2D box). The model file (written
//! atomically) records the choice and every candidate's figures.

use anyhow::{bail, Context, Result};
use fusion::config::FusionConfig;
use fusion::score_model::{FitOptions, ScoreModel};
use kitti::KittiRoot;
use pipeline::fit::search::{select, Pins, SearchOptions};
use pipeline::fit::{FitFrame, FrameRows};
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
    /// Folds of the cross-validation that chooses the settings (frames, disjoint).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(2..=50))]
    folds: u64,
    /// Seed of the folds' shuffle.
    #[arg(long, default_value_t = 15)]
    seed: u64,
    /// Print every candidate's cross-validated AP, not only the one chosen.
    #[arg(long)]
    print: bool,
}

/// `hlcf fuse --score-model`: load the model, take over the settings it was fitted with (score
/// transform, floor, label policy; refused where `given` holds a key whose value contradicts
/// them), and refuse it for other fusion settings or (unless `allow_fit_frames`) for frames it
/// was fitted on. Errors name the model file.
pub fn open_model(path: &Path, cfg: &mut FusionConfig, given: &[String], ids: &[String], allow_fit_frames: bool) -> Result<ScoreModel> {
    let model = ScoreModel::from_file(path)?;
    model.apply_settings(cfg, given).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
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
    let pins = Pins::from_keys(&args.inputs.given_keys()?);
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
    let velodyne = ids.iter().all(|id| root.path("velodyne", id, "bin").exists());
    let points = !args.no_points && velodyne;
    if !velodyne && !args.no_points {
        eprintln!("notice: velodyne/ is missing for some frames of the split: the model has no points-in-box feature");
    }
    // Detection Recovery runs in the cross-validation as in `hlcf fuse` (with the geometric
    // baseline): it needs the point clouds too.
    let recovery = right.is_some() && cfg.modules.recovery && velodyne;

    let t0 = Instant::now();
    let files = FuseInputs { lidar: &args.inputs.lidar, left: &left, right: right.as_ref() };
    let frames = ids.iter().map(|id| FitFrame::load(&root, id, &files, points || recovery)).collect::<Result<Vec<_>>>()?;
    let t_read = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let opts = SearchOptions { folds: args.folds as usize, seed: args.seed, fit: FitOptions { points, ..FitOptions::default() } };
    let (cfg, selection) =
        select(&frames, &cfg, &pins, &opts).map_err(|e| anyhow::anyhow!("{}: choosing the fusion's settings: {e}", args.split.display()))?;
    let t_search = t1.elapsed().as_secs_f64();
    let mut rows = FrameRows::default();
    frames.iter().for_each(|f| rows.extend(&f.samples(&cfg, points)));
    let mut model = rows.fit(&ids, &cfg, &opts.fit).with_context(|| format!("fitting on {}", args.split.display()))?;
    model.selection = Some(selection);
    kitti::write_atomic(&args.out, model.to_toml_string().as_bytes())?;
    report(&args, &model, &rows, points, [t_read, t_search]);
    Ok(())
}

/// What the fit found, on the terminal.
fn report(args: &Args, model: &ScoreModel, rows: &FrameRows, points: bool, [t_read, t_search]: [f64; 2]) {
    let n = model.fit_frames.len();
    println!(
        "fitted {} on {n} frames: {} LiDAR boxes, {} recovered boxes ({} on ignored neighbour objects left out)",
        args.out.display(),
        rows.lidar.len(),
        rows.recovered.len(),
        rows.left_out
    );
    let sel = model.selection.as_ref().expect("a fitted model records its selection");
    if args.print {
        print!("{}", sel.table());
    } else {
        println!("  settings: {} ({}); every candidate: --print", sel.chosen().name, sel.reason);
    }
    for c in &model.classes {
        println!("  {}: {} boxes, target mass {:.1}, mean log loss {:.4}", c.class, c.samples, c.positive, c.mean_log_loss);
    }
    for c in &model.recovered {
        println!("  recovered {}: {} boxes, target mass {:.1}, mean log loss {:.4}", c.class, c.samples, c.positive, c.mean_log_loss);
    }
    if rows.recovered.is_empty() {
        println!("  no recovered boxes on the split (recovery needs --rgb-right and velodyne/): recovered boxes keep the rule-based score");
    }
    let missing: Vec<&str> =
        ["Pedestrian", "Cyclist", "Car"].into_iter().filter(|n| !model.classes.iter().any(|c| c.class == *n)).collect();
    if !missing.is_empty() {
        println!("  no model (too few boxes; rule-based score kept): {}", missing.join(", "));
    }
    println!(
        "  features {} ({}); {:.1} s to read the split, {:.1} s to choose the settings ({} candidates x {} folds)",
        model.features.len(),
        if points { "with points in boxes" } else { "no points" },
        t_read,
        t_search,
        sel.candidates.len(),
        sel.folds
    );
}
