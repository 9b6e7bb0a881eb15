//! Fuzzing the KITTI parsers with mutated real files (testdata::fuzz): labels and result files,
//! calibration, the one-line 2D detection format, split files, devkit AP tables and velodyne
//! sweeps. Every case must give either the exact reading of the input or an error naming the
//! file and, for line formats, the first bad line; never a panic.
//!
//! The normal tests run a short smoke campaign. A long one (its count and failures are printed):
//!
//! ```sh
//! HLCF_FUZZ_CASES=1000000 HLCF_FUZZ_SEED=7 HLCF_FUZZ_CRASH_DIR=/tmp/hlcf-fuzz \
//!   nice -n 10 cargo test --release -p hlcf-kitti --test fuzz -- --nocapture
//! ```

use kitti::{parse_calib, parse_det2d_lines, parse_objects, parse_points, parse_split, ScoreColumn, MAX_COORD};
use std::path::{Path, PathBuf};
use testdata::fuzz::{self, Kind};

const SMOKE: u64 = 10_000;

/// Up to `n` files of `dir` with extension `ext`, sorted, read whole.
fn files(dir: &Path, ext: &str, n: usize) -> Vec<Vec<u8>> {
    let Ok(rd) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut paths: Vec<PathBuf> =
        rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|e| e == ext)).collect();
    paths.sort();
    paths.iter().take(n).map(|p| std::fs::read(p).unwrap()).collect()
}

fn shared_files(rel: &str, ext: &str, n: usize) -> Vec<Vec<u8>> {
    testdata::shared(&format!("data/{rel}")).map(|d| files(&d, ext, n)).unwrap_or_default()
}

/// The first `n` lines of a text, as seeds of `per` lines each.
fn line_chunks(text: &[u8], n: usize, per: usize) -> Vec<Vec<u8>> {
    let lines: Vec<&[u8]> = text.split_inclusive(|&b| b == b'\n').take(n).collect();
    lines.chunks(per).map(|c| c.concat()).collect()
}

fn sample(rel: &str) -> PathBuf {
    testdata::sample_root().join(rel)
}

const PATH: &str = "/fuzz/000042.txt";

/// The error must name the file and exactly `line`.
fn expect_error_at<T: std::fmt::Debug>(r: kitti::Result<T>, line: usize, why: &str) -> Result<(), String> {
    match r {
        Ok(v) => Err(format!("accepted, but line {line} is bad ({why}): {v:?}")),
        Err(e) if e.path != Path::new(PATH) => Err(format!("error does not name the file: {e}")),
        Err(e) if e.line != Some(line) => Err(format!("error names line {:?}, the first bad line is {line} ({why}): {e}", e.line)),
        Err(e) if e.what.is_empty() || !e.to_string().starts_with(&format!("{PATH}:{line}: ")) => Err(format!("bad message: {e}")),
        Err(_) => Ok(()),
    }
}

fn finite(tok: &str) -> Option<f64> {
    tok.parse::<f64>().ok().filter(|v| v.is_finite())
}

// ---------------------------------------------------------------------------------------------
// Labels and result files.

/// What a label line must read as, or why it is bad.
fn label_oracle(tok: &[&str], score: ScoreColumn) -> Result<Vec<f64>, String> {
    let n_ok = match score {
        ScoreColumn::Required => tok.len() == 16,
        _ => tok.len() == 15 || tok.len() == 16,
    };
    if !n_ok {
        return Err(format!("{} fields", tok.len()));
    }
    let mut v = Vec::new();
    for t in &tok[1..] {
        v.push(finite(t).ok_or_else(|| format!("'{t}' is not a finite number"))?);
    }
    let occ = v[1];
    if occ.fract() != 0.0 || occ < i32::MIN as f64 || occ > i32::MAX as f64 {
        return Err(format!("occluded '{}'", tok[2]));
    }
    Ok(v)
}

