//! `hlcf detect` against the three commands it joins, on the shared frames (or the shipped one)
//! with the parity checkpoints (tiny PointPillars and Faster R-CNN, random weights: this checks
//! the plumbing): the same result files as `hlcf lidar`, `hlcf rgb` and `hlcf fuse` one after
//! the other; shards that merge into the whole; a killed run resumed to the same files; bad
//! frames reported with the others going on.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const PP: &str = "tests/fixtures/pointpillars";
const FR: &str = "tests/fixtures/faster_rcnn";

fn hlcf(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hlcf"));
    c.current_dir(testdata::repo()).args(args);
    c
}

fn run(c: &mut Command) -> Output {
    let o = c.output().unwrap();
    assert!(!String::from_utf8_lossy(&o.stderr).contains("panicked"), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

/// A KITTI root and a split of its frames with a point cloud: the shared 14 when present.
fn frames(tmp: &Path) -> (PathBuf, PathBuf, Vec<String>) {
    let root = testdata::shared("data/kitti").unwrap_or_else(testdata::sample_root);
    let mut ids: Vec<String> = std::fs::read_dir(root.join("training/velodyne"))
        .unwrap()
        .filter_map(|e| e.ok()?.path().file_stem()?.to_str().map(String::from))
        .collect();
    ids.sort();
    let split = tmp.join("split.txt");
    std::fs::write(&split, ids.join("\n") + "\n").unwrap();
    (root, split, ids)
}

fn detect_args<'a>(root: &'a str, split: &'a str, out: &'a str) -> Vec<String> {
    let v = [
        "detect", "--data", root, "--split", split, "--device", "cpu", "--out", out,
        "--lidar-weights", &format!("{PP}/tiny.pth"), "--lidar-model-config", &format!("{PP}/tiny_config.json"),
        "--lidar-keys", &format!("{PP}/tiny_keys.tsv"), "--lidar-score-thresholds", "0,0,0",
        "--rgb-weights", &format!("{FR}/tiny.pth"), "--rgb-model-config", &format!("{FR}/tiny_config.json"),
        "--rgb-keys", &format!("{FR}/tiny_keys.tsv"),
    ];
    v.iter().map(|s| s.to_string()).collect()
}

/// `<id>.txt` files of a folder, by name.
fn results(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| {
            let p = e.ok()?.path();
            let name = p.file_name()?.to_str()?.to_string();
            (name.ends_with(".txt") && !name.starts_with('.')).then(|| (name, std::fs::read(&p).unwrap()))
        })
        .collect()
}

