//! Detection Recovery: end to end on the real stereo frame KITTI 000107, every formula against a
//! hand computation, and robustness (no points, degenerate boxes, empty inputs, NaN).

mod recovery_common;

use fusion::localizer::{Frustum, GeometricBaseline, Localizer};
use point_ops::crop::CpuPointOps;
use fusion::recovery::frustum::*;
use fusion::recovery::pairing::*;
use fusion::recovery::score::*;
use fusion::recovery::*;
use geometry::{bev_iou, iou_3d, Box2d, Box3d, Calib, Class, Det2d, Det3d, ImageSize, View};
use nalgebra::{Matrix3, Matrix3x4, Vector3};
use recovery_common::*;
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

// ---------------------------------------------------------------------------------------------
// A hand-built rectified stereo rig: f = 100 px, principal point (50, 40), baseline 0.5 m, LiDAR
// at the left camera (x forward, y left, z up).

const F: f64 = 100.0;
const B: f64 = 0.5;

fn rig() -> Calib {
    let k = Matrix3x4::new(F, 0.0, 50.0, 0.0, 0.0, F, 40.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let mut p3 = k;
    p3[(0, 3)] = -F * B;
    let tr = Matrix3x4::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    Calib::new([k, k, k, p3], Matrix3::identity(), tr, None).unwrap()
}

const RIG_SIZE: ImageSize = ImageSize { width: 100, height: 80 };

fn det(x1: f64, y1: f64, x2: f64, y2: f64, class: Class, score: f64) -> Det2d {
    Det2d { bbox: Box2d::new(x1, y1, x2, y2), class, score }
}

/// A localizer that returns a fixed LiDAR-frame box (converted into each frustum's frame).
struct Fixed(Option<Box3d>);
impl Localizer for Fixed {
    fn localize(&self, f: &Frustum) -> Result<Option<Box3d>, String> {
        Ok(self.0.map(|b| to_frustum_frame(&b, f.yaw)))
    }
}

/// Points on the faces of a box (a grid), intensity 0.5.
fn box_surface_points(b: &Box3d, n: usize) -> Vec<[f32; 4]> {
    let mut out = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (s, t) = ((i as f64 + 0.5) / n as f64 - 0.5, (j as f64 + 0.5) / n as f64);
            // The rear face (towards the sensor) and the top.
            let local = [(-b.l * 0.5, s * b.w, t * b.h), (s * b.l, (t - 0.5) * b.w, b.h)];
            for (lx, ly, lz) in local {
                let (sn, cs) = b.yaw.sin_cos();
                out.push([(b.x + lx * cs - ly * sn) as f32, (b.y + lx * sn + ly * cs) as f32, (b.z + lz) as f32, 0.5]);
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Formulas against hand computations.

#[test]
fn epipolar_cost_on_a_rectified_pair_is_the_sum_of_row_differences() {
    let c = rig();
    let f = geometry::fundamental_matrix(c.p_of(View::Left), c.p_of(View::Right));
    // Rectified: the epipolar line of (u, v) is the row v, so each corner's distance is |v_r - v_l|.
    let l = Box2d::new(10.0, 20.0, 30.0, 40.0);
    let r = Box2d::new(5.0, 22.0, 25.0, 37.0);
    // corners (x1,y1) (x2,y1) (x2,y2) (x1,y2): 2 + 2 + 3 + 3
    assert!((epipolar_cost(&f, &l, &r) - 10.0).abs() < 1e-9, "{}", epipolar_cost(&f, &l, &r));
    // A horizontal shift (disparity) costs nothing.
    assert!(epipolar_cost(&f, &l, &Box2d::new(-7.0, 20.0, 13.0, 40.0)).abs() < 1e-9);
    // Corners in the same order: a box whose top and bottom are swapped in height is penalised.
    let r2 = Box2d::new(10.0, 25.0, 30.0, 35.0);
    assert!((epipolar_cost(&f, &l, &r2) - 20.0).abs() < 1e-9);
}

#[test]
fn class_gate_adds_max_plus_one_only_where_a_car_meets_another_class() {
    assert!(class_gated(Class::Car, Class::Pedestrian));
    assert!(class_gated(Class::Cyclist, Class::Car));
    assert!(!class_gated(Class::Pedestrian, Class::Cyclist));
    assert!(!class_gated(Class::Car, Class::Car));
    let left = [det(0., 0., 1., 1., Class::Car, 0.9), det(0., 0., 1., 1., Class::Pedestrian, 0.9)];
    let right = [det(0., 0., 1., 1., Class::Car, 0.9), det(0., 0., 1., 1., Class::Cyclist, 0.9)];
    let mut cost = vec![1.0, 2.0, 7.0, 4.0];
    apply_class_gate(&mut cost, &left, &right);
    // max of the ungated matrix is 7: Car-Cyc and Ped-Car become 8, the others stay.
    assert_eq!(cost, vec![1.0, 8.0, 8.0, 4.0]);
}

#[test]
fn class_gate_makes_a_car_pair_with_the_car() {
    let c = rig();
    // Left Car box on rows 20-40; the right Pedestrian box lies on the same rows (cost 0), the
    // right Car box 3 px lower (cost 12). Without the gate the Car pairs with the pedestrian.
    let left = [det(40., 20., 60., 40., Class::Car, 0.9)];
    let right = [det(30., 20., 50., 40., Class::Pedestrian, 0.9), det(30., 23., 50., 43., Class::Car, 0.9)];
    let on = RecoveryConfig::default();
    let off = RecoveryConfig { class_gate: false, ..Default::default() };
    assert_eq!(pair_boxes(&c, RIG_SIZE, RIG_SIZE, &left, &right, &on), vec![(0, 1)]);
    assert_eq!(pair_boxes(&c, RIG_SIZE, RIG_SIZE, &left, &right, &off), vec![(0, 0)]);
    // Pedestrian and Cyclist may pair.
    let left = [det(40., 20., 60., 40., Class::Pedestrian, 0.9)];
    let right = [det(30., 20., 50., 40., Class::Cyclist, 0.9)];
    assert_eq!(pair_boxes(&c, RIG_SIZE, RIG_SIZE, &left, &right, &on), vec![(0, 0)]);
}

#[test]
fn pairing_keeps_all_min_n_m_pairs_unless_a_distance_gate_is_set() {
    let c = rig();
    let left = [det(10., 10., 20., 30., Class::Car, 0.9), det(60., 40., 80., 70., Class::Car, 0.9)];
    let right = [
        det(55., 40., 75., 70., Class::Car, 0.9),
        det(5., 50., 15., 70., Class::Car, 0.9),
        det(0., 0., 3., 3., Class::Car, 0.9),
    ];
    let cfg = RecoveryConfig::default();
    let p = pair_boxes(&c, RIG_SIZE, RIG_SIZE, &left, &right, &cfg);
    assert_eq!(p.len(), 2);
    // Costs 2|dy1| + 2|dy2|: l1-r0 0, l0-r2 2*10 + 2*27 = 74 (optimal total 74).
    assert_eq!(p, vec![(0, 2), (1, 0)]);
    // A 50 px gate drops the 74 px pair.
    let gated = RecoveryConfig { max_pair_cost: Some(50.0), ..Default::default() };
    assert_eq!(pair_boxes(&c, RIG_SIZE, RIG_SIZE, &left, &right, &gated), vec![(1, 0)]);
}

#[test]
fn enlargement_is_half_the_fraction_on_each_side() {
    let b = Box2d::new(100.0, 50.0, 200.0, 150.0).enlarge(0.05);
    assert_eq!((b.x1, b.y1, b.x2, b.y2), (97.5, 47.5, 202.5, 152.5));
    assert_eq!(RecoveryConfig::default().enlarge, 0.05);
}

#[test]
fn gaussian_mask_matches_hand_values_and_takes_the_max_over_views() {
    let b = Box2d::new(0.0, 0.0, 10.0, 20.0); // centre (5, 10), w 10, h 20
    assert_eq!(gaussian_mask(5.0, 10.0, &b), 1.0);
    assert!((gaussian_mask(15.0, 10.0, &b) - (-0.5f64).exp()).abs() < 1e-15);
    assert!((gaussian_mask(5.0, 30.0, &b) - (-0.5f64).exp()).abs() < 1e-15);
    assert!((gaussian_mask(15.0, 30.0, &b) - (-1.0f64).exp()).abs() < 1e-15);
    assert_eq!(gaussian_mask(1.0, 1.0, &Box2d::new(0.0, 0.0, 0.0, 5.0)), 0.0);

    // A point 10 m ahead on the left camera's axis projects to (50, 40) left, (45, 40) right.
    let c = rig();
    let p = [10.0, 0.0, 0.0];
    let left = Box2d::new(40.0, 30.0, 60.0, 50.0); // centred on the left projection: L = 1
    let right = Box2d::new(60.0, 30.0, 80.0, 50.0); // centre (70, 40): du = -25, w = 20
    assert!((mask_channel(&c, p, &left, &right) - 1.0).abs() < 1e-12);
    let far_left = Box2d::new(0.0, 30.0, 20.0, 50.0); // centre 10: du = 40 -> exp(-1600/800)
    let l_val = (-(40.0f64 * 40.0) / 800.0).exp();
    let r_val = (-(25.0f64 * 25.0) / 800.0).exp();
    assert!((mask_channel(&c, p, &far_left, &right) - l_val.max(r_val)).abs() < 1e-12);
    // Behind both cameras: 0.
    assert_eq!(mask_channel(&c, [-5.0, 0.0, 0.0], &left, &right), 0.0);
}

#[test]
fn frustum_yaw_is_the_bearing_of_the_left_box_centre() {
    let c = rig();
    // Centre on the principal point: straight ahead.
    assert!(frustum_yaw(&c, &Box2d::new(40.0, 30.0, 60.0, 50.0)).abs() < 1e-12);
    // u = 150 = cx + f: 45 degrees to the right (-y).
    assert!((frustum_yaw(&c, &Box2d::new(140.0, 30.0, 160.0, 50.0)) + FRAC_PI_4).abs() < 1e-12);
    // u = cx - f: 45 degrees to the left; v does not matter.
    assert!((frustum_yaw(&c, &Box2d::new(-60.0, 0.0, -40.0, 20.0)) - FRAC_PI_4).abs() < 1e-12);
}

#[test]
fn frustum_frame_round_trips_and_rotates_the_axis_onto_x() {
    let yaw = 0.7;
    let p = [3.0, -2.0, 1.5];
    let q = point_to_frustum_frame(p, yaw);
    let back = point_from_frustum_frame(q, yaw);
    for k in 0..3 {
        assert!((back[k] - p[k]).abs() < 1e-12);
    }
    // A point on the frustum's axis lands on +x.
    let on_axis = [2.0 * yaw.cos(), 2.0 * yaw.sin(), 0.3];
    let q = point_to_frustum_frame(on_axis, yaw);
    assert!((q[0] - 2.0).abs() < 1e-12 && q[1].abs() < 1e-12 && q[2] == 0.3);
    // Boxes: centre and heading, wrapped.
    for (i, &yaw) in [-3.0, -1.0, 0.0, 0.5, 2.9, PI - 1e-9].iter().enumerate() {
        let b = Box3d { x: 10.0 - i as f64, y: -3.0 + i as f64, z: -1.6, l: 3.9, w: 1.6, h: 1.56, yaw: 3.0 - i as f64 };
        let f = to_frustum_frame(&b, yaw);
        assert!(f.yaw >= -PI && f.yaw < PI);
        let r = from_frustum_frame(&f, yaw);
        assert!((r.x - b.x).abs() < 1e-12 && (r.y - b.y).abs() < 1e-12 && r.z == b.z);
        assert!(geometry::wrap_angle(r.yaw - b.yaw).abs() < 1e-12);
        assert_eq!((r.l, r.w, r.h), (b.l, b.w, b.h));
        // The frame change is a rotation: the box keeps its shape relative to the points.
        let c = b.corners()[6];
        let cf = point_to_frustum_frame([c.x, c.y, c.z], yaw);
        assert!(f.contains(Vector3::new(cf[0], cf[1], cf[2]) * (1.0 - 1e-12) + f.gravity_centre() * 1e-12));
    }
    // from_frustum_frame: centre Rz(yaw) c, heading + yaw.
    let r = from_frustum_frame(&Box3d { x: 1.0, y: 0.0, z: 0.0, l: 1.0, w: 1.0, h: 1.0, yaw: 0.1 }, FRAC_PI_2);
    assert!(r.x.abs() < 1e-12 && (r.y - 1.0).abs() < 1e-12 && (r.yaw - (0.1 + FRAC_PI_2)).abs() < 1e-12);
}

#[test]
fn label_and_score_rule() {
    let p = 1.0 / 3.0;
    let (c, s) =
        label_and_score(&det(0., 0., 1., 1., Class::Cyclist, 0.9), &det(0., 0., 1., 1., Class::Cyclist, 0.8), p);
    assert_eq!(c, Class::Cyclist);
    assert!((s - 0.9 * 0.8 * 3.0).abs() < 1e-12);
    let (c, s) =
        label_and_score(&det(0., 0., 1., 1., Class::Car, 0.9), &det(0., 0., 1., 1., Class::Pedestrian, 0.95), p);
    assert_eq!((c, s), (Class::Pedestrian, 0.95));
    let (c, s) =
        label_and_score(&det(0., 0., 1., 1., Class::Car, 0.7), &det(0., 0., 1., 1., Class::Pedestrian, 0.6), p);
    assert_eq!((c, s), (Class::Car, 0.7));
    // A tie goes to the left view.
    let (c, _) =
        label_and_score(&det(0., 0., 1., 1., Class::Pedestrian, 0.5), &det(0., 0., 1., 1., Class::Cyclist, 0.5), p);
    assert_eq!(c, Class::Pedestrian);
    assert!((final_score(2.16, 0.5, 0.8) - 2.16 * 0.4).abs() < 1e-12);
}

#[test]
fn tau_r_is_strict_and_either_view_suffices() {
    assert!(!verified(0.3, 0.3, 0.3));
    assert!(verified(0.3000001, 0.0, 0.3));
    assert!(verified(0.0, 0.9, 0.3));
    assert!(!verified(0.1, 0.2, 0.3));
}

/// The recovered box of a synthetic car 10 m ahead, through `recover` with a fixed localizer:
/// verification and score use the IoUs of its projections with the ORIGINAL boxes.
#[test]
fn recover_scores_by_the_projection_ious_and_applies_tau_r() {
    let c = rig();
    let size = ImageSize::new(200, 120);
    let car = Box3d { x: 10.0, y: 0.0, z: -0.8, l: 3.9, w: 1.6, h: 1.56, yaw: 0.0 };
    let pts = box_surface_points(&car, 10);
    let lb = c.project_box_unclamped(View::Left, &car).unwrap();
    let rb = c.project_box_unclamped(View::Right, &car).unwrap();
    let left = [Det2d { bbox: lb, class: Class::Car, score: 0.9 }];
    let right = [Det2d { bbox: rb, class: Class::Car, score: 0.8 }];
    let input =
        RecoveryInput { calib: &c, left_size: size, right_size: size, points: &pts, left: &left, right: &right };
    let cfg = RecoveryConfig::default();

    let out = recover(&input, &cfg, &CpuPointOps, &Fixed(Some(car)));
    assert_eq!((out.stats.pairs, out.stats.frustums_kept, out.stats.recovered), (1, 1, 1));
    let d = out.dets[0];
    assert_eq!(d.class, Class::Car);
    assert!((d.bbox.x - car.x).abs() < 1e-9 && (d.bbox.y - car.y).abs() < 1e-9);
    let (il, ir) = (out.links[0].iou_left, out.links[0].iou_right);
    assert!((il - 1.0).abs() < 1e-9 && (ir - 1.0).abs() < 1e-9);
    assert!((d.score - 0.9 * 0.8 * 3.0).abs() < 1e-9);

    // A box shifted sideways: IoU in (0, 1) in both views; score = s_rgb * IoU_l * IoU_r.
    let shifted = Box3d { y: car.y - 0.5, ..car };
    let out = recover(&input, &cfg, &CpuPointOps, &Fixed(Some(shifted)));
    let (il, ir) = projection_ious(&c, &shifted, &lb, &rb, None);
    assert!(il > 0.3 && il < 1.0 && ir > 0.3 && ir < 1.0);
    assert!((out.dets[0].score - 2.16 * il * ir).abs() < 1e-9);

    // Moved far sideways: max IoU below tau_r -> rejected (but the frustum was kept).
    let off = Box3d { y: car.y - 1.5, ..car };
    let (il, ir) = projection_ious(&c, &off, &lb, &rb, None);
    assert!(il.max(ir) < 0.3, "{il} {ir}");
    let out = recover(&input, &cfg, &CpuPointOps, &Fixed(Some(off)));
    assert_eq!((out.stats.frustums_kept, out.stats.recovered), (1, 0));
    // ... unless tau_r is lowered below its IoU.
    let low = RecoveryConfig { tau_r: il.max(ir) * 0.5, ..Default::default() };
    assert_eq!(recover(&input, &low, &CpuPointOps, &Fixed(Some(off))).stats.recovered, 1);

    // Behind the cameras, non-finite or no box: nothing, no panic.
    for b in [Some(Box3d { x: -10.0, ..car }), Some(Box3d { x: f64::NAN, ..car }), None] {
        assert_eq!(recover(&input, &cfg, &CpuPointOps, &Fixed(b)).stats.recovered, 0);
    }
}

#[test]
fn p_min_is_strict() {
    let c = rig();
    let size = ImageSize::new(200, 120);
    let left = [det(40., 30., 60., 50., Class::Pedestrian, 0.9)];
    let right = [det(35., 30., 55., 50., Class::Pedestrian, 0.9)];
    // Points 10 m ahead on the axis project to (50, 40) and (45, 40): inside both boxes.
    let on_axis = |n: usize| -> Vec<[f32; 4]> { (0..n).map(|i| [10.0 + i as f32 * 0.01, 0.0, 0.0, 0.1]).collect() };
    let any = Fixed(Some(Box3d { x: 10.0, y: 0.0, z: -0.8, l: 0.8, w: 0.6, h: 1.73, yaw: 0.0 }));
    let cfg = RecoveryConfig::default();
    for (n, kept) in [(10, 0), (11, 1)] {
        let pts = on_axis(n);
        let input =
            RecoveryInput { calib: &c, left_size: size, right_size: size, points: &pts, left: &left, right: &right };
        assert_eq!(recover(&input, &cfg, &CpuPointOps, &any).stats.frustums_kept, kept, "{n} points");
    }
}

/// Every frustum gets its own class one-hot (the release shared one per frame).
#[test]
fn each_frustum_carries_its_own_one_hot() {
    struct Record(std::cell::RefCell<Vec<(Class, [f32; 3], usize)>>);
    impl Localizer for Record {
        fn localize(&self, f: &Frustum) -> Result<Option<Box3d>, String> {
            self.0.borrow_mut().push((f.class, f.one_hot(), f.points.len()));
            assert!(f.points.iter().all(|p| p[4] > 0.0 && p[4] <= 1.0), "mask channel in (0, 1]");
            Ok(None)
        }
    }
    let c = rig();
    let size = ImageSize::new(200, 120);
    let ped = Box3d { x: 10.0, y: 2.0, z: -1.0, l: 0.8, w: 0.6, h: 1.73, yaw: 0.0 };
    let car = Box3d { x: 12.0, y: -3.0, z: -1.0, l: 3.9, w: 1.6, h: 1.56, yaw: 0.0 };
    let mut pts = box_surface_points(&ped, 6);
    pts.extend(box_surface_points(&car, 6));
    let mk =
        |b: &Box3d, v: View, class: Class| Det2d { bbox: c.project_box_unclamped(v, b).unwrap(), class, score: 0.9 };
    let left = [mk(&ped, View::Left, Class::Pedestrian), mk(&car, View::Left, Class::Car)];
    let right = [mk(&car, View::Right, Class::Car), mk(&ped, View::Right, Class::Pedestrian)];
    let rec = Record(Default::default());
    let input =
        RecoveryInput { calib: &c, left_size: size, right_size: size, points: &pts, left: &left, right: &right };
    let out = recover(&input, &RecoveryConfig::default(), &CpuPointOps, &rec);
    assert_eq!(out.stats.pairs, 2);
    let got = rec.0.into_inner();
    assert_eq!(got.len(), 2);
    assert_eq!((got[0].0, got[0].1), (Class::Pedestrian, [1.0, 0.0, 0.0]));
    assert_eq!((got[1].0, got[1].1), (Class::Car, [0.0, 0.0, 1.0]));
}

#[test]
fn frustum_points_are_the_rotated_points_with_the_mask_channel() {
    let fd = frame_000107();
    for o in &fd.objects {
        let r = o.right.unwrap();
        let idx = point_ops::crop::PointOps::frustum_crop(
            &CpuPointOps,
            &fd.points,
            &fd.calib,
            &[(o.left.enlarge(0.05), r.enlarge(0.05))],
        )
        .remove(0);
        let yaw = frustum_yaw(&fd.calib, &o.left);
        let got = frustum_points(&fd.calib, &fd.points, &idx, &o.left, &r, yaw);
        assert_eq!(got.len(), idx.len());
        for (g, &i) in got.iter().zip(&idx) {
            let p = fd.points[i as usize];
            let q = [p[0] as f64, p[1] as f64, p[2] as f64];
            let want = point_to_frustum_frame(q, yaw);
            let l = mask_channel(&fd.calib, q, &o.left, &r);
            for k in 0..3 {
                assert!((g[k] as f64 - want[k]).abs() < 1e-5);
            }
            assert_eq!(g[3], p[3]);
            assert!((g[4] as f64 - l).abs() < 1e-6 && l > 0.5, "{} vs {l}", g[4]);
        }
        // The frustum's axis is +x: the points' mean bearing in the frustum frame is near 0.
        let mean_y: f64 = got.iter().map(|p| p[1] as f64 / p[0] as f64).sum::<f64>() / got.len() as f64;
        assert!(mean_y.abs() < 0.1, "{mean_y}");
    }
}

// ---------------------------------------------------------------------------------------------
// Robustness.

#[test]
fn empty_degenerate_out_of_image_and_nan_inputs_never_panic() {
    let c = rig();
    let size = ImageSize::new(200, 120);
    let car = Box3d { x: 10.0, y: 0.0, z: -0.8, l: 3.9, w: 1.6, h: 1.56, yaw: 0.0 };
    let good_pts = box_surface_points(&car, 10);
    let lb = c.project_box_unclamped(View::Left, &car).unwrap();
    let rb = c.project_box_unclamped(View::Right, &car).unwrap();
    let good_l = Det2d { bbox: lb, class: Class::Car, score: 0.9 };
    let good_r = Det2d { bbox: rb, class: Class::Car, score: 0.9 };
    let nan_pts: Vec<[f32; 4]> = vec![[f32::NAN, 0.0, 0.0, 0.0]; 50];
    let no_pts: Vec<[f32; 4]> = Vec::new();
    let bad_boxes = [
        det(10., 10., 10., 30., Class::Car, 0.9),           // zero width
        det(30., 10., 10., 30., Class::Car, 0.9),           // inverted
        det(500., 10., 600., 30., Class::Car, 0.9),         // right of the image
        det(-50., -40., -10., -5., Class::Car, 0.9),        // above-left of the image
        det(f64::NAN, 10., 20., 30., Class::Car, 0.9),      // NaN
        det(10., 10., f64::INFINITY, 30., Class::Car, 0.9), // infinite
        Det2d { score: f64::NAN, ..good_l },                // NaN score
    ];
    let loc = Fixed(Some(car));
    let baseline = GeometricBaseline::default();
    let cfg = RecoveryConfig::default();
    let run = |pts: &[[f32; 4]], l: &[Det2d], r: &[Det2d], calib: &Calib| {
        let input = RecoveryInput { calib, left_size: size, right_size: size, points: pts, left: l, right: r };
        // The geometric baseline on the same inputs: it must not panic either.
        let _ = recover(&input, &cfg, &CpuPointOps, &baseline);
        recover(&input, &cfg, &CpuPointOps, &loc)
    };
    // Sanity: the good pair is recovered.
    assert_eq!(run(&good_pts, &[good_l], &[good_r], &c).stats.recovered, 1);
    // Empty inputs.
    assert_eq!(run(&good_pts, &[], &[good_r], &c).stats.pairs, 0);
    assert_eq!(run(&good_pts, &[good_l], &[], &c).stats.pairs, 0);
    assert_eq!(run(&no_pts, &[], &[], &c).stats.pairs, 0);
    // No points in the frustum, or only NaN points.
    let o = run(&no_pts, &[good_l], &[good_r], &c);
    assert_eq!((o.stats.pairs, o.stats.frustums_kept), (1, 0));
    let o = run(&nan_pts, &[good_l], &[good_r], &c);
    assert_eq!((o.stats.pairs, o.stats.frustums_kept), (1, 0));
    // Unusable boxes take no part in pairing: the good pair still forms, whatever their order.
    for b in bad_boxes {
        let o = run(&good_pts, &[b, good_l], &[good_r, b], &c);
        assert_eq!((o.stats.pairs, o.stats.recovered), (1, 1), "{b:?}");
        assert_eq!((o.links[0].left, o.links[0].right), (1, 0));
        let o = run(&good_pts, &[b], &[b], &c);
        assert_eq!(o.stats.pairs, 0, "{b:?}");
    }
    // A NaN calibration: no pair (non-finite costs), no panic.
    let mut p = c.p;
    p[3][(0, 0)] = f64::NAN;
    if let Some(nan_calib) = Calib::new(p, c.r0_rect, c.tr_velo_to_cam, None) {
        let o = run(&good_pts, &[good_l], &[good_r], &nan_calib);
        assert_eq!(o.stats.recovered, 0);
    }
    // Zero-size images: every box is out of view.
    let input = RecoveryInput {
        calib: &c,
        left_size: ImageSize::new(0, 0),
        right_size: ImageSize::new(0, 0),
        points: &good_pts,
        left: &[good_l],
        right: &[good_r],
    };
    assert_eq!(recover(&input, &cfg, &CpuPointOps, &loc).stats.pairs, 0);
}

#[test]
fn config_round_trips_through_toml_and_rejects_unknown_keys() {
    let cfg = RecoveryConfig { p_min: 5, max_pair_cost: Some(40.0), clamp_projection: true, ..Default::default() };
    let text = toml::to_string(&cfg).unwrap();
    assert_eq!(toml::from_str::<RecoveryConfig>(&text).unwrap(), cfg);
    let partial: RecoveryConfig = toml::from_str("tau_r = 0.5").unwrap();
    assert_eq!(partial, RecoveryConfig { tau_r: 0.5, ..Default::default() });
    assert!(toml::from_str::<RecoveryConfig>("tau = 0.5").is_err());
    let d = RecoveryConfig::default();
    assert_eq!((d.enlarge, d.p_min, d.tau_r, d.prior), (0.05, 10, 0.3, 1.0 / 3.0));
    // hlcf's default clamps the verification projection (the release does not).
    assert!(d.class_gate && d.max_pair_cost.is_none() && d.clamp_projection);
}

// ---------------------------------------------------------------------------------------------
// KITTI 000107, the real stereo pair: 7 cars at 4-43 m. The 2D boxes are built as the authors
// build training data (left = label_2 box, right = GT box projected into P3, clamped); the LiDAR
// "detections" are the GT boxes with some removed.

struct Recovered {
    object: usize,
    centre_err: f64,
    bev: f64,
    iou3d: f64,
}

/// Run recovery on the 2D boxes of the removed objects (emulating Bbox Matching: they are the
/// unmatched ones) and match the recovered boxes to the removed objects one to one.
fn recover_removed(fd: &FrameData, removed: &[usize], cfg: &RecoveryConfig) -> (Vec<Recovered>, RecoveryOutput) {
    let (l, r, idx) = dets_of(&fd.objects, removed);
    let input = RecoveryInput {
        calib: &fd.calib,
        left_size: fd.left_size,
        right_size: fd.right_size,
        points: &fd.points,
        left: &l,
        right: &r,
    };
    let out = recover(&input, cfg, &CpuPointOps, &GeometricBaseline::default());
    let mut got = Vec::new();
    for (d, link) in out.dets.iter().zip(&out.links) {
        let object = idx[link.left];
        let gt = &fd.objects[object].box3d;
        let centre_err = (d.bbox.x - gt.x).hypot(d.bbox.y - gt.y);
        got.push(Recovered { object, centre_err, bev: bev_iou(&d.bbox, gt), iou3d: iou_3d(&d.bbox, gt) });
    }
    (got, out)
}

fn frame_000107() -> FrameData {
    let fd = load(&kitti_root_with("000107").expect("the shipped sample holds 000107"), "000107");
    assert_eq!(fd.objects.len(), 7);
    assert!(fd.objects.iter().all(|o| o.class == Class::Car && o.right.is_some()));
    fd
}

fn subsets() -> Vec<Vec<usize>> {
    let mut s: Vec<Vec<usize>> = (0..7).map(|i| vec![i]).collect();
    s.push((0..7).collect());
    s.push(vec![1, 3]);
    s.push(vec![2, 4, 6]);
    s.push(vec![0, 5]);
    s
}

/// What the README reports for these recoveries (BEV centre errors 0.03-0.18 m, BEV IoU
/// 0.848-0.913), with a margin for the other subsets of removed cars.
const MAX_CENTRE_ERR: f64 = 0.25;
const MIN_BEV_IOU: f64 = 0.8;

/// Check one run: every removed object (except those in `not_expected`) comes back exactly once,
/// class Car, within `MAX_CENTRE_ERR` in BEV and with `MIN_BEV_IOU`; nothing else comes back.
fn check(fd: &FrameData, removed: &[usize], cfg: &RecoveryConfig, not_expected: &[usize], tag: &str) {
    let (got, out) = recover_removed(fd, removed, cfg);
    let expected: Vec<usize> = removed.iter().copied().filter(|i| !not_expected.contains(i)).collect();
    assert_eq!(out.stats.pairs, removed.len(), "{tag} {removed:?}: pairs");
    for g in &got {
        println!(
            "[{tag}] removed {removed:?}: car {} (GT x {:.1} m) recovered: BEV centre error {:.2} m, BEV IoU {:.3}, 3D IoU {:.3}",
            g.object, fd.objects[g.object].box3d.x, g.centre_err, g.bev, g.iou3d
        );
    }
    let mut objs: Vec<usize> = got.iter().map(|g| g.object).collect();
    objs.sort();
    assert_eq!(objs, expected, "{tag} {removed:?}: recovered objects");
    for (g, d) in got.iter().zip(&out.dets) {
        assert_eq!(d.class, Class::Car);
        assert!(g.centre_err < MAX_CENTRE_ERR, "{tag}: car {} BEV centre {:.2} m off", g.object, g.centre_err);
        assert!(g.bev > MIN_BEV_IOU, "{tag}: car {} BEV IoU {:.3}", g.object, g.bev);
        assert!(d.score > 0.0 && d.score.is_finite());
    }
}

#[test]
fn kitti_000107_every_removed_car_is_recovered_as_the_readme_reports() {
    let fd = frame_000107();
    // The untouched cars stay matched: their GT boxes project onto their own 2D boxes with
    // IoU > tau_b = 0.5 in both views (what Bbox Matching needs), so they never reach recovery.
    for o in &fd.objects {
        let pl = fd.calib.project_box(View::Left, &o.box3d, fd.left_size).unwrap();
        assert!(geometry::iou_2d(&pl, &o.left) > 0.5);
    }
    // Release rules, except that the projections are clamped to the images for verification:
    // every car comes back.
    let better = RecoveryConfig { clamp_projection: true, ..Default::default() };
    for removed in subsets() {
        check(&fd, &removed, &better, &[], "clamped");
    }
}

#[test]
fn kitti_000107_release_rules_lose_only_the_truncated_car() {
    let fd = frame_000107();
    // Car 0 (4.3 m, truncated 0.81) is cut by the image border: its unclamped projection
    // overlaps its clamped 2D box by less than tau_r even for the ground-truth box itself, so the
    // release's verification always rejects it. All the others come back.
    let gt = &fd.objects[0];
    let (il, ir) = projection_ious(&fd.calib, &gt.box3d, &gt.left, gt.right.as_ref().unwrap(), None);
    assert!(il.max(ir) < 0.3, "{il} {ir}");
    for removed in subsets() {
        let release = RecoveryConfig { clamp_projection: false, ..Default::default() };
        check(&fd, &removed, &release, &[0], "release");
    }
}

/// The full pipeline (Bbox Matching -> Detection Recovery -> Semantic Fusion): LiDAR = GT minus
/// the removed cars, 2D = all cars in both views. The untouched cars stay matched LiDAR boxes and
/// exactly the removed ones are recovered.
#[test]
fn kitti_000107_full_pipeline_recovers_exactly_the_removed_cars() {
    use fusion::config::FusionConfig;
    use fusion::pipeline::{fuse_frame, FrameInput, Origin};
    let fd = frame_000107();
    let all: Vec<usize> = (0..7).collect();
    let (l, r, _) = dets_of(&fd.objects, &all);
    let cfg = FusionConfig::default();
    assert!(cfg.recovery.clamp_projection, "hlcf's default recovers truncated objects");
    for removed in subsets() {
        let lidar: Vec<Det3d> = (0..7)
            .filter(|i| !removed.contains(i))
            .map(|i| Det3d { bbox: fd.objects[i].box3d, class: Class::Car, score: 0.9 })
            .collect();
        let input = FrameInput {
            calib: &fd.calib,
            left_size: fd.left_size,
            right_size: Some(fd.right_size),
            lidar: &lidar,
            left: &l,
            right: Some(&r),
            points: Some(&fd.points),
        };
        let out = fuse_frame(&input, &cfg, &CpuPointOps, &GeometricBaseline::default());
        assert_eq!(out.stats.lidar_matched, lidar.len(), "removed {removed:?}: untouched cars stay matched");
        let kept = out.dets.iter().filter(|d| d.origin != Origin::Recovered).count();
        assert_eq!(kept, lidar.len(), "removed {removed:?}");
        let rec: Vec<&Det3d> = out.dets.iter().filter(|d| d.origin == Origin::Recovered).map(|d| &d.det).collect();
        assert_eq!(rec.len(), removed.len(), "removed {removed:?}: {:?}", out.stats);
        // One to one with the removed cars, as close as the README reports.
        let mut used = [false; 7];
        for d in rec {
            let (k, err) = removed
                .iter()
                .map(|&i| (i, (d.bbox.x - fd.objects[i].box3d.x).hypot(d.bbox.y - fd.objects[i].box3d.y)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert!(err < MAX_CENTRE_ERR && !used[k], "removed {removed:?}: car {k} at {err:.2} m");
            used[k] = true;
            assert_eq!(d.class, Class::Car);
        }
    }
}

/// Recovered-box rows where a box is a true positive more often the better its projections
/// overlap the 2D boxes and the more points its box holds.
fn recovered_population(n: usize, seed: u64) -> Vec<fusion::recovered_model::RecoveredSample> {
    use fusion::recovered_model::{RecoveredEvidence, RecoveredSample};
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (il, ir): (f64, f64) = (rng.random_range(0.3..0.95), rng.random_range(0.0..0.95));
            let box_points = rng.random_range(0..300u32);
            let logit = 6.0 * (il * ir - 0.3) + 0.5 * (box_points as f64).ln_1p() - 2.0;
            let tp = rng.random_bool(1.0 / (1.0 + (-logit).exp()));
            let evidence = RecoveredEvidence {
                class: Class::Car,
                rgb_score: rng.random_range(0.5..3.0),
                views_agree: true,
                iou_left: il,
                iou_right: ir,
                frustum_points: box_points + rng.random_range(11..500u32),
                box_points,
                height_px: rng.random_range(20.0..200.0),
                distance: rng.random_range(5.0..60.0),
            };
            RecoveredSample { evidence, target: if tp { 1.0 } else { 0.0 } }
        })
        .collect()
}

/// A score model for Cars: LiDAR part from a plain population, recovered part from
/// [`recovered_population`].
fn model_with_recovered_part() -> fusion::score_model::ScoreModel {
    use fusion::score_model::{BoxEvidence, FitOptions, Sample, ScoreModel, ViewEvidence};
    let lidar: Vec<Sample> = (0..400)
        .map(|i| {
            let s = (i % 97) as f64 / 97.0;
            let e = BoxEvidence {
                class: Class::Car,
                score: s,
                left: ViewEvidence { in_view: true, matched: (i % 3 == 0).then_some((Class::Car, 0.9, 0.8)) },
                right: ViewEvidence::default(),
                height_px: 30.0 + (i % 50) as f64,
                distance: 10.0 + (i % 40) as f64,
                points: None,
            };
            Sample { evidence: e, target: if (i * 7919) % 100 < (s * 100.0) as usize { 1.0 } else { 0.0 } }
        })
        .collect();
    let ids: Vec<String> = (0..20).map(|i| format!("x{i:05}")).collect();
    let mut m = ScoreModel::fit(&lidar, &ids, &fusion::config::FusionConfig::default(), &FitOptions::default()).unwrap();
    m.fit_recovered(&recovered_population(3000, 5), &FitOptions::default()).unwrap();
    m
}

#[test]
fn the_recovered_boxes_model_learns_the_overlaps_and_points_and_survives_its_file() {
    use fusion::recovered_model::{RecoveredEvidence, RECOVERED_FEATURES};
    let m = model_with_recovered_part();
    assert!(m.scores_recovered());
    let car = &m.recovered[0];
    let w = |name: &str| car.weights[RECOVERED_FEATURES.iter().position(|f| *f == name).unwrap()];
    assert!(w("rgb_log_score") >= 0.0, "monotone in the 2D score");
    assert!(w("iou_left") > 0.0 && w("iou_right") > 0.0 && w("log1p_box_points") > 0.0, "{:?}", car.weights);
    let e = |il: f64, ir: f64, pts: u32| RecoveredEvidence {
        class: Class::Car,
        rgb_score: 1.5,
        views_agree: true,
        iou_left: il,
        iou_right: ir,
        frustum_points: pts + 100,
        box_points: pts,
        height_px: 60.0,
        distance: 20.0,
    };
    let (good, bad) = (m.score_recovered(&e(0.9, 0.9, 200)).unwrap(), m.score_recovered(&e(0.35, 0.1, 3)).unwrap());
    assert!(good > 0.5 && bad < 0.5 && (0.0..1.0).contains(&bad), "{good} {bad}");
    assert_eq!(m.score_recovered(&RecoveredEvidence { class: Class::Pedestrian, ..e(0.9, 0.9, 200) }), None, "no Pedestrian model");
    let back = fusion::score_model::ScoreModel::from_toml_str(&m.to_toml_string(), "m.toml").unwrap();
    assert_eq!(back, m);
    let bad_features = m.to_toml_string().replace("\"log1p_box_points\"", "\"box_points\"");
    let err = fusion::score_model::ScoreModel::from_toml_str(&bad_features, "m.toml").unwrap_err().0;
    assert!(err.contains("m.toml") && err.contains("recovered-box features"), "{err}");
}

/// The full pipeline on 000107 with a score model that has a recovered part: each recovered box
/// scores what the model gives its evidence (on the LiDAR boxes' scale, in (0, 1)), the evidence
/// is the recovery's own (its IoUs, more than p_min frustum points, points in the box), and
/// without the recovered part the rule-based score stays.
#[test]
fn kitti_000107_recovered_boxes_are_scored_by_the_model() {
    use fusion::config::FusionConfig;
    use fusion::pipeline::{fit_evidence, fuse_frame, fuse_frame_scored, FrameInput, Origin};
    let fd = frame_000107();
    let all: Vec<usize> = (0..7).collect();
    let (l, r, _) = dets_of(&fd.objects, &all);
    let removed = [1usize, 3, 5];
    let lidar: Vec<Det3d> = (0..7)
        .filter(|i| !removed.contains(i))
        .map(|i| Det3d { bbox: fd.objects[i].box3d, class: Class::Car, score: 0.9 })
        .collect();
    let input = FrameInput {
        calib: &fd.calib,
        left_size: fd.left_size,
        right_size: Some(fd.right_size),
        lidar: &lidar,
        left: &l,
        right: Some(&r),
        points: Some(&fd.points),
    };
    let cfg = FusionConfig::default();
    let loc = GeometricBaseline::default();
    let m = model_with_recovered_part();
    let ev = fit_evidence(&input, &cfg, Some((&CpuPointOps, &loc)), None);
    assert_eq!(ev.recovered.len(), removed.len(), "the removed cars come back");
    let rules = fuse_frame(&input, &cfg, &CpuPointOps, &loc);
    let rule_scores: Vec<f64> = rules.dets.iter().filter(|d| d.origin == Origin::Recovered).map(|d| d.det.score).collect();
    for ((d, e), rule) in ev.recovered.iter().zip(&rule_scores) {
        assert!(e.frustum_points > cfg.recovery.p_min as u32 && e.box_points > 0, "{e:?}");
        assert!(e.iou_left.max(e.iou_right) > cfg.recovery.tau_r && e.views_agree, "{e:?}");
        assert!((e.rgb_score - 1.0 / cfg.semantic.prior).abs() < 1e-12, "both views 1.0, agreeing: 1 / prior");
        assert!((d.score - rule).abs() < 1e-12 && (*rule - e.rgb_score * e.iou_left * e.iou_right).abs() < 1e-12, "the rule-based score");
    }
    let scored = fuse_frame_scored(&input, &cfg, &m, &CpuPointOps, &loc);
    let got: Vec<f64> = scored.dets.iter().filter(|d| d.origin == Origin::Recovered).map(|d| d.det.score).collect();
    assert_eq!(got.len(), removed.len());
    for (g, (_, e)) in got.iter().zip(&ev.recovered) {
        let want = m.score_recovered(e).unwrap();
        assert_eq!(*g, want);
        assert!(*g > 0.0 && *g < 1.0);
    }
    // Without the recovered part: the rule-based score.
    let mut plain = m.clone();
    plain.fit_recovered(&[], &fusion::score_model::FitOptions::default()).unwrap();
    assert!(!plain.scores_recovered());
    let out = fuse_frame_scored(&input, &cfg, &plain, &CpuPointOps, &loc);
    let kept: Vec<f64> = out.dets.iter().filter(|d| d.origin == Origin::Recovered).map(|d| d.det.score).collect();
    assert_eq!(kept, rule_scores);
}
