//! The geometric "RGB baseline" localizer on hand-built stereo scenes.

use fusion::localizer::{bev_ray_intersection, Frustum, GeometricBaseline, ANCHOR_SIZES};
use point_ops::crop::{CpuPointOps, PointOps};
use fusion::recovery::frustum::{from_frustum_frame, frustum_points, frustum_yaw};
use geometry::{wrap_angle, Box2d, Box3d, Calib, Class, ImageSize, View};
use nalgebra::{Matrix3, Matrix3x4};
use std::f64::consts::FRAC_PI_2;

/// Rectified rig: f = 100 px, principal point (200, 100), baseline 0.5 m, LiDAR at the left camera.
fn rig() -> Calib {
    let k = Matrix3x4::new(100.0, 0.0, 200.0, 0.0, 0.0, 100.0, 100.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let mut p3 = k;
    p3[(0, 3)] = -50.0;
    let tr = Matrix3x4::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    Calib::new([k, k, k, p3], Matrix3::identity(), tr, None).unwrap()
}

/// Points on the four side faces of a box (a grid per face).
fn surface(b: &Box3d, n: usize) -> Vec<[f32; 4]> {
    let mut out = Vec::new();
    let (s, c) = b.yaw.sin_cos();
    let g = |i: usize| (i as f64 + 0.5) / n as f64;
    for i in 0..n {
        for j in 0..n {
            let (a, t) = (g(i) - 0.5, g(j));
            let local = [
                (-0.5 * b.l, a * b.w, t * b.h),
                (0.5 * b.l, a * b.w, t * b.h),
                (a * b.l, -0.5 * b.w, t * b.h),
                (a * b.l, 0.5 * b.w, t * b.h),
            ];
            for (x, y, z) in local {
                out.push([(b.x + x * c - y * s) as f32, (b.y + x * s + y * c) as f32, (b.z + z) as f32, 0.3]);
            }
        }
    }
    out
}

/// The frustum of an object as Detection Recovery builds it: boxes = the clamped projections,
/// points = the crop of the enlarged boxes, in the frustum frame with the mask channel.
fn frustum_of<'a>(calib: &'a Calib, size: ImageSize, b: &Box3d, class: Class) -> Frustum<'a> {
    let pts = surface(b, 12);
    let left = calib.project_box(View::Left, b, size).unwrap();
    let right = calib.project_box(View::Right, b, size).unwrap();
    let idx = CpuPointOps.frustum_crop(&pts, calib, &[(left.enlarge(0.05), right.enlarge(0.05))]).remove(0);
    let yaw = frustum_yaw(calib, &left);
    let points = frustum_points(calib, &pts, &idx, &left, &right, yaw);
    Frustum { points, class, left, right, left_size: size, right_size: size, yaw, calib }
}

#[test]
fn bev_ray_intersection_by_hand() {
    // y = 0 (from the origin along +x) meets the ray from (0, -1) along (1, 1) at (1, 0); the
    // height is the first ray's there.
    let p = bev_ray_intersection([0.0, 0.0, 2.0], [1.0, 0.0, -0.5], [0.0, -1.0, 0.0], [1.0, 1.0, 0.0]).unwrap();
    assert!((p[0] - 1.0).abs() < 1e-12 && p[1].abs() < 1e-12 && (p[2] - 1.5).abs() < 1e-12);
    // Parallel, or meeting behind either origin: none.
    assert!(bev_ray_intersection([0.0; 3], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [2.0, 0.0, 0.0]).is_none());
    assert!(bev_ray_intersection([0.0; 3], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 1.0, 0.0]).is_none());
    assert!(bev_ray_intersection([0.0; 3], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 1.0, 0.0]).is_none());
    assert!(bev_ray_intersection([0.0; 3], [f64::NAN, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 1.0, 0.0]).is_none());
}

#[test]
fn bottom_intersections_of_an_off_axis_car_are_opposite_footprint_corners() {
    let c = rig();
    let car = Box3d { x: 15.0, y: -4.0, z: -1.6, l: 3.9, w: 1.6, h: 1.56, yaw: 0.0 };
    let l = c.project_box_unclamped(View::Left, &car).unwrap();
    let r = c.project_box_unclamped(View::Right, &car).unwrap();
    let [a, b] = GeometricBaseline::bottom_intersections(&c, &l, &r);
    let (a, b) = (a.unwrap(), b.unwrap());
    // Left image edge: the front-left corner (largest bearing); right edge: the rear-right one.
    assert!((a[0] - 16.95).abs() < 1e-9 && (a[1] + 3.2).abs() < 1e-9, "{a:?}");
    assert!((b[0] - 13.05).abs() < 1e-9 && (b[1] + 4.8).abs() < 1e-9, "{b:?}");
    // The bottom edge y2 is the image of the nearest bottom corners (depth 13.05): the bottom
    // ray is at the bottom face's height there, and lower further away.
    assert!((b[2] + 1.6).abs() < 1e-9, "{b:?}");
    assert!((a[2] + 1.6 * 16.95 / 13.05).abs() < 1e-9, "{a:?}");
}

