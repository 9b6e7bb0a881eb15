//! `hlcf`: hybrid late-cascade fusion of LiDAR and stereo RGB 3D detection.

use clap::{Parser, Subcommand};

mod demo_cmd;
mod bench_cmd;
mod detect_cmd;
mod eval_cmd;
mod fuse_cmd;
mod fuse_fit_cmd;
mod gpu_check_cmd;
mod info_cmd;
mod lidar_cmd;
mod rgb_cmd;
mod train_cmd;
mod viz;

#[derive(Parser)]
#[command(name = "hlcf", version, about = "Hybrid late-cascade fusion of LiDAR and stereo RGB for 3D object detection")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the shipped sample: fuse real published detections of KITTI 000107 and draw them.
    Demo(demo_cmd::Args),
    /// What a frame holds: point count, image sizes, objects by class.
    Info(info_cmd::Args),
    /// Draw a frame: the left image with projected 3D boxes above a bird's-eye view.
    Viz(viz::Args),
    /// The LiDAR branch alone: PointPillars (mmdet3d weights) over a KITTI root.
    Lidar(lidar_cmd::Args),
    /// The RGB branch alone: Faster R-CNN (mmdet weights) on image_2 / image_3 of a KITTI root.
    Rgb(rgb_cmd::Args),
    /// Raw sensors to fused boxes: PointPillars, Faster R-CNN on both images, the fusion.
    Detect(detect_cmd::Args),
    /// The paper's speed table: the whole pipeline on real frames, per stage and frames/s.
    Bench(bench_cmd::BenchArgs),
    /// KITTI evaluation, identical to the official devkit (R11 and R40).
    Eval(eval_cmd::Args),
    /// Fuse any LiDAR detector's 3D boxes with any RGB detector's 2D boxes.
    Fuse(fuse_cmd::Args),
    /// Fit a score fusion on a labelled split, for `hlcf fuse --score-model`.
    FuseFit(fuse_fit_cmd::Args),
    /// Train the Frustum PointNet localizer on KITTI ground truth, for `hlcf fuse --localizer`.
    TrainLocalizer(train_cmd::Args),
    /// Each network on the GPU against the CPU on one frame (random weights): errors and times.
    GpuCheck(gpu_check_cmd::Args),
}

fn main() {
    // Die quietly on a closed pipe (`hlcf info ... | head`) instead of panicking on print.
    #[cfg(unix)]
    // SAFETY: called first thing, before any other thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    pipeline::device::software_vulkan_defaults();
    // A fixed mmap threshold: glibc otherwise raises it (up to 32 MiB) each time a large block
    // is freed, so that over the first frames ever more of the networks' buffers move from
    // mmap into the heap, and a long run's memory steps up for a while before it is flat.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
    }
    pipeline::panics::install();
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Demo(a) => demo_cmd::run(a),
        Command::Info(a) => info_cmd::run(a),
        Command::Viz(a) => viz::run(a),
        Command::Lidar(a) => lidar_cmd::run(a),
        Command::Rgb(a) => rgb_cmd::run(a),
        Command::Detect(a) => detect_cmd::run(a),
        Command::Bench(a) => bench_cmd::bench(a),
        Command::Eval(a) => eval_cmd::run(a),
        Command::Fuse(a) => fuse_cmd::run(a),
        Command::FuseFit(a) => fuse_fit_cmd::run(a),
        Command::TrainLocalizer(a) => train_cmd::run(a),
        Command::GpuCheck(a) => gpu_check_cmd::run(a),
    };
    if let Err(e) = res {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
