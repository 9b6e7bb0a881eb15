//! Bad input to the evaluation: the messages name the file, the line and what to do.

use kitti::eval;
use std::path::Path;

const GT: &str = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n";
const DET: &str = "Car -1 -1 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57 0.9\n";
const DET_NO_SCORE: &str = "Car -1 -1 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n";

fn layout(dir: &Path, det: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let gt = dir.join("label_2");
    let pred = dir.join("pred");
    std::fs::create_dir_all(&gt).unwrap();
    std::fs::create_dir_all(&pred).unwrap();
    std::fs::write(gt.join("000001.txt"), GT).unwrap();
    std::fs::write(gt.join("000002.txt"), GT).unwrap();
    std::fs::write(pred.join("000001.txt"), det).unwrap();
    (gt, pred)
}

#[test]
fn malformed_line_names_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = DET.replace("1.85", "x1.85");
    let (gt, pred) = layout(tmp.path(), &format!("{DET}\n{bad}"));
    let e = eval::load_frames(&gt, &pred, None, false).unwrap_err().to_string();
    let want = format!("{}:3: alpha: 'x1.85' is not a number", pred.join("000001.txt").display());
    assert_eq!(e, want);

    // Ground truth too.
    std::fs::write(pred.join("000001.txt"), DET).unwrap();
    std::fs::write(gt.join("000002.txt"), format!("{GT}Car 0.00 0 1.85\n")).unwrap();
    let e = eval::load_frames(&gt, &pred, None, false).unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}:2: 4 fields", gt.join("000002.txt").display())), "{e}");
}

#[test]
fn result_without_score_needs_no_score() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, pred) = layout(tmp.path(), DET_NO_SCORE);
    let e = eval::load_frames(&gt, &pred, None, false).unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}:1: 15 fields, expected 16", pred.join("000001.txt").display())), "{e}");
    assert!(e.contains("--no-score"), "{e}");
    let frames = eval::load_frames(&gt, &pred, None, true).unwrap();
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[0].det.len(), 1);
    assert_eq!(frames[0].det[0].score, Some(1.0));
    // The second frame has no result file: no detections, not an error.
    assert!(frames[1].det.is_empty());
    // With --no-score a score that is present is ignored too (every detection ranks equally).
    std::fs::write(pred.join("000001.txt"), DET).unwrap();
    assert_eq!(eval::load_frames(&gt, &pred, None, true).unwrap()[0].det[0].score, Some(1.0));
}

#[test]
fn split_frames_need_ground_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, pred) = layout(tmp.path(), DET);
    let split = tmp.path().join("val.txt");
    std::fs::write(&split, "000001\n000002\n000007\n9\n").unwrap();
    let e = eval::load_frames(&gt, &pred, Some(&split), false).unwrap_err().to_string();
    assert_eq!(
        e,
        format!(
            "{}: 2 frame(s) of the split have no ground-truth file in {} (first: {}; e.g. 000007, 000009)",
            split.display(),
            gt.display(),
            gt.join("000007.txt").display()
        )
    );
    std::fs::write(&split, "1\n2\n").unwrap();
    let frames = eval::load_frames(&gt, &pred, Some(&split), false).unwrap();
    assert_eq!(frames.iter().map(|f| f.id.as_str()).collect::<Vec<_>>(), ["000001", "000002"]);
}

#[test]
fn missing_folders_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, _) = layout(tmp.path(), DET);
    let nowhere = tmp.path().join("nowhere");
    let e = eval::load_frames(&gt, &nowhere, None, false).unwrap_err().to_string();
    assert_eq!(e, format!("{}: prediction folder not found", nowhere.display()));
    let e = eval::load_frames(&nowhere, &gt, None, false).unwrap_err().to_string();
    assert_eq!(e, format!("{}: ground-truth folder not found", nowhere.display()));
}

#[test]
fn without_split_every_gt_file_is_a_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, pred) = layout(tmp.path(), DET);
    std::fs::write(pred.join("000005.txt"), DET).unwrap(); // no ground truth: not evaluated
    std::fs::write(gt.join("notes.md"), "not a label").unwrap();
    let frames = eval::load_frames(&gt, &pred, None, false).unwrap();
    assert_eq!(frames.iter().map(|f| f.id.as_str()).collect::<Vec<_>>(), ["000001", "000002"]);
}