fn check_labels(bytes: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    let path = Path::new(PATH);
    for score in [ScoreColumn::Label, ScoreColumn::Required, ScoreColumn::Optional] {
        let r = parse_objects(&text, path, score);
        let mut expected = Vec::new();
        let mut bad = None;
        for (i, line) in text.lines().enumerate() {
            let tok: Vec<&str> = line.split_whitespace().collect();
            if tok.is_empty() {
                continue;
            }
            match label_oracle(&tok, score) {
                Ok(v) => expected.push((tok[0].to_string(), v)),
                Err(why) => {
                    bad = Some((i + 1, why));
                    break;
                }
            }
        }
        if let Some((line, why)) = bad {
            expect_error_at(r, line, &why).map_err(|e| format!("{score:?}: {e}"))?;
            continue;
        }
        let objs = r.map_err(|e| format!("{score:?}: refused a valid file: {e}"))?;
        if objs.len() != expected.len() {
            return Err(format!("{score:?}: {} objects from {} lines", objs.len(), expected.len()));
        }
        for (o, (kind, v)) in objs.iter().zip(&expected) {
            let got = [
                o.truncated, o.occluded as f64, o.alpha, o.bbox.x1, o.bbox.y1, o.bbox.x2, o.bbox.y2, o.hwl[0], o.hwl[1],
                o.hwl[2], o.loc[0], o.loc[1], o.loc[2], o.ry,
            ];
            if &o.kind != kind || got[..] != v[..14] || o.score != v.get(14).copied() {
                return Err(format!("{score:?}: misread: {o:?} from {kind} {v:?}"));
            }
        }
        // Written back and read again: the same objects, to the written precision.
        let written = kitti::format_objects(&objs);
        let again = parse_objects(&written, path, ScoreColumn::Optional)
            .map_err(|e| format!("cannot read back what format_objects wrote: {e}\n{written}"))?;
        for (a, b) in objs.iter().zip(&again) {
            let near = |x: f64, y: f64, decimals: f64| (x - y).abs() <= 0.5 * 10f64.powf(-decimals) * (1.0 + 1e-9) + x.abs() * 1e-15;
            let geo = |o: &kitti::Object| {
                [o.alpha, o.bbox.x1, o.bbox.y1, o.bbox.x2, o.bbox.y2, o.hwl[0], o.hwl[1], o.hwl[2], o.loc[0], o.loc[1], o.loc[2], o.ry]
            };
            let ok = a.kind == b.kind
                && a.occluded == b.occluded
                && a.score == b.score
                && near(a.truncated, b.truncated, 2.0)
                && geo(a).iter().zip(geo(b)).all(|(&x, y)| near(x, y, 4.0));
            if !ok || objs.len() != again.len() {
                return Err(format!("round trip changed {a:?} into {b:?}"));
            }
        }
    }
    Ok(())
}

