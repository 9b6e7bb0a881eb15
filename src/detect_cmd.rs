//! `hlcf detect`: from raw sensors to fused boxes in one pass; `hlcf bench`: its speed table.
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

use anyhow::{Context, Result, bail};
use fusion::localizer::{GeometricBaseline, Localizer};
use geometry::{Class, Det2d};
use indicatif::{ProgressBar, ProgressStyle};
use kitti::{KittiRoot, Object, ScoreColumn};
use models::faster_rcnn::{FasterRcnn, ImageU8};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The networks' weights and settings (`hlcf detect` and `hlcf bench`).
#[derive(clap::Args)]
pub struct NetArgs {
    /// PointPillars weights (mmdet3d .pth or weights_convert's .safetensors); required but with
    /// `hlcf bench --random-weights`.
    #[arg(long)]
    lidar_weights: Option<PathBuf>,
    /// PointPillars model config (JSON); default: the stock KITTI 3-class model.
    #[arg(long)]
    lidar_model_config: Option<PathBuf>,
    /// The key list a PointPillars .pth must match; default: the stock model's.
    #[arg(long)]
    lidar_keys: Option<PathBuf>,
    /// Keep LiDAR boxes with at least these scores (Pedestrian, Cyclist, Car), as `hlcf lidar`.
    #[arg(long, value_delimiter = ',', default_values_t = [0.2, 0.3, 0.3])]
    lidar_score_thresholds: Vec<f64>,
    /// Faster R-CNN weights (mmdet .pth or .safetensors); required but with `hlcf bench
    /// --random-weights`.
    #[arg(long)]
    rgb_weights: Option<PathBuf>,
    /// Faster R-CNN model config (JSON); default: the release's.
    #[arg(long)]
    rgb_model_config: Option<PathBuf>,
    /// The key list a Faster R-CNN .pth must match; default: the release model's.
    #[arg(long)]
    rgb_keys: Option<PathBuf>,
    /// Detection Recovery's localizer (Frustum PointNet weights); default: the geometric baseline.
    #[arg(long)]
    localizer: Option<PathBuf>,
    /// Fusion configuration (TOML), as `hlcf fuse --config`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a fusion configuration key (repeatable), as `hlcf fuse --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// `auto` (a hardware GPU when a working one is found, else the CPU; a software Vulkan such
    /// as lavapipe is skipped), `gpu` (any adapter) or `cpu`: one device for the networks and
    /// the point kernels.
    #[arg(long, value_enum, default_value_t = crate::device::DeviceChoice::Auto)]
    device: crate::device::DeviceChoice,
}

