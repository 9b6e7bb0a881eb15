//! `hlcf viz`: the left image with projected 3D boxes, a legend strip, and a bird's-eye view of
//! the points with the same boxes. One colour per source: ground truth first, then each --dets.

use anyhow::{Context, Result};
use kitti::KittiRoot;
use pipeline::draw::frame_png;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (the folder holding training/, or training/ itself).
    #[arg(long)]
    pub data: PathBuf,
    /// Frame id, e.g. 000107.
    #[arg(long)]
    pub frame: String,
    /// KITTI result files to draw, or folders holding <frame>.txt (one colour each).
    #[arg(long, num_args = 1..)]
    pub dets: Vec<PathBuf>,
    /// Draw detections with at least this score.
    #[arg(long, default_value_t = 0.0)]
    pub min_score: f64,
    /// Do not draw the ground-truth labels.
    #[arg(long)]
    pub no_gt: bool,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let root = KittiRoot::new(&args.data)?;
    let inputs: Vec<&std::path::Path> = args.dets.iter().map(|d| d.as_path()).collect();
    kitti::guard_output_file(&args.out, Some(&args.data), &inputs).context("--out")?;
    let id = crate::info_cmd::normalise_id(&args.frame)?;
    let (png, (w, h, n, sources)) = frame_png(&root, &id, &args.dets, args.min_score, !args.no_gt)?;
    kitti::write_atomic(&args.out, &png)?;
    println!("wrote {} ({w}x{h}, {n} boxes from {sources} sources)", args.out.display());
    Ok(())
}
