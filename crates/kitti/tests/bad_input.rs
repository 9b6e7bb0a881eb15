//! Bad input gives an error naming the file (and line) and what is wrong: never a panic.

use kitti::{read_calib, read_objects, read_points, read_split, KittiRoot, ScoreColumn};
use std::path::{Path, PathBuf};

const CALIB: &str = include_str!("../../../data/sample/training/calib/000107.txt");

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn err_of<T: std::fmt::Debug>(r: kitti::Result<T>) -> String {
    r.expect_err("must be an error").to_string()
}

#[test]
fn point_cloud_of_wrong_size_is_named_as_truncated() {
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "000001.bin", &[0u8; 16 * 3 + 5]);
    let e = err_of(read_points(&p));
    assert!(e.contains("000001.bin") && e.contains("53 bytes is not a multiple of 16"), "{e}");
}

#[test]
fn non_finite_points_are_named_with_their_index() {
    let d = tempfile::tempdir().unwrap();
    let mut bytes = Vec::new();
    for (i, v) in [1.0f32, 2.0, 3.0, 0.5, 4.0, f32::NAN, 1.0, 0.2, 1.0, 1.0, f32::INFINITY, 0.0].iter().enumerate() {
        let _ = i;
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let p = write(d.path(), "nan.bin", &bytes);
    let e = err_of(read_points(&p));
    assert!(e.contains("nan.bin") && e.contains("point 1 has a non-finite y"), "{e}");
}

#[test]
fn implausibly_far_points_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let bytes: Vec<u8> = [1.0f32, 2.0, 3.0, 0.5, 4.0, 5.0, 3.0e30, 0.1].iter().flat_map(|v| v.to_le_bytes()).collect();
    let p = write(d.path(), "far.bin", &bytes);
    let e = err_of(read_points(&p));
    assert!(e.contains("far.bin") && e.contains("point 1 has an implausible z"), "{e}");
}

#[test]
fn calib_without_p3_or_with_a_short_row() {
    let d = tempfile::tempdir().unwrap();
    let no_p3: String = CALIB.lines().filter(|l| !l.starts_with("P3:")).map(|l| format!("{l}\n")).collect();
    let p = write(d.path(), "no_p3.txt", no_p3.as_bytes());
    let e = err_of(read_calib(&p));
    assert!(e.contains("no_p3.txt") && e.contains("missing P3"), "{e}");

    let short: String = CALIB
        .lines()
        .map(|l| if l.starts_with("R0_rect:") { "R0_rect: 1 0 0 0 1 0 0 0\n".to_string() } else { format!("{l}\n") })
        .collect();
    let p = write(d.path(), "short.txt", short.as_bytes());
    let e = err_of(read_calib(&p));
    assert!(e.contains("short.txt:5:") && e.contains("R0_rect has 8 values, expected 9"), "{e}");

    let bad = CALIB.replace("7.215377000000e+02", "7.21x");
    let p = write(d.path(), "bad.txt", bad.as_bytes());
    let e = err_of(read_calib(&p));
    assert!(e.contains("bad.txt:1:") && e.contains("'7.21x' is not a number"), "{e}");
}

#[test]
fn label_lines_with_missing_fields_or_non_numbers() {
    let d = tempfile::tempdir().unwrap();
    let good = "Car 0.00 0 -1.44 470.09 178.30 539.83 233.30 1.58 1.65 3.91 -3.28 1.77 22.89 -1.58\n";
    let p = write(d.path(), "000002.txt", format!("{good}Car 0.00 0 -1.44 470.09 178.30 539.83 233.30 1.58 1.65 3.91 -3.28 1.77 22.89\n").as_bytes());
    let e = err_of(read_objects(&p, ScoreColumn::Label));
    assert!(e.contains("000002.txt:2:") && e.contains("14 fields, expected 15"), "{e}");

    let p = write(d.path(), "000003.txt", good.replace("22.89", "far").as_bytes());
    let e = err_of(read_objects(&p, ScoreColumn::Label));
    assert!(e.contains("000003.txt:1:") && e.contains("z: 'far' is not a number"), "{e}");

    let p = write(d.path(), "000004.txt", good.replace("1.65", "nan").as_bytes());
    let e = err_of(read_objects(&p, ScoreColumn::Label));
    assert!(e.contains("000004.txt:1:") && e.contains("width: 'nan' is not finite"), "{e}");

    // A result file needs its score column.
    let p = write(d.path(), "000005.txt", good.as_bytes());
    let e = err_of(read_objects(&p, ScoreColumn::Required));
    assert!(e.contains("000005.txt:1:") && e.contains("15 fields, expected 16"), "{e}");
    assert_eq!(read_objects(&p, ScoreColumn::Optional).unwrap()[0].score, None);
}

