//! Geometry on synthetic inputs: rotated BEV IoU against a polygon-clipping oracle (`geo`),
//! 3D IoU, RQ decomposition, the fundamental matrix of a rectified pair, round trips.

use geo::{Area, BooleanOps, Coord, LineString, Polygon};
use geometry::*;
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};

fn geo_poly(c: [(f64, f64); 4]) -> Polygon<f64> {
    let mut pts: Vec<Coord<f64>> = c.iter().map(|&(x, y)| Coord { x, y }).collect();
    pts.push(pts[0]);
    Polygon::new(LineString::new(pts), vec![])
}

fn random_box(rng: &mut impl Rng) -> Box3d {
    Box3d {
        x: rng.random_range(-3.0..3.0),
        y: rng.random_range(-3.0..3.0),
        z: rng.random_range(-1.0..1.0),
        l: rng.random_range(0.2..5.0),
        w: rng.random_range(0.2..3.0),
        h: rng.random_range(0.5..2.0),
        yaw: rng.random_range(-4.0..4.0),
    }
}

#[test]
fn bev_iou_agrees_with_polygon_clipping_oracle_on_10k_random_pairs() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let mut overlapping = 0;
    for i in 0..10_000 {
        let a = random_box(&mut rng);
        let mut b = random_box(&mut rng);
        if i % 10 == 0 {
            // Identical footprints and shared edges are the hard cases for clipping.
            b = Box3d { yaw: a.yaw + std::f64::consts::FRAC_PI_2 * (i % 4) as f64, ..a };
        }
        let pa = geo_poly(a.bev_corners());
        let pb = geo_poly(b.bev_corners());
        let inter = pa.intersection(&pb).unsigned_area();
        let oracle = inter / (pa.unsigned_area() + pb.unsigned_area() - inter);
        let ours = bev_iou(&a, &b);
        // geo's own clipping is accurate to about 1e-9 on identical footprints.
        assert!((ours - oracle).abs() < 1e-7, "pair {i}: ours {ours} oracle {oracle}\n{a:?}\n{b:?}");
        if oracle > 0.0 {
            overlapping += 1;
        }
    }
    assert!(overlapping > 3000, "the random pairs must exercise overlaps ({overlapping})");
}

#[test]
fn iou_3d_of_hand_built_boxes() {
    let a = Box3d { x: 0.0, y: 0.0, z: 0.0, l: 2.0, w: 2.0, h: 2.0, yaw: 0.0 };
    assert!((iou_3d(&a, &a) - 1.0).abs() < 1e-12);
    // Shifted up by half its height: intersection 2*2*1 = 4, union 8 + 8 - 4 = 12.
    let b = Box3d { z: 1.0, ..a };
    assert!((iou_3d(&a, &b) - 4.0 / 12.0).abs() < 1e-12);
    // Rotated by 45 degrees about the same centre: the octagon of area 8(sqrt2 - 1).
    let c = Box3d { yaw: std::f64::consts::FRAC_PI_4, ..a };
    let inter = 8.0 * (2f64.sqrt() - 1.0);
    assert!((bev_iou(&a, &c) - inter / (8.0 - inter)).abs() < 1e-12);
    // Touching faces: no overlap.
    let d = Box3d { x: 2.0, ..a };
    assert_eq!(iou_3d(&a, &d), 0.0);
    assert_eq!(iou_3d(&a, &Box3d { z: 2.0, ..a }), 0.0);
}

#[test]
fn iou_2d_without_plus_one() {
    let a = Box2d::new(0.0, 0.0, 10.0, 10.0);
    let b = Box2d::new(5.0, 0.0, 15.0, 10.0);
    assert!((iou_2d(&a, &b) - 50.0 / 150.0).abs() < 1e-12);
    assert_eq!(iou_2d(&a, &Box2d::new(10.0, 0.0, 20.0, 10.0)), 0.0);
    assert_eq!(iou_2d(&Box2d::new(3.0, 3.0, 3.0, 3.0), &Box2d::new(3.0, 3.0, 3.0, 3.0)), 0.0);
}

#[test]
fn rq_decomposition_reconstructs_and_has_positive_diagonal() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for _ in 0..200 {
        let m: Matrix3<f64> = Matrix3::from_fn(|_, _| rng.random_range(-5.0..5.0));
        if m.determinant().abs() < 1e-3 {
            continue;
        }
        let (k, r) = rq3(&m);
        assert!(((k * r) - m).norm() < 1e-9);
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-9);
        for i in 0..3 {
            assert!(k[(i, i)] > 0.0);
            for j in 0..i {
                assert!(k[(i, j)].abs() < 1e-9, "K must be upper triangular: {k}");
            }
        }
    }
}

