//! `hlcf fuse`: fuse any LiDAR detector's 3D boxes with any RGB detector's 2D boxes, read from
//! files (the paper's plug-in claim; no network weights needed).
//!
//! Inputs per frame of the split: `--lidar DIR/<id>.txt` (KITTI result files, 16 columns),
//! `--rgb-left` and optionally `--rgb-right` (a folder of KITTI-format files whose 3D fields are
//! placeholders, score last; or one file in Frustum PointNets' one-line format), the calibration
//! and (for Detection Recovery) `velodyne/<id>.bin` of `--data`.
//!
//! Behaviour, documented for users:
//! - A frame missing from an input has no detections from it (counted in the summary).
//! - Ids in the inputs that are not in the split are ignored (counted in the summary).
//! - Image size: image_2 / image_3 PNG headers; where image_2 is absent, KITTI's size for the
//!   recording day recognised by P2's focal length (one notice); unknown focal length: the frame
//!   fails, naming its calibration file.
//! - Detection Recovery runs on a frame only with right-image detections and a point cloud.
//! - A frame that fails (unreadable or malformed file: the error names file:line) is reported and
//!   skipped (no output file), the others go on; the exit status is non-zero at the end if any
//!   frame failed, and `summary.json` lists the failures.
//! - LiDAR boxes that pass through keep their input line (2D box, alpha, truncation...) with the
//!   fused class and score; recovered boxes get the projection into image_2 as their 2D box.

use anyhow::{bail, Context, Result};
use fusion::config::{FusionConfig, ScoreMap};
use fusion::localizer::{GeometricBaseline, Localizer};
use fusion::pipeline::{FrameInput, FrameStats, Origin};
use geometry::{Calib, Det2d, Det3d, ImageSize, View};
use indicatif::{ProgressBar, ProgressStyle};
use kitti::{KittiRoot, Object, ScoreColumn};
use serde_json::json;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The inputs and fusion settings that `hlcf fuse` and `hlcf fuse-fit` share.
#[derive(clap::Args)]
pub struct FusionInputs {
    /// KITTI object root (the folder holding training/, or training/ itself): calib/, and where
    /// present image_2/, image_3/ (sizes) and velodyne/ (recovery).
    #[arg(long)]
    pub data: PathBuf,
    /// Folder of the LiDAR detector's KITTI result files, <id>.txt, 16 columns.
    #[arg(long)]
    pub lidar: PathBuf,
    /// Left-image 2D detections: a folder of KITTI-format files (<id>.txt, score last) or one
    /// file of lines `<image path> <class id> <score> <xmin> <ymin> <xmax> <ymax>`.
    #[arg(long)]
    pub rgb_left: PathBuf,
    /// Right-image 2D detections, same formats (needed for matching in image_3 and recovery).
    #[arg(long)]
    pub rgb_right: Option<PathBuf>,
    /// Fusion configuration (TOML); keys not given keep the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a configuration key, e.g. `--set matching.unmatched=remove`,
    /// `--set rgb.score_thresholds=[0.4,0.4,0.7]`, `--set modules.semantic=false` (repeatable,
    /// applied after --config).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// The paper's rules where hlcf's defaults differ: unmatched LiDAR boxes removed
    /// (`matching.unmatched = "remove"`), verification on unclamped projections
    /// (`recovery.clamp_projection = false`); applied
    /// before --set.
    #[arg(long)]
    pub paper: bool,
}

impl FusionInputs {
    /// The effective configuration: the defaults, then --config, then --paper, then --set.
    pub fn config(&self) -> Result<FusionConfig> {
        fusion_config(self.config.as_deref(), self.paper, &self.set)
    }
}

