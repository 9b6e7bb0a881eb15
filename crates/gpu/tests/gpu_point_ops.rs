//! The WGSL kernels on wgpu (lavapipe in CI) agree exactly with the CPU twin in the point_ops crate.

mod common;

use point_ops::crop::{CpuPointOps, PointOps};
use geometry::{Box2d, Box3d};
use gpu::GpuPointOps;
use rand::{Rng, SeedableRng};
use std::sync::OnceLock;

/// The kernels on the test process's GPU, or `None` where a skip is allowed.
fn gpu() -> Option<&'static GpuPointOps> {
    static OPS: OnceLock<Option<GpuPointOps>> = OnceLock::new();
    OPS.get_or_init(|| common::gpu_context().map(GpuPointOps::new)).as_ref()
}

fn roots() -> Vec<kitti::KittiRoot> {
    let mut r = vec![kitti::KittiRoot::new(&testdata::sample_root()).unwrap()];
    r.extend(testdata::shared("data/kitti").map(|p| kitti::KittiRoot::new(&p).unwrap()));
    r
}

fn assert_same(gpu: &GpuPointOps, points: &[[f32; 4]], calib: &geometry::Calib, pairs: &[(Box2d, Box2d)], boxes: &[Box3d], what: &str) -> usize {
    // The strict calls: the GPU's own answer or an error, never the CPU twin's.
    let g = gpu.try_frustum_crop(points, calib, pairs).unwrap_or_else(|e| panic!("{what}: GPU frustum crop: {e}"));
    let c = CpuPointOps.frustum_crop(points, calib, pairs);
    assert_eq!(g.len(), pairs.len());
    for (k, (a, b)) in g.iter().zip(&c).enumerate() {
        if a != b {
            let only_gpu: Vec<&u32> = a.iter().filter(|i| b.binary_search(i).is_err()).take(5).collect();
            let only_cpu: Vec<&u32> = b.iter().filter(|i| a.binary_search(i).is_err()).take(5).collect();
            panic!("{what}: frustum {k} differs ({} GPU vs {} CPU points; only GPU {only_gpu:?}, only CPU {only_cpu:?})", a.len(), b.len());
        }
    }
    let (gc, gf) = gpu.try_points_in_boxes(points, boxes).unwrap_or_else(|e| panic!("{what}: GPU points in boxes: {e}"));
    let (cc, cf) = CpuPointOps.points_in_boxes(points, boxes);
    assert!(gc == cc, "{what}: per-box counts differ at box {:?}", gc.iter().zip(&cc).position(|(a, b)| a != b));
    assert!(gf == cf, "{what}: per-point box indices differ at point {:?}", gf.iter().zip(&cf).position(|(a, b)| a != b));
    c.iter().map(|v| v.len()).sum::<usize>() + cc.iter().map(|&v| v as usize).sum::<usize>()
}

#[test]
fn sum_of_2_pow_20_ones_is_exact() {
    let Some(g) = gpu() else { return };
    assert_eq!(g.context().sum_ones(1 << 20), 1 << 20);
    assert_eq!(g.context().sum_ones(1000), 1000);
}

#[test]
fn gpu_equals_cpu_on_real_frames_with_gt_and_random_boxes() {
    let Some(g) = gpu() else { return };
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut frames = 0;
    for root in roots() {
        for id in root.frame_ids().unwrap() {
            let calib = root.calib(&id).unwrap();
            let size = root.left_size(&id).unwrap();
            let points = root.points(&id).unwrap();
            let labels = root.labels(&id).unwrap().unwrap();
            let (pairs, boxes) = common::gt_inputs(&labels, &calib, size);
            let hits = assert_same(g, &points, &calib, &pairs, &boxes, &format!("{id} GT"));
            assert!(hits > 0, "{id}: the GT boxes must hold points");
            // 1000 random 2D pairs (some past the image border) and 1000 random 3D boxes.
            let (w, h) = (size.w(), size.h());
            let pairs: Vec<(Box2d, Box2d)> = (0..1000)
                .map(|_| {
                    let x1 = rng.random_range(-50.0..w);
                    let y1 = rng.random_range(-50.0..h);
                    let l = Box2d::new(x1, y1, x1 + rng.random_range(1.0..400.0), y1 + rng.random_range(1.0..200.0));
                    let d = rng.random_range(0.0..80.0);
                    (l, Box2d::new(l.x1 - d, l.y1, l.x2 - d, l.y2))
                })
                .collect();
            let boxes: Vec<Box3d> = (0..1000)
                .map(|_| Box3d {
                    x: rng.random_range(-70.0..70.0),
                    y: rng.random_range(-40.0..40.0),
                    z: rng.random_range(-3.0..1.0),
                    l: rng.random_range(0.3..8.0),
                    w: rng.random_range(0.3..3.0),
                    h: rng.random_range(0.5..3.0),
                    yaw: rng.random_range(-3.2..3.2),
                })
                .collect();
            assert_same(g, &points, &calib, &pairs, &boxes, &format!("{id} random"));
            frames += 1;
        }
    }
    assert!(frames >= 1);
}

