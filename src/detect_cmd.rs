//! `hlcf detect`: from raw sensors to fused boxes in one pass (issue 14, work in progress).
//!
//! Per frame of the split: PointPillars on the FOV- and range-cropped sweep, Faster R-CNN on
//! image_2 and image_3, then the fusion of `hlcf fuse` (the same `Fuser`, the same config). The
//! branches' detections go through the text of their KITTI files before the fusion, exactly as
//! `hlcf lidar` + `hlcf rgb` + `hlcf fuse` would read them, so the results are the same files.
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

use anyhow::{bail, Context, Result};
use fusion::localizer::{GeometricBaseline, Localizer};
use geometry::{Class, Det2d};
use indicatif::{ProgressBar, ProgressStyle};
use kitti::{KittiRoot, Object, ScoreColumn};
use models::faster_rcnn::{FasterRcnn, FasterRcnnConfig, ImageU8};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (the folder holding training/, or training/ itself).
    #[arg(long)]
    data: PathBuf,
    /// PointPillars weights (mmdet3d .pth or weights_convert's .safetensors).
    #[arg(long)]
    lidar_weights: PathBuf,
    /// PointPillars model config (JSON); default: the stock KITTI 3-class model.
    #[arg(long)]
    lidar_model_config: Option<PathBuf>,
    /// The key list a PointPillars .pth must match; default: the stock model's.
    #[arg(long)]
    lidar_keys: Option<PathBuf>,
    /// Keep LiDAR boxes with at least these scores (Pedestrian, Cyclist, Car), as `hlcf lidar`.
    #[arg(long, value_delimiter = ',', default_values_t = [0.2, 0.3, 0.3])]
    lidar_score_thresholds: Vec<f64>,
    /// Faster R-CNN weights (mmdet .pth or .safetensors).
    #[arg(long)]
    rgb_weights: PathBuf,
    /// Faster R-CNN model config (JSON); default: the release's.
    #[arg(long)]
    rgb_model_config: Option<PathBuf>,
    /// The key list a Faster R-CNN .pth must match; default: the release model's.
    #[arg(long)]
    rgb_keys: Option<PathBuf>,
    /// Detection Recovery's localizer (Frustum PointNet weights); default: the geometric baseline.
    #[arg(long)]
    localizer: Option<PathBuf>,
    /// Output folder: <id>.txt fused KITTI results and summary.json.
    #[arg(long)]
    out: PathBuf,
    /// ImageSets file of the frames to run; default: every frame of calib/.
    #[arg(long)]
    split: Option<PathBuf>,
    /// `auto` (the GPU when a working one is found, else the CPU), `gpu` or `cpu`: one device
    /// for the networks and the point kernels.
    #[arg(long, value_enum, default_value_t = crate::device::DeviceChoice::Auto)]
    device: crate::device::DeviceChoice,
    /// Fusion configuration (TOML), as `hlcf fuse --config`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a fusion configuration key (repeatable), as `hlcf fuse --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Also write the branches' own files (LiDAR 3D, both 2D views) under <out>/branches/.
    #[arg(long)]
    keep_branches: bool,
    /// Skip frames whose result file exists.
    #[arg(long)]
    resume: bool,
    /// Run the K-th of N deterministic shares of the split (K in 1..=N).
    #[arg(long, value_parser = parse_shard)]
    shard: Option<(usize, usize)>,
}

fn parse_shard(s: &str) -> std::result::Result<(usize, usize), String> {
    let (k, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: expected K/N, e.g. 2/4"))?;
    let k: usize = k.trim().parse().map_err(|_| format!("{s:?}: K is not a number"))?;
    let n: usize = n.trim().parse().map_err(|_| format!("{s:?}: N is not a number"))?;
    if n == 0 || k == 0 || k > n {
        return Err(format!("{s:?}: need 1 <= K <= N"));
    }
    Ok((k, n))
}

/// The frames of shard K of N: positions K-1, K-1+N, ... of the split.
pub fn shard_ids(ids: &[String], shard: Option<(usize, usize)>) -> Vec<String> {
    match shard {
        None => ids.to_vec(),
        Some((k, n)) => ids.iter().enumerate().filter(|(i, _)| i % n == k - 1).map(|(_, id)| id.clone()).collect(),
    }
}

fn read_rgb(path: &Path) -> Result<ImageU8> {
    if !path.is_file() {
        bail!("{}: no such image", path.display());
    }
    let img = kitti::read_image(path)?;
    Ok(ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() })
}