/// The defaults, then the TOML file, then the paper's rules, then the `--set` overrides.
pub(crate) fn fusion_config(file: Option<&Path>, paper: bool, set: &[String]) -> Result<FusionConfig> {
    let mut cfg = match file {
        Some(p) => FusionConfig::from_file(p)?,
        None => FusionConfig::default(),
    };
    if paper {
        // The release's behaviour where hlcf's defaults differ from it.
        let paper = FusionConfig::paper();
        cfg.matching.unmatched = paper.matching.unmatched;
        cfg.recovery.clamp_projection = paper.recovery.clamp_projection;
    }
    for s in set {
        cfg.set(s)?;
    }
    Ok(cfg)
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub inputs: FusionInputs,
    /// Output folder for the fused KITTI result files and summary.json.
    #[arg(long)]
    out: PathBuf,
    /// ImageSets file of the frames to fuse; default: every frame of calib/.
    #[arg(long)]
    split: Option<PathBuf>,
    /// The 2D box written for LiDAR boxes: `input` (the LiDAR result file's own: the line passes
    /// through with the fused class and score), `projected` (the 3D box's clamped projection into
    /// image_2, as for recovered boxes), `rgb` (the matched left 2D detection's box where there is
    /// one, else projected). Note that KITTI's evaluation uses the 2D box height for the
    /// difficulty of detections in every metric, so `rgb` moves 3D/BEV AP too.
    #[arg(long, value_enum, default_value_t = BboxOut::Input)]
    bbox: BboxOut,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Where the point kernels of Detection Recovery run: `auto` (a hardware GPU when a working
    /// one is found, else the CPU with a one-line notice; a software Vulkan is skipped), `gpu`
    /// (any adapter; an error without one) or `cpu`. The results are identical.
    #[arg(long, value_enum, default_value_t = crate::device::DeviceChoice::Auto)]
    device: crate::device::DeviceChoice,
    /// A score model from `hlcf fuse-fit`: it replaces the rule-based score of the LiDAR boxes
    /// (matching, recovery and labels unchanged). Refused under other fusion settings and for
    /// frames it was fitted on.
    #[arg(long)]
    score_model: Option<PathBuf>,
    /// Fuse frames the score model was fitted on anyway (its scores there are optimistic).
    #[arg(long, requires = "score_model")]
    allow_fit_frames: bool,
    /// Detection Recovery's localizer: Frustum PointNet weights (safetensors from
    /// `weights_convert --model frustum-pointnet-release`, or the release's `.pth`, converted in
    /// memory). It runs on `--device`. Without it, the paper's geometric RGB baseline.
    #[arg(long)]
    localizer: Option<PathBuf>,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum BboxOut {
    Projected,
    Input,
    Rgb,
}

/// 2D detections of one view: a folder of per-frame files, or all frames read from one file.
pub(crate) enum Rgb {
    Dir(PathBuf),
    Lines(BTreeMap<String, Vec<Det2d>>),
}

impl Rgb {
    pub(crate) fn open(path: &Path) -> Result<Rgb> {
        if path.is_dir() {
            Ok(Rgb::Dir(path.to_path_buf()))
        } else if path.is_file() {
            Ok(Rgb::Lines(kitti::read_det2d_lines(path)?))
        } else {
            bail!("{}: no such file or folder", path.display())
        }
    }

    /// The frame's detections, `None` when the input has none for it.
    pub(crate) fn frame(&self, id: &str) -> Result<Option<Vec<Det2d>>> {
        match self {
            Rgb::Lines(m) => Ok(m.get(id).cloned()),
            Rgb::Dir(d) => {
                let p = d.join(format!("{id}.txt"));
                if !p.exists() {
                    return Ok(None);
                }
                Ok(Some(det2d_of(&kitti::read_objects(&p, ScoreColumn::Required)?)))
            }
        }
    }

    fn ids(&self) -> Result<BTreeSet<String>> {
        match self {
            Rgb::Lines(m) => Ok(m.keys().cloned().collect()),
            Rgb::Dir(d) => txt_ids(d),
        }
    }
}

/// A KITTI-format 2D result file's lines of our classes as detections.
pub(crate) fn det2d_of(objects: &[Object]) -> Vec<Det2d> {
    objects.iter().filter_map(|o| Some(Det2d { bbox: o.bbox, class: o.class()?, score: o.score.unwrap_or(1.0) })).collect()
}

/// The points the fusion uses (Detection Recovery, the score model's counts): the sweep cropped
/// to the LiDAR range and to image_2's field of view.
pub(crate) fn fusion_points(raw: &[[f32; 4]], calib: &Calib, left_size: ImageSize) -> Vec<[f32; 4]> {
    kitti::fov_filter(&kitti::range_filter(raw, &kitti::POINT_CLOUD_RANGE), calib, left_size)
}

fn txt_ids(dir: &Path) -> Result<BTreeSet<String>> {
    Ok(kitti::list_ids(dir)?.into_iter().collect())
}

/// KITTI's image_2 size per recording day, recognised by P2's focal length.
const SIZE_BY_FOCAL: [(f64, u32, u32); 4] =
    [(721.5377, 1242, 375), (707.0493, 1224, 370), (718.3351, 1238, 374), (718.856, 1241, 376)];

pub(crate) fn size_from_focal(calib: &Calib) -> Option<ImageSize> {
    let f = calib.p_of(View::Left)[(0, 0)];
    SIZE_BY_FOCAL.iter().find(|(ff, _, _)| (f - ff).abs() < 1e-3).map(|&(_, w, h)| ImageSize::new(w, h))
}

/// One frame's detections from the two branches: read from the input files (`hlcf fuse`), or
/// the networks' own outputs (`hlcf detect`). `None`: the input has nothing for the frame.
pub(crate) struct BranchDets {
    pub lidar: LidarFrame,
    pub left: Option<Vec<Det2d>>,
    pub right: Option<Vec<Det2d>>,
}

/// The branches' detections of frame `id` from the input files.
fn read_branches(args: &Args, left: &Rgb, right: Option<&Rgb>, id: &str, calib: &Calib) -> Result<BranchDets> {
    Ok(BranchDets {
        lidar: read_lidar(&args.inputs.lidar, id, calib)?,
        left: left.frame(id)?,
        right: match right {
            Some(r) => r.frame(id)?,
            None => None,
        },
    })
}

/// A frame read ahead: its calibration, image sizes and point cloud.
pub(crate) struct Preloaded {
    pub calib: Calib,
    pub left_size: ImageSize,
    pub right_size: Option<ImageSize>,
    pub points: Vec<[f32; 4]>,
}

/// What the fusion of one frame found besides its objects.
pub(crate) struct FrameReport {
    pub stats: FrameStats,
    /// image_2 was absent: the size came from P2's focal length.
    pub size_from_focal: bool,
    /// Each module's wall time.
    pub times: fusion::pipeline::StageTimes,
}

/// The fusion of single frames: one configuration, point ops and localizer for all of them.
pub(crate) struct Fuser<'a> {
    pub root: &'a KittiRoot,
    pub cfg: &'a FusionConfig,
    pub model: Option<&'a fusion::score_model::ScoreModel>,
    pub ops: &'a dyn fusion::point_ops::PointOps,
    pub loc: &'a dyn Localizer,
    pub bbox: BboxOut,
    /// Whether there is a right-image input at all (a frame without right detections then
    /// still counts the view).
    pub right_input: bool,
}

impl Fuser<'_> {
    /// The frame's calibration and image sizes, then (with `dets`) its fused objects.
    pub(crate) fn fuse(&self, id: &str, dets: impl FnOnce(&Calib) -> Result<BranchDets>) -> Result<(Vec<Object>, FrameReport)> {
        self.fuse_frame(id, None, dets)
    }

    /// [`Fuser::fuse`] on a frame already read (`hlcf detect` reads it ahead).
    pub(crate) fn fuse_frame(&self, id: &str, pre: Option<&Preloaded>, dets: impl FnOnce(&Calib) -> Result<BranchDets>) -> Result<(Vec<Object>, FrameReport)> {
        if let Some(p) = pre {
            return self.fuse_read(id, &p.calib, (p.left_size, false), p.right_size, Some(&p.points), dets);
        }
        let root = self.root;
        let calib_path = root.path("calib", id, "txt");
        let calib = root.calib(id)?;
        let img2 = root.path("image_2", id, "png");
        let (left_size, size_from_focal) = if img2.exists() {
            (root.left_size(id)?, false)
        } else {
            let s = size_from_focal(&calib).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: no {} and P2's focal length {} is not one of KITTI's (721.5377, 707.0493, 718.3351, 718.856): cannot tell the image size",
                    calib_path.display(),
                    img2.display(),
                    calib.p_of(View::Left)[(0, 0)]
                )
            })?;
            (s, true)
        };
        let right_size = root.right_size(id)?;
        self.fuse_read(id, &calib, (left_size, size_from_focal), right_size, None, dets)
    }

    /// The fusion of a frame whose calibration and sizes are known; `raw_points` is its point
    /// cloud when already read (else it is read here where needed).
    fn fuse_read(
        &self,
        id: &str,
        calib: &Calib,
        (left_size, size_from_focal): (ImageSize, bool),
        right_size: Option<ImageSize>,
        raw_points: Option<&[[f32; 4]]>,
        dets: impl FnOnce(&Calib) -> Result<BranchDets>,
    ) -> Result<(Vec<Object>, FrameReport)> {
        let root = self.root;
        let BranchDets { lidar: LidarFrame { objects, lidar, det_obj, .. }, left, right } = dets(calib)?;
        let velo = root.path("velodyne", id, "bin");
        let has_points = raw_points.is_some() || velo.exists();
        let model_points = self.model.is_some_and(|m| m.uses_points());
        if model_points && !has_points {
            bail!("{}: missing, and the score model counts the points inside the boxes", velo.display());
        }
        let points = if (self.cfg.modules.recovery && self.right_input || model_points) && has_points {
            let read;
            let p = match raw_points {
                Some(p) => p,
                None => {
                    read = root.points(id)?;
                    &read
                }
            };
            Some(fusion_points(p, calib, left_size))
        } else {
            None
        };
        let input = FrameInput {
            calib: &calib,
            left_size,
            right_size,
            lidar: &lidar,
            left: left.as_deref().unwrap_or(&[]),
            // A right input without this frame: no right detections (matching in image_3
            // still counts the view; recovery finds nothing to pair).
            right: self.right_input.then(|| right.as_deref().unwrap_or(&[])),
            points: points.as_deref(),
        };
        let (out, times) = fusion::pipeline::fuse_frame_timed(&input, self.cfg, self.model, self.ops, self.loc);
        if let Some(e) = &out.stats.localizer_error {
            anyhow::bail!("localizer: {e}");
        }
        let objects: Vec<Object> = out
            .dets
            .iter()
            .map(|f| match f.origin {
                Origin::Lidar { index, left: matched, .. } => {
                    let mut o = objects[det_obj[index]].clone();
                    o.kind = f.det.class.name().to_string();
                    o.score = Some(f.det.score);
                    let projected = || calib.project_box(View::Left, &f.det.bbox, left_size);
                    match self.bbox {
                        BboxOut::Input => {}
                        BboxOut::Projected => o.bbox = projected().unwrap_or(o.bbox),
                        BboxOut::Rgb => {
                            let l = left.as_deref().unwrap_or(&[]);
                            o.bbox = match matched {
                                Some(k) => l[k].bbox.clamp(left_size.w(), left_size.h()),
                                None => projected().unwrap_or(o.bbox),
                            }
                        }
                    }
                    o
                }
                Origin::Recovered => kitti::object_from_det3d(&f.det, &calib, left_size),
            })
            .collect();
        Ok((objects, FrameReport { stats: out.stats, size_from_focal, times }))
    }
}