#[test]
fn edge_cases() {
    let Some(g) = gpu() else { return };
    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let calib = root.calib("000107").unwrap();
    let size = root.left_size("000107").unwrap();
    let points = root.points("000107").unwrap();
    let whole = Box2d::new(0.0, 0.0, size.w(), size.h());
    let gt: Vec<Box3d> = root.labels("000107").unwrap().unwrap().iter().filter(|o| o.class().is_some()).map(|o| o.box3d(&calib)).collect();

    // No points, no boxes.
    assert_eq!(g.try_frustum_crop(&[], &calib, &[(whole, whole)]).unwrap(), vec![Vec::<u32>::new()]);
    assert!(g.try_frustum_crop(&points, &calib, &[]).unwrap().is_empty());
    assert_eq!(g.try_points_in_boxes(&[], &gt).unwrap(), (vec![0; gt.len()], vec![]));
    assert_eq!(g.try_points_in_boxes(&points[..10], &[]).unwrap(), (vec![], vec![-1; 10]));

    // Whole-image boxes touching the border: exactly the points in both views' fields of view;
    // points behind the camera (half the sweep) never count.
    let n = assert_same(g, &points, &calib, &[(whole, whole)], &gt, "whole image");
    assert!(n > 10_000);
    let behind: Vec<[f32; 4]> = points.iter().filter(|p| p[0] < -1.0).copied().collect();
    assert!(!behind.is_empty());
    assert_eq!(g.try_frustum_crop(&behind, &calib, &[(whole, whole)]).unwrap(), vec![Vec::<u32>::new()]);

    // Sizes that are not multiples of the workgroup size.
    for n in [1usize, 255, 257, 1000, 65_537] {
        let pts: Vec<[f32; 4]> = points.iter().cycle().take(n).copied().collect();
        assert_same(g, &pts, &calib, &[(whole, whole), (whole.enlarge(-0.5), whole)], &gt, &format!("N = {n}"));
    }

    // N = 2^20 + 12345: more points than one dispatch covers (4096 x 256), so the kernels loop.
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let big: Vec<[f32; 4]> = (0..(1 << 20) + 12_345)
        .map(|_| [rng.random_range(-5.0..70.0), rng.random_range(-40.0..40.0), rng.random_range(-3.0..2.0), rng.random_range(0.0..1.0)])
        .collect();
    let pairs = [(whole, whole), (Box2d::new(600.0, 150.0, 700.0, 250.0), Box2d::new(550.0, 150.0, 650.0, 250.0))];
    let n = assert_same(g, &big, &calib, &pairs, &gt, "N = 2^20 + 12345");
    assert!(n > 100_000);

    // Buffers are reused: a small frame after a big one is still exact.
    assert_same(g, &points[..300], &calib, &pairs, &gt, "small after big");
}

#[test]
fn a_forced_fallback_is_counted_and_the_strict_calls_refuse_it() {
    let Some(g) = gpu() else { return };
    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let calib = root.calib("000107").unwrap();
    let size = root.left_size("000107").unwrap();
    let points = root.points("000107").unwrap();
    let labels = root.labels("000107").unwrap().unwrap();
    let (pairs, boxes) = common::gt_inputs(&labels, &calib, size);
    // The shared device, with a binding cap far below the sweep's size: the GPU cannot take it.
    let small = GpuPointOps::new(g.context().clone()).with_max_binding(1024);
    let err = small.try_frustum_crop(&points, &calib, &pairs).unwrap_err();
    assert!(err.to_string().contains("more than one GPU binding holds"), "{err}");
    assert!(small.try_points_in_boxes(&points, &boxes).is_err());
    assert_eq!(small.fallbacks(), 0, "the strict calls never fall back");
    // The trait's calls answer with the CPU twin, and say so in the count.
    assert_eq!(small.frustum_crop(&points, &calib, &pairs), CpuPointOps.frustum_crop(&points, &calib, &pairs));
    assert_eq!(small.points_in_boxes(&points, &boxes), CpuPointOps.points_in_boxes(&points, &boxes));
    assert_eq!(small.fallbacks(), 2);
    assert_eq!(PointOps::fallbacks(&small), 2);
    // A few points still fit: the GPU answers and nothing more is counted.
    let few = &points[..20];
    assert_eq!(small.frustum_crop(few, &calib, &pairs[..1]), CpuPointOps.frustum_crop(few, &calib, &pairs[..1]));
    assert_eq!(small.fallbacks(), 2);
}
