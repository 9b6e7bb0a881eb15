//! `hlcf train-localizer`: train the Frustum PointNet on KITTI ground truth (crates/train).

use anyhow::{bail, Context, Result};
use pipeline::device::DeviceChoice;
use clap::Parser;
use std::path::PathBuf;
use train::dataset::{root_samples, DatasetConfig};
use train::run::{Event, Output, Run, RunConfig};
use train::schedule::ScheduleConfig;
use train::OptimConfig;

#[derive(Parser)]
pub struct Args {
    /// KITTI root (the folder holding `training/`).
    #[arg(long)]
    data: PathBuf,
    /// ImageSets file of the training frames (frames without a point cloud are counted and skipped).
    #[arg(long)]
    split: PathBuf,
    /// ImageSets file of the validation frames.
    #[arg(long)]
    val_split: PathBuf,
    /// Output folder: last.safetensors (weights, optimizer state, run state; written atomically
    /// after every epoch), best.safetensors (the weights of the best validation IoU_3D, for
    /// `hlcf fuse --localizer`), metrics.jsonl, curve.png.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 100)]
    epochs: usize,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// `auto`: a hardware GPU when there is one, else the CPU (a software Vulkan such as lavapipe
    /// is not taken: it trains far slower than the CPU backend); `gpu`: any wgpu device,
    /// lavapipe included; `cpu`.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Go on from `OUT/last.safetensors` (the same settings as the run that wrote it).
    #[arg(long)]
    resume: bool,
    /// `fixed` (the release's loss with its bugs fixed) or `release` (bug for bug).
    #[arg(long, default_value = "fixed")]
    loss: String,
    /// `release` (the paper's localizer) or `tiny` (a narrow one for smoke tests).
    #[arg(long, default_value = "release")]
    net: String,
    /// Start from these weights (safetensors or the release's .pth) instead of random ones.
    #[arg(long, conflicts_with = "resume")]
    init: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train without the augmentation (object noise, flip, scale, shuffle).
    #[arg(long)]
    no_augment: bool,
    /// Base learning rate (the release: 5e-4).
    #[arg(long, default_value_t = 5e-4)]
    lr: f64,
    /// Warm-up iterations (the release: 1000).
    #[arg(long, default_value_t = 1000)]
    warmup: u64,
}

