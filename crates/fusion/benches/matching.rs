//! Bbox Matching + Semantic Fusion per frame, single thread, against a naive reference in the same
//! run.
//!
//! `cargo bench -p hlcf-fusion --bench matching` (data: ../shared/data beside the checkout, or
//! `$HLCF_SHARED/data`).
//!
//! Two inputs:
//! 1. the 14 real frames of `kitti/training`: GT 3D boxes of the three classes as LiDAR input and
//!    the label_2 boxes as 2D input;
//! 2. the 1500 DEV frames with real detections: hxb_car_3d (33 boxes a frame on average, no score
//!    threshold, so the assignment sees large matrices) with cascade_rcnn_car_2d (41 a frame,
//!    thresholded at 0.5 inside the fusion).
//!
//! Timed: `fusion::pipeline::match_and_fuse` (score thresholds, projection, IoU matrix,
//! assignment, Semantic Fusion; no file I/O), the paper's rules. The naive reference does the same
//! straightforwardly: corners projected one by one into a Vec, a Vec<Vec<f64>> IoU matrix padded to
//! a square, and fresh allocations everywhere. Both outputs are checked to agree.

use fusion::config::FusionConfig;
use fusion::pipeline::{match_and_fuse, FrameInput};
use fusion::semantic::{fuse, Labelled};
use geometry::{iou_2d, Box2d, Calib, Class, Det2d, Det3d, ImageSize, View};
use kitti::{KittiRoot, ScoreColumn};
use nalgebra::Vector4;
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

struct Frame {
    calib: Calib,
    size: ImageSize,
    lidar: Vec<Det3d>,
    left: Vec<Det2d>,
}

fn data_root() -> PathBuf {
    testdata::shared("data").unwrap_or_else(|| PathBuf::from("../shared/data"))
}

fn gt_frames(root: &std::path::Path) -> Vec<Frame> {
    let kr = KittiRoot::new(&root.join("kitti")).expect("kitti root");
    let mut out = Vec::new();
    for id in kr.frame_ids().unwrap() {
        let calib = kr.calib(&id).unwrap();
        let size = kr.left_size(&id).unwrap();
        let labels = kr.labels(&id).unwrap().unwrap_or_default();
        let lidar: Vec<Det3d> = labels.iter().filter_map(|o| o.det3d(&calib)).collect();
        let left = labels
            .iter()
            .filter_map(|o| Some(Det2d { bbox: o.bbox, class: o.class()?, score: 0.9 }))
            .collect();
        out.push(Frame { calib, size, lidar, left });
    }
    out
}

fn size_from_focal(c: &Calib) -> ImageSize {
    let f = c.p_of(View::Left)[(0, 0)];
    for (ff, w, h) in [(721.5377, 1242, 375), (707.0493, 1224, 370), (718.3351, 1238, 374), (718.856, 1241, 376)] {
        if (f - ff).abs() < 1e-3 {
            return ImageSize::new(w, h);
        }
    }
    ImageSize::new(1242, 375)
}

fn dev_frames(root: &std::path::Path) -> Vec<Frame> {
    let kr = KittiRoot::new(&root.join("kitti_val_dev")).expect("kitti_val_dev root");
    let ids = kitti::read_split(&root.join("kitti_val_dev/ImageSets/dev.txt")).unwrap();
    let det = root.join("detections_dev");
    ids.iter()
        .map(|id| {
            let calib = kr.calib(id).unwrap();
            let size = size_from_focal(&calib);
            let read = |set: &str| kitti::read_objects(&det.join(set).join(format!("{id}.txt")), ScoreColumn::Required).unwrap();
            let lidar = read("hxb_car_3d").iter().filter_map(|o| o.det3d(&calib)).collect();
            let left = read("cascade_rcnn_car_2d")
                .iter()
                .filter_map(|o| Some(Det2d { bbox: o.bbox, class: o.class()?, score: o.score? }))
                .collect();
            Frame { calib, size, lidar, left }
        })
        .collect()
}