#[test]
fn detect_gives_the_files_of_lidar_rgb_and_fuse() {
    let d = tempfile::tempdir().unwrap();
    let (root, split, ids) = frames(d.path());
    let (r, s) = (root.to_str().unwrap(), split.to_str().unwrap());
    let seq = d.path().join("seq");
    let o = run(hlcf(&["lidar", "--data", r, "--split", s, "--device", "cpu", "--score-thresholds", "0,0,0"])
        .args(["--weights", &format!("{PP}/tiny.pth"), "--model-config", &format!("{PP}/tiny_config.json"), "--keys", &format!("{PP}/tiny_keys.tsv"), "--out"])
        .arg(seq.join("lidar")));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // frames without image_3 fail that view (the exit status says so); the others are written
    run(hlcf(&["rgb", "--data", r, "--split", s, "--device", "cpu"])
        .args(["--weights", &format!("{FR}/tiny.pth"), "--model-config", &format!("{FR}/tiny_config.json"), "--keys", &format!("{FR}/tiny_keys.tsv"), "--out"])
        .arg(seq.join("rgb")));
    let o = run(hlcf(&["fuse", "--data", r, "--split", s, "--device", "cpu", "--lidar"])
        .arg(seq.join("lidar"))
        .arg("--rgb-left")
        .arg(seq.join("rgb/image_2"))
        .arg("--rgb-right")
        .arg(seq.join("rgb/image_3"))
        .arg("--out")
        .arg(seq.join("fused")));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let one = d.path().join("detect");
    let o = run(hlcf(&[]).args(detect_args(r, s, one.to_str().unwrap())).arg("--keep-branches"));
    let all_right = ids.iter().all(|id| root.join(format!("training/image_3/{id}.png")).exists());
    assert_eq!(o.status.success(), all_right, "{}", String::from_utf8_lossy(&o.stderr));
    let fused = results(&one);
    assert_eq!(fused.len(), ids.len(), "a result per frame");
    assert_eq!(fused, results(&seq.join("fused")), "detect and lidar + rgb + fuse give different results");
    assert_eq!(results(&one.join("branches/lidar")), results(&seq.join("lidar")));
    assert_eq!(results(&one.join("branches/image_2")), results(&seq.join("rgb/image_2")));
    assert_eq!(results(&one.join("branches/image_3")), results(&seq.join("rgb/image_3")));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(one.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["detected"], ids.len());
    for stage in ["io", "lidar", "rgb_both_views", "bbox_matching", "detection_recovery", "semantic_fusion", "write"] {
        assert!(summary["timings"][stage]["mean_ms"].as_f64().is_some(), "{stage}: {summary}");
    }

    // three shards merge into the whole run
    let mut merged = BTreeMap::new();
    for k in 1..=3 {
        let out = d.path().join(format!("shard{k}"));
        run(hlcf(&[]).args(detect_args(r, s, out.to_str().unwrap())).args(["--shard", &format!("{k}/3")]));
        let part = results(&out);
        assert!(part.keys().all(|name| !merged.contains_key(name)), "shards overlap");
        merged.extend(part);
    }
    assert_eq!(merged, fused, "the shards' results differ from one run's");

    // killed mid-way, then resumed: the same files, and only complete ones at any moment
    let cut = d.path().join("cut");
    let mut child = hlcf(&[]).args(detect_args(r, s, cut.to_str().unwrap())).stderr(std::process::Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    while results_if_any(&cut) < 2.min(ids.len()) && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    for (name, bytes) in results(&cut) {
        assert_eq!(Some(&bytes), fused.get(&name), "{name}: a killed run left an incomplete or different file");
    }
    run(hlcf(&[]).args(detect_args(r, s, cut.to_str().unwrap())).arg("--resume"));
    assert_eq!(results(&cut), fused, "the resumed run's results differ from the uninterrupted run's");
}

/// `hlcf bench` counts each stage's reads of device memory (every one a synchronisation with the
/// GPU) and prints them on a GPU; on the CPU engine nothing is read from a device. The counts of
/// the networks are held: each is a synchronisation a frame waits on.
#[test]
fn bench_counts_the_device_reads() {
    let d = tempfile::tempdir().unwrap();
    let bench = |device: &str, json: &Path| {
        let o = run(hlcf(&["bench", "--data", "data/sample", "--random-weights", "1", "--random-localizer", "tiny", "--frames", "1", "--device", device])
            .args(["--lidar-model-config", &format!("{PP}/tiny_config.json"), "--lidar-keys", &format!("{PP}/tiny_keys.tsv")])
            .args(["--rgb-model-config", &format!("{FR}/tiny_config.json"), "--rgb-keys", &format!("{FR}/tiny_keys.tsv"), "--json"])
            .arg(json));
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
        (String::from_utf8_lossy(&o.stdout).into_owned(), v)
    };
    let (_, cpu) = bench("cpu", &d.path().join("cpu.json"));
    for stage in ["lidar", "rgb_both_views", "detection_recovery", "localizer"] {
        assert_eq!(cpu["stages"][stage]["device_reads_per_frame"].as_f64(), Some(0.0), "{stage}: {cpu}");
    }
    if !common::gpu_expected() {
        return;
    }
    let (table, gpu) = bench("gpu", &d.path().join("gpu.json"));
    assert!(table.contains("device reads / frame"), "{table}");
    // PointPillars: the head's three maps in one read. Faster R-CNN, both views as one batch:
    // every RPN level of both in one read, then per view the RoI head's two outputs in one
    // (both suppressions on the host). The localizer, its point kernels on the network's
    // device: the logits for the object draw, then the outputs, per batch of frustums.
    let reads = |stage: &str| gpu["stages"][stage]["device_reads_per_frame"].as_f64().unwrap();
    assert_eq!(reads("lidar"), 1.0, "{gpu}");
    assert_eq!(reads("rgb_both_views"), 3.0, "{gpu}");
    assert_eq!(reads("localizer"), 2.0, "{gpu}");
    assert!(table.contains("of which the localizer (per batch)"), "{table}");
}

/// Monocular data (a root without image_3/, as many users download KITTI): `detect` runs the left
/// view alone with one notice and exit status 0, and gives the files of `lidar` + `rgb --view
/// left` + `fuse` without a right input; `--views both` there fails each frame's right view.
#[test]
fn a_root_without_image_3_runs_the_left_view_alone() {
    let d = tempfile::tempdir().unwrap();
    let (full, _, _) = frames(d.path());
    let mono = d.path().join("mono/training");
    std::fs::create_dir_all(&mono).unwrap();
    let id = "000107";
    for (folder, ext) in [("calib", "txt"), ("velodyne", "bin"), ("image_2", "png"), ("label_2", "txt")] {
        std::fs::create_dir_all(mono.join(folder)).unwrap();
        std::fs::copy(full.join(format!("training/{folder}/{id}.{ext}")), mono.join(format!("{folder}/{id}.{ext}"))).unwrap();
    }
    let split = d.path().join("split.txt");
    std::fs::write(&split, format!("{id}\n")).unwrap();
    let (r, s) = (mono.to_str().unwrap(), split.to_str().unwrap());

    let out = d.path().join("detect");
    let o = run(hlcf(&[]).args(detect_args(r, s, out.to_str().unwrap())).arg("--keep-branches"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(err.matches("notice: no image_3").count(), 1, "{err}");
    assert!(!err.contains("error:"), "{err}");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!((summary["views"].as_str(), summary["detected"].as_u64()), (Some("left"), Some(1)), "{summary}");
    assert!(summary["timings"]["rgb_left_view"]["n"].as_u64() == Some(1), "{summary}");
    assert!(!out.join("branches/image_3").join(format!("{id}.txt")).exists());

    let seq = d.path().join("seq");
    let o = run(hlcf(&["lidar", "--data", r, "--split", s, "--device", "cpu", "--score-thresholds", "0,0,0"])
        .args(["--weights", &format!("{PP}/tiny.pth"), "--model-config", &format!("{PP}/tiny_config.json"), "--keys", &format!("{PP}/tiny_keys.tsv"), "--out"])
        .arg(seq.join("lidar")));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(hlcf(&["rgb", "--data", r, "--split", s, "--device", "cpu", "--view", "left"])
        .args(["--weights", &format!("{FR}/tiny.pth"), "--model-config", &format!("{FR}/tiny_config.json"), "--keys", &format!("{FR}/tiny_keys.tsv"), "--out"])
        .arg(seq.join("rgb")));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(hlcf(&["fuse", "--data", r, "--split", s, "--device", "cpu", "--lidar"])
        .arg(seq.join("lidar"))
        .arg("--rgb-left")
        .arg(seq.join("rgb/image_2"))
        .arg("--out")
        .arg(seq.join("fused")));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(results(&out), results(&seq.join("fused")), "detect on monocular data and lidar + rgb + fuse differ");
    assert_eq!(results(&out.join("branches/image_2")), results(&seq.join("rgb/image_2")));

    // asked for both views, the missing right image is each frame's reported failure
    let both = d.path().join("both");
    let o = run(hlcf(&[]).args(detect_args(r, s, both.to_str().unwrap())).args(["--views", "both"]));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("image_3") && err.contains("no such image"), "{err}");
    assert_eq!(results(&both).len(), 1, "the frame is fused without its right view");
}

fn results_if_any(dir: &Path) -> usize {
    if dir.is_dir() { results(dir).len() } else { 0 }
}

/// A corrupt point cloud fails its frame; a missing image_3 and an undecodable image_2 fail
/// their view (the frame is fused without it); the other frames are written.
#[test]
fn bad_frames_are_reported_and_the_others_go_on() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("kitti/training");
    let sample = testdata::sample_root().join("training");
    for f in ["calib", "image_2", "image_3", "velodyne"] {
        std::fs::create_dir_all(root.join(f)).unwrap();
    }
    for id in ["000107", "000108", "000109", "000110"] {
        std::fs::copy(sample.join("calib/000107.txt"), root.join(format!("calib/{id}.txt"))).unwrap();
        std::fs::copy(sample.join("velodyne/000107.bin"), root.join(format!("velodyne/{id}.bin"))).unwrap();
        std::fs::copy(sample.join("image_2/000107.png"), root.join(format!("image_2/{id}.png"))).unwrap();
        std::fs::copy(sample.join("image_3/000107.png"), root.join(format!("image_3/{id}.png"))).unwrap();
    }
    // 000108: a point cloud cut mid-point; 000109: no image_3; 000110: image_2 cut after its header
    let bin = std::fs::read(sample.join("velodyne/000107.bin")).unwrap();
    std::fs::write(root.join("velodyne/000108.bin"), &bin[..bin.len() - 6]).unwrap();
    std::fs::remove_file(root.join("image_3/000109.png")).unwrap();
    let png = std::fs::read(sample.join("image_2/000107.png")).unwrap();
    std::fs::write(root.join("image_2/000110.png"), &png[..png.len() / 3]).unwrap();
    let split = d.path().join("split.txt");
    std::fs::write(&split, "000107\n000108\n000109\n000110\n").unwrap();
    let out = d.path().join("out");
    let o = run(hlcf(&[]).args(detect_args(root.to_str().unwrap(), split.to_str().unwrap(), out.to_str().unwrap())));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("frame 000108") && err.contains("velodyne/000108.bin"), "{err}");
    assert!(err.contains("frame 000109 image_3") && err.contains("image_3/000109.png"), "{err}");
    assert!(err.contains("frame 000110 image_2") && err.contains("image_2/000110.png"), "{err}");
    let r = results(&out);
    assert!(r.contains_key("000107.txt") && r.contains_key("000109.txt") && r.contains_key("000110.txt"), "{:?}", r.keys());
    assert!(!r.contains_key("000108.txt"));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["failed"].as_array().unwrap().len(), 1, "{summary}");
    assert_eq!(summary["failed_views"].as_array().unwrap().len(), 2, "{summary}");
}