/// A 2D detection as `hlcf rgb` writes it.
fn rgb_object(d: &models::faster_rcnn::Detection, class: Class) -> Object {
    let b = d.bbox;
    Object {
        kind: class.name().to_string(),
        truncated: -1.0,
        occluded: -1,
        alpha: -10.0,
        bbox: geometry::Box2d::new(b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64),
        hwl: [-1.0, -1.0, -1.0],
        loc: [-1000.0, -1000.0, -1000.0],
        ry: -10.0,
        score: Some(d.score as f64),
    }
}

/// Per-stage wall times (ms), for the summary's mean and p95.
#[derive(Default)]
struct Timings(std::collections::BTreeMap<&'static str, Vec<f64>>);

impl Timings {
    fn add(&mut self, stage: &'static str, t: Instant) {
        self.0.entry(stage).or_default().push(t.elapsed().as_secs_f64() * 1e3);
    }
    fn json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (k, v) in &self.0 {
            let mut s = v.clone();
            s.sort_by(|a, b| a.total_cmp(b));
            let p95 = s[((s.len() as f64 * 0.95).ceil() as usize).clamp(1, s.len()) - 1];
            m.insert(k.to_string(), json!({ "mean_ms": s.iter().sum::<f64>() / s.len() as f64, "p95_ms": p95, "n": s.len() }));
        }
        serde_json::Value::Object(m)
    }
}

fn rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

