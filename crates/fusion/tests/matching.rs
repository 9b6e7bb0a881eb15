//! Bbox Matching on hand-built boxes with a hand-checkable camera.

use fusion::matching::{match_boxes, match_view, LidarStatus, ViewInput};
use geometry::{iou_2d, Box2d, Box3d, Calib, Class, Det2d, Det3d, ImageSize, View};
use nalgebra::{Matrix3, Matrix3x4};

const F: f64 = 700.0;
const CX: f64 = 600.0;
const CY: f64 = 180.0;
const SIZE: ImageSize = ImageSize { width: 1242, height: 375 };

/// Pinhole K = [F 0 CX; 0 F CY; 0 0 1], R0 = I, LiDAR (x fwd, y left, z up) -> camera (x right,
/// y down, z fwd); the right camera 0.54 m to the right.
fn calib() -> Calib {
    let k = |tx: f64| Matrix3x4::new(F, 0.0, CX, tx, 0.0, F, CY, 0.0, 0.0, 0.0, 1.0, 0.0);
    let tr = Matrix3x4::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    Calib::new([k(0.0), k(0.0), k(0.0), k(-0.54 * F)], Matrix3::identity(), tr, None).unwrap()
}

fn car(x: f64, y: f64) -> Det3d {
    // l along x (yaw 0), bottom at z = -1: corners x +-2, y +-1, z in [-1, 1].
    Det3d { bbox: Box3d { x, y, z: -1.0, l: 4.0, w: 2.0, h: 2.0, yaw: 0.0 }, class: Class::Car, score: 0.9 }
}

fn det2d(x1: f64, y1: f64, x2: f64, y2: f64) -> Det2d {
    Det2d { bbox: Box2d::new(x1, y1, x2, y2), class: Class::Car, score: 0.9 }
}

/// The projection of car(20, 0) by hand: u = F X / Z + CX over X in [-1, 1], Z in [18, 22]
/// (extremes at Z = 18), v likewise.
fn car20_by_hand() -> Box2d {
    Box2d::new(CX - F / 18.0, CY - F / 18.0, CX + F / 18.0, CY + F / 18.0)
}

fn left<'a>(dets: &'a [Det2d]) -> ViewInput<'a> {
    ViewInput { view: View::Left, size: SIZE, dets }
}

#[test]
fn projection_matches_hand_computation() {
    let c = calib();
    let m = match_view(&[car(20.0, 0.0)], &c, &left(&[]), 0.5);
    let p = m.projected[0].unwrap();
    let h = car20_by_hand();
    for (a, b) in [(p.x1, h.x1), (p.y1, h.y1), (p.x2, h.x2), (p.y2, h.y2)] {
        assert!((a - b).abs() < 1e-9, "{p:?} vs {h:?}");
    }
}

#[test]
fn identical_box_matches_with_iou_one() {
    let c = calib();
    let h = car20_by_hand();
    let dets = [det2d(h.x1, h.y1, h.x2, h.y2)];
    let r = match_boxes(&[car(20.0, 0.0)], &c, &[left(&dets)], 0.5);
    assert_eq!(r.status, vec![LidarStatus::Matched]);
    let (k, iou) = r.views[0].lidar_to_2d[0].unwrap();
    assert_eq!(k, 0);
    assert!((iou - 1.0).abs() < 1e-12);
    assert!(r.views[0].unassigned.is_empty());
}

#[test]
fn tau_b_is_strict() {
    let c = calib();
    let h = car20_by_hand();
    // Shift the 2D box right by a third of its width: IoU = (2/3) / (4/3) = 0.5 up to rounding.
    let w = h.width();
    let d = det2d(h.x1 + w / 3.0, h.y1, h.x2 + w / 3.0, h.y2);
    let iou = iou_2d(&h, &d.bbox);
    assert!((iou - 0.5).abs() < 1e-9);
    let proj_iou = {
        let m = match_view(&[car(20.0, 0.0)], &c, &left(&[d]), 0.0);
        m.lidar_to_2d[0].unwrap().1
    };
    // Exactly tau_b: not a pair. Just below: a pair.
    let at = match_boxes(&[car(20.0, 0.0)], &c, &[left(&[d])], proj_iou);
    assert_eq!(at.status, vec![LidarStatus::Unmatched]);
    assert_eq!(at.views[0].unassigned, vec![0]);
    let below = match_boxes(&[car(20.0, 0.0)], &c, &[left(&[d])], proj_iou - 1e-12);
    assert_eq!(below.status, vec![LidarStatus::Matched]);
    // A third more shift: IoU 1/5, never a pair at 0.5.
    let d2 = det2d(h.x1 + w / 1.5, h.y1, h.x2 + w / 1.5, h.y2);
    assert_eq!(match_boxes(&[car(20.0, 0.0)], &c, &[left(&[d2])], 0.5).status, vec![LidarStatus::Unmatched]);
}