/// Resident memory stays flat over a run: after 100 frames (the shared frames repeated, as
/// links under new ids) within 5% of after 10, as summary.json reports it. The run has 110
/// frames, so that at both points the reader is a few frames ahead.
#[test]
fn memory_stays_flat_over_100_frames() {
    let d = tempfile::tempdir().unwrap();
    let (src, _, ids) = frames(d.path());
    let root = d.path().join("kitti/training");
    for f in ["calib", "velodyne", "image_2", "image_3"] {
        std::fs::create_dir_all(root.join(f)).unwrap();
    }
    let mut split = String::new();
    for k in 0..110 {
        let (from, to) = (&ids[k % ids.len()], format!("{k:06}"));
        for (f, ext) in [("calib", "txt"), ("velodyne", "bin"), ("image_2", "png"), ("image_3", "png")] {
            let s = src.join(format!("training/{f}/{from}.{ext}"));
            if s.exists() {
                std::os::unix::fs::symlink(&s, root.join(format!("{f}/{to}.{ext}"))).unwrap();
            }
        }
        split += &format!("{to}\n");
    }
    let split_path = d.path().join("split.txt");
    std::fs::write(&split_path, split).unwrap();
    let out = d.path().join("out");
    run(hlcf(&[]).args(detect_args(root.to_str().unwrap(), split_path.to_str().unwrap(), out.to_str().unwrap())));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["detected"], 110, "{summary}");
    let (a, b) = (summary["rss_mb"]["after_10_frames"].as_f64().unwrap(), summary["rss_mb"]["after_100_frames"].as_f64().unwrap());
    eprintln!("resident memory after 10 frames {a:.1} MB, after 100 {b:.1} MB; every 10: {}", summary["rss_mb"]["every_10_frames"]);
    assert!((b - a).abs() <= 0.05 * a, "resident memory grew from {a:.1} MB after 10 frames to {b:.1} MB after 100");
}

