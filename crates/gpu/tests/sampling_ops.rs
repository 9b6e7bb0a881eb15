//! The sampling kernels (farthest point sampling, ball query, three-NN) on wgpu (lavapipe in CI)
//! agree exactly with the CPU twin in the point_ops crate: indices equal, distances bit-equal.

mod common;

use point_ops::crop::{CpuPointOps, PointOps};
use point_ops::sampling::{CpuSamplingOps, SamplingError, SamplingOps};
use gpu::{GpuSamplingOps, SamplingGpuError};
use rand::{Rng, SeedableRng};
use std::sync::OnceLock;

/// The kernels on the test process's GPU, or `None` where a skip is allowed.
fn gpu() -> Option<&'static GpuSamplingOps> {
    static OPS: OnceLock<Option<GpuSamplingOps>> = OnceLock::new();
    OPS.get_or_init(|| common::gpu_context().map(GpuSamplingOps::new)).as_ref()
}

fn bits(d: &[[f32; 3]]) -> Vec<[u32; 3]> {
    d.iter().map(|v| [v[0].to_bits(), v[1].to_bits(), v[2].to_bits()]).collect()
}

fn first_diff<T: PartialEq>(a: &[T], b: &[T]) -> Option<usize> {
    a.iter().zip(b).position(|(x, y)| x != y)
}

/// FPS with the strict GPU call against the CPU twin; returns the samples.
fn same_fps(g: &GpuSamplingOps, pts: &[[f32; 3]], batch: usize, npoint: usize, what: &str) -> Vec<u32> {
    let gv = g.try_furthest_point_sample(pts, batch, npoint).unwrap_or_else(|e| panic!("{what}: GPU FPS: {e}"));
    let cv = CpuSamplingOps.furthest_point_sample(pts, batch, npoint).unwrap();
    assert_eq!(gv.len(), batch * npoint, "{what}");
    assert!(gv == cv, "{what}: FPS differs at {:?}", first_diff(&gv, &cv));
    cv
}

#[allow(clippy::too_many_arguments)]
fn same_ball(g: &GpuSamplingOps, pts: &[[f32; 3]], ctr: &[[f32; 3]], batch: usize, r0: f32, r1: f32, ns: usize, what: &str) -> Vec<u32> {
    let gv = g.try_ball_query(pts, ctr, batch, r0, r1, ns).unwrap_or_else(|e| panic!("{what}: GPU ball query: {e}"));
    let cv = CpuSamplingOps.ball_query(pts, ctr, batch, r0, r1, ns).unwrap();
    assert_eq!(gv.len(), ctr.len() * ns, "{what}");
    assert!(gv == cv, "{what}: ball query differs at {:?}", first_diff(&gv, &cv));
    cv
}

fn same_nn(g: &GpuSamplingOps, unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize, what: &str) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let (gd, gi) = g.try_three_nn(unknown, known, batch).unwrap_or_else(|e| panic!("{what}: GPU three nn: {e}"));
    let (cd, ci) = CpuSamplingOps.three_nn(unknown, known, batch).unwrap();
    assert!(gi == ci, "{what}: three-NN indices differ at {:?}", first_diff(&gi, &ci));
    assert!(bits(&gd) == bits(&cd), "{what}: three-NN distances differ at {:?}", first_diff(&bits(&gd), &bits(&cd)));
    (cd, ci)
}

/// Gather `idx` (per batch element, `per` of them) from clouds of `n` points.
fn gather(pts: &[[f32; 3]], n: usize, idx: &[u32], per: usize) -> Vec<[f32; 3]> {
    idx.iter().enumerate().map(|(j, &i)| pts[(j / per) * n + i as usize]).collect()
}