pub fn run(args: Args) -> Result<()> {
    if args.lidar_score_thresholds.len() != 3 {
        bail!("--lidar-score-thresholds takes three values (Pedestrian, Cyclist, Car)");
    }
    let root = KittiRoot::new(&args.data)?;
    let all = match &args.split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    };
    let ids = shard_ids(&all, args.shard);
    let mut inputs = vec![args.lidar_weights.as_path(), args.rgb_weights.as_path()];
    inputs.extend(args.lidar_model_config.as_deref());
    inputs.extend(args.rgb_model_config.as_deref());
    inputs.extend(args.localizer.as_deref());
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // a killed run may leave the temporary files of its atomic writes (.<id>.txt.<random>.tmp)
    if let Ok(entries) = std::fs::read_dir(&args.out) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.ends_with(".tmp") && name.contains(".txt.") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    let branch_dir = |b: &str| args.out.join("branches").join(b);
    if args.keep_branches {
        for b in ["lidar", "image_2", "image_3"] {
            std::fs::create_dir_all(branch_dir(b)).with_context(|| format!("creating {}", branch_dir(b).display()))?;
        }
    }
    let cfg = crate::fuse_cmd::fusion_config(args.config.as_deref(), false, &args.set)?;

    // One GPU context for the networks and the point kernels.
    let gpu = crate::device::gpu_context(args.device, "the networks and point kernels")?;
    let device = crate::device::burn_device_on(gpu.as_ref(), args.device)?;
    let pp_config = match &args.lidar_model_config {
        Some(p) => models::PointPillarsConfig::from_json_file(p)?,
        None => models::PointPillarsConfig::kitti_3class(),
    };
    let range = pp_config.point_cloud_range;
    let pp_bytes = crate::device::pointpillars_weights(&args.lidar_weights, args.lidar_keys.as_deref())?;
    let pp = models::PointPillars::load_bytes(pp_config, pp_bytes, &device)
        .map_err(|e| crate::panics::with_quiet(e.into()))
        .with_context(|| format!("loading {}", args.lidar_weights.display()))?;
    let rgb_config = match &args.rgb_model_config {
        Some(p) => FasterRcnnConfig::from_json_file(p)?,
        None => FasterRcnnConfig::release(),
    };
    let classes: Vec<Class> = rgb_config
        .classes
        .iter()
        .map(|n| Class::from_name(n).ok_or_else(|| anyhow::anyhow!("rgb model config: class {n:?} is not Car, Pedestrian or Cyclist")))
        .collect::<Result<_>>()?;
    let contract = if rgb_config.num_anchors() == 3 {
        weights_convert::Model::FasterRcnnR101FpnKitti3ClassStock
    } else {
        weights_convert::Model::FasterRcnnR101FpnKitti3Class
    };
    let rgb_bytes = crate::device::weights_bytes(&args.rgb_weights, contract, args.rgb_keys.as_deref())?;
    let frcnn = FasterRcnn::load_bytes(rgb_config, rgb_bytes, &args.rgb_weights.display().to_string(), &device)
        .map_err(|e| crate::panics::with_quiet(e.into()))?;
    let ops = crate::device::point_ops_on(gpu.as_ref());
    let loc: Box<dyn Localizer> = match &args.localizer {
        Some(p) => Box::new(crate::device::frustum_localizer(p, gpu.as_ref(), args.device)?),
        None => Box::new(GeometricBaseline::default()),
    };
    eprintln!("networks on {}", if crate::device::is_gpu(&device) { "the GPU (wgpu)" } else { "the CPU" });
    let fuser = crate::fuse_cmd::Fuser {
        root: &root,
        cfg: &cfg,
        model: None,
        ops: ops.as_ref(),
        loc: loc.as_ref(),
        bbox: crate::fuse_cmd::BboxOut::Input,
        right_input: true,
    };

    let pb = ProgressBar::new(ids.len() as u64);
    pb.set_style(
        ProgressStyle::with_template("detect {bar:40} {pos}/{len} frames {per_sec} [{elapsed_precise} < {eta_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let (mut done, mut skipped) = (0usize, 0usize);
    let mut failed: Vec<serde_json::Value> = Vec::new();
    // a view without its image: the frame is fused without its detections, and reported
    let mut failed_views: Vec<serde_json::Value> = Vec::new();
    let mut times = Timings::default();
    let mut rss_after_10 = None;
    for id in &ids {
        pb.inc(1);
        let result = args.out.join(format!("{id}.txt"));
        if args.resume && result.is_file() {
            skipped += 1;
            continue;
        }
        let mut view_errors: Vec<String> = Vec::new();
        let res = (|| -> Result<()> {
            let t = Instant::now();
            let calib = root.calib(id)?;
            let size = root.left_size(id)?;
            let points = root.points(id)?;
            times.add("io", t);
            let t = Instant::now();
            let fov = kitti::fov_filter(&points, &calib, size);
            let input = kitti::range_filter(&fov, &range);
            let dets = pp.detect(&input).map_err(|e| crate::panics::with_quiet(e.into()))?;
            let lidar: Vec<Object> = dets
                .iter()
                .filter(|d| d.score >= args.lidar_score_thresholds[d.class.index()])
                .map(|d| kitti::object_from_det3d(d, &calib, size))
                .collect();
            times.add("lidar", t);
            // a view whose image is missing or unreadable has no detections (as `hlcf rgb` writes
            // no file for it and `hlcf fuse` then reads none); it is reported
            let mut views: Vec<Option<String>> = Vec::with_capacity(2);
            for (folder, stage) in [("image_2", "rgb_left"), ("image_3", "rgb_right")] {
                let t = Instant::now();
                let d = read_rgb(&root.path(folder, id, "png"))
                    .and_then(|img| frcnn.detect(&img).map_err(|e| crate::panics::with_quiet(e.into())));
                match d {
                    Ok(d) => {
                        let objs: Vec<Object> = d.iter().filter_map(|d| classes.get(d.label).map(|&c| rgb_object(d, c))).collect();
                        views.push(Some(kitti::format_objects(&objs)));
                        times.add(stage, t);
                    }
                    Err(e) => {
                        view_errors.push(format!("{folder}: {e:#}"));
                        views.push(None);
                    }
                }
            }
            // the branches' files, as the separate commands write and `hlcf fuse` reads them
            let lidar_text = kitti::format_objects(&lidar);
            if args.keep_branches {
                kitti::write_atomic(&branch_dir("lidar").join(format!("{id}.txt")), lidar_text.as_bytes())?;
                for (b, text) in ["image_2", "image_3"].iter().zip(&views) {
                    let p = branch_dir(b).join(format!("{id}.txt"));
                    match text {
                        Some(text) => kitti::write_atomic(&p, text.as_bytes())?,
                        None => {
                            let _ = std::fs::remove_file(&p);
                        }
                    }
                }
            }
            let named = |b: &str| args.out.join("branches").join(b).join(format!("{id}.txt"));
            let t = Instant::now();
            let (objects, _) = fuser.fuse(id, |calib| {
                let objects = kitti::parse_objects(&lidar_text, &named("lidar"), ScoreColumn::Required)?;
                let lidar = crate::fuse_cmd::lidar_frame(objects, calib, false);
                let view = |k: usize, b: &str| -> Result<Option<Vec<Det2d>>> {
                    let Some(text) = &views[k] else { return Ok(None) };
                    let objs = kitti::parse_objects(text, &named(b), ScoreColumn::Required)?;
                    Ok(Some(objs.iter().filter_map(|o| Some(Det2d { bbox: o.bbox, class: o.class()?, score: o.score.unwrap_or(1.0) })).collect()))
                };
                Ok(crate::fuse_cmd::BranchDets { lidar, left: view(0, "image_2")?, right: view(1, "image_3")? })
            })?;
            times.add("fusion", t);
            kitti::write_objects_atomic(&result, &objects)?;
            Ok(())
        })();
        for e in &view_errors {
            pb.suspend(|| eprintln!("error: frame {id} {e}"));
            failed_views.push(json!({ "id": id, "error": e }));
        }
        match res {
            Ok(()) => {
                done += 1;
                if done == 10 {
                    rss_after_10 = rss_mb();
                }
            }
            Err(e) => {
                let msg = format!("{e:#}");
                pb.suspend(|| eprintln!("error: frame {id}: {msg}"));
                let removed = result.exists() && std::fs::remove_file(&result).is_ok();
                failed.push(json!({ "id": id, "error": msg, "removed_stale_result": removed }));
            }
        }
    }
    pb.finish_and_clear();
    let summary = json!({
        "frames": ids.len(),
        "split_frames": all.len(),
        "shard": args.shard.map(|(k, n)| format!("{k}/{n}")),
        "detected": done,
        "skipped_existing": skipped,
        "failed": failed,
        "failed_views": failed_views,
        "timings": times.json(),
        "rss_mb": { "after_10_frames": rss_after_10, "at_end": rss_mb() },
        "device": if crate::device::is_gpu(&device) { "gpu" } else { "cpu" },
        "localizer": args.localizer.as_ref().map_or("geometric_baseline".to_string(), |p| format!("frustum_pointnet:{}", p.display())),
        "config": cfg.to_toml_string(),
    });
    let summary_path = args.out.join("summary.json");
    kitti::write_atomic(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    println!(
        "{done} of {} frames into {} ({skipped} skipped as done, {} failed, {} views without their image)",
        ids.len(),
        args.out.display(),
        failed.len(),
        failed_views.len()
    );
    if !failed.is_empty() || !failed_views.is_empty() {
        bail!("{} frames and {} views failed (listed above and in {})", failed.len(), failed_views.len(), summary_path.display());
    }
    Ok(())
}
