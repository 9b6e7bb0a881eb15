//! `hlcf lidar`: the LiDAR branch alone (PointPillars) over a KITTI root, KITTI result files out.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use kitti::KittiRoot;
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
    #[arg(long, value_enum, default_value_t = crate::device::DeviceChoice::Auto)]
    device: crate::device::DeviceChoice,
}

pub fn run(args: Args) -> Result<()> {
    if args.score_thresholds.len() != 3 {
        anyhow::bail!("--score-thresholds takes three values (Pedestrian, Cyclist, Car)");
    }
    let root = KittiRoot::new(&args.data)?;
    let ids = match &args.split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    };
    // Never into the dataset's folders, nor over an input.
    let mut inputs = vec![args.weights.as_path()];
    inputs.extend(args.model_config.as_deref());
    inputs.extend(args.keys.as_deref());
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let config = crate::device::pointpillars_config(args.model_config.as_deref())?;
    config.validate().with_context(|| format!("model config {}", args.model_config.as_deref().unwrap_or("(stock)".as_ref()).display()))?;
    // The model's own range, as mmdet3d's test pipeline crops (PointsRangeFilter).
    let range = config.point_cloud_range;
    let weights = crate::device::pointpillars_weights(&args.weights, args.keys.as_deref())?;
    let device = crate::device::burn_device(args.device)?;
    let load = |device: &burn::tensor::Device| {
        models::PointPillars::load_bytes(config.clone(), weights.clone(), device)
            .map_err(|e| crate::panics::with_quiet(e.into()))
            .with_context(|| format!("loading {}", args.weights.display()))
    };
    let mut model = crate::device::load_network(&device, args.device, "PointPillars", &load)?;
    let say_engine = |m: &models::PointPillars| {
        eprintln!("PointPillars: {}", match m.engine() {
            models::Engine::Host => "the CPU's host engine",
            models::Engine::Burn if !crate::device::is_gpu(m.device()) => "Burn on the CPU (flex)",
            models::Engine::Burn => "Burn on the GPU (wgpu)",
        })
    };
    say_engine(&model);

    let pb = ProgressBar::new(ids.len() as u64);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} frames {elapsed} {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    let (mut failed, mut boxes) = (0usize, 0usize);
    for id in &ids {
        let res = (|| -> Result<usize> {
            let calib = root.calib(id)?;
            let size = root.left_size(id)?;
            let points = root.points(id)?;
            let fov = kitti::fov_filter(&points, &calib, size);
            let input = kitti::range_filter(&fov, &range);
            let dets = match model.detect(&input) {
                Ok(d) => d,
                // A GPU that fails at run time: with --device auto, the CPU takes over for
                // this frame and the rest; with --device gpu, the frame fails, naming the stage.
                Err(e) if crate::device::falls_back(model.device(), args.device) => {
                    let e = crate::panics::with_quiet(e.into());
                    pb.suspend(|| eprintln!("notice: {}; PointPillars continues on the CPU", crate::panics::one_line(&e)));
                    model = load(&burn::tensor::Device::flex())?;
                    pb.suspend(|| say_engine(&model));
                    model.detect(&input)?
                }
                Err(e) => return Err(crate::panics::with_quiet(e.into())),
            };
            let objects: Vec<kitti::Object> = dets
                .iter()
                .filter(|d| d.score >= args.score_thresholds[d.class.index()])
                .map(|d| kitti::object_from_det3d(d, &calib, size))
                .collect();
            kitti::write_objects_atomic(&args.out.join(format!("{id}.txt")), &objects)?;
            Ok(objects.len())
        })();
        match res {
            Ok(n) => boxes += n,
            Err(e) => {
                failed += 1;
                pb.suspend(|| eprintln!("error: frame {id}: {e:#}"));
                let _ = std::fs::remove_file(args.out.join(format!("{id}.txt")));
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    println!("{} of {} frames into {}: {boxes} boxes", ids.len() - failed, ids.len(), args.out.display());
    if failed > 0 {
        anyhow::bail!("{failed} frames failed (see above)");
    }
    Ok(())
}