/// The frustums of the ground-truth pairs of a frame, each resampled to 1024 points (with
/// replacement where it has fewer, as the release does: duplicates make ties).
fn frustums(root: &kitti::KittiRoot, id: &str, rng: &mut impl Rng) -> Vec<[f32; 3]> {
    let calib = root.calib(id).unwrap();
    let size = root.left_size(id).unwrap();
    let points = root.points(id).unwrap();
    let labels = root.labels(id).unwrap().unwrap();
    let (pairs, _) = common::gt_inputs(&labels, &calib, size);
    let mut out = Vec::new();
    for f in CpuPointOps.frustum_crop(&points, &calib, &pairs) {
        if f.is_empty() {
            continue;
        }
        for j in 0..1024 {
            let i = if f.len() >= 1024 { f[j * f.len() / 1024] } else { f[rng.random_range(0..f.len())] };
            let p = points[i as usize];
            out.push([p[0], p[1], p[2]]);
        }
    }
    out
}

/// One PointNet++ set-abstraction and feature-propagation pass's ops on `batch` clouds of `n`.
fn pointnet_pass(g: &GpuSamplingOps, pts: &[[f32; 3]], batch: usize, n: usize, what: &str) {
    for npoint in [128, 32.min(n)] {
        let idx = same_fps(g, pts, batch, npoint, &format!("{what} FPS {npoint}"));
        let centres = gather(pts, n, &idx, npoint);
        for (r0, r1, ns) in [(0.0, 0.2, 32), (0.0, 0.4, 64), (0.0, 0.8, 128), (0.2, 0.8, 16), (0.0, 3.0, 2000)] {
            same_ball(g, pts, &centres, batch, r0, r1, ns, &format!("{what} ball {r0}-{r1} x {ns}"));
        }
        let (d, _) = same_nn(g, pts, &centres, batch, &format!("{what} three-NN to {npoint}"));
        assert!(d.iter().all(|v| v[0] <= v[1] && v[1] <= v[2] && v[2].is_finite()));
    }
}

#[test]
fn gpu_equals_cpu_on_real_frustums_of_1024_points() {
    let Some(g) = gpu() else { return };
    let mut rng = rand::rngs::StdRng::seed_from_u64(13);
    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let pts = frustums(&root, "000107", &mut rng);
    let batch = pts.len() / 1024;
    assert!(batch >= 3, "000107 has several GT frustums, got {batch}");
    pointnet_pass(g, &pts, batch, 1024, "000107");
    // npoint == N on real points (with the resampling's duplicates).
    let all = same_fps(g, &pts, batch, 1024, "000107 FPS 1024");
    assert!(all.chunks(1024).all(|c| c[0] == 0));
    // The other real frames, where present.
    if let Some(p) = testdata::shared("data/kitti") {
        let root = kitti::KittiRoot::new(&p).unwrap();
        for id in root.frame_ids().unwrap().into_iter().take(4) {
            let pts = frustums(&root, &id, &mut rng);
            if !pts.is_empty() {
                pointnet_pass(g, &pts, pts.len() / 1024, 1024, &id);
            }
        }
    }
}

