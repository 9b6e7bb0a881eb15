//! CPU path vs GPU path of the point kernels on the real frames, per frame, in one run.
//!
//!     cargo bench -p hlcf-models --bench kernels
//!
//! Under lavapipe the "GPU" is software Vulkan on the same two cores; on a machine with a GPU
//! and its Vulkan driver the same command measures the real device (WGPU_ADAPTER_NAME picks one).

#[path = "../tests/common/mod.rs"]
mod common;

use point_ops::crop::{CpuPointOps, PointOps};
use geometry::{Box2d, Box3d};
use gpu::{GpuContext, GpuPointOps};
use std::time::Instant;

struct Input {
    points: Vec<[f32; 4]>,
    calib: geometry::Calib,
    pairs: Vec<(Box2d, Box2d)>,
    boxes: Vec<Box3d>,
}

fn inputs() -> Vec<Input> {
    let root = testdata::shared("data/kitti").unwrap_or_else(testdata::sample_root);
    let root = kitti::KittiRoot::new(&root).unwrap();
    let mut out = Vec::new();
    for id in root.frame_ids().unwrap() {
        let calib = root.calib(&id).unwrap();
        let size = root.left_size(&id).unwrap();
        let labels = root.labels(&id).unwrap().unwrap_or_default();
        let (pairs, boxes) = common::gt_inputs(&labels, &calib, size);
        out.push(Input { points: root.points(&id).unwrap(), calib, pairs, boxes });
    }
    out
}

/// Median over `reps` passes of the per-frame time, in ms.
fn time(reps: usize, frames: &[Input], f: &dyn Fn(&Input)) -> f64 {
    let mut per = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        for fr in frames {
            f(fr);
        }
        per.push(t.elapsed().as_secs_f64() * 1e3 / frames.len() as f64);
    }
    per.sort_by(f64::total_cmp);
    per[per.len() / 2]
}

fn main() {
    let frames = inputs();
    let ctx = match GpuContext::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("no GPU: {e}");
            std::process::exit(1);
        }
    };
    println!("device: {}", ctx.describe());
    let gpu = GpuPointOps::new(ctx);
    let pts: usize = frames.iter().map(|f| f.points.len()).sum::<usize>() / frames.len();
    println!("{} real frames, {pts} points per frame on average (the whole sweep), GT boxes", frames.len());
    // Warm-up: shader compilation and buffer allocation are not per-frame costs.
    for f in &frames {
        gpu.try_frustum_crop(&f.points, &f.calib, &f.pairs).expect("GPU frustum crop");
        gpu.try_points_in_boxes(&f.points, &f.boxes).expect("GPU points in boxes");
    }
    let reps = 7;
    let cpu_crop = time(reps, &frames, &|f| drop(CpuPointOps.frustum_crop(&f.points, &f.calib, &f.pairs)));
    let gpu_crop = time(reps, &frames, &|f| drop(gpu.try_frustum_crop(&f.points, &f.calib, &f.pairs).expect("GPU frustum crop")));
    let cpu_pib = time(reps, &frames, &|f| drop(CpuPointOps.points_in_boxes(&f.points, &f.boxes)));
    let gpu_pib = time(reps, &frames, &|f| drop(gpu.try_points_in_boxes(&f.points, &f.boxes).expect("GPU points in boxes")));
    println!("{:<18} {:>12} {:>12} {:>10}", "kernel", "CPU ms/frame", "GPU ms/frame", "CPU / GPU");
    println!("{:<18} {:>12.3} {:>12.3} {:>10.2}", "frustum_crop", cpu_crop, gpu_crop, cpu_crop / gpu_crop);
    println!("{:<18} {:>12.3} {:>12.3} {:>10.2}", "points_in_boxes", cpu_pib, gpu_pib, cpu_pib / gpu_pib);
    println!("(GPU times include upload and read-back; the CPU path is single-threaded)");
}