#[test]
fn in_view_out_of_view_and_removal() {
    let c = calib();
    let lidar = [
        car(20.0, 0.0),   // in view, matched
        car(30.0, 5.0),   // in view, no 2D box: unmatched (a LiDAR false positive)
        car(-20.0, 0.0),  // wholly behind the camera
        car(5.0, 40.0),   // far to the left, outside the image
        car(1.5, 0.0),    // straddles the near plane: clipped, in view (fills the image)
    ];
    let h = car20_by_hand();
    let dets = [det2d(h.x1, h.y1, h.x2, h.y2)];
    let r = match_boxes(&lidar, &c, &[left(&dets)], 0.5);
    use LidarStatus::*;
    assert_eq!(r.status, vec![Matched, Unmatched, OutOfView, OutOfView, Unmatched]);
    assert!(r.views[0].projected[2].is_none());
    assert!(r.views[0].projected[3].is_none());
    let near = r.views[0].projected[4].unwrap();
    assert_eq!((near.x1, near.y1, near.x2, near.y2), (0.0, 0.0, 1242.0, 375.0));
}

#[test]
fn right_view_alone_can_match() {
    let c = calib();
    let lidar = [car(20.0, 0.0)];
    let m_right = match_view(&lidar, &c, &ViewInput { view: View::Right, size: SIZE, dets: &[] }, 0.5);
    let pr = m_right.projected[0].unwrap();
    // Right camera: u shifted by -0.54 F / Z, between -0.54F/18 and -0.54F/22 at the two ends.
    assert!(pr.x1 < car20_by_hand().x1);
    let right = [det2d(pr.x1, pr.y1, pr.x2, pr.y2)];
    let r = match_boxes(
        &lidar,
        &c,
        &[left(&[]), ViewInput { view: View::Right, size: SIZE, dets: &right }],
        0.5,
    );
    assert_eq!(r.status, vec![LidarStatus::Matched]);
    assert!(r.views[0].lidar_to_2d[0].is_none());
    assert_eq!(r.views[1].lidar_to_2d[0].unwrap().0, 0);
}

#[test]
fn assignment_maximises_total_iou_and_ignores_class() {
    let c = calib();
    let lidar = [car(20.0, 0.0), car(20.0, -1.0)];
    let m0 = match_view(&lidar, &c, &left(&[]), 0.5);
    let (p0, p1) = (m0.projected[0].unwrap(), m0.projected[1].unwrap());
    // 2D box A lies between the two projections (slightly nearer p0), B is exactly p1.
    let mid = |a: f64, b: f64| 0.6 * a + 0.4 * b;
    let a = Det2d { class: Class::Pedestrian, ..det2d(mid(p0.x1, p1.x1), p0.y1, mid(p0.x2, p1.x2), p0.y2) };
    let b = det2d(p1.x1, p1.y1, p1.x2, p1.y2);
    let r = match_boxes(&lidar, &c, &[left(&[b, a])], 0.5);
    // The optimal pairs, and a Pedestrian 2D box matches a Car 3D box (class is ignored).
    assert_eq!(r.views[0].lidar_to_2d[0].map(|x| x.0), Some(1));
    assert_eq!(r.views[0].lidar_to_2d[1].map(|x| x.0), Some(0));
    assert_eq!(r.status, vec![LidarStatus::Matched, LidarStatus::Matched]);

    // One 2D box spanning both projections, the other exactly the first: the assignment gives
    // the exact box to the first and the spanning one to the second (the total-maximising
    // choice; a row-greedy matcher on IoU alone is checked against in tests/assign.rs).
    let big = det2d(p1.x1, p0.y1, p0.x2, p0.y2); // spans both projections
    let r = match_boxes(&lidar, &c, &[left(&[big, det2d(p0.x1, p0.y1, p0.x2, p0.y2)])], 0.0);
    assert_eq!(r.views[0].lidar_to_2d[0].map(|x| x.0), Some(1));
    assert_eq!(r.views[0].lidar_to_2d[1].map(|x| x.0), Some(0));
}

#[test]
fn unassigned_and_invalid_2d_boxes() {
    let c = calib();
    let h = car20_by_hand();
    let dets = [
        det2d(h.x1, h.y1, h.x2, h.y2),          // matched
        det2d(100.0, 100.0, 150.0, 200.0),      // valid, unassigned
        det2d(f64::NAN, 0.0, 10.0, 10.0),       // not finite
        det2d(50.0, 50.0, 40.0, 60.0),          // inverted
        det2d(2000.0, 10.0, 2100.0, 50.0),      // outside the image
        det2d(-50.0, 300.0, 30.0, 400.0),       // partly outside: clamped, valid
    ];
    let r = match_boxes(&[car(20.0, 0.0)], &c, &[left(&dets)], 0.5);
    assert_eq!(r.views[0].unassigned, vec![1, 5]);
    assert_eq!(r.views[0].invalid, vec![2, 3, 4]);
    assert_eq!(r.views[0].clamped[5], Box2d::new(0.0, 300.0, 30.0, 375.0));
    assert_eq!(r.views[0].det2d_to_lidar[0], Some(0));
}

#[test]
fn non_finite_3d_boxes_and_empty_inputs() {
    let c = calib();
    let mut bad = car(20.0, 0.0);
    bad.bbox.x = f64::NAN;
    let r = match_boxes(&[bad], &c, &[left(&[det2d(0.0, 0.0, 100.0, 100.0)])], 0.5);
    assert_eq!(r.status, vec![LidarStatus::OutOfView]);
    assert_eq!(r.views[0].unassigned, vec![0]);
    let r = match_boxes(&[], &c, &[left(&[])], 0.5);
    assert!(r.status.is_empty() && r.views[0].unassigned.is_empty());
}