#[test]
fn fuzz_label_and_result_files() {
    let mut seeds = files(&sample("training/label_2"), "txt", 10);
    seeds.extend(files(&sample("detections/hxb_car_3d"), "txt", 10));
    seeds.extend(files(&sample("detections/cascade_rcnn_car_2d"), "txt", 10));
    seeds.extend(shared_files("kitti/training/label_2", "txt", 14));
    for det in ["hxb_car_3d", "pointgnn_car_3d", "fpointnet_v1_3d", "cascade_rcnn_car_2d"] {
        seeds.extend(shared_files(&format!("detections_dev/{det}"), "txt", 6));
    }
    seeds.push(Vec::new());
    let dict = ["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "DontCare", "-10", "-1000", "0.00"];
    fuzz::run("labels", Kind::Text, &seeds, &dict, fuzz::cases(SMOKE), check_labels).assert_clean();
}

// ---------------------------------------------------------------------------------------------
// Calibration.

const CALIB_KEYS: [(&str, &str, usize); 6] = [
    ("P0", "P0", 12),
    ("P1", "P1", 12),
    ("P2", "P2", 12),
    ("P3", "P3", 12),
    ("R0_rect", "R_rect", 9),
    ("Tr_velo_to_cam", "Tr_velo_cam", 12),
];

fn check_calib(bytes: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    let r = parse_calib(&text, Path::new(PATH));
    // Line by line: `KEY: finite numbers`, each key once.
    let mut rows: Vec<(String, usize, Vec<f64>)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let Some((key, rest)) = line.split_once(':') else { return expect_error_at(r, i + 1, "no colon") };
        let key = key.trim();
        let vals: Option<Vec<f64>> = rest.split_whitespace().map(finite).collect();
        let Some(vals) = vals else { return expect_error_at(r, i + 1, "not a finite number") };
        if rows.iter().any(|(k, _, _)| k == key) {
            return expect_error_at(r, i + 1, "key twice");
        }
        rows.push((key.to_string(), i + 1, vals));
    }
    let find = |k: &str| rows.iter().find(|(key, _, _)| key == k);
    // Required rows in the parser's order; the first missing or miscounted one is the error.
    let mut p2 = Vec::new();
    for (key, alias, n) in CALIB_KEYS {
        match find(key).or_else(|| find(alias)) {
            None => {
                return match r {
                    Err(e) if e.line.is_none() && e.what == format!("missing {key}") && e.path == Path::new(PATH) => Ok(()),
                    other => Err(format!("{key} is missing, got {other:?}")),
                }
            }
            Some((_, line, v)) if v.len() != n => return expect_error_at(r, *line, "wrong count"),
            Some((_, _, v)) if key == "P2" => p2 = v.clone(),
            Some(_) => {}
        }
    }
    if let Some((_, line, v)) = find("Tr_imu_to_velo").or_else(|| find("Tr_imu_velo")) {
        if v.len() != 12 {
            return expect_error_at(r, *line, "Tr_imu_to_velo count");
        }
    }
    match r {
        // Not invertible or overflowing: an error for the file, not a line.
        Err(e) if e.line.is_none() && e.path == Path::new(PATH) && (e.what.contains("invertible") || e.what.contains("overflow")) => Ok(()),
        Err(e) => Err(format!("refused a well-formed file: {e}")),
        Ok(c) => {
            let got: Vec<f64> = (0..3).flat_map(|r| (0..4).map(move |k| (r, k))).map(|(r, k)| c.p_of(geometry::View::Left)[(r, k)]).collect();
            if got != p2 {
                return Err(format!("P2 misread: {got:?} from {p2:?}"));
            }
            let m = c.lidar_to_image(geometry::View::Right);
            if !m.iter().all(|v| v.is_finite()) || !c.rect_to_lidar(nalgebra::Vector3::new(1.0, 2.0, 3.0)).iter().all(|v| v.is_finite()) {
                return Err("accepted a calibration whose transforms are not finite".into());
            }
            Ok(())
        }
    }
}

#[test]
fn fuzz_calib_files() {
    let mut seeds = files(&sample("training/calib"), "txt", 10);
    seeds.extend(shared_files("kitti/training/calib", "txt", 14));
    seeds.extend(shared_files("kitti_val_dev/training/calib", "txt", 10));
    seeds.push(Vec::new());
    let dict: Vec<&str> = CALIB_KEYS.iter().flat_map(|(k, a, _)| [*k, *a]).chain(["P2:", "R0_rect:", "Tr_imu_to_velo:", "Tr_imu_velo"]).collect();
    fuzz::run("calib", Kind::Text, &seeds, &dict, fuzz::cases(SMOKE), check_calib).assert_clean();
}

// ---------------------------------------------------------------------------------------------
// The one-line 2D detection format.

