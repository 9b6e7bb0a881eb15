//! `hlcf fuse` on the 14 real KITTI frames (../shared/data/kitti): ground-truth 3D boxes as the
//! LiDAR input and the label_2 boxes as the 2D input must match almost one to one; with right
//! boxes for frame 000107 (the GT projected into P3) and its point cloud, Detection Recovery runs.
//! Skipped with a message when the data is absent; a failure in CI.

use std::path::PathBuf;
use std::process::Command;

fn kitti() -> Option<PathBuf> {
    testdata::shared("data/kitti")
}

#[test]
fn ground_truth_matches_itself_and_recovery_runs_with_a_right_view() {
    let Some(k) = kitti() else { return };
    let root = kitti::KittiRoot::new(&k).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let (lidar, left, right, out) = (tmp.path().join("lidar"), tmp.path().join("left"), tmp.path().join("right"), tmp.path().join("out"));
    for d in [&lidar, &left, &right] {
        std::fs::create_dir_all(d).unwrap();
    }
    let mut n_objects = 0;
    for id in root.frame_ids().unwrap() {
        let calib = root.calib(&id).unwrap();
        let mut labels: Vec<kitti::Object> = root.labels(&id).unwrap().unwrap_or_default();
        labels.retain(|o| o.class().is_some());
        n_objects += labels.len();
        let scored: Vec<kitti::Object> = labels.iter().map(|o| kitti::Object { score: Some(0.9), ..o.clone() }).collect();
        kitti::write_objects_atomic(&left.join(format!("{id}.txt")), &scored).unwrap();
        if id != "000107" {
            kitti::write_objects_atomic(&lidar.join(format!("{id}.txt")), &scored).unwrap();
        } else {
            // As if the LiDAR branch had missed every object of 000107: no LiDAR file.
            n_objects -= labels.len();
            let size = root.left_size(&id).unwrap();
            let r: Vec<kitti::Object> = scored
                .iter()
                .filter_map(|o| {
                    let b = calib.project_box(geometry::View::Right, &o.box3d(&calib), size)?;
                    Some(kitti::Object { bbox: b, ..o.clone() })
                })
                .collect();
            kitti::write_objects_atomic(&right.join(format!("{id}.txt")), &r).unwrap();
        }
    }
    let o = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .arg("fuse")
        .arg("--data")
        .arg(&k)
        .arg("--lidar")
        .arg(&lidar)
        .arg("--rgb-left")
        .arg(&left)
        .arg("--rgb-right")
        .arg(&right)
        .arg("--out")
        .arg(&out)
        .args(["--set", "lidar.score_thresholds=[0,0,0]", "--set", "rgb.score_thresholds=[0,0,0]", "--paper"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("focal length"), "image sizes come from the PNGs here");
    let sum: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let t = &sum["total"];
    let matched = t["lidar_matched"].as_u64().unwrap() as usize;
    // Ground truth projected vs its own 2D boxes: all but heavily truncated objects match.
    assert!(matched * 10 >= n_objects * 9, "{matched} of {n_objects} matched: {t}");
    assert_eq!(t["lidar_out"].as_u64().unwrap() as usize, matched);
    // Every frame has a point cloud and the right input is given (frames missing from it have no
    // right detections, so nothing to pair).
    assert_eq!(sum["recovery_frames"]["ran"], 14, "{}", sum["recovery_frames"]);
    assert_eq!(sum["missing_in_input"]["rgb_right"], 13);
    assert_eq!(sum["missing_in_input"]["lidar"], 1);
    let f107 = sum["per_frame"].as_array().unwrap().iter().find(|f| f["id"] == "000107").unwrap();
    assert!(f107["stats"]["pairs"].as_u64().unwrap() >= 1, "{f107}");
    assert!(f107["stats"]["frustums_kept"].as_u64().unwrap() >= 1, "{f107}");
    // The LiDAR input lacks 000107's cars (see above), so they come back from the stereo pair:
    // all but the truncated nearest one, which the release's unclamped verification rejects.
    assert!(f107["stats"]["recovered"].as_u64().unwrap() >= 5, "{f107}");
    eprintln!("{matched} of {n_objects} GT objects matched; recovery on 000107: pairs {}, frustums {}, recovered {}", t["pairs"], t["frustums_kept"], t["recovered"]);
}
