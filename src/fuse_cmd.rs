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
use fusion::config::FusionConfig;
use fusion::localizer::{GeometricBaseline, Localizer};
use kitti::KittiRoot;
use pipeline::fuse::{outside_split, run_fuse, FuseInputs, FuseRun};
use pipeline::fuser::{BboxOut, Fuser};
use pipeline::inputs::{fill_min_max, txt_ids, Rgb};
use pipeline::DeviceChoice;
use serde_json::json;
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
        pipeline::inputs::fusion_config(self.config.as_deref(), self.paper, &self.set)
    }

    /// The keys given in --config or by --set (not left to the defaults).
    pub fn given_keys(&self) -> Result<Vec<String>> {
        pipeline::inputs::given_keys(self.config.as_deref(), &self.set)
    }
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
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// A score model from `hlcf fuse-fit`: it replaces the rule-based score of the LiDAR boxes
    /// (matching and recovery unchanged) and brings the LiDAR score transform, floor and label
    /// policy the fit chose; a --config / --set value that contradicts them is refused. Refused
    /// under other fusion settings and for frames it was fitted on.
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

/// The localizer of a run: the Frustum PointNet where recovery runs and one is given, else the
/// geometric baseline (with a notice when one was given in vain).
fn localizer(args: &Args, recovers: bool, gpu: Option<&std::sync::Arc<gpu::GpuContext>>, notices: &mut Vec<String>) -> Result<Box<dyn Localizer>> {
    Ok(match &args.localizer {
        Some(p) if recovers => Box::new(pipeline::localizer::frustum_localizer(p, gpu, args.device)?),
        Some(_) => {
            let n = "--localizer: Detection Recovery does not run (it needs --rgb-right and modules.recovery), so the localizer is not loaded".to_string();
            eprintln!("notice: {n}");
            notices.push(n);
            Box::new(GeometricBaseline::default())
        }
        None => Box::new(GeometricBaseline::default()),
    })
}

pub fn run(args: Args) -> Result<()> {
    let mut cfg = args.inputs.config()?;
    if args.print_config {
        print!("{}", cfg.to_toml_string());
        return Ok(());
    }
    let root = KittiRoot::new(&args.inputs.data)?;
    pipeline::fuse::check_lidar_dir(&args.inputs.lidar)?;
    // Not into the dataset's folders, nor over, inside or around an input.
    let inputs: Vec<&Path> = [Some(args.inputs.lidar.as_path()), Some(args.inputs.rgb_left.as_path()), args.inputs.rgb_right.as_deref()]
        .into_iter()
        .flatten()
        .collect();
    kitti::guard_output_dir(&args.out, Some(&args.inputs.data), &inputs).context("--out")?;
    let left = Rgb::open(&args.inputs.rgb_left)?;
    let right = args.inputs.rgb_right.as_deref().map(Rgb::open).transpose()?;
    let ids = pipeline::batch::split_ids(&root, args.split.as_deref())?;
    let model = match &args.score_model {
        Some(p) => Some(crate::fuse_fit_cmd::open_model(p, &mut cfg, &args.inputs.given_keys()?, &ids, args.allow_fit_frames)?),
        None => None,
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let ignored = [
        outside_split(&ids, &txt_ids(&args.inputs.lidar)?),
        outside_split(&ids, &left.ids()?),
        right.as_ref().map(|r| r.ids()).transpose()?.map_or(0, |s| outside_split(&ids, &s)),
    ];
    let mut notices = fill_min_max(&mut cfg, &ids, &args.inputs.lidar, &left, right.as_ref())?;
    for n in &notices {
        eprintln!("notice: {n}");
    }
    // The kernels only run for recovery; don't open a GPU for frames that cannot recover.
    let recovers = args.inputs.rgb_right.is_some() && cfg.modules.recovery;
    let gpu = pipeline::device::gpu_context(if recovers { args.device } else { DeviceChoice::Cpu }, "point kernels")?;
    let ops = pipeline::device::point_ops_on(gpu.as_ref());
    let loc = localizer(&args, recovers, gpu.as_ref(), &mut notices)?;
    let fuser = Fuser { root: &root, cfg: &cfg, model: model.as_ref(), ops: ops.as_ref(), loc: loc.as_ref(), bbox: args.bbox, right_input: right.is_some() };
    let files = FuseInputs { lidar: &args.inputs.lidar, left: &left, right: right.as_ref() };
    let mut run = run_fuse(&fuser, &files, &ids, &args.out);
    notices.append(&mut run.notices);
    let summary = json!({
        "frames": ids.len(),
        "fused": ids.len() - run.failed.len(),
        "failed": run.failed.iter().map(|f| f.json()).collect::<Vec<_>>(),
        "missing_in_input": { "lidar": run.missing[0], "rgb_left": run.missing[1], "rgb_right": run.missing[2] },
        "ignored_ids_not_in_split": { "lidar": ignored[0], "rgb_left": ignored[1], "rgb_right": ignored[2] },
        "recovery_frames": run.recovery_runs,
        "point_kernel_cpu_fallbacks": ops.fallbacks(),
        "total": run.total,
        "notices": notices,
        "config": cfg.to_toml_string(),
        "score_model": args.score_model.as_ref().map(|p| p.display().to_string()),
        "localizer": match &args.localizer {
            Some(p) if recovers => format!("frustum_pointnet:{}", p.display()),
            _ => "geometric_baseline".to_string(),
        },
        "per_frame": run.per_frame,
    });
    let summary_path = args.out.join("summary.json");
    kitti::write_atomic(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    print_summary(&run, ids.len(), ignored, &args.out, &summary_path);
    if !run.failed.is_empty() {
        bail!("{} of {} frames failed (listed above and in {})", run.failed.len(), ids.len(), summary_path.display());
    }
    Ok(())
}

/// The run's counts on the terminal.
fn print_summary(run: &FuseRun, frames: usize, ignored: [usize; 3], out: &Path, summary_path: &Path) {
    let t = &run.total;
    let [ml, mr, mrr] = run.missing;
    let [il, ir, irr] = ignored;
    println!("fused {} of {frames} frames into {}", frames - run.failed.len(), out.display());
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
        run.recovery_runs.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "),
        t.pairs,
        t.frustums_kept,
        t.recovered
    );
    println!(
        "  missing in input (no detections): lidar {ml}, rgb-left {mr}, rgb-right {mrr}; ids not in the split ignored: lidar {il}, rgb-left {ir}, rgb-right {irr}"
    );
    println!("  detections written {}; summary {}", t.out, summary_path.display());
}