#[test]
fn missing_and_unreadable_images() {
    let d = tempfile::tempdir().unwrap();
    for sub in ["calib", "image_2", "velodyne", "label_2"] {
        std::fs::create_dir_all(d.path().join("training").join(sub)).unwrap();
    }
    write(&d.path().join("training/calib"), "000001.txt", CALIB.as_bytes());
    let root = KittiRoot::new(d.path()).unwrap();
    let e = err_of(root.left_size("000001"));
    assert!(e.contains("image_2/000001.png") && e.contains("cannot open image"), "{e}");
    write(&d.path().join("training/image_2"), "000001.png", b"not a png at all");
    write(&d.path().join("training/velodyne"), "000001.bin", &[0u8; 32]);
    let e = err_of(root.frame("000001"));
    assert!(e.contains("image_2/000001.png") && e.contains("image"), "{e}");
    // Not a KITTI root at all.
    let e = err_of(KittiRoot::new(&d.path().join("training/image_2")));
    assert!(e.contains("not a KITTI object root"), "{e}");
}

#[test]
fn split_files_with_junk() {
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "val.txt", b"000001\n12\n\nabc\n");
    let e = err_of(read_split(&p));
    assert!(e.contains("val.txt:4:") && e.contains("'abc' is not a frame id"), "{e}");
    let p = write(d.path(), "ok.txt", b"000001\n12\n");
    assert_eq!(read_split(&p).unwrap(), vec!["000001", "000012"]);
}

#[test]
fn det2d_one_line_format_errors() {
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "rgb.txt", b"dataset/image_2/000001.png 2 0.99 389 181 424 202\ndataset/image_2/000001.png 7 0.5 1 2 3 4\n");
    let e = err_of(kitti::read_det2d_lines(&p));
    assert!(e.contains("rgb.txt:2:") && e.contains("class id '7'"), "{e}");
    let p = write(d.path(), "rgb2.txt", b"dataset/image_2/000001.png 2 0.99 389 181 424 202\ndataset/image_2/000004.png 1 0.5 1 2 3 4\n");
    let m = kitti::read_det2d_lines(&p).unwrap();
    assert_eq!(m["000001"][0].class, geometry::Class::Car);
    assert_eq!(m["000004"][0].class, geometry::Class::Pedestrian);
}

#[test]
fn results_are_written_atomically_and_read_back() {
    let d = tempfile::tempdir().unwrap();
    let calib = kitti::parse_calib(CALIB, Path::new("calib")).unwrap();
    let det = geometry::Det3d {
        bbox: geometry::Box3d { x: 15.0, y: 1.0, z: -1.6, l: 3.9, w: 1.6, h: 1.56, yaw: 0.2 },
        class: geometry::Class::Car,
        score: 12.345678901,
    };
    let obj = kitti::object_from_det3d(&det, &calib, geometry::ImageSize::new(1242, 375));
    let p = d.path().join("000107.txt");
    std::fs::write(&p, "old contents\n").unwrap();
    kitti::write_objects_atomic(&p, &[obj.clone()]).unwrap();
    let back = read_objects(&p, ScoreColumn::Required).unwrap();
    assert_eq!(back.len(), 1);
    assert_eq!(back[0].score, Some(12.345678901));
    let b = back[0].box3d(&calib);
    assert!((b.x - 15.0).abs() < 1e-3 && (b.yaw - 0.2).abs() < 1e-3, "{b:?}");
    assert!(back[0].bbox.is_nonempty());
    // No temporary files are left behind.
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    // A folder that does not exist is an error naming the file.
    let e = err_of(kitti::write_objects_atomic(&d.path().join("missing/000107.txt"), &[obj]));
    assert!(e.contains("missing/000107.txt") && e.contains("cannot write"), "{e}");
}