fn check_det2d(bytes: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    let r = parse_det2d_lines(&text, Path::new(PATH));
    let mut expected: kitti::Det2dFrame = Default::default();
    for (i, line) in text.lines().enumerate() {
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.is_empty() {
            continue;
        }
        let bad = |why: &str| expect_error_at(r.clone(), i + 1, why);
        if tok.len() != 7 {
            return bad("field count");
        }
        let stem = Path::new(tok[0]).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let Some(n) = Some(&stem).filter(|s| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit())).and_then(|s| s.parse::<u64>().ok()) else {
            return bad("not a frame image");
        };
        let class = match tok[1] {
            "1" => geometry::Class::Pedestrian,
            "2" => geometry::Class::Car,
            "3" => geometry::Class::Cyclist,
            _ => return bad("class id"),
        };
        let v: Option<Vec<f64>> = tok[2..].iter().map(|t| finite(t)).collect();
        let Some(v) = v else { return bad("not a finite number") };
        expected.entry(format!("{n:06}")).or_default().push(geometry::Det2d {
            bbox: geometry::Box2d::new(v[1], v[2], v[3], v[4]),
            class,
            score: v[0],
        });
    }
    match r {
        Ok(got) if got == expected => Ok(()),
        Ok(got) => Err(format!("misread: {got:?}, expected {expected:?}")),
        Err(e) => Err(format!("refused a valid file: {e}")),
    }
}

#[test]
fn fuzz_det2d_lines() {
    let mut seeds = vec![
        b"dataset/KITTI/object/training/image_2/000001.png 2 0.998467 389 181 424 202\n7.png 1 0.5 1 2 3 4\n".to_vec(),
        Vec::new(),
    ];
    if let Some(p) = testdata::shared("data/detections_dev/fpointnet_2d/rgb_detection_dev.txt") {
        seeds.extend(line_chunks(&std::fs::read(p).unwrap(), 300, 30));
    }
    let dict = ["1", "2", "3", "0", "4", "000001.png", "a/b/000007.png", ".png", "x.png", "/", "image_2/"];
    fuzz::run("det2d", Kind::Text, &seeds, &dict, fuzz::cases(SMOKE), check_det2d).assert_clean();
}

// ---------------------------------------------------------------------------------------------
// Split files.

fn check_split(bytes: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    let r = parse_split(&text, Path::new(PATH));
    let mut expected = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let Some(n) = Some(t).filter(|t| t.bytes().all(|b| b.is_ascii_digit())).and_then(|t| t.parse::<u64>().ok()) else {
            return expect_error_at(r, i + 1, "not a frame id");
        };
        let id = format!("{n:06}");
        if expected.contains(&id) {
            return expect_error_at(r, i + 1, "listed twice");
        }
        expected.push(id);
    }
    match r {
        Ok(got) if got == expected => Ok(()),
        Ok(got) => Err(format!("misread: {got:?}, expected {expected:?}")),
        Err(e) => Err(format!("refused a valid file: {e}")),
    }
}

#[test]
fn fuzz_split_files() {
    let mut seeds = files(&sample("ImageSets"), "txt", 5);
    for rel in ["kitti/ImageSets/val.txt", "kitti_val_dev/ImageSets/dev.txt"] {
        if let Some(p) = testdata::shared(&format!("data/{rel}")) {
            seeds.extend(line_chunks(&std::fs::read(p).unwrap(), 200, 40));
        }
    }
    seeds.push(Vec::new());
    fuzz::run("split", Kind::Text, &seeds, &["000001", "7", "0", "+5", "-3"], fuzz::cases(SMOKE), check_split).assert_clean();
}

// ---------------------------------------------------------------------------------------------
// Devkit AP tables (`hlcf eval --expect`).

fn check_expected_tsv(bytes: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    let n_lines = text.lines().count();
    match kitti::eval::parse_expected_tsv(&text, Path::new(PATH)) {
        Ok(rows) if rows.iter().all(|r| r.ap_r11.is_finite() && r.ap_r40.is_finite()) => Ok(()),
        Ok(rows) => Err(format!("accepted a non-finite AP: {rows:?}")),
        Err(e) if e.path == Path::new(PATH) && e.line.is_some_and(|l| (1..=n_lines).contains(&l)) => Ok(()),
        Err(e) => Err(format!("error without the file and a line of it: {e}")),
    }
}