/// `hlcf bench` on the shipped frame, on the CPU and on the default device: the paper's stages
/// with mean and p95, frames/s, and the JSON. The default device takes a hardware GPU only: in
/// CI (lavapipe alone) it is the CPU, with the notice. (`--device gpu` runs in `gpu_check.rs`.)
#[test]
fn bench_prints_the_speed_table() {
    let d = tempfile::tempdir().unwrap();
    for (device, name) in [(Some("cpu"), "cpu"), (None, "default")] {
        let json = d.path().join(format!("{name}.json"));
        let mut args = detect_args("data/sample", "data/sample/ImageSets/sample.txt", "unused");
        args[0] = "bench".into();
        // bench has no --out; drop it and pick the device
        let at = args.iter().position(|a| a == "--out").unwrap();
        args.drain(at..at + 2);
        let dev = args.iter().position(|a| a == "--device").unwrap();
        args.drain(dev..dev + 2);
        let mut c = hlcf(&[]);
        c.args(&args).args(["--frames", "3", "--json"]).arg(&json);
        if let Some(dv) = device {
            c.args(["--device", dv]);
        }
        let o = run(&mut c);
        let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success(), "{err}");
        for row in ["voxelization + PointPillars", "Faster R-CNN x2", "Bbox Matching", "Detection Recovery", "Semantic Fusion", "I/O", "frames/s"] {
            assert!(out.contains(row), "{name}: no {row:?} in\n{out}");
        }
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        assert!(v["frames_per_s"].as_f64().unwrap() > 0.0);
        assert_eq!(v["weights"], "checkpoints");
        if device.is_none() && testdata::in_ci() {
            assert_eq!(v["device"], "CPU", "the default device skips lavapipe: {err}");
            assert!(err.contains("notice: only a software GPU was found"), "{err}");
        }
    }
}