#[test]
fn baseline_localizes_cars_along_and_across_the_road() {
    let c = rig();
    let size = ImageSize::new(400, 200);
    let base = GeometricBaseline::default();
    let [l, w, h] = ANCHOR_SIZES[2];
    for (x, y, yaw) in [(15.0, -4.0, 0.0), (20.0, 3.0, 0.0), (12.0, 5.0, FRAC_PI_2), (25.0, -6.0, FRAC_PI_2)] {
        let car = Box3d { x, y, z: -1.7, l, w, h, yaw };
        let f = frustum_of(&c, size, &car, Class::Car);
        assert!(f.points.len() > 10);
        let got = base.localize_lidar(&f).unwrap();
        let err = (got.x - x).hypot(got.y - y);
        assert!(err < 0.05, "{car:?} -> {got:?}");
        assert!(wrap_angle(2.0 * (got.yaw - yaw)).abs() < 1e-9, "yaw {} for {yaw}", got.yaw);
        // Points spread uniformly over the faces: their mean height is the box's middle.
        assert!((got.z - car.z).abs() < 0.05, "z {} for {}", got.z, car.z);
        assert_eq!((got.l, got.w, got.h), (l, w, h));
        // Through the trait: the same box, in the frustum frame.
        let back = from_frustum_frame(&base.localize(&f).unwrap(), f.yaw);
        assert!((back.x - got.x).abs() < 1e-9 && (back.y - got.y).abs() < 1e-9);
        assert!(wrap_angle(back.yaw - got.yaw).abs() < 1e-9);
    }
}

#[test]
fn baseline_uses_the_class_anchor() {
    let c = rig();
    let size = ImageSize::new(400, 200);
    for (class, [l, w, h]) in [(Class::Pedestrian, ANCHOR_SIZES[0]), (Class::Cyclist, ANCHOR_SIZES[1])] {
        let obj = Box3d { x: 12.0, y: -2.5, z: -1.7, l, w, h, yaw: 0.0 };
        let f = frustum_of(&c, size, &obj, class);
        let got = GeometricBaseline::default().localize_lidar(&f).unwrap();
        assert_eq!((got.l, got.w, got.h), (l, w, h));
        assert!((got.x - obj.x).hypot(got.y - obj.y) < 0.05, "{class}: {got:?}");
    }
}

#[test]
fn baseline_recovers_a_car_cut_by_the_image_border_from_its_other_edge() {
    let c = rig();
    let size = ImageSize::new(300, 200);
    let [l, w, h] = ANCHOR_SIZES[2];
    // Near and to the right: the right part of the car is outside both images.
    let car = Box3d { x: 5.0, y: -3.0, z: -1.7, l, w, h, yaw: 0.0 };
    let f = frustum_of(&c, size, &car, Class::Car);
    assert_eq!((f.left.x2, f.right.x2), (300.0, 300.0), "cut by the border");
    // The paper's rule alone would average in the meaningless border-ray intersection.
    let [a, b] = GeometricBaseline::bottom_intersections(&c, &f.left, &f.right);
    if let (Some(a), Some(b)) = (a, b) {
        assert!(((a[0] + b[0]) * 0.5 - car.x).hypot((a[1] + b[1]) * 0.5 - car.y) > 1.0);
    }
    let got = GeometricBaseline::default().localize_lidar(&f).unwrap();
    assert!((got.x - car.x).hypot(got.y - car.y) < 0.1, "{got:?}");
    assert_eq!(got.yaw, 0.0);
    // Cut on both sides: no usable edge, no box.
    let wide = Frustum {
        left: Box2d::new(0.0, f.left.y1, 300.0, f.left.y2),
        right: Box2d::new(0.0, f.right.y1, 300.0, f.right.y2),
        ..f.clone()
    };
    assert!(GeometricBaseline::default().localize(&wide).is_none());
}

#[test]
fn baseline_without_points_falls_back_to_the_bottom_rays() {
    let c = rig();
    let size = ImageSize::new(400, 200);
    let car = Box3d { x: 15.0, y: -4.0, z: -1.6, l: 3.9, w: 1.6, h: 1.56, yaw: 0.0 };
    let mut f = frustum_of(&c, size, &car, Class::Car);
    f.points.clear();
    let got = GeometricBaseline::default().localize_lidar(&f).unwrap();
    assert!((got.x - 15.0).abs() < 1e-6 && (got.y + 4.0).abs() < 1e-6);
    assert!((got.z + 1.6).abs() < 1e-6 && got.yaw == 0.0);
    // NaN points are ignored.
    f.points = vec![[f32::NAN, 0.0, 0.0, 0.0, 1.0]; 20];
    assert!(GeometricBaseline::default().localize_lidar(&f).unwrap().is_finite());
}

#[test]
fn one_hot_follows_the_frustum_class() {
    let c = rig();
    let size = ImageSize::new(400, 200);
    let car = Box3d { x: 15.0, y: -4.0, z: -1.6, l: 3.9, w: 1.6, h: 1.56, yaw: 0.0 };
    let f = frustum_of(&c, size, &car, Class::Car);
    assert_eq!(f.one_hot(), [0.0, 0.0, 1.0]);
    assert_eq!(Frustum { class: Class::Pedestrian, ..f.clone() }.one_hot(), [1.0, 0.0, 0.0]);
    assert_eq!(Frustum { class: Class::Cyclist, ..f }.one_hot(), [0.0, 1.0, 0.0]);
}