#[test]
fn fuzz_expected_ap_tables() {
    let mut seeds = shared_files("expected_ap", "tsv", 5);
    seeds.push(b"class\tmetric\tdifficulty\tap_r11\tap_r40\nCar\tbbox\teasy\t90.7239\t96.6134\n".to_vec());
    let dict = ["\t", "Car", "Pedestrian", "Cyclist", "bbox", "bev", "3d", "aos", "easy", "moderate", "hard", "class"];
    fuzz::run("expected_tsv", Kind::Text, &seeds, &dict, fuzz::cases(SMOKE), check_expected_tsv).assert_clean();
}

// ---------------------------------------------------------------------------------------------
// Velodyne sweeps.

fn check_points(bytes: &[u8]) -> Result<(), String> {
    let r = parse_points(bytes, Path::new("/fuzz/000042.bin"));
    let named = |e: &kitti::Error| e.path == Path::new("/fuzz/000042.bin") && e.line.is_none();
    if bytes.len() % 16 != 0 {
        return match r {
            Err(e) if named(&e) && e.what.contains("not a multiple of 16") => Ok(()),
            other => Err(format!("a {}-byte file (truncated) gave {:?}", bytes.len(), other.map(|p| p.len()))),
        };
    }
    let f = |i: usize| f32::from_le_bytes(bytes[i..i + 4].try_into().unwrap());
    for (k, rec) in (0..bytes.len()).step_by(16).enumerate() {
        let p = [f(rec), f(rec + 4), f(rec + 8), f(rec + 12)];
        if !p.iter().all(|v| v.is_finite()) || !p[..3].iter().all(|v| v.abs() <= MAX_COORD) {
            return match r {
                Err(e) if named(&e) && e.what.starts_with(&format!("point {k} ")) => Ok(()),
                other => Err(format!("point {k} {p:?} is bad, got {:?}", other.map(|p| p.len()))),
            };
        }
    }
    let pts = r.map_err(|e| format!("refused a valid sweep: {e}"))?;
    let bits: Vec<u32> = pts.iter().flatten().map(|v| v.to_bits()).collect();
    let want: Vec<u32> = (0..bytes.len()).step_by(4).map(|i| f(i).to_bits()).collect();
    if bits != want {
        return Err("misread values".into());
    }
    Ok(())
}

#[test]
fn fuzz_velodyne_sweeps() {
    // Whole sweeps are 2 MB; their first and a middle 1000 points keep each case fast.
    let mut whole = files(&sample("training/velodyne"), "bin", 1);
    whole.extend(shared_files("kitti/training/velodyne", "bin", 3));
    let mut seeds: Vec<Vec<u8>> = Vec::new();
    for w in &whole {
        let mid = (w.len() / 32) * 16;
        seeds.push(w[..w.len().min(16_000)].to_vec());
        seeds.push(w[mid..w.len().min(mid + 16_000)].to_vec());
    }
    seeds.push(Vec::new());
    fuzz::run("velodyne", Kind::F32Records, &seeds, &[], fuzz::cases(SMOKE), check_points).assert_clean();
}

/// The file readers name the file when it is not text or cannot be read.
#[test]
fn unreadable_files_are_named() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("000001.txt");
    std::fs::write(&p, b"Car 0 0 \xff\xfe 1 2 3 4 5 6 7 8 9 10 11\n").unwrap();
    let name = p.display().to_string();
    for e in [
        kitti::read_objects(&p, ScoreColumn::Label).map(|_| ()).unwrap_err(),
        kitti::read_calib(&p).map(|_| ()).unwrap_err(),
        kitti::read_det2d_lines(&p).map(|_| ()).unwrap_err(),
        kitti::read_split(&p).map(|_| ()).unwrap_err(),
    ] {
        assert!(e.to_string().starts_with(&format!("{name}: cannot read")), "{e}");
    }
    let missing = d.path().join("nope.bin");
    let e = kitti::read_points(&missing).unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}: cannot read point cloud", missing.display())), "{e}");
}
