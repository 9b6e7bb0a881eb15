//! The devkit check without ../shared: the committed fixture (tests/fixtures/eval, the 1500 DEV
//! frames' labels and two real detection sets, packed) unpacked into a KITTI layout, evaluated,
//! and compared with the official devkit's own AP tables committed beside it.

use flate2::read::GzDecoder;
use kitti::eval::{self, EvalOptions, Metric, OverlapSet};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    testdata::repo().join("tests/fixtures/eval")
}

/// Unpack `<id>\t<line>` lines into `dir/<id>.txt`; `ids` get a file even when they have no line.
fn unpack(gz: &Path, dir: &Path, ids: &[String]) {
    let mut text = String::new();
    GzDecoder::new(std::fs::File::open(gz).unwrap()).read_to_string(&mut text).unwrap();
    let mut files: BTreeMap<&str, String> = ids.iter().map(|id| (id.as_str(), String::new())).collect();
    for line in text.lines() {
        let (id, rest) = line.split_once('\t').expect("id<TAB>line");
        let f = files.entry(id).or_default();
        f.push_str(rest);
        f.push('\n');
    }
    std::fs::create_dir_all(dir).unwrap();
    for (id, body) in files {
        std::fs::write(dir.join(format!("{id}.txt")), body).unwrap();
    }
}

fn run(set: &str, tmp: &Path) -> Vec<eval::ApRow> {
    let fx = fixture();
    let split = fx.join("dev.txt");
    let ids = kitti::read_split(&split).unwrap();
    assert_eq!(ids.len(), 1500);
    let gt = tmp.join("label_2");
    if !gt.is_dir() {
        unpack(&fx.join("label_2.tsv.gz"), &gt, &ids);
    }
    let pred = tmp.join(set);
    unpack(&fx.join(format!("{set}.tsv.gz")), &pred, &[]);
    let frames = eval::load_frames(&gt, &pred, Some(&split), false).unwrap();
    let rows = eval::evaluate(&frames, &EvalOptions::default());
    let path = fx.join(format!("{set}__DEV.tsv"));
    let expected = eval::parse_expected_tsv(&std::fs::read_to_string(&path).unwrap(), &path).unwrap();
    match eval::compare_expected(&rows, &expected, 0.01) {
        Ok(worst) => println!("{set}: {} rows as the devkit, largest difference {worst:.6}", expected.len()),
        Err(msg) => panic!("{set} differs from the devkit:\n{msg}"),
    }
    rows
}

#[test]
fn fixture_reproduces_devkit_tables() {
    let tmp = tempfile::tempdir().unwrap();
    let fp = run("fpointnet_v1_3d", tmp.path());
    // Three classes, no aos (fpointnet writes alpha = -10), strict and loose.
    assert_eq!(fp.iter().filter(|r| r.overlap == OverlapSet::Strict).count(), 27);
    assert!(fp.iter().all(|r| r.metric != Metric::Aos));
    let pg = run("pointgnn_car_3d", tmp.path());
    // Car only, with aos (alpha = 0 everywhere, so the devkit does compute it).
    assert_eq!(pg.iter().filter(|r| r.overlap == OverlapSet::Strict).count(), 12);
    assert!(pg.iter().any(|r| r.metric == Metric::Aos));

    // The loose set: bbox and aos as strict (mmdet3d keeps 0.7 / 0.5 / 0.5 for them); bev and 3d
    // use lower thresholds, so their AP can only be higher.
    for rows in [&fp, &pg] {
        for l in rows.iter().filter(|r| r.overlap == OverlapSet::Loose) {
            let s = rows
                .iter()
                .find(|s| {
                    s.overlap == OverlapSet::Strict
                        && (s.class, s.metric, s.difficulty) == (l.class, l.metric, l.difficulty)
                })
                .unwrap();
            match l.metric {
                Metric::Bbox | Metric::Aos => assert_eq!(l.curve, s.curve),
                _ => assert!(l.ap_r40 >= s.ap_r40 && l.ap_r11 >= s.ap_r11, "{l:?} vs {s:?}"),
            }
        }
    }
}