/// Fill `score_min` / `score_max` of `min_max` score maps from the whole set.
pub(crate) fn fill_min_max(cfg: &mut FusionConfig, ctx_ids: &[String], lidar_dir: &Path, left: &Rgb, right: Option<&Rgb>) -> Result<Vec<String>> {
    let mut notes = Vec::new();
    let range = |v: &mut dyn Iterator<Item = f64>| -> Option<(f64, f64)> {
        v.fold(None, |acc, s| match acc {
            None => Some((s, s)),
            Some((lo, hi)) => Some((lo.min(s), hi.max(s))),
        })
    };
    if cfg.lidar.score_map == ScoreMap::MinMax && (cfg.lidar.score_min.is_none() || cfg.lidar.score_max.is_none()) {
        let mut scores = Vec::new();
        for id in ctx_ids {
            let p = lidar_dir.join(format!("{id}.txt"));
            if p.exists() {
                // Malformed files fail their frame later; here they only do not count.
                if let Ok(objs) = kitti::read_objects(&p, ScoreColumn::Required) {
                    scores.extend(objs.iter().filter(|o| o.class().is_some()).filter_map(|o| o.score));
                }
            }
        }
        if let Some((lo, hi)) = range(&mut scores.into_iter()) {
            cfg.lidar.score_min.get_or_insert(lo);
            cfg.lidar.score_max.get_or_insert(hi);
            notes.push(format!("lidar min_max score range from the set: [{lo}, {hi}]"));
        }
    }
    if cfg.rgb.score_map == ScoreMap::MinMax && (cfg.rgb.score_min.is_none() || cfg.rgb.score_max.is_none()) {
        let mut scores = Vec::new();
        for id in ctx_ids {
            for v in std::iter::once(left).chain(right) {
                if let Ok(Some(d)) = v.frame(id) {
                    scores.extend(d.iter().map(|d| d.score));
                }
            }
        }
        if let Some((lo, hi)) = range(&mut scores.into_iter()) {
            cfg.rgb.score_min.get_or_insert(lo);
            cfg.rgb.score_max.get_or_insert(hi);
            notes.push(format!("rgb min_max score range from the set: [{lo}, {hi}]"));
        }
    }
    Ok(notes)
}

