//! Detection Recovery per frame on the 14 real KITTI frames, single thread.
//!
//! `cargo bench -p hlcf-fusion --bench recovery` (KITTI root: `HLCF_KITTI_ROOT`, default
//! ../shared/data/kitti). Inputs as the authors build training data: left boxes = label_2 boxes of
//! the three classes, right boxes = the GT boxes projected into P3; all of them go to recovery
//! (as if the LiDAR branch had missed every object). The frustum crop runs on the WHOLE velodyne
//! cloud (~100k points; the FOV- and range-filtered one is timed too). The localizer is excluded
//! (a trivial one: the class anchor at the frustum points' mean), and the geometric baseline
//! localizer is timed on its own. Baseline in the same run: the same `recover` with a naive
//! crop (per pair, every point projected separately in f64 through `Calib::project`).

#[path = "../tests/recovery_common/mod.rs"]
mod recovery_common;

use fusion::localizer::{Frustum, GeometricBaseline, Localizer, ANCHOR_SIZES};
use point_ops::crop::{CpuPointOps, PointOps};
use fusion::recovery::{recover, RecoveryConfig, RecoveryInput};
use geometry::{Box2d, Box3d, Calib, Det2d, View};
use nalgebra::Vector3;
use recovery_common::*;
use std::hint::black_box;
use std::time::Instant;