pub fn run(args: Args) -> Result<()> {
    if args.batch == 0 || args.epochs == 0 {
        bail!("--batch and --epochs must be at least 1");
    }
    // every step allocates and frees maps of hundreds of MB: keep them (train::memory)
    train::memory::keep_freed_memory();
    let config = RunConfig {
        net: args.net.clone(),
        batch: args.batch,
        loss: args.loss.clone(),
        seed: args.seed,
        augment: !args.no_augment,
        schedule: ScheduleConfig { base_lr: args.lr, warmup_iters: args.warmup, ..ScheduleConfig::default() },
    };
    let net_cfg = config.net_config()?;
    config.loss_kind()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create the output folder", args.out.display()))?;
    let out = Output { dir: args.out.clone() };
    if !args.resume && out.last().exists() {
        bail!("{} exists: pass --resume to go on with that run, or choose another --out", out.last().display());
    }

    let root = kitti::KittiRoot::new(&args.data)?;
    let sets = Sets::read(&root, &args)?;
    let (device, ops, what) = pipeline::device::training_device(args.device)?;
    eprintln!("training on {what}");
    let mut run = start(&args, config, &net_cfg, &out, &device, &ops)?;

    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("epoch {prefix} [{bar:30}] {pos}/{len} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let mut on = |e: Event| progress(&bar, args.epochs, e);
    run.fit_check = sets.fit_check;
    let res = run.train(args.epochs, &sets.train, &sets.val, &out, ops.as_ref(), &mut on);
    bar.finish_and_clear();
    // the curve of whatever finished, even when an epoch failed
    if !run.state.history.is_empty() {
        let png = pipeline::draw::training_curve(&run.state.history);
        kitti::write_atomic(&out.dir.join("curve.png"), &png)?;
    }
    res?;
    match run.state.best_iou_3d {
        Some(b) => eprintln!("done: best validation IoU_3D {b:.4} in {}", out.best().display()),
        None => {
            eprintln!("done (no validation frustums: no best checkpoint)");
            return Ok(());
        }
    }
    compare_with_baseline(&root, &out, &net_cfg, &sets.jittered_val, &device, ops)
}

/// The datasets of a run, read once.
struct Sets {
    train: Vec<train::dataset::Sample>,
    val: Vec<train::dataset::Sample>,
    /// One JITTERED copy of each val object (as a 2D detector would give the boxes), seeded apart
    /// from the training copies: the comparison with the geometric baseline.
    jittered_val: Vec<train::dataset::Sample>,
    /// The training objects unjittered: the fit check.
    fit_check: Vec<train::dataset::Sample>,
}

impl Sets {
    fn read(root: &kitti::KittiRoot, args: &Args) -> Result<Self> {
        let read = |split: &PathBuf, cfg: DatasetConfig, what: &str| -> Result<Vec<train::dataset::Sample>> {
            let ids = kitti::read_split(split)?;
            let set = root_samples(root, &ids, &cfg, &point_ops::CpuPointOps);
            for (id, e) in &set.failed {
                eprintln!("warning: {what} frame {id}: {e}; skipped");
            }
            eprintln!(
                "{what}: {} frustums from {} frames ({} frames of {} have no point cloud here)",
                set.samples.len(),
                set.frames,
                set.absent,
                split.display()
            );
            Ok(set.samples)
        };
        let seed = args.seed;
        let sets = Sets {
            train: read(&args.split, DatasetConfig { seed, ..DatasetConfig::train() }, "train")?,
            val: read(&args.val_split, DatasetConfig { seed, ..DatasetConfig::val() }, "val")?,
            jittered_val: read(
                &args.val_split,
                DatasetConfig { copies: 1, seed: seed ^ 0x5eed, ..DatasetConfig::train() },
                "val (jittered 2D boxes, for the baseline comparison)",
            )?,
            fit_check: read(&args.split, DatasetConfig { seed, ..DatasetConfig::val() }, "train objects (unjittered, for the fit check)")?,
        };
        if sets.train.is_empty() {
            bail!("{}: no training frustums (no frame of the split has a point cloud and labelled objects)", args.split.display());
        }
        Ok(sets)
    }
}

/// The run to train: resumed from `out`'s last checkpoint, or new from `--init` weights or a
/// random start (which depends on --seed only).
fn start(
    args: &Args,
    config: RunConfig,
    net_cfg: &models::frustum_pointnet::FrustumPointNetConfig,
    out: &Output,
    device: &burn::tensor::Device,
    ops: &pipeline::device::SharedSamplingOps,
) -> Result<Run> {
    let optim = OptimConfig { lr: args.lr, ..OptimConfig::default() };
    if args.resume {
        let r = Run::resume(&out.last(), &config, optim, device)?;
        eprintln!("resuming {} after epoch {}", out.last().display(), r.state.epochs_done);
        return Ok(r);
    }
    let net = match &args.init {
        Some(w) => {
            let bytes = pipeline::weights::weights_bytes(w, weights_convert::Model::FrustumPointNetRelease, None)?;
            let what = w.display().to_string();
            let loc = models::frustum_pointnet::FrustumPointNet::load_bytes(net_cfg.clone(), bytes, &what, device, ops.clone())?;
            loc.net().clone()
        }
        None => {
            device.seed(args.seed);
            models::frustum_pointnet::FrustumPointNetNet::init(net_cfg, device)
        }
    };
    Ok(Run::new(config, net, optim, device)?)
}

/// The progress bar's reaction to a training event.
fn progress(bar: &indicatif::ProgressBar, epochs: usize, e: Event) {
    match e {
        Event::EpochStart { epoch, batches } => {
            bar.reset();
            bar.set_length(batches as u64);
            bar.set_prefix(format!("{}/{}", epoch + 1, epochs));
        }
        Event::Step { loss, frustums_per_s, .. } => {
            bar.set_message(format!("loss {loss:.4}  {frustums_per_s:.1} frustums/s"));
            bar.inc(1);
        }
        // a hidden bar (stderr not a terminal) prints nothing: the epoch lines go to stderr then
        Event::Epoch(r) if bar.is_hidden() => eprintln!("{}", r.summary_line()),
        Event::Epoch(r) => bar.println(r.summary_line()),
    }
}

/// The best checkpoint and the geometric baseline on the val objects with jittered 2D boxes,
/// through the localizer interface of Detection Recovery: IoU_3D per class, printed and written
/// to OUT/comparison.json.
fn compare_with_baseline(
    root: &kitti::KittiRoot,
    out: &Output,
    net_cfg: &models::frustum_pointnet::FrustumPointNetConfig,
    samples: &[train::dataset::Sample],
    device: &burn::tensor::Device,
    ops: pipeline::device::SharedSamplingOps,
) -> Result<()> {
    let (a, b) = train::run::baseline_comparison(root, &out.best(), net_cfg, samples, device, ops)?;
    let cell = |v: Option<f32>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    eprintln!("val objects with jittered 2D boxes, mean IoU_3D (share above 0.5/0.5/0.7):");
    for (name, m) in [("trained localizer", &a), ("geometric baseline", &b)] {
        let c: Vec<String> = (0..3)
            .map(|k| format!("{} {} ({})", ["Ped", "Cyc", "Car"][k], cell(m.class_mean_iou_3d[k]), cell(m.class_hit_rate[k])))
            .collect();
        eprintln!("  {name:<18} all {:.3}  {}", m.mean_iou_3d, c.join("  "));
    }
    let json = serde_json::json!({ "objects": samples.len(), "trained": a, "geometric_baseline": b });
    kitti::write_atomic(&out.dir.join("comparison.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    Ok(())
}