impl NetArgs {
    fn inputs(&self) -> Vec<&Path> {
        let mut v: Vec<&Path> = Vec::new();
        v.extend(self.lidar_weights.as_deref());
        v.extend(self.rgb_weights.as_deref());
        v.extend(self.lidar_model_config.as_deref());
        v.extend(self.rgb_model_config.as_deref());
        v.extend(self.localizer.as_deref());
        v.extend(self.config.as_deref());
        v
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
    #[arg(long, value_parser = parse_shard)]
    shard: Option<(usize, usize)>,
    /// Also draw each frame (as `hlcf viz`: ground truth where labelled, the fused boxes with a
    /// score of at least --viz-min-score) into DIR/<id>.png.
    #[arg(long, value_name = "DIR")]
    viz: Option<PathBuf>,
    #[arg(long, default_value_t = 0.3)]
    viz_min_score: f64,
}

/// Everything loaded once: the device, the networks, the point ops and the localizer.
struct Networks {
    device: burn::tensor::Device,
    pp: models::PointPillars,
    range: [f32; 6],
    lidar_thresholds: [f64; 3],
    frcnn: FasterRcnn,
    classes: Vec<Class>,
    ops: Box<dyn fusion::point_ops::PointOps>,
    loc: Box<dyn Localizer>,
}

/// Where the networks' weights come from: the files of `NetArgs`, or seeded random values in
/// each model's keys and shapes (`hlcf bench --random-weights`: timing without checkpoints).
#[derive(Clone, Copy, PartialEq, Eq)]
enum WeightSource<'a> {
    Files,
    /// The seed and the localizer's layout (`None`: the geometric baseline).
    Random(u64, Option<&'a str>),
}

/// A network's weights as safetensors bytes and a name for messages: the file given (checked
/// against `model`'s key list, or `keys`), or random ones in that key list.
fn net_weights(
    source: WeightSource<'_>,
    file: Option<&Path>,
    flag: &str,
    model: weights_convert::Model,
    keys: Option<&Path>,
) -> Result<(Vec<u8>, String)> {
    match (source, file) {
        (WeightSource::Files, Some(p)) => Ok((crate::device::weights_bytes(p, model, keys)?, p.display().to_string())),
        (WeightSource::Files, None) => bail!("{flag} is required"),
        (WeightSource::Random(..), Some(p)) => bail!("--random-weights replaces {flag} ({} given)", p.display()),
        (WeightSource::Random(seed, _), None) => {
            Ok((crate::device::random_weights(model, keys, seed)?, format!("random weights (seed {seed}) of {}", model.cli_name())))
        }
    }
}

impl Networks {
    fn load(a: &NetArgs, choice: crate::device::DeviceChoice, source: WeightSource<'_>) -> Result<Self> {
        let lidar_thresholds: [f64; 3] = a
            .lidar_score_thresholds
            .as_slice()
            .try_into()
            .map_err(|_| anyhow::anyhow!("--lidar-score-thresholds takes three values (Pedestrian, Cyclist, Car)"))?;
        // one GPU context for the networks and the point kernels
        let gpu = crate::device::gpu_context(choice, "the networks and point kernels")?;
        let device = crate::device::burn_device_on(gpu.as_ref(), choice)?;
        let pp_config = crate::device::pointpillars_config(a.lidar_model_config.as_deref())?;
        let range = pp_config.point_cloud_range;
        let (pp_bytes, pp_what) = net_weights(
            source,
            a.lidar_weights.as_deref(),
            "--lidar-weights",
            weights_convert::Model::PointPillarsKitti3Class,
            a.lidar_keys.as_deref(),
        )?;
        let pp = models::PointPillars::load_bytes(pp_config, pp_bytes, &device)
            .map_err(|e| crate::panics::with_quiet(e.into()))
            .with_context(|| format!("loading {pp_what}"))?;
        let rgb_config = crate::device::faster_rcnn_config(a.rgb_model_config.as_deref())?;
        let classes = crate::rgb_cmd::classes_of(&rgb_config)?;
        let (rgb_bytes, rgb_what) =
            net_weights(source, a.rgb_weights.as_deref(), "--rgb-weights", crate::rgb_cmd::contract_of(&rgb_config), a.rgb_keys.as_deref())?;
        let frcnn =
            FasterRcnn::load_bytes(rgb_config, rgb_bytes, &rgb_what, &device).map_err(|e| crate::panics::with_quiet(e.into()))?;
        let ops = crate::device::point_ops_on(gpu.as_ref());
        let loc: Box<dyn Localizer> = match (source, &a.localizer) {
            (WeightSource::Files, Some(p)) => Box::new(crate::device::frustum_localizer(p, gpu.as_ref(), choice)?),
            (WeightSource::Files, None) => Box::new(GeometricBaseline::default()),
            (WeightSource::Random(..), Some(p)) => bail!("--random-weights replaces --localizer ({} given)", p.display()),
            (WeightSource::Random(_, None), None) => Box::new(GeometricBaseline::default()),
            (WeightSource::Random(seed, Some(layout)), None) => {
                let cfg = crate::device::localizer_config(layout)?;
                let bytes = crate::device::random_localizer_bytes(&cfg, seed)?;
                let what = format!("random weights (seed {seed}) of the {layout} layout");
                Box::new(crate::device::frustum_localizer_from_bytes(cfg, bytes, &what, gpu.as_ref(), choice)?)
            }
        };
        eprintln!(
            "networks on {}",
            if crate::device::is_gpu(&device) {
                "the GPU (wgpu)"
            } else {
                "the CPU"
            }
        );
        Ok(Networks {
            device,
            pp,
            range,
            lidar_thresholds,
            frcnn,
            classes,
            ops,
            loc,
        })
    }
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
        Some((k, n)) => ids
            .iter()
            .enumerate()
            .filter(|(i, _)| i % n == k - 1)
            .map(|(_, id)| id.clone())
            .collect(),
    }
}

