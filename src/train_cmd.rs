//! `hlcf train-localizer`: train the Frustum PointNet on KITTI ground truth (crates/train).

use crate::device::DeviceChoice;
use anyhow::{bail, Context, Result};
use clap::Parser;
use std::path::PathBuf;
use std::sync::Arc;
use train::dataset::{root_samples, DatasetConfig};
use train::run::{EpochRecord, Event, Output, Run, RunConfig};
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

/// The device for training: see `Args::device`.
fn training_device(choice: DeviceChoice) -> Result<(burn::tensor::Device, Arc<dyn fusion::sampling::SamplingOps + Send + Sync>, String)> {
    let cpu = || -> (burn::tensor::Device, Arc<dyn fusion::sampling::SamplingOps + Send + Sync>, String) {
        (burn::tensor::Device::flex(), Arc::new(fusion::sampling::CpuSamplingOps), "the CPU (flex)".into())
    };
    let ctx = match choice {
        DeviceChoice::Cpu => return Ok(cpu()),
        _ => crate::device::gpu_context(choice, "training")?,
    };
    let Some(ctx) = ctx else { return Ok(cpu()) };
    let device = crate::device::burn_device_on(Some(&ctx), choice)?;
    if !crate::device::is_gpu(&device) {
        return Ok(cpu());
    }
    let what = ctx.describe();
    Ok((device, Arc::new(gpu::GpuSamplingOps::new(ctx)), what))
}

pub fn run(args: Args) -> Result<()> {
    if args.batch == 0 || args.epochs == 0 {
        bail!("--batch and --epochs must be at least 1");
    }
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
    let point_ops = fusion::point_ops::CpuPointOps;
    let read = |split: &PathBuf, cfg: DatasetConfig, what: &str| -> Result<Vec<train::dataset::Sample>> {
        let ids = kitti::read_split(split)?;
        let set = root_samples(&root, &ids, &cfg, &point_ops);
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
    let train_set = read(&args.split, DatasetConfig { seed: args.seed, ..DatasetConfig::train() }, "train")?;
    let val_set = read(&args.val_split, DatasetConfig { seed: args.seed, ..DatasetConfig::val() }, "val")?;
    // the comparison with the geometric baseline: one JITTERED copy of each val object (as a 2D
    // detector would give the boxes), seeded apart from the training copies
    let jittered_val = read(&args.val_split, DatasetConfig { copies: 1, seed: args.seed ^ 0x5eed, ..DatasetConfig::train() }, "val (jittered 2D boxes, for the baseline comparison)")?;
    let fit_check = read(&args.split, DatasetConfig { seed: args.seed, ..DatasetConfig::val() }, "train objects (unjittered, for the fit check)")?;
    if train_set.is_empty() {
        bail!("{}: no training frustums (no frame of the split has a point cloud and labelled objects)", args.split.display());
    }

    let (device, ops, what) = training_device(args.device)?;
    eprintln!("training on {what}");
    let optim = OptimConfig { lr: args.lr, ..OptimConfig::default() };
    let mut run = if args.resume {
        let r = Run::resume(&out.last(), &config, optim, &device)?;
        eprintln!("resuming {} after epoch {}", out.last().display(), r.state.epochs_done);
        r
    } else {
        let net = match &args.init {
            Some(w) => {
                let bytes = crate::device::weights_bytes(w, weights_convert::Model::FrustumPointNetRelease, None)?;
                let what = w.display().to_string();
                let loc = models::frustum_pointnet::FrustumPointNet::load_bytes(net_cfg.clone(), bytes, &what, &device, ops.clone())?;
                loc.net().clone()
            }
            None => {
                // the random start depends on --seed only
                device.seed(args.seed);
                models::frustum_pointnet::FrustumPointNetNet::init(&net_cfg, &device)
            }
        };
        Run::new(config, net, optim, &device)?
    };

    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("epoch {prefix} [{bar:30}] {pos}/{len} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let mut on = |e: Event| match e {
        Event::EpochStart { epoch, batches } => {
            bar.reset();
            bar.set_length(batches as u64);
            bar.set_prefix(format!("{}/{}", epoch + 1, args.epochs));
        }
        Event::Step { loss, frustums_per_s, .. } => {
            bar.set_message(format!("loss {loss:.4}  {frustums_per_s:.1} frustums/s"));
            bar.inc(1);
        }
        // a hidden bar (stderr not a terminal) prints nothing: the epoch lines go to stderr then
        Event::Epoch(r) if bar.is_hidden() => eprintln!("{}", epoch_line(r)),
        Event::Epoch(r) => bar.println(epoch_line(r)),
    };
    run.fit_check = fit_check;
    let res = run.train(args.epochs, &train_set, &val_set, &out, ops.as_ref(), &mut on);
    bar.finish_and_clear();
    // the curve of whatever finished, even when an epoch failed
    if !run.state.history.is_empty() {
        let png = crate::viz::training_curve(&run.state.history);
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
    compare_with_baseline(&root, &out, &net_cfg, &jittered_val, &device, ops)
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
    ops: Arc<dyn fusion::sampling::SamplingOps + Send + Sync>,
) -> Result<()> {
    let mut frames = train::run::FrameGeometry::new();
    for s in samples {
        if !frames.contains_key(&s.frame) {
            let left = root.left_size(&s.frame)?;
            let right = root.right_size(&s.frame)?.unwrap_or(left);
            frames.insert(s.frame.clone(), (root.calib(&s.frame)?, left, right));
        }
    }
    let bytes = train::checkpoint::strip_optimizer(std::fs::read(out.best())?, &out.best().display().to_string())?;
    let trained = models::frustum_pointnet::FrustumPointNet::load_bytes(
        net_cfg.clone(),
        bytes,
        &out.best().display().to_string(),
        &device.clone().inner(),
        ops,
    )?;
    let baseline = fusion::localizer::GeometricBaseline::default();
    let a = train::run::ValMetrics::from_ious(&train::run::localizer_ious(&trained, samples, &frames)?);
    let b = train::run::ValMetrics::from_ious(&train::run::localizer_ious(&baseline, samples, &frames)?);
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

fn epoch_line(r: &EpochRecord) -> String {
    let class = |c: usize| match r.val.class_mean_iou_3d[c] {
        Some(v) => format!("{v:.3}"),
        None => "-".into(),
    };
    let fit = match &r.fit {
        Some(f) => format!("  train objects IoU_3D {:.4} (Car {})", f.mean_iou_3d, f.class_mean_iou_3d[2].map_or("-".into(), |v| format!("{v:.3}"))),
        None => String::new(),
    };
    format!(
        "epoch {:>3}: loss {:.4}  lr {:.2e}  {:.1} frustums/s  val IoU_3D {:.4} (Ped {} Cyc {} Car {}){fit}{}",
        r.epoch + 1,
        r.loss,
        r.lr,
        r.frustums_per_s,
        r.val.mean_iou_3d,
        class(0),
        class(1),
        class(2),
        if r.best { "  best" } else { "" }
    )
}
