//! CpuPointOps on the 14 real KITTI frames: bit-exact agreement with a literal transcription of
//! the documented f32 arithmetic (what a GPU twin must also match), agreement with a naive f64
//! projection up to points on a box edge, and points-in-boxes against `Box3d::contains`.

#[path = "../../fusion/tests/recovery_common/mod.rs"]
mod recovery_common;

use point_ops::crop::{projection_matrices_f32, BoxParamsF32, CpuPointOps, ImageBoxF32, PointOps};
use geometry::{Box2d, Box3d, Calib, View};
use nalgebra::Vector3;
use recovery_common::*;

const FRAMES: [&str; 14] = [
    "000000", "000001", "000002", "000003", "000004", "000005", "000006", "000007", "000008", "000009", "000076",
    "000107", "000142", "000217",
];

/// The frames' (enlarged) GT box pairs, plus a few large and overlapping boxes so that every
/// frame has several pairs and many points inside them.
fn pairs_of(fd: &FrameData) -> Vec<(Box2d, Box2d)> {
    let mut pairs: Vec<(Box2d, Box2d)> =
        fd.objects.iter().filter_map(|o| Some((o.left.enlarge(0.05), o.right?.enlarge(0.05)))).collect();
    let (w, h) = (fd.left_size.w(), fd.left_size.h());
    pairs.push((Box2d::new(0.0, 0.0, w, h), Box2d::new(0.0, 0.0, w, h)));
    pairs.push((Box2d::new(w * 0.3, h * 0.4, w * 0.6, h * 0.9), Box2d::new(w * 0.28, h * 0.4, w * 0.58, h * 0.9)));
    pairs.push((Box2d::new(w * 0.5, h * 0.3, w * 0.9, h * 0.7), Box2d::new(w * 0.45, h * 0.3, w * 0.85, h * 0.7)));
    pairs
}