/// Per-stage wall times (ms), for the summary's and the benchmark's mean and p95.
#[derive(Default)]
pub struct Timings(pub std::collections::BTreeMap<&'static str, Vec<f64>>);

impl Timings {
    fn add(&mut self, stage: &'static str, t: Instant) {
        self.add_ms(stage, t.elapsed().as_secs_f64() * 1e3);
    }
    fn add_ms(&mut self, stage: &'static str, ms: f64) {
        self.0.entry(stage).or_default().push(ms);
    }
    /// (mean, p95) of a stage.
    fn stats(v: &[f64]) -> (f64, f64) {
        let mut s = v.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        let p95 = s[((s.len() as f64 * 0.95).ceil() as usize).clamp(1, s.len()) - 1];
        (s.iter().sum::<f64>() / s.len() as f64, p95)
    }
    fn json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (k, v) in &self.0 {
            let (mean, p95) = Self::stats(v);
            m.insert(k.to_string(), json!({ "mean_ms": mean, "p95_ms": p95, "n": v.len() }));
        }
        serde_json::Value::Object(m)
    }
}

/// The networks and the fusion of one run.
struct Pipeline<'a> {
    root: &'a KittiRoot,
    nets: &'a Networks,
    fuser: crate::fuse_cmd::Fuser<'a>,
}

/// One frame's outputs: the fused objects and the branches' files' text (`None`: the view's
/// image was missing or unreadable, reported in `view_errors`).
struct FrameOut {
    fused: Vec<Object>,
    lidar_text: String,
    views: Vec<Option<String>>,
    view_errors: Vec<String>,
}

/// One frame's inputs, read (and the images decoded) ahead of the networks.
struct FrameRead {
    pre: crate::fuse_cmd::Preloaded,
    images: Vec<Result<ImageU8>>,
}

/// Read frame `id`: calibration, image sizes, point cloud, both images decoded.
fn read_frame(root: &KittiRoot, id: &str) -> Result<FrameRead> {
    let calib = root.calib(id)?;
    let left_size = root.left_size(id)?;
    let right_size = root.right_size(id)?;
    let points = root.points(id)?;
    let images = ["image_2", "image_3"].iter().map(|f| crate::rgb_cmd::read_rgb(&root.path(f, id, "png"))).collect();
    Ok(FrameRead {
        pre: crate::fuse_cmd::Preloaded {
            calib,
            left_size,
            right_size,
            points,
        },
        images,
    })
}

