//! `hlcf info`: what one frame holds.

use anyhow::Result;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (the folder holding training/, or training/ itself).
    #[arg(long)]
    data: PathBuf,
    /// Frame id, e.g. 000107.
    #[arg(long)]
    frame: String,
}

pub fn run(args: Args) -> Result<()> {
    let root = kitti::KittiRoot::new(&args.data)?;
    let id = normalise_id(&args.frame)?;
    let calib = root.calib(&id)?;
    let points = root.points(&id)?;
    let left = root.left_size(&id)?;
    let right = root.right_size(&id)?;
    let fov = kitti::fov_filter(&points, &calib, left);
    let in_range = kitti::range_filter(&fov, &kitti::POINT_CLOUD_RANGE);
    println!("frame {id} in {}", root.split_dir.display());
    println!("points      {} ({} in the left camera's view, {} of them in the detection range)", points.len(), fov.len(), in_range.len());
    println!("image_2     {}x{}", left.width, left.height);
    match right {
        Some(r) => println!("image_3     {}x{} (stereo pair)", r.width, r.height),
        None => println!("image_3     absent (no right view: Detection Recovery cannot run)"),
    }
    match root.labels(&id)? {
        None => println!("label_2     absent"),
        Some(objs) => {
            let mut by_kind: BTreeMap<&str, usize> = BTreeMap::new();
            for o in &objs {
                *by_kind.entry(o.kind.as_str()).or_default() += 1;
            }
            let list: Vec<String> = by_kind.iter().map(|(k, n)| format!("{k} {n}")).collect();
            println!("label_2     {} objects: {}", objs.len(), list.join(", "));
            for o in objs.iter().filter(|o| o.class().is_some()) {
                let b = o.box3d(&calib);
                let side = if b.y >= 0.0 { "left" } else { "right" };
                println!(
                    "  {:<10} {:>5.1} m ahead, {:>4.1} m {side:<5}  l w h {:.2} {:.2} {:.2} m, occluded {}, truncated {:.2}, 2D box height {:.0} px",
                    o.kind, b.x, b.y.abs(), b.l, b.w, b.h, o.occluded, o.truncated, o.bbox.height()
                );
            }
        }
    }
    Ok(())
}

/// Accept "107" or "000107".
pub fn normalise_id(s: &str) -> Result<String> {
    let n: u64 = s.trim().parse().map_err(|_| anyhow::anyhow!("frame id '{s}' is not a number"))?;
    Ok(format!("{n:06}"))
}