#[test]
fn gpu_equals_cpu_on_random_clouds_with_duplicates() {
    let Some(g) = gpu() else { return };
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    // Coordinates on a coarse grid: many equal distances, and duplicate points.
    for n in [1usize, 2, 3, 5, 255, 257, 1000, 1023, 1024, 1025, 3000] {
        let batch = 3;
        let pts: Vec<[f32; 3]> = (0..batch * n)
            .map(|_| [rng.random_range(-4..4) as f32 * 0.5, rng.random_range(-4..4) as f32 * 0.5, rng.random_range(-2..2) as f32 * 0.25])
            .collect();
        let what = format!("grid N = {n}");
        let npoint = n.min(64);
        let idx = same_fps(g, &pts, batch, npoint, &what);
        same_fps(g, &pts, batch, n.min(1100), &format!("{what}, npoint = N"));
        // More samples than points, as the released box net asks (32 of 16): index 0 repeats.
        let over = same_fps(g, &pts, batch, n + 7, &format!("{what}, npoint = N + 7"));
        assert!(over.chunks(n + 7).all(|c| c[n..].iter().all(|&i| i == 0)), "{what}: {over:?}");
        let centres = gather(&pts, n, &idx, npoint);
        for (r0, r1, ns) in [(0.0, 0.5, 8), (0.5, 1.0, 300), (0.0, 1e-3, 5)] {
            same_ball(g, &pts, &centres, batch, r0, r1, ns, &format!("{what} ball {r0}-{r1}"));
        }
        same_nn(g, &pts, &centres, batch, &format!("{what} three-NN"));
        // Continuous random coordinates too.
        let pts: Vec<[f32; 3]> = (0..batch * n)
            .map(|_| [rng.random_range(-5.0..40.0), rng.random_range(-20.0..20.0), rng.random_range(-3.0..1.0)])
            .collect();
        let idx = same_fps(g, &pts, batch, npoint, &format!("continuous N = {n}"));
        let centres = gather(&pts, n, &idx, npoint);
        same_ball(g, &pts, &centres, batch, 0.0, 2.0, 32, &format!("continuous N = {n} ball"));
        same_nn(g, &pts, &centres, batch, &format!("continuous N = {n} three-NN"));
    }
    // Fewer than 3 known points: +inf and index 0 on both.
    for m in [0usize, 1, 2, 3] {
        let known: Vec<[f32; 3]> = (0..2 * m).map(|i| [i as f32, 0.0, 0.0]).collect();
        let unknown: Vec<[f32; 3]> = (0..10).map(|i| [i as f32 * 0.3, 1.0, 0.0]).collect();
        let (d, i) = same_nn(g, &unknown, &known, 2, &format!("{m} known"));
        assert!(d.iter().all(|v| v[m.min(3)..].iter().all(|x| *x == f32::INFINITY)), "{m} known: {d:?}");
        assert!(i.iter().all(|v| v[m.min(3)..].iter().all(|x| *x == 0)));
    }
}

#[test]
fn edge_cases() {
    let Some(g) = gpu() else { return };
    // Empty batches and empty outputs.
    assert_eq!(g.try_furthest_point_sample(&[], 0, 16).unwrap(), Vec::<u32>::new());
    let pts: Vec<[f32; 3]> = (0..20).map(|i| [i as f32, (i % 3) as f32, 0.0]).collect();
    assert_eq!(g.try_furthest_point_sample(&pts, 2, 0).unwrap(), Vec::<u32>::new());
    assert_eq!(g.try_ball_query(&pts, &[], 2, 0.0, 1.0, 4).unwrap(), Vec::<u32>::new());
    assert_eq!(g.try_three_nn(&[], &pts, 2).unwrap(), (vec![], vec![]));
    // Centres without points: zeros, as the CPU twin.
    assert_eq!(same_ball(g, &[], &pts, 1, 0.0, 1.0, 3, "no points"), vec![0; 60]);
    // nsample larger than the hits: padded with the first hit.
    let got = same_ball(g, &pts, &pts[..1], 1, 0.0, 1.5, 10, "padding");
    assert_eq!(got, vec![0, 1, 0, 0, 0, 0, 0, 0, 0, 0]);
    // More batch elements than one dispatch dimension holds (65535): the FPS kernel loops.
    let batch = 70_000;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let many: Vec<[f32; 3]> = (0..batch * 6).map(|_| [rng.random_range(0..3) as f32, rng.random_range(0..3) as f32, 0.0]).collect();
    same_fps(g, &many, batch, 4, "70000 batch elements");
    // Bad inputs: the CPU twin's errors, from the strict calls and the trait's alike.
    let nan = [[0.0, f32::NAN, 0.0], [1.0, 0.0, 0.0]];
    type Case = (Result<Vec<u32>, SamplingError>, Result<Vec<u32>, SamplingGpuError>);
    let cases: Vec<Case> = vec![
        (CpuSamplingOps.furthest_point_sample(&[], 1, 1), g.try_furthest_point_sample(&[], 1, 1)),
        (CpuSamplingOps.furthest_point_sample(&nan, 1, 2), g.try_furthest_point_sample(&nan, 1, 2)),
        (CpuSamplingOps.furthest_point_sample(&pts, 3, 2), g.try_furthest_point_sample(&pts, 3, 2)),
        (CpuSamplingOps.ball_query(&pts, &pts, 1, 0.0, 1.0, 0), g.try_ball_query(&pts, &pts, 1, 0.0, 1.0, 0)),
        (CpuSamplingOps.ball_query(&pts, &nan, 1, 0.0, 1.0, 2), g.try_ball_query(&pts, &nan, 1, 0.0, 1.0, 2)),
        (CpuSamplingOps.ball_query(&pts, &pts, 1, 1.0, 1.0, 2), g.try_ball_query(&pts, &pts, 1, 1.0, 1.0, 2)),
    ];
    for (k, (c, gv)) in cases.into_iter().enumerate() {
        let c = c.unwrap_err();
        match gv {
            // (as text: the NaN case holds a NaN, never equal to itself)
            Err(SamplingGpuError::Input(e)) => assert_eq!(e.to_string(), c.to_string(), "case {k}"),
            other => panic!("case {k}: expected the input error {c}, got {other:?}"),
        }
    }
    assert!(matches!(g.furthest_point_sample(&nan, 1, 2), Err(SamplingError::BadCoordinate { index: 0, .. })));
    assert_eq!(g.fallbacks(), 0);
    assert!(matches!(g.try_three_nn(&nan, &pts, 1), Err(SamplingGpuError::Input(SamplingError::BadCoordinate { .. }))));
    // More samples than points is no error (mmcv's behaviour): index 0 repeats on both.
    let over = same_fps(g, &pts, 1, 21, "21 of 20");
    assert_eq!(over[20], 0);
    // Buffers are reused: a small call after a big one is still exact.
    same_fps(g, &pts, 2, 10, "small after big");
}