/// `--random-weights SEED` times the networks without checkpoint files (here the tiny layouts'
/// key lists), says that its detections mean nothing, and cannot be mixed with weight files.
#[test]
fn bench_with_random_weights_needs_no_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let json = d.path().join("random.json");
    let tiny = [
        "--lidar-model-config", &format!("{PP}/tiny_config.json"), "--lidar-keys", &format!("{PP}/tiny_keys.tsv"),
        "--rgb-model-config", &format!("{FR}/tiny_config.json"), "--rgb-keys", &format!("{FR}/tiny_keys.tsv"),
    ]
    .map(String::from);
    let o = run(hlcf(&["bench", "--data", "data/sample", "--device", "cpu", "--frames", "1", "--random-weights", "5"])
        .args(["--random-localizer", "tiny"])
        .args(&tiny)
        .arg("--json")
        .arg(&json));
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(out.contains("weights: random (seed 5)") && out.contains("meaningless"), "{out}");
    assert!(err.contains("localizer: Frustum PointNet (random weights (seed 5) of the tiny layout)"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["weights"], "random (seed 5)");
    // random weights replace the files: both at once is an error naming the flag
    let o = run(hlcf(&["bench", "--data", "data/sample", "--device", "cpu", "--random-weights", "5", "--lidar-weights", &format!("{PP}/tiny.pth")])
        .args(&tiny));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--random-weights replaces --lidar-weights"), "{}", String::from_utf8_lossy(&o.stderr));
    // without either, the weights are required
    let o = run(&mut hlcf(&["bench", "--data", "data/sample", "--device", "cpu"]));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--lidar-weights is required"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `hlcf detect --device gpu` (lavapipe in CI) runs the networks and the point kernels on the
/// GPU, without a fallback, and its branches give the CPU's boxes: one GPU box for each CPU box
/// of the LiDAR branch (3D IoU > 0.99, score within 1e-4) and of both views (2D IoU > 0.99; the
/// boxes at the 100-box cut may trade places with a near-tie and are left out).
#[test]
fn detect_on_the_gpu_gives_the_cpu_branches() {
    if !common::gpu_expected() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let (cpu, gpu_out) = (d.path().join("cpu"), d.path().join("gpu"));
    run(hlcf(&[]).args(detect_args("data/sample", "data/sample/ImageSets/sample.txt", cpu.to_str().unwrap())).arg("--keep-branches"));
    let mut args = detect_args("data/sample", "data/sample/ImageSets/sample.txt", gpu_out.to_str().unwrap());
    let dev = args.iter().position(|a| a == "--device").unwrap();
    args[dev + 1] = "gpu".into();
    let o = run(hlcf(&[]).args(args).arg("--keep-branches"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("networks on the GPU (wgpu)") && err.contains("point kernels on") && !err.contains("notice"), "{err}");
    let calib = kitti::read_calib(&testdata::repo().join("data/sample/training/calib/000107.txt")).unwrap();
    let read = |dir: &Path, branch: &str| kitti::read_objects(&dir.join("branches").join(branch).join("000107.txt"), kitti::ScoreColumn::Required).unwrap();
    let (c, g) = (read(&cpu, "lidar"), read(&gpu_out, "lidar"));
    assert!(!c.is_empty());
    assert_eq!(c.len(), g.len(), "LiDAR branch");
    let lost = geometry::unmatched_one_to_one(&c, &g, |a, b| {
        let iou = geometry::iou_3d(&a.box3d(&calib), &b.box3d(&calib));
        (a.kind == b.kind && iou > 0.99 && (a.score.unwrap() - b.score.unwrap()).abs() <= 1e-4).then_some(iou)
    });
    assert!(lost.is_empty(), "LiDAR boxes without their GPU twin: {lost:?}");
    for view in ["image_2", "image_3"] {
        let (c, g) = (read(&cpu, view), read(&gpu_out, view));
        assert_eq!(c.len(), g.len(), "{view}");
        let cut = c.iter().map(|o| o.score.unwrap()).fold(f64::INFINITY, f64::min) + 1e-4;
        let kept: Vec<kitti::Object> = c.iter().filter(|a| a.score.unwrap() > cut).cloned().collect();
        // the same box: IoU > 0.99, or (a box clipped to a line on the image border has no area)
        // every corner within 0.01 px
        let same = |a: &kitti::Object, b: &kitti::Object| {
            let (p, q) = (&a.bbox, &b.bbox);
            let corners = [p.x1 - q.x1, p.y1 - q.y1, p.x2 - q.x2, p.y2 - q.y2].iter().fold(0.0f64, |m, d| m.max(d.abs()));
            let iou = geometry::iou_2d(p, q);
            (iou > 0.99 || corners <= 0.01).then_some(iou.max(1.0 - corners))
        };
        let lost = geometry::unmatched_one_to_one(&kept, &g, |a, b| {
            (a.kind == b.kind && (a.score.unwrap() - b.score.unwrap()).abs() <= 1e-4).then(|| same(a, b)).flatten()
        });
        assert!(lost.is_empty(), "{view}: boxes without their GPU twin: {:?}", lost.iter().map(|&i| &kept[i]).collect::<Vec<_>>());
    }
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(gpu_out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["detected"], 1, "{summary}");
    assert_eq!(summary["point_kernel_cpu_fallbacks"], 0, "the GPU point kernels fell back to the CPU");
}

/// `--viz DIR` draws each frame as `hlcf viz` does.
#[test]
fn viz_draws_each_frame() {
    let d = tempfile::tempdir().unwrap();
    let (out, viz) = (d.path().join("out"), d.path().join("viz"));
    let o = run(hlcf(&[])
        .args(detect_args("data/sample", "data/sample/ImageSets/sample.txt", out.to_str().unwrap()))
        .arg("--viz")
        .arg(&viz));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(viz.join("000107.png")).expect("a PNG per frame");
    assert!(img.width() >= 1242 && img.height() > 375, "{}x{}", img.width(), img.height());
}
