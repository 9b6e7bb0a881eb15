//! `hlcf demo`: the main job on the frame the repository ships. Fuses the published LiDAR and 2D
//! detections of KITTI frame 000107 (data/sample/detections) with hlcf's default configuration,
//! then draws ground truth, LiDAR input and fused output in one picture.

use anyhow::{Context, Result};
use clap::Parser;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// The shipped sample (a KITTI root with detections/ beside training/).
    #[arg(long, default_value = "data/sample")]
    data: PathBuf,
    /// Output folder: fused/ (KITTI result files, summary.json) and 000107.png.
    #[arg(long, default_value = "demo_output")]
    out: PathBuf,
}

/// Parse a subcommand's flags as if from the command line.
#[derive(Parser)]
struct Sub<A: clap::Args> {
    #[command(flatten)]
    a: A,
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap_or_default()
}

pub fn run(args: Args) -> Result<()> {
    let dets = args.data.join("detections");
    let (lidar, rgb) = (dets.join("hxb_car_3d"), dets.join("cascade_rcnn_car_2d"));
    if !lidar.is_dir() || !rgb.is_dir() {
        anyhow::bail!("{}: no detections/hxb_car_3d and detections/cascade_rcnn_car_2d (the shipped sample has them)", args.data.display());
    }
    kitti::guard_output_dir(&args.out, Some(&args.data), &[&dets]).context("--out")?;
    let fused = args.out.join("fused");
    std::fs::create_dir_all(&fused).with_context(|| format!("creating {}", fused.display()))?;
    let split = args.data.join("ImageSets/sample.txt");
    println!("fusing the published detections of frame 000107: {} (LiDAR) + {} (2D, left image)", lidar.display(), rgb.display());
    let fuse = Sub::<crate::fuse_cmd::Args>::try_parse_from([
        "fuse", "--data", path(&args.data), "--lidar", path(&lidar), "--rgb-left", path(&rgb),
        "--out", path(&fused), "--split", path(&split),
    ])?;
    crate::fuse_cmd::run(fuse.a)?;
    let png = args.out.join("000107.png");
    let viz = Sub::<crate::viz::Args>::try_parse_from([
        "viz", "--data", path(&args.data), "--frame", "000107", "--min-score", "0.3", "--out", path(&png),
        "--dets", path(&lidar), path(&fused),
    ])?;
    crate::viz::run(viz.a)?;
    println!("green: ground truth, red: LiDAR detections (score >= 0.3), blue: fused output; open {}", png.display());
    Ok(())
}