/// The naive reference: same rules, straightforward code. Returns (lidar index, class, score).
fn naive(f: &Frame, cfg: &FusionConfig) -> Vec<(usize, Class, f64)> {
    let lidar: Vec<(usize, Det3d)> = f
        .lidar
        .iter()
        .cloned()
        .enumerate()
        .filter(|(_, d)| d.score >= cfg.lidar.score_thresholds[d.class.index()])
        .collect();
    let dets2d: Vec<Det2d> = f.left.iter().cloned().filter(|d| d.score >= cfg.rgb.score_thresholds[d.class.index()]).collect();
    let m = *f.calib.lidar_to_image(View::Left);
    let mut projected: Vec<Option<Box2d>> = Vec::new();
    for (_, d) in &lidar {
        let corners: Vec<Vector4<f64>> = d.bbox.corners().iter().map(|c| Vector4::new(c.x, c.y, c.z, 1.0)).collect();
        let pts: Vec<(f64, f64, f64)> = corners.iter().map(|c| m * c).map(|q| (q.x / q.z, q.y / q.z, q.z)).collect();
        // The release's rule plus its fix: corners in front of the camera only, none: out of view
        // (Calib::project_box clips at a near plane instead; they differ only for boxes that
        // straddle the camera plane).
        let front: Vec<&(f64, f64, f64)> = pts.iter().filter(|p| p.2 > 0.0).collect();
        if front.is_empty() {
            projected.push(None);
            continue;
        }
        let b = Box2d::new(
            front.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
            front.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
            front.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
            front.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
        );
        let b = b.clamp(f.size.w(), f.size.h());
        projected.push(b.is_nonempty().then_some(b));
    }
    let rows: Vec<usize> = (0..lidar.len()).filter(|&i| projected[i].is_some()).collect();
    let n = rows.len().max(dets2d.len());
    let mut iou: Vec<Vec<f64>> = vec![vec![0.0; n]; n];
    for (r, &i) in rows.iter().enumerate() {
        for (c, d) in dets2d.iter().enumerate() {
            iou[r][c] = iou_2d(projected[i].as_ref().unwrap(), &d.bbox.clamp(f.size.w(), f.size.h()));
        }
    }
    let flat: Vec<f64> = iou.iter().flatten().cloned().collect();
    let pairs = fusion::assign::linear_sum_assignment(&flat, n, n, true);
    let mut out = Vec::new();
    for (r, c) in pairs {
        if r < rows.len() && c < dets2d.len() && iou[r][c] > cfg.matching.tau_b {
            let (idx, d) = lidar[rows[r]];
            let s = fuse(Labelled::new(d.class, d.score), Some(Labelled::new(dets2d[c].class, dets2d[c].score)), None, cfg.semantic.prior);
            out.push((idx, s.class, s.score));
        }
    }
    out.sort_by_key(|x| x.0);
    out
}

fn bench(name: &str, frames: &[Frame], reps: usize) {
    let cfg = FusionConfig::paper();
    let inputs: Vec<FrameInput> = frames
        .iter()
        .map(|f| FrameInput { calib: &f.calib, left_size: f.size, right_size: None, lidar: &f.lidar, left: &f.left, right: None, points: None })
        .collect();
    // Agreement (on the matched set; the assignment of a square padded matrix may break exact
    // IoU ties differently, so compare counts and, where unique, the pairs).
    let mut agree = 0;
    for (f, inp) in frames.iter().zip(&inputs) {
        let a: Vec<(usize, Class, f64)> = match_and_fuse(inp, &cfg)
            .dets
            .iter()
            .map(|d| match d.origin {
                fusion::pipeline::Origin::Lidar { index, .. } => (index, d.det.class, d.det.score),
                _ => unreachable!(),
            })
            .collect();
        let b = naive(f, &cfg);
        if a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.0 == y.0 && x.1 == y.1 && (x.2 - y.2).abs() < 1e-12) {
            agree += 1;
        }
    }
    let nl: usize = frames.iter().map(|f| f.lidar.len()).sum();
    let n2: usize = frames.iter().map(|f| f.left.len()).sum();
    let time = |f: &dyn Fn()| {
        f(); // warm-up
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        t.elapsed().as_secs_f64() / (reps * frames.len()) as f64 * 1e3
    };
    let fast = time(&|| {
        for inp in &inputs {
            black_box(match_and_fuse(black_box(inp), &cfg));
        }
    });
    let slow = time(&|| {
        for f in frames {
            black_box(naive(black_box(f), &cfg));
        }
    });
    println!(
        "{name}: {} frames ({:.1} LiDAR boxes, {:.1} 2D boxes a frame), outputs agree on {agree}/{} frames",
        frames.len(),
        nl as f64 / frames.len() as f64,
        n2 as f64 / frames.len() as f64,
        frames.len()
    );
    println!("  match_and_fuse  {fast:.4} ms/frame   (goal < 0.2 ms)");
    println!("  naive reference {slow:.4} ms/frame   ratio {:.2}x", slow / fast);
}

fn main() {
    let root = data_root();
    if !root.join("kitti").is_dir() {
        eprintln!("no KITTI data at {} (set HLCF_SHARED): nothing to benchmark", root.display());
        return;
    }
    // Single thread by construction (nothing here spawns threads).
    bench("kitti/training GT (14 real frames)", &gt_frames(&root), 2000);
    if root.join("kitti_val_dev").is_dir() {
        bench("DEV hxb_car_3d + cascade_rcnn_car_2d", &dev_frames(&root), 5);
    }
}
