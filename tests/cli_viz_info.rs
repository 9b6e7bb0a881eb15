//! End-to-end: `hlcf info` and `hlcf viz` on the frame shipped in data/sample.

use std::process::Command;

fn hlcf(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hlcf")).args(args).current_dir(testdata::repo()).output().unwrap()
}

const GT: [u8; 3] = [40, 230, 70];

#[test]
fn info_lists_what_the_frame_holds() {
    let out = hlcf(&["info", "--data", "data/sample", "--frame", "107"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(s.contains("points      103344"), "{s}");
    assert!(s.contains("image_2     1242x375") && s.contains("image_3     1242x375"), "{s}");
    assert!(s.contains("Car 7, DontCare 2, Misc 1"), "{s}");
}

#[test]
fn info_names_a_missing_frame() {
    let out = hlcf(&["info", "--data", "data/sample", "--frame", "5"]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("calib/000005.txt") && e.contains("cannot read"), "{e}");
}

#[test]
fn viz_draws_boxes_where_the_projection_says() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("000107.png");
    let out = hlcf(&["viz", "--data", "data/sample", "--frame", "000107", "--out", png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = image::open(&png).unwrap().to_rgb8();
    // The left image (1242x375), a 28-px legend, then the bird's-eye view 70 m deep at 1242/80 px/m.
    let scale = 1242.0 / 80.0;
    assert_eq!(img.width(), 1242);
    assert_eq!(img.height(), 375 + 28 + (70.0f64 * scale).round() as u32);

    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let calib = root.calib("000107").unwrap();
    let labels = root.labels("000107").unwrap().unwrap();
    let near_gt = |x: f64, y: f64| {
        // Anti-aliasing-free lines: the exact colour within 2 px of the expected spot.
        (-2..=2).any(|dx: i64| {
            (-2..=2).any(|dy: i64| {
                let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
                px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() && img.get_pixel(px as u32, py as u32).0 == GT
            })
        })
    };
    let mut checked = 0;
    for o in labels.iter().filter(|o| o.class().is_some()) {
        let b = o.box3d(&calib);
        let c = b.corners();
        // Midpoints of the box's 12 edges, wherever they project inside the image.
        for (i, j) in geometry::Box3d::EDGES {
            let m = (c[i] + c[j]) * 0.5;
            let (u, v, d) = calib.project(geometry::View::Left, m);
            let (_, _, di) = calib.project(geometry::View::Left, c[i]);
            let (_, _, dj) = calib.project(geometry::View::Left, c[j]);
            if d > 0.5 && di > 0.5 && dj > 0.5 && u > 3.0 && v > 3.0 && u < 1238.0 && v < 371.0 {
                assert!(near_gt(u, v), "no box line at ({u:.0}, {v:.0}) for {:?}", o.loc);
                checked += 1;
            }
        }
        // The bird's-eye view: the box's centre line from the centre to the front edge.
        let (fx, fy) = ((b.bev_corners()[0].0 + b.bev_corners()[3].0) * 0.5, (b.bev_corners()[0].1 + b.bev_corners()[3].1) * 0.5);
        let (mx, my) = ((b.x + fx) * 0.5, (b.y + fy) * 0.5);
        assert!(near_gt((40.0 - my) * scale, 403.0 + (70.0 - mx) * scale), "no BEV box at {mx:.1}, {my:.1}");
    }
    assert!(checked > 40, "{checked} edge midpoints checked");
    // Far from every box (the sky, top left), the image is untouched.
    let orig = image::open(testdata::repo().join("data/sample/training/image_2/000107.png")).unwrap().to_rgb8();
    assert_eq!(img.get_pixel(20, 20), orig.get_pixel(20, 20));
}

#[test]
fn viz_reports_an_unreadable_detection_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("000107.txt");
    std::fs::write(&bad, "Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 2 x 0.1 0.9\n").unwrap();
    let png = dir.path().join("v.png");
    let out = hlcf(&["viz", "--data", "data/sample", "--frame", "107", "--dets", bad.to_str().unwrap(), "--out", png.to_str().unwrap()]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("000107.txt:1:") && e.contains("z: 'x' is not a number"), "{e}");
    assert!(!png.exists(), "nothing is written on error");
}

#[test]
fn viz_never_writes_into_the_dataset_or_the_inputs() {
    let image = testdata::sample_root().join("training/image_2/000107.png");
    let before = std::fs::read(&image).unwrap();
    for (out, what) in [
        ("data/sample/training/image_2/000107.png", "refusing to write into the dataset"),
        ("data/sample/detections/hxb_car_3d/000107.png", "is inside the input"),
    ] {
        let o = hlcf(&["viz", "--data", "data/sample", "--frame", "107", "--dets", "data/sample/detections/hxb_car_3d", "--out", out]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("--out") && e.contains(what), "{out}: {e}");
    }
    assert_eq!(std::fs::read(&image).unwrap(), before);
    assert!(!testdata::sample_root().join("detections/hxb_car_3d/000107.png").exists());
}
