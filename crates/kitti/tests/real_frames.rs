//! Geometry on REAL KITTI frames: the 14 frames of ../shared/data/kitti and the frame shipped in
//! the repository (data/sample).

use geometry::{epipolar_distance, fundamental_matrix, iou_2d, View};
use kitti::KittiRoot;
use nalgebra::Vector3;

fn roots() -> Vec<KittiRoot> {
    let mut r = vec![KittiRoot::new(&testdata::sample_root()).unwrap()];
    r.extend(testdata::shared("data/kitti").map(|p| KittiRoot::new(&p).unwrap()));
    r
}

#[test]
fn projected_3d_boxes_overlap_their_2d_labels() {
    let mut all = Vec::new();
    let mut frames = 0;
    for root in roots() {
        for id in root.frame_ids().unwrap() {
            frames += 1;
            let calib = root.calib(&id).unwrap();
            let size = root.left_size(&id).unwrap();
            for (k, o) in root.labels(&id).unwrap().unwrap().iter().enumerate() {
                let Some(class) = o.class() else { continue };
                let proj = calib
                    .project_box(View::Left, &o.box3d(&calib), size)
                    .unwrap_or_else(|| panic!("{id} object {k} ({class}) does not project into image_2"));
                let iou = iou_2d(&proj, &o.bbox);
                let min = if class == geometry::Class::Pedestrian { 0.45 } else { 0.9 };
                assert!(iou >= min, "frame {id} object {k} ({class}): IoU {iou:.3} < {min}, projected {proj:?} label {:?}", o.bbox);
                all.push(iou);
            }
        }
    }
    all.sort_by(f64::total_cmp);
    let median = all[all.len() / 2];
    eprintln!("{} objects in {frames} frames, median IoU {median:.3}, min {:.3}", all.len(), all[0]);
    assert!(median >= 0.95, "median IoU {median}");
}

#[test]
fn stereo_pair_000107_satisfies_the_epipolar_constraint() {
    for root in roots() {
        let id = "000107";
        if !root.path("image_3", id, "png").exists() {
            continue;
        }
        let calib = root.calib(id).unwrap();
        let f = fundamental_matrix(calib.p_of(View::Left), calib.p_of(View::Right));
        let labels = root.labels(id).unwrap().unwrap();
        let mut n = 0;
        for o in labels.iter().filter(|o| o.class().is_some()) {
            let c = o.box3d(&calib).gravity_centre();
            let (ul, vl, dl) = calib.project(View::Left, c);
            let (ur, vr, dr) = calib.project(View::Right, c);
            assert!(dl > 0.0 && dr > 0.0);
            let d = epipolar_distance(&f, (ul, vl), (ur, vr));
            assert!(d < 0.5, "epipolar distance {d} px");
            assert!((vl - vr).abs() < 1.0, "rows differ: {vl} vs {vr}");
            // The right camera sits to the right: disparity is positive.
            assert!(ul > ur);
            n += 1;
        }
        assert_eq!(n, 7, "000107 holds 7 cars");
    }
}

#[test]
fn lidar_camera_round_trips_are_exact() {
    for root in roots() {
        for id in root.frame_ids().unwrap() {
            let calib = root.calib(&id).unwrap();
            for o in root.labels(&id).unwrap().unwrap().iter().filter(|o| o.class().is_some()) {
                let b = o.box3d(&calib);
                let (hwl, loc, ry) = calib.box_to_camera(&b);
                for k in 0..3 {
                    assert!((hwl[k] - o.hwl[k]).abs() < 1e-5);
                    assert!((loc[k] - o.loc[k]).abs() < 1e-5, "{id}: {loc:?} vs {:?}", o.loc);
                }
                let dry = geometry::wrap_angle(ry - o.ry);
                assert!(dry.abs() < 1e-5, "{id}: ry {ry} vs {}", o.ry);
                let back = calib.box_from_camera(hwl, loc, ry);
                for (a, c) in [(back.x, b.x), (back.y, b.y), (back.z, b.z), (back.yaw, b.yaw)] {
                    assert!((a - c).abs() < 1e-5);
                }
            }
            for p in root.points(&id).unwrap().iter().step_by(97) {
                let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                assert!((calib.rect_to_lidar(calib.lidar_to_rect(v)) - v).norm() < 1e-5);
            }
        }
    }
}

#[test]
fn fov_crop_keeps_only_points_seen_by_image_2() {
    let root = KittiRoot::new(&testdata::sample_root()).unwrap();
    let frame = root.frame("000107").unwrap();
    let size = frame.left_size();
    let fov = kitti::fov_filter(&frame.points, &frame.calib, size);
    // A 360-degree sweep; the camera sees roughly a fifth of it.
    assert!(fov.len() > 10_000 && fov.len() < frame.points.len() / 3, "{} of {}", fov.len(), frame.points.len());
    for p in &fov {
        let (u, v, d) = frame.calib.project(View::Left, Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        assert!(d > 0.0 && u >= 0.0 && v >= 0.0 && u <= size.w() && v <= size.h());
    }
    let r = kitti::range_filter(&fov, &kitti::POINT_CLOUD_RANGE);
    assert!(r.iter().all(|p| p[0] > 0.0 && p[0] < 69.12 && p[1].abs() < 39.68 && p[2] > -3.0 && p[2] < 1.0));
    assert!(r.len() < fov.len());
}