#[test]
fn fundamental_matrix_of_a_rectified_pair_maps_to_rows() {
    // Two cameras 0.54 m apart on the x axis: epipolar lines are image rows.
    let k = Matrix3::new(700.0, 0.0, 600.0, 0.0, 700.0, 180.0, 0.0, 0.0, 1.0);
    let mut pl = Mat34::zeros();
    pl.fixed_view_mut::<3, 3>(0, 0).copy_from(&k);
    let mut pr = pl;
    pr[(0, 3)] = -700.0 * 0.54;
    let f = fundamental_matrix(&pl, &pr);
    let proj = |p: &Mat34, x: Vector3<f64>| {
        let q = p * x.push(1.0);
        (q.x / q.z, q.y / q.z)
    };
    let x = Vector3::new(1.5, 0.7, 12.0);
    let (l, r) = (proj(&pl, x), proj(&pr, x));
    assert!(epipolar_distance(&f, l, r) < 1e-9);
    // A point 3 px off the row is 3 px from the line.
    assert!((epipolar_distance(&f, l, (r.0 + 40.0, r.1 + 3.0)) - 3.0).abs() < 1e-9);
}

#[test]
fn wrap_angle_range() {
    for a in [-10.0, -std::f64::consts::PI, 0.0, 3.2, std::f64::consts::PI, 17.0] {
        let w = wrap_angle(a);
        assert!((-std::f64::consts::PI..std::f64::consts::PI).contains(&w), "{a} -> {w}");
        assert!(((a - w) / (2.0 * std::f64::consts::PI)).fract().abs() < 1e-9 || ((a - w) / (2.0 * std::f64::consts::PI)).fract().abs() > 1.0 - 1e-9);
    }
}

#[test]
fn box_corners_and_contains() {
    let b = Box3d { x: 10.0, y: 2.0, z: -1.5, l: 4.0, w: 2.0, h: 1.5, yaw: 0.3 };
    let g = b.gravity_centre();
    for c in b.corners() {
        assert!(b.contains(g + (c - g) * 0.999));
        assert!(!b.contains(g + (c - g) * 1.001));
    }
    assert!(b.contains(b.gravity_centre()));
    assert!(!b.contains(Vector3::new(10.0, 2.0, 0.01)));
    let (s, c) = 0.3f64.sin_cos();
    // 1.9 m ahead along the heading: inside; 2.1 m: outside.
    assert!(b.contains(Vector3::new(10.0 + 1.9 * c, 2.0 + 1.9 * s, -1.0)));
    assert!(!b.contains(Vector3::new(10.0 + 2.1 * c, 2.0 + 2.1 * s, -1.0)));
}

#[test]
fn projection_clips_boxes_reaching_behind_the_camera() {
    let mut p = [Mat34::zeros(); 4];
    let k = Matrix3::new(700.0, 0.0, 600.0, 0.0, 700.0, 180.0, 0.0, 0.0, 1.0);
    for pk in p.iter_mut() {
        pk.fixed_view_mut::<3, 3>(0, 0).copy_from(&k);
    }
    // LiDAR (x fwd, y left, z up) -> camera (x right, y down, z fwd).
    let tr = Mat34::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    let calib = Calib::new(p, Matrix3::identity(), tr, None).unwrap();
    let size = ImageSize::new(1200, 360);
    // Wholly behind: no box.
    let behind = Box3d { x: -10.0, y: 0.0, z: -1.0, l: 4.0, w: 2.0, h: 1.5, yaw: 0.0 };
    assert!(calib.project_box(View::Left, &behind, size).is_none());
    // Straddling the camera plane, to the left: it must reach the left image border, never fold
    // over to the right side.
    let beside = Box3d { x: 0.5, y: 3.0, z: -1.0, l: 6.0, w: 2.0, h: 1.5, yaw: 0.0 };
    let r = calib.project_box(View::Left, &beside, size).unwrap();
    assert_eq!(r.x1, 0.0);
    assert!(r.x2 < 600.0, "{r:?}");
    // Round trip of points through the rectified frame.
    let q = Vector3::new(12.3, -4.5, 0.7);
    assert!((calib.rect_to_lidar(calib.lidar_to_rect(q)) - q).norm() < 1e-12);
}