/// One frame of the LiDAR detector's result file: its lines, and the boxes of our classes as
/// detections with the line each came from. A missing file is a frame without detections.
pub struct LidarFrame {
    pub objects: Vec<Object>,
    pub lidar: Vec<Det3d>,
    /// `lidar[i]` came from `objects[det_obj[i]]`.
    pub det_obj: Vec<usize>,
    pub missing: bool,
}

pub fn read_lidar(dir: &Path, id: &str, calib: &Calib) -> Result<LidarFrame> {
    let path = dir.join(format!("{id}.txt"));
    let missing = !path.exists();
    let objects = if missing { Vec::new() } else { kitti::read_objects(&path, ScoreColumn::Required)? };
    Ok(lidar_frame(objects, calib, missing))
}

/// A LiDAR result file's lines as the fusion's input.
pub(crate) fn lidar_frame(objects: Vec<Object>, calib: &Calib, missing: bool) -> LidarFrame {
    let (mut lidar, mut det_obj) = (Vec::with_capacity(objects.len()), Vec::with_capacity(objects.len()));
    for (k, o) in objects.iter().enumerate() {
        if let Some(d) = o.det3d(calib) {
            lidar.push(d);
            det_obj.push(k);
        }
    }
    LidarFrame { objects, lidar, det_obj, missing }
}