impl Pipeline<'_> {
    fn frame(&self, id: &str, times: &mut Timings) -> Result<FrameOut> {
        let t = Instant::now();
        let read = read_frame(self.root, id)?;
        times.add("io", t);
        self.frame_read(id, read, times)
    }

    fn frame_read(&self, id: &str, read: FrameRead, times: &mut Timings) -> Result<FrameOut> {
        let FrameRead { pre, images } = read;
        let (calib, size, points) = (&pre.calib, pre.left_size, &pre.points);
        let t = Instant::now();
        let fov = kitti::fov_filter(points, calib, size);
        let input = kitti::range_filter(&fov, &self.nets.range);
        let dets = self.nets.pp.detect(&input).map_err(|e| crate::panics::with_quiet(e.into()))?;
        let lidar: Vec<Object> = dets
            .iter()
            .filter(|d| d.score >= self.nets.lidar_thresholds[d.class.index()])
            .map(|d| kitti::object_from_det3d(d, calib, size))
            .collect();
        times.add("lidar", t);
        // a view whose image is missing or unreadable has no detections (as `hlcf rgb` writes no
        // file for it and `hlcf fuse` then reads none); it is reported
        let (mut views, mut view_errors) = (Vec::with_capacity(2), Vec::new());
        let t = Instant::now();
        // both views as one batch where the engine allows (the same padded size on Burn's engine)
        let folders = ["image_2", "image_3"];
        let ok: Vec<&ImageU8> = images.iter().filter_map(|i| i.as_ref().ok()).collect();
        let mut dets = self.nets.frcnn.detect_many(&ok).into_iter();
        for (img, folder) in images.iter().zip(folders) {
            let d = match img {
                Ok(_) => dets.next().expect("one result per image").map_err(|e| crate::panics::with_quiet(e.into())),
                Err(e) => Err(anyhow::anyhow!("{e:#}")),
            };
            match d {
                Ok(d) => {
                    let objs: Vec<Object> = d.iter().filter_map(|d| self.nets.classes.get(d.label).map(|&c| crate::rgb_cmd::object(d, c))).collect();
                    views.push(Some(kitti::format_objects(&objs)));
                }
                Err(e) => {
                    view_errors.push(format!("{folder}: {e:#}"));
                    views.push(None);
                }
            }
        }
        times.add("rgb_both_views", t);
        // the fusion reads the branches' files' text, as `hlcf fuse` reads the files
        let lidar_text = kitti::format_objects(&lidar);
        let named = |b: &str| PathBuf::from(format!("<{b} of frame {id}>"));
        let t = Instant::now();
        let (fused, report) = self.fuser.fuse_frame(id, Some(&pre), |calib| {
            let objects = kitti::parse_objects(&lidar_text, &named("lidar"), ScoreColumn::Required)?;
            let lidar = crate::fuse_cmd::lidar_frame(objects, calib, false);
            let view = |k: usize, b: &str| -> Result<Option<Vec<Det2d>>> {
                let Some(text) = &views[k] else { return Ok(None) };
                let objs = kitti::parse_objects(text, &named(b), ScoreColumn::Required)?;
                Ok(Some(crate::fuse_cmd::det2d_of(&objs)))
            };
            Ok(crate::fuse_cmd::BranchDets {
                lidar,
                left: view(0, "image_2")?,
                right: view(1, "image_3")?,
            })
        })?;
        let total = t.elapsed().as_secs_f64() * 1e3;
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        let (m, s, r) = (ms(report.times.matching), ms(report.times.semantic), ms(report.times.recovery));
        times.add_ms("bbox_matching", m);
        times.add_ms("semantic_fusion", s);
        times.add_ms("detection_recovery", r);
        times.add_ms("fusion_other", (total - m - s - r).max(0.0));
        Ok(FrameOut {
            fused,
            lidar_text,
            views,
            view_errors,
        })
    }
}

/// A `/proc/self/status` field in MB (VmRSS: resident now; VmHWM: the peak so far).
fn status_mb(field: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    Some(line.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

fn rss_mb() -> Option<f64> {
    status_mb("VmRSS:")
}

/// Resident memory once the allocator has handed its free pages back (glibc's `malloc_trim`):
/// what the run still holds, without the transient buffers of the last frame that the
/// allocator keeps for reuse. Also what a long run wants between frames.
fn retained_mb() -> Option<f64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> i32;
        }
        // SAFETY: glibc's malloc_trim takes a byte count and only returns free memory to the OS.
        unsafe {
            malloc_trim(0);
        }
    }
    rss_mb()
}

fn peak_mb() -> Option<f64> {
    status_mb("VmHWM:")
}

/// The fusion settings and the run's pipeline over `root`.
fn fuser<'a>(root: &'a KittiRoot, cfg: &'a fusion::config::FusionConfig, nets: &'a Networks) -> crate::fuse_cmd::Fuser<'a> {
    crate::fuse_cmd::Fuser {
        root,
        cfg,
        model: None,
        ops: nets.ops.as_ref(),
        loc: nets.loc.as_ref(),
        bbox: crate::fuse_cmd::BboxOut::Input,
        right_input: true,
    }
}