#[test]
fn a_forced_fallback_is_counted_and_the_strict_calls_refuse_it() {
    let Some(g) = gpu() else { return };
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    let pts: Vec<[f32; 3]> = (0..2048).map(|_| [rng.random_range(0.0..10.0), rng.random_range(0.0..10.0), 0.0]).collect();
    let ctr = &pts[..64];
    // The shared device, with a binding cap far below the input's size.
    let small = GpuSamplingOps::new(g.context().clone()).with_max_binding(1024);
    let err = small.try_furthest_point_sample(&pts, 2, 16).unwrap_err();
    assert!(matches!(err, SamplingGpuError::Gpu(_)) && err.to_string().contains("more than one GPU binding holds"), "{err}");
    assert!(matches!(small.try_ball_query(&pts, ctr, 1, 0.0, 1.0, 8), Err(SamplingGpuError::Gpu(_))));
    assert!(matches!(small.try_three_nn(&pts, ctr, 1), Err(SamplingGpuError::Gpu(_))));
    assert_eq!(small.fallbacks(), 0, "the strict calls never fall back");
    // The trait's calls answer with the CPU twin, and say so in the count.
    assert_eq!(small.furthest_point_sample(&pts, 2, 16), CpuSamplingOps.furthest_point_sample(&pts, 2, 16));
    assert_eq!(small.ball_query(&pts, ctr, 1, 0.0, 1.0, 8), CpuSamplingOps.ball_query(&pts, ctr, 1, 0.0, 1.0, 8));
    assert_eq!(small.three_nn(&pts, ctr, 1), CpuSamplingOps.three_nn(&pts, ctr, 1));
    assert_eq!(small.fallbacks(), 3);
    assert_eq!(SamplingOps::fallbacks(&small), 3);
    // An input error is not a fallback.
    assert!(small.furthest_point_sample(&[[f32::NAN, 0.0, 0.0]], 1, 1).is_err());
    assert_eq!(small.fallbacks(), 3);
    // A few points still fit: the GPU answers and nothing more is counted.
    assert_eq!(small.furthest_point_sample(&pts[..20], 1, 5), CpuSamplingOps.furthest_point_sample(&pts[..20], 1, 5));
    assert_eq!(small.fallbacks(), 3);
}