/// The naive reference crop.
struct NaiveOps;
impl PointOps for NaiveOps {
    fn frustum_crop(&self, points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Vec<Vec<u32>> {
        let inside = |b: &Box2d, u: f64, v: f64| u >= b.x1 && u <= b.x2 && v >= b.y1 && v <= b.y2;
        pairs
            .iter()
            .map(|(l, r)| {
                let mut out = Vec::new();
                for (i, p) in points.iter().enumerate() {
                    let x = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                    let (ul, vl, dl) = calib.project(View::Left, x);
                    let (ur, vr, dr) = calib.project(View::Right, x);
                    if dl > 0.0 && dr > 0.0 && inside(l, ul, vl) && inside(r, ur, vr) {
                        out.push(i as u32);
                    }
                }
                out
            })
            .collect()
    }
    fn points_in_boxes(&self, points: &[[f32; 4]], boxes: &[Box3d]) -> (Vec<u32>, Vec<i32>) {
        CpuPointOps.points_in_boxes(points, boxes)
    }
}

/// Localizer stand-in: the class anchor at the mean of the frustum's points.
struct Trivial;
impl Localizer for Trivial {
    fn localize(&self, f: &Frustum) -> Result<Option<Box3d>, String> {
        let n = f.points.len() as f64;
        let (mut x, mut y, mut z) = (0.0, 0.0, 0.0);
        for p in &f.points {
            x += p[0] as f64;
            y += p[1] as f64;
            z += p[2] as f64;
        }
        let [l, w, h] = ANCHOR_SIZES[f.class.index()];
        Ok(Some(Box3d { x: x / n, y: y / n, z: z / n - h * 0.5, l, w, h, yaw: 0.0 }))
    }
}

/// Median seconds of `f` over enough repetitions to fill about `budget` seconds (at least 5).
fn time<R>(budget: f64, mut f: impl FnMut() -> R) -> f64 {
    let t0 = Instant::now();
    black_box(f());
    let once = t0.elapsed().as_secs_f64().max(1e-7);
    let reps = ((budget / once) as usize).clamp(5, 2000);
    let mut v: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed().as_secs_f64()
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let Some(root) = testdata::shared("data/kitti") else { return };
    let root = kitti::KittiRoot::new(&root).expect("KITTI root");
    let ids = root.frame_ids().expect("frame ids");
    let cfg = RecoveryConfig::default();
    println!("Detection Recovery per frame, single thread, localizer excluded (median of repetitions)");
    println!(
        "columns: points = whole velodyne cloud, fov = range+FOV-filtered cloud, fr.pts = points in the frustums,"
    );
    println!("  crop = PointOps::frustum_crop alone (whole cloud), recover = the whole of recover() (whole cloud),");
    println!(
        "  fov recover = recover() on the filtered cloud, baseline = extra time of the geometric baseline localizer"
    );
    println!(
        "{:>6} {:>7} {:>6} {:>5} {:>5} {:>6} | {:>8} {:>8} {:>6} | {:>8} {:>8} {:>6} | {:>8} {:>8} | {:>8}",
        "frame",
        "points",
        "fov",
        "pairs",
        "kept",
        "fr.pts",
        "crop us",
        "naive",
        "ratio",
        "recov us",
        "naive",
        "ratio",
        "fov us",
        "naive",
        "base us"
    );
    let (mut sf, mut sn, mut sff, mut sfn, mut sb, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0);
    let (mut sc, mut scn) = (0.0, 0.0);
    let mut worst: f64 = 0.0;
    for id in &ids {
        let fd = load(&root, id);
        let all: Vec<usize> = (0..fd.objects.len()).collect();
        let (l, r, _): (Vec<Det2d>, Vec<Det2d>, _) = dets_of(&fd.objects, &all);
        if l.is_empty() {
            println!("{id:>6}: no objects of the three classes in view of both images, skipped");
            continue;
        }
        fn mk<'a>(fd: &'a FrameData, points: &'a [[f32; 4]], l: &'a [Det2d], r: &'a [Det2d]) -> RecoveryInput<'a> {
            RecoveryInput {
                calib: &fd.calib,
                left_size: fd.left_size,
                right_size: fd.right_size,
                points,
                left: l,
                right: r,
            }
        }
        let (raw_in, fov_in) = (mk(&fd, &fd.raw, &l, &r), mk(&fd, &fd.points, &l, &r));
        let out_fast = recover(&raw_in, &cfg, &CpuPointOps, &Trivial);
        let out_naive = recover(&raw_in, &cfg, &NaiveOps, &Trivial);
        assert_eq!(out_fast.dets, out_naive.dets, "frame {id}: fast and naive crops disagree");
        let pairs: Vec<(Box2d, Box2d)> =
            fusion::recovery::pair_boxes(&fd.calib, fd.left_size, fd.right_size, &l, &r, &cfg)
                .iter()
                .map(|&(a, b)| (l[a].bbox.enlarge(cfg.enlarge), r[b].bbox.enlarge(cfg.enlarge)))
                .collect();
        let fr_pts: usize = CpuPointOps.frustum_crop(&fd.raw, &fd.calib, &pairs).iter().map(Vec::len).sum();
        let tc = time(0.2, || CpuPointOps.frustum_crop(&fd.raw, &fd.calib, &pairs));
        let tcn = time(0.2, || NaiveOps.frustum_crop(&fd.raw, &fd.calib, &pairs));
        let tf = time(0.3, || recover(&raw_in, &cfg, &CpuPointOps, &Trivial));
        let tn = time(0.3, || recover(&raw_in, &cfg, &NaiveOps, &Trivial));
        let tff = time(0.2, || recover(&fov_in, &cfg, &CpuPointOps, &Trivial));
        let tfn = time(0.2, || recover(&fov_in, &cfg, &NaiveOps, &Trivial));
        // The geometric baseline alone, on this frame's frustums.
        let base = GeometricBaseline::default();
        let tb = time(0.1, || recover(&fov_in, &cfg, &CpuPointOps, &base)) - tff;
        println!(
            "{id:>6} {:>7} {:>6} {:>5} {:>5} {:>6} | {:>8.1} {:>8.1} {:>5.1}x | {:>8.1} {:>8.1} {:>5.1}x | {:>8.1} {:>8.1} | {:>8.1}",
            fd.raw.len(),
            fd.points.len(),
            out_fast.stats.pairs,
            out_fast.stats.frustums_kept,
            fr_pts,
            tc * 1e6,
            tcn * 1e6,
            tcn / tc,
            tf * 1e6,
            tn * 1e6,
            tn / tf,
            tff * 1e6,
            tfn * 1e6,
            tb.max(0.0) * 1e6
        );
        sc += tc;
        scn += tcn;
        sf += tf;
        sn += tn;
        sff += tff;
        sfn += tfn;
        sb += tb.max(0.0);
        worst = worst.max(tf);
        n += 1;
    }
    let k = n as f64;
    println!(
        "mean over {n} frames: frustum crop of the whole cloud {:.1} us (naive {:.1} us, {:.1}x faster)",
        sc / k * 1e6,
        scn / k * 1e6,
        scn / sc
    );
    println!(
        "mean over {n} frames: recover() on the whole cloud {:.1} us (naive {:.1} us, {:.1}x faster), worst frame {:.1} us; \
         FOV cloud {:.1} us (naive {:.1} us, {:.1}x); geometric baseline localizer {:.1} us; goal < 1000 us",
        sf / k * 1e6,
        sn / k * 1e6,
        sn / sf,
        worst * 1e6,
        sff / k * 1e6,
        sfn / k * 1e6,
        sfn / sff,
        sb / k * 1e6
    );
}