pub fn run(args: Args) -> Result<()> {
    let root = KittiRoot::new(&args.data)?;
    let all = match &args.split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    };
    let ids = shard_ids(&all, args.shard);
    let mut inputs = args.nets.inputs();
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    let cfg = crate::fuse_cmd::fusion_config(args.nets.config.as_deref(), false, &args.nets.set)?;
    let nets = Networks::load(&args.nets, args.nets.device, WeightSource::Files)?;
    let device = nets.device.clone();
    // the output folders once the networks are loaded: a bad checkpoint leaves nothing behind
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
    if let Some(v) = &args.viz {
        kitti::guard_output_dir(v, Some(&args.data), &inputs).context("--viz")?;
        std::fs::create_dir_all(v).with_context(|| format!("creating {}", v.display()))?;
    }
    let branch_dir = |b: &str| args.out.join("branches").join(b);
    if args.keep_branches {
        for b in ["lidar", "image_2", "image_3"] {
            std::fs::create_dir_all(branch_dir(b)).with_context(|| format!("creating {}", branch_dir(b).display()))?;
        }
    }
    let pipe = Pipeline {
        root: &root,
        nets: &nets,
        fuser: fuser(&root, &cfg, &nets),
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
    let (mut rss_every_10, mut peak_every_10): (Vec<Option<f64>>, Vec<Option<f64>>) = (Vec::new(), Vec::new());
    // --resume: frames with a result are done (written atomically and last, so complete)
    let todo: Vec<&String> = ids
        .iter()
        .filter(|id| !(args.resume && args.out.join(format!("{id}.txt")).is_file()))
        .collect();
    skipped += ids.len() - todo.len();
    pb.inc(skipped as u64);
    // the next frames are read and their images decoded while the networks run on this one
    let (tx, rx) = std::sync::mpsc::sync_channel::<(Result<FrameRead>, f64)>(2);
    std::thread::scope(|scope| {
        let reader_root = &root;
        let reader_todo = &todo;
        scope.spawn(move || {
            for id in reader_todo.iter() {
                let t = Instant::now();
                let r = read_frame(reader_root, id);
                if tx.send((r, t.elapsed().as_secs_f64() * 1e3)).is_err() {
                    break;
                }
            }
        });
        for (id, (read, io_ms)) in todo.iter().copied().zip(rx.iter()) {
            pb.inc(1);
            times.add_ms("io", io_ms);
            let result = args.out.join(format!("{id}.txt"));
            let mut view_errors: Vec<String> = Vec::new();
            let res = (|| -> Result<()> {
                let f = pipe.frame_read(id, read?, &mut times)?;
                view_errors = f.view_errors;
                if args.keep_branches {
                    kitti::write_atomic(&branch_dir("lidar").join(format!("{id}.txt")), f.lidar_text.as_bytes())?;
                    for (b, text) in ["image_2", "image_3"].iter().zip(&f.views) {
                        let p = branch_dir(b).join(format!("{id}.txt"));
                        match text {
                            Some(text) => kitti::write_atomic(&p, text.as_bytes())?,
                            None => {
                                let _ = std::fs::remove_file(&p);
                            }
                        }
                    }
                }
                let t = Instant::now();
                kitti::write_objects_atomic(&result, &f.fused)?;
                times.add("write", t);

                Ok(())
            })();
            for e in &view_errors {
                pb.suspend(|| eprintln!("error: frame {id} {e}"));
                failed_views.push(json!({ "id": id, "error": e }));
            }
            // a drawing that fails is reported; the frame's result stands
            if let (Ok(()), Some(v)) = (&res, &args.viz) {
                let t = Instant::now();
                let drawn = crate::viz::frame_png(&root, id, std::slice::from_ref(&result), args.viz_min_score, true)
                    .and_then(|(png, _)| Ok(kitti::write_atomic(&v.join(format!("{id}.png")), &png)?));
                match drawn {
                    Ok(()) => times.add("viz", t),
                    Err(e) => {
                        pb.suspend(|| eprintln!("error: frame {id} --viz: {e:#}"));
                        failed_views.push(json!({ "id": id, "error": format!("viz: {e:#}") }));
                    }
                }
            }
            match res {
                Ok(()) => {
                    done += 1;
                    if done % 10 == 0 {
                        rss_every_10.push(retained_mb());
                        peak_every_10.push(peak_mb());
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
    });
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
        "rss_mb": {
            "after_10_frames": rss_every_10.first().copied().flatten(),
            "after_100_frames": rss_every_10.get(9).copied().flatten(),
            "every_10_frames": rss_every_10,
            "at_end": rss_mb(),
            "peak_after_10_frames": peak_every_10.first().copied().flatten(),
            "peak_after_100_frames": peak_every_10.get(9).copied().flatten(),
            "peak_every_10_frames": peak_every_10,
        },
        "device": if crate::device::is_gpu(&device) { "gpu" } else { "cpu" },
        // calls of the GPU point kernels that their CPU twin answered (0 on a working GPU)
        "point_kernel_cpu_fallbacks": nets.ops.fallbacks(),
        "localizer": args.nets.localizer.as_ref().map_or("geometric_baseline".to_string(), |p| format!("frustum_pointnet:{}", p.display())),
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
        bail!(
            "{} frames and {} views failed (listed above and in {})",
            failed.len(),
            failed_views.len(),
            summary_path.display()
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// KITTI object root.
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    nets: NetArgs,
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
const STAGES: [(&str, &str); 7] = [
    ("io", "I/O (calib, points, both PNGs)"),
    ("lidar", "voxelization + PointPillars"),
    ("rgb_both_views", "Faster R-CNN x2 (image_2, image_3)"),
    ("bbox_matching", "Bbox Matching"),
    ("detection_recovery", "Detection Recovery"),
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
    let ids = match &args.split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    };
    if ids.is_empty() {
        bail!("no frames to run");
    }
    if let Some(j) = &args.json {
        kitti::guard_output_file(j, Some(&args.data), &args.nets.inputs()).context("--json")?;
    }
    let cfg = crate::fuse_cmd::fusion_config(args.nets.config.as_deref(), false, &args.nets.set)?;
    let layout = (args.random_localizer != "none").then_some(args.random_localizer.as_str());
    let source = args.random_weights.map_or(WeightSource::Files, |seed| WeightSource::Random(seed, layout));
    let nets = Networks::load(&args.nets, args.nets.device, source)?;
    let pipe = Pipeline {
        root: &root,
        nets: &nets,
        fuser: fuser(&root, &cfg, &nets),
    };
    let t = Instant::now();
    let warm = pipe
        .frame(&ids[0], &mut Timings::default())
        .with_context(|| format!("warm-up frame {}", ids[0]))?;
    eprintln!("warm-up frame {}: {:.0} ms", ids[0], t.elapsed().as_secs_f64() * 1e3);
    drop(warm);
    let mut times = Timings::default();
    let mut missing_views = 0usize;
    let t0 = Instant::now();
    for k in 0..args.frames {
        let id = &ids[k % ids.len()];
        let f = pipe.frame(id, &mut times).with_context(|| format!("frame {id}"))?;
        missing_views += f.view_errors.len();
    }
    let total = t0.elapsed().as_secs_f64();
    let fps = args.frames as f64 / total;
    let device = if crate::device::is_gpu(&nets.device) { "GPU (wgpu)" } else { "CPU" };
    println!(
        "hlcf bench: {} frames on the {device} (warm-up excluded), {fps:.2} frames/s",
        args.frames
    );
    let weights = match args.random_weights {
        Some(seed) => {
            println!("weights: random (seed {seed}): the times are the networks', the detections are meaningless");
            format!("random (seed {seed})")
        }
        None => "checkpoints".to_string(),
    };
    println!("| stage | mean ms | p95 ms |");
    println!("| --- | --- | --- |");
    let mut rows = serde_json::Map::new();
    for (key, what) in STAGES {
        if let Some(v) = times.0.get(key) {
            let (mean, p95) = Timings::stats(v);
            println!("| {what} | {mean:.1} | {p95:.1} |");
            rows.insert(
                key.to_string(),
                json!({ "what": what, "mean_ms": mean, "p95_ms": p95, "n": v.len() }),
            );
        }
    }
    println!("| whole pipeline | {:.1} | |", 1e3 / fps);
    if missing_views > 0 {
        println!("note: {missing_views} views had no image (their Faster R-CNN time is not in the table)");
    }
    if let Some(j) = &args.json {
        let v =
            json!({ "device": device, "weights": weights, "frames": args.frames, "frames_per_s": fps, "stages": rows, "views_without_image": missing_views });
        kitti::write_atomic(j, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}