pub fn run(args: Args) -> Result<()> {
    let mut cfg = args.inputs.config()?;
    if args.print_config {
        print!("{}", cfg.to_toml_string());
        return Ok(());
    }
    let root = KittiRoot::new(&args.inputs.data)?;
    if !args.inputs.lidar.is_dir() {
        bail!("{}: --lidar must be a folder of <id>.txt result files", args.inputs.lidar.display());
    }
    // Not into the dataset's folders, nor over, inside or around an input.
    let inputs: Vec<&Path> = [Some(args.inputs.lidar.as_path()), Some(args.inputs.rgb_left.as_path()), args.inputs.rgb_right.as_deref()]
        .into_iter()
        .flatten()
        .collect();
    kitti::guard_output_dir(&args.out, Some(&args.inputs.data), &inputs).context("--out")?;
    let left = Rgb::open(&args.inputs.rgb_left)?;
    let right = args.inputs.rgb_right.as_deref().map(Rgb::open).transpose()?;
    let ids = match &args.split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    };
    let model = match &args.score_model {
        Some(p) => Some(crate::fuse_fit_cmd::open_model(p, &mut cfg, &ids, args.allow_fit_frames)?),
        None => None,
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;

    // Ids of the inputs that are not in the split.
    let split_set: BTreeSet<&str> = ids.iter().map(|s| s.as_str()).collect();
    let outside = |set: BTreeSet<String>| set.iter().filter(|i| !split_set.contains(i.as_str())).count();
    let ignored_lidar = outside(txt_ids(&args.inputs.lidar)?);
    let ignored_left = outside(left.ids()?);
    let ignored_right = right.as_ref().map(|r| r.ids()).transpose()?.map_or(0, outside);

    let mut notices = fill_min_max(&mut cfg, &ids, &args.inputs.lidar, &left, right.as_ref())?;
    for n in &notices {
        eprintln!("notice: {n}");
    }
    // The kernels only run for recovery; don't open a GPU for frames that cannot recover.
    let recovers = args.inputs.rgb_right.is_some() && cfg.modules.recovery;
    let gpu = crate::device::gpu_context(if recovers { args.device } else { crate::device::DeviceChoice::Cpu }, "point kernels")?;
    let ops = crate::device::point_ops_on(gpu.as_ref());
    let loc: Box<dyn Localizer> = match &args.localizer {
        Some(p) if recovers => Box::new(crate::device::frustum_localizer(p, gpu.as_ref(), args.device)?),
        Some(_) => {
            let n = "--localizer: Detection Recovery does not run (it needs --rgb-right and modules.recovery), so the localizer is not loaded".to_string();
            eprintln!("notice: {n}");
            notices.push(n);
            Box::new(GeometricBaseline::default())
        }
        None => Box::new(GeometricBaseline::default()),
    };

    let pb = ProgressBar::new(ids.len() as u64);
    pb.set_style(
        ProgressStyle::with_template("fuse {bar:40} {pos}/{len} frames [{elapsed_precise} < {eta_precise}] {msg}")
            .expect("valid template"),
    );
    let mut total = FrameStats::default();
    let mut per_frame = Vec::with_capacity(ids.len());
    let mut failed: Vec<serde_json::Value> = Vec::new();
    let (mut miss_lidar, mut miss_left, mut miss_right) = (0usize, 0usize, 0usize);
    let mut size_notice = false;
    let mut recovery_runs: BTreeMap<String, usize> = BTreeMap::new();
    let fuser = Fuser {
        root: &root,
        cfg: &cfg,
        model: model.as_ref(),
        ops: ops.as_ref(),
        loc: loc.as_ref(),
        bbox: args.bbox,
        right_input: right.is_some(),
    };
    for id in &ids {
        pb.inc(1);
        let res = (|| -> Result<FrameStats> {
            let (objects, report) = fuser.fuse(id, |calib| {
                let d = read_branches(&args, &left, right.as_ref(), id, calib)?;
                miss_lidar += d.lidar.missing as usize;
                miss_left += d.left.is_none() as usize;
                miss_right += (right.is_some() && d.right.is_none()) as usize;
                Ok(d)
            })?;
            if report.size_from_focal && !size_notice {
                size_notice = true;
                let n = format!(
                    "no image_2 in {}: image sizes from P2's focal length (KITTI's size per recording day)",
                    root.split_dir.display()
                );
                pb.suspend(|| eprintln!("notice: {n}"));
                notices.push(n);
            }
            kitti::write_objects_atomic(&args.out.join(format!("{id}.txt")), &objects)?;
            Ok(report.stats)
        })();
        match res {
            Ok(st) => {
                total += &st;
                *recovery_runs.entry(json!(st.recovery).as_str().unwrap_or("?").to_string()).or_default() += 1;
                per_frame.push(json!({ "id": id, "stats": st }));
            }
            Err(e) => {
                let msg = format!("{e:#}");
                pb.suspend(|| eprintln!("error: frame {id}: {msg}"));
                // A result left by an earlier run must not pass for this run's output.
                let stale = args.out.join(format!("{id}.txt"));
                let removed = stale.exists() && std::fs::remove_file(&stale).is_ok();
                failed.push(json!({ "id": id, "error": msg, "removed_stale_result": removed }));
            }
        }
    }
    pb.finish_and_clear();

    let summary = json!({
        "frames": ids.len(),
        "fused": ids.len() - failed.len(),
        "failed": failed,
        "missing_in_input": { "lidar": miss_lidar, "rgb_left": miss_left, "rgb_right": miss_right },
        "ignored_ids_not_in_split": { "lidar": ignored_lidar, "rgb_left": ignored_left, "rgb_right": ignored_right },
        "recovery_frames": recovery_runs,
        "point_kernel_cpu_fallbacks": ops.fallbacks(),
        "total": total,
        "notices": notices,
        "config": cfg.to_toml_string(),
        "score_model": args.score_model.as_ref().map(|p| p.display().to_string()),
        "localizer": match &args.localizer {
            Some(p) if recovers => format!("frustum_pointnet:{}", p.display()),
            _ => "geometric_baseline".to_string(),
        },
        "per_frame": per_frame,
    });
    let summary_path = args.out.join("summary.json");
    kitti::write_atomic(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;

    let t = &total;
    println!("fused {} of {} frames into {}", ids.len() - failed.len(), ids.len(), args.out.display());
    println!(
        "  LiDAR boxes {}: below threshold {}, matched {}, unmatched removed {}, unmatched kept (down-weighted) {}, out of view {}; relabelled {}",
        t.lidar_in, t.lidar_below_threshold, t.lidar_matched, t.lidar_removed, t.lidar_kept_unmatched, t.lidar_out_of_view, t.relabelled
    );
    println!(
        "  2D boxes left {} / right {}: below threshold {}, invalid {}, matched {} / {}, unassigned {} / {}",
        t.left_in, t.right_in, t.rgb_below_threshold, t.rgb_invalid, t.left_matched, t.right_matched, t.left_unassigned, t.right_unassigned
    );
    println!(
        "  recovery: {} ; pairs {}, frustums kept {}, recovered {}",
        recovery_runs.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "),
        t.pairs,
        t.frustums_kept,
        t.recovered
    );
    println!(
        "  missing in input (no detections): lidar {miss_lidar}, rgb-left {miss_left}, rgb-right {miss_right}; ids not in the split ignored: lidar {ignored_lidar}, rgb-left {ignored_left}, rgb-right {ignored_right}"
    );
    println!("  detections written {}; summary {}", t.out, summary_path.display());
    if !failed.is_empty() {
        bail!("{} of {} frames failed (listed above and in {})", failed.len(), ids.len(), summary_path.display());
    }
    Ok(())
}