/// A literal transcription of the arithmetic contract in `point_ops`' documentation: per pair,
/// per point, no shortcuts.
fn spec_frustum_crop(points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Vec<Vec<u32>> {
    let m = projection_matrices_f32(calib);
    let q = |m: &[f32; 12], p: &[f32; 4], i: usize| {
        ((m[4 * i] * p[0] + m[4 * i + 1] * p[1]) + m[4 * i + 2] * p[2]) + m[4 * i + 3]
    };
    let inside = |b: &ImageBoxF32, q0: f32, q1: f32, q2: f32| {
        b.x1 * q2 <= q0 && q0 <= b.x2 * q2 && b.y1 * q2 <= q1 && q1 <= b.y2 * q2
    };
    pairs
        .iter()
        .map(|(l, r)| {
            let (bl, br) = (ImageBoxF32::new(l), ImageBoxF32::new(r));
            (0..points.len() as u32)
                .filter(|&i| {
                    let p = &points[i as usize];
                    let (l0, l1, l2) = (q(&m[0], p, 0), q(&m[0], p, 1), q(&m[0], p, 2));
                    let (r0, r1, r2) = (q(&m[1], p, 0), q(&m[1], p, 1), q(&m[1], p, 2));
                    l2 > 0.0 && r2 > 0.0 && inside(&bl, l0, l1, l2) && inside(&br, r0, r1, r2)
                })
                .collect()
        })
        .collect()
}

/// The naive f64 reference: project every point through `Calib::project` and divide.
fn naive_f64(points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Vec<Vec<u32>> {
    let inside = |b: &Box2d, u: f64, v: f64| u >= b.x1 && u <= b.x2 && v >= b.y1 && v <= b.y2;
    pairs
        .iter()
        .map(|(l, r)| {
            (0..points.len() as u32)
                .filter(|&i| {
                    let p = &points[i as usize];
                    let x = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                    let (ul, vl, dl) = calib.project(View::Left, x);
                    let (ur, vr, dr) = calib.project(View::Right, x);
                    dl > 0.0 && dr > 0.0 && inside(l, ul, vl) && inside(r, ur, vr)
                })
                .collect()
        })
        .collect()
}

#[test]
fn frustum_crop_is_bit_exact_with_the_documented_arithmetic_on_14_real_frames() {
    let mut total = 0;
    for id in FRAMES {
        let Some(root) = kitti_root_with(id) else { continue };
        let fd = load(&root, id);
        let pairs = pairs_of(&fd);
        for points in [&fd.raw, &fd.points] {
            let got = CpuPointOps.frustum_crop(points, &fd.calib, &pairs);
            assert_eq!(got, spec_frustum_crop(points, &fd.calib, &pairs), "frame {id}");
            for g in &got {
                assert!(g.windows(2).all(|w| w[0] < w[1]), "ascending");
            }
            total += got.iter().map(Vec::len).sum::<usize>();
        }
    }
    assert!(total > 10_000, "the pairs must select many points ({total})");
}

#[test]
fn frustum_crop_agrees_with_a_naive_f64_projection_except_on_box_edges() {
    let (mut differ, mut total) = (0usize, 0usize);
    for id in FRAMES {
        let Some(root) = kitti_root_with(id) else { continue };
        let fd = load(&root, id);
        let pairs = pairs_of(&fd);
        let got = CpuPointOps.frustum_crop(&fd.raw, &fd.calib, &pairs);
        let want = naive_f64(&fd.raw, &fd.calib, &pairs);
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            total += w.len();
            let gs: std::collections::BTreeSet<u32> = g.iter().copied().collect();
            let ws: std::collections::BTreeSet<u32> = w.iter().copied().collect();
            for &i in gs.symmetric_difference(&ws) {
                differ += 1;
                // Such a point must lie within f32 rounding (1e-3 px) of an edge of a box.
                let p = fd.raw[i as usize];
                let x = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let near = [(View::Left, &pairs[k].0), (View::Right, &pairs[k].1)].iter().any(|(v, b)| {
                    let (u, vv, _) = fd.calib.project(*v, x);
                    [u - b.x1, u - b.x2, vv - b.y1, vv - b.y2].iter().any(|d| d.abs() < 1e-3)
                });
                assert!(near, "frame {id} pair {k} point {i} differs away from any edge");
            }
        }
    }
    println!("f32 vs f64: {differ} boundary points differ out of {total} selected");
    assert!(differ * 10_000 <= total, "{differ} of {total}");
}

#[test]
fn frustum_crop_handles_empty_nan_and_behind_camera_inputs() {
    let fd = load(&kitti_root_with("000107").expect("the shipped sample holds 000107"), "000107");
    let full = Box2d::new(0.0, 0.0, 1242.0, 375.0);
    assert!(CpuPointOps.frustum_crop(&fd.raw, &fd.calib, &[]).is_empty());
    assert_eq!(CpuPointOps.frustum_crop(&[], &fd.calib, &[(full, full)]), vec![Vec::<u32>::new()]);
    let pts = [
        [f32::NAN, 0.0, 0.0, 0.0],
        [10.0, f32::NAN, 0.0, 0.0],
        [f32::INFINITY, 0.0, 0.0, 0.0],
        [-10.0, 0.0, 0.0, 0.0], // behind
        [10.0, 0.0, -1.0, 0.0], // in view
    ];
    let nan_box = Box2d::new(f64::NAN, 0.0, 1242.0, 375.0);
    let got = CpuPointOps.frustum_crop(
        &pts,
        &fd.calib,
        &[(full, full), (nan_box, full), (full, Box2d::new(5.0, 5.0, 5.0, 5.0))],
    );
    assert_eq!(got, vec![vec![4], vec![], vec![]]);
}

#[test]
fn points_in_boxes_matches_box3d_contains_on_real_frames() {
    let mut inside_total = 0;
    for id in FRAMES {
        let Some(root) = kitti_root_with(id) else { continue };
        let fd = load(&root, id);
        let mut boxes: Vec<Box3d> = fd.objects.iter().map(|o| o.box3d).collect();
        // Overlapping boxes: "first box containing it" must be the lowest index.
        boxes.extend(boxes.clone().iter().map(|b| Box3d { l: b.l * 1.5, w: b.w * 1.5, yaw: b.yaw + 0.3, ..*b }));
        let (counts, first) = CpuPointOps.points_in_boxes(&fd.raw, &boxes);
        assert_eq!((counts.len(), first.len()), (boxes.len(), fd.raw.len()));
        let params: Vec<BoxParamsF32> = boxes.iter().map(BoxParamsF32::new).collect();
        let mut want_counts = vec![0u32; boxes.len()];
        let mut f64_differs = 0;
        for (i, p) in fd.raw.iter().enumerate() {
            let mut want_first = -1;
            for (k, b) in params.iter().enumerate() {
                if b.contains(p[0], p[1], p[2]) {
                    want_counts[k] += 1;
                    if want_first < 0 {
                        want_first = k as i32;
                    }
                }
                let f64_in = boxes[k].contains(Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                if f64_in != b.contains(p[0], p[1], p[2]) {
                    f64_differs += 1;
                }
            }
            assert_eq!(first[i], want_first, "frame {id} point {i}");
        }
        assert_eq!(counts, want_counts, "frame {id}");
        assert!(f64_differs <= 2, "frame {id}: f32 and f64 containment differ on {f64_differs} point-box pairs");
        inside_total += counts.iter().sum::<u32>();
    }
    assert!(inside_total > 5_000, "{inside_total}");
    // Empty inputs and NaN.
    let (c, f) = CpuPointOps.points_in_boxes(&[], &[]);
    assert!(c.is_empty() && f.is_empty());
    let b = Box3d { x: 0.0, y: 0.0, z: 0.0, l: 2.0, w: 2.0, h: 2.0, yaw: 0.0 };
    let nb = Box3d { x: f64::NAN, ..b };
    let (c, f) =
        CpuPointOps.points_in_boxes(&[[0.0, 0.0, 1.0, 0.0], [f32::NAN, 0.0, 1.0, 0.0], [1.0, 1.0, 2.0, 0.0]], &[nb, b]);
    assert_eq!((c, f), (vec![0, 2], vec![1, -1, 1]));
}
