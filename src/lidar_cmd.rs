//! `hlcf lidar`: the LiDAR branch alone (PointPillars) over a KITTI root, KITTI result files out.

use anyhow::{Context, Result};
use kitti::KittiRoot;
use pipeline::batch::Batch;
use pipeline::branches::{lidar_input, lidar_objects, score_thresholds};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (the folder holding training/, or training/ itself).
    #[arg(long)]
    data: PathBuf,
    /// PointPillars weights: a .safetensors written by weights_convert, or mmdet3d's .pth
    /// checkpoint itself (converted in memory, with the same checks).
    #[arg(long)]
    weights: PathBuf,
    /// The model's config as JSON (the mmdet3d reference generator's `*_config.json`); default:
    /// the stock KITTI 3-class PointPillars.
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// The key list (`key<TAB>[shape]` lines) a .pth must match; default: the stock model's.
    #[arg(long)]
    keys: Option<PathBuf>,
    /// Output folder for <id>.txt KITTI result files.
    #[arg(long)]
    out: PathBuf,
    /// ImageSets file of the frames to run; default: every frame of calib/.
    #[arg(long)]
    split: Option<PathBuf>,
    /// Keep boxes with at least these scores (Pedestrian, Cyclist, Car): the release's values.
    #[arg(long, value_delimiter = ',', default_values_t = [0.2, 0.3, 0.3])]
    score_thresholds: Vec<f64>,
    /// `auto` (a hardware GPU through wgpu when a working one is found, else the CPU with a
    /// notice; a software Vulkan such as lavapipe is skipped), `gpu` (any adapter, software
    /// ones included) or `cpu`.
    #[arg(long, value_enum, default_value_t = pipeline::DeviceChoice::Auto)]
    device: pipeline::DeviceChoice,
}

pub fn run(args: Args) -> Result<()> {
    let thresholds = score_thresholds(&args.score_thresholds, "--score-thresholds")?;
    let root = KittiRoot::new(&args.data)?;
    let ids = pipeline::batch::split_ids(&root, args.split.as_deref())?;
    // Never into the dataset's folders, nor over an input.
    let mut inputs = vec![args.weights.as_path()];
    inputs.extend(args.model_config.as_deref());
    inputs.extend(args.keys.as_deref());
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let config = pipeline::weights::pointpillars_config(args.model_config.as_deref())?;
    config.validate().with_context(|| format!("model config {}", args.model_config.as_deref().unwrap_or("(stock)".as_ref()).display()))?;
    // The model's own range, as mmdet3d's test pipeline crops (PointsRangeFilter).
    let range = config.point_cloud_range;
    let weights = pipeline::weights::pointpillars_weights(&args.weights, args.keys.as_deref())?;
    let device = pipeline::device::burn_device(args.device)?;
    let load = |device: &burn::tensor::Device| {
        models::PointPillars::load_bytes(config.clone(), weights.clone(), device)
            .map_err(|e| pipeline::panics::with_quiet(e.into()))
            .with_context(|| format!("loading {}", args.weights.display()))
    };
    let mut model = pipeline::device::load_network(&device, args.device, "PointPillars", &load)?;
    eprintln!("PointPillars: {}", engine_name(&model));
    if let Some(why) = model.engine_fallback() {
        eprintln!("notice: PointPillars: {why}");
    }

    let mut batch = Batch::new(ids.len(), "{bar:40} {pos}/{len} frames {elapsed} {msg}");
    let mut boxes = 0usize;
    for id in &ids {
        let out = args.out.join(format!("{id}.txt"));
        boxes += batch
            .unit(id, Some(&out), |b| {
                let calib = root.calib(id)?;
                let size = root.left_size(id)?;
                let input = lidar_input(&root.points(id)?, &calib, size, &range);
                let objects = match lidar_objects(&model, &input, &thresholds, &calib, size) {
                    Ok(o) => o,
                    // A GPU that fails at run time: with --device auto, the CPU takes over for
                    // this frame and the rest; with --device gpu, the frame fails, naming the stage.
                    Err(e) if pipeline::device::falls_back(model.device(), args.device) => {
                        b.say(&format!("notice: {}; PointPillars continues on the CPU", pipeline::panics::one_line(&e)));
                        model = load(&burn::tensor::Device::flex())?;
                        b.say(&format!("PointPillars: {}", engine_name(&model)));
                        lidar_objects(&model, &input, &thresholds, &calib, size)?
                    }
                    Err(e) => return Err(e),
                };
                kitti::write_objects_atomic(&out, &objects)?;
                Ok(objects.len())
            })
            .unwrap_or(0);
    }
    let failed = batch.finish().len();
    println!("{} of {} frames into {}: {boxes} boxes", ids.len() - failed, ids.len(), args.out.display());
    if failed > 0 {
        anyhow::bail!("{failed} frames failed (see above)");
    }
    Ok(())
}

/// Which engine runs the model, for the terminal.
fn engine_name(m: &models::PointPillars) -> &'static str {
    match m.engine() {
        models::Engine::Host => "the CPU's host engine",
        models::Engine::Burn if !pipeline::device::is_gpu(m.device()) => "Burn on the CPU (flex)",
        models::Engine::Burn => "Burn on the GPU (wgpu)",
    }
}
