//! `hlcf rgb` end to end with the tiny mmdet Faster R-CNN fixture (its own config and key list)
//! on the shipped stereo frame 000107: the .pth is converted in memory, both views run, the
//! detections are written as KITTI-format files that `hlcf fuse` reads. Numerical parity with
//! mmdet is the models crate's test; here the CLI's files must equal the library's detections.

use models::faster_rcnn::{FasterRcnn, FasterRcnnConfig, ImageU8};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const FX: &str = "tests/fixtures/faster_rcnn";

fn rgb(data: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["rgb", "--data"])
        .arg(data)
        .args(["--weights", &format!("{FX}/tiny.pth"), "--model-config", &format!("{FX}/tiny_config.json")])
        .args(["--keys", &format!("{FX}/tiny_keys.tsv"), "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn library_detections(view: &str) -> Vec<models::faster_rcnn::Detection> {
    let repo = testdata::repo();
    let contract = weights_convert::Model::FasterRcnnR101FpnKitti3Class.contract_from_file(repo.join(FX).join("tiny_keys.tsv")).unwrap();
    let (bytes, _) = weights_convert::convert_to_bytes(&repo.join(FX).join("tiny.pth"), &contract).unwrap();
    let cfg = FasterRcnnConfig::from_json_file(&repo.join(FX).join("tiny_config.json")).unwrap();
    let m = FasterRcnn::load_bytes(cfg, bytes, "tiny", &burn::tensor::Device::flex()).unwrap();
    let img = kitti::read_image(&repo.join(format!("data/sample/training/{view}/000107.png"))).unwrap();
    let img = ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() };
    m.detect(&img).unwrap()
}

#[test]
fn rgb_branch_writes_both_views_and_fuse_reads_them() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("rgb");
    let o = rgb(Path::new("data/sample"), &out, &["--device", "cpu"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("Faster R-CNN: Burn on the CPU"), "{err}");
    let names = ["Car", "Pedestrian", "Cyclist"];
    for view in ["image_2", "image_3"] {
        let objs = kitti::read_objects(&out.join(view).join("000107.txt"), kitti::ScoreColumn::Required).unwrap();
        let lib = library_detections(view);
        assert!(!lib.is_empty());
        assert_eq!(objs.len(), lib.len(), "{view}: the CLI and the library keep different numbers of boxes");
        for (o, l) in objs.iter().zip(&lib) {
            assert_eq!(o.kind, names[l.label], "{view}");
            assert_eq!(o.score.unwrap(), l.score as f64, "{view}: the score is written in full");
            let b = [o.bbox.x1, o.bbox.y1, o.bbox.x2, o.bbox.y2];
            for k in 0..4 {
                assert!((b[k] - l.bbox[k] as f64).abs() < 1e-4, "{view}: {b:?} vs {:?}", l.bbox);
            }
            // in the original 1242 x 375 image
            assert!(b[0] >= 0.0 && b[2] <= 1242.0 + 1e-3 && b[1] >= 0.0 && b[3] <= 375.0 + 1e-3, "{b:?}");
        }
    }
    // `hlcf fuse` takes both folders as they are
    let fused = d.path().join("fused");
    let f = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["fuse", "--data", "data/sample", "--lidar", "data/sample/detections/hxb_car_3d", "--rgb-left"])
        .arg(out.join("image_2"))
        .arg("--rgb-right")
        .arg(out.join("image_3"))
        .arg("--out")
        .arg(&fused)
        .output()
        .unwrap();
    assert!(f.status.success(), "{}", String::from_utf8_lossy(&f.stderr));
    assert!(fused.join("000107.txt").is_file());
}

/// A missing image_3 and an undecodable image_2 fail their own view of their own frame, named;
/// the other view and the other frame are written; the exit status says something failed.
#[test]
fn a_bad_image_fails_its_view_alone() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("kitti/training");
    let sample = testdata::sample_root().join("training");
    for f in ["calib", "image_2", "image_3"] {
        std::fs::create_dir_all(root.join(f)).unwrap();
    }
    for id in ["000107", "000108"] {
        std::fs::copy(sample.join("calib/000107.txt"), root.join(format!("calib/{id}.txt"))).unwrap();
    }
    std::fs::copy(sample.join("image_2/000107.png"), root.join("image_2/000107.png")).unwrap();
    // 000107: no image_3; 000108: a truncated image_2
    let png = std::fs::read(sample.join("image_2/000107.png")).unwrap();
    std::fs::write(root.join("image_2/000108.png"), &png[..png.len() / 3]).unwrap();
    std::fs::copy(sample.join("image_3/000107.png"), root.join("image_3/000108.png")).unwrap();
    let out: PathBuf = d.path().join("rgb");
    let o = rgb(&root, &out, &["--device", "cpu"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("frame 000107 image_3") && err.contains("image_3/000107.png"), "{err}");
    assert!(err.contains("frame 000108 image_2") && err.contains("image_2/000108.png"), "{err}");
    assert!(out.join("image_2/000107.txt").is_file() && out.join("image_3/000108.txt").is_file());
    assert!(!out.join("image_3/000107.txt").exists() && !out.join("image_2/000108.txt").exists());
    assert!(String::from_utf8_lossy(&o.stdout).contains("2 of 4 images"), "{}", String::from_utf8_lossy(&o.stdout));
}

/// `--device gpu` takes any adapter (lavapipe in CI) and gives the CPU's detections, one GPU box
/// per CPU box; the default device (`auto`) skips a software GPU with one notice and writes the
/// CPU's file exactly. In CI a GPU run that fell back to the CPU fails this test.
#[test]
fn rgb_on_the_gpu_and_on_the_default_device() {
    let d = tempfile::tempdir().unwrap();
    let (gpu_dir, auto_dir, cpu_dir) = (d.path().join("gpu"), d.path().join("auto"), d.path().join("cpu"));
    let o = rgb(Path::new("data/sample"), &cpu_dir, &["--view", "left", "--device", "cpu"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cpu_file = std::fs::read_to_string(cpu_dir.join("image_2/000107.txt")).unwrap();
    let hardware = gpu::choose_adapter(gpu::AdapterPolicy::HardwareOnly, &gpu::GpuContext::adapters());
    if let gpu::AdapterChoice::OnlySoftware(_) = hardware {
        let o = rgb(Path::new("data/sample"), &auto_dir, &["--view", "left"]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success() && !err.contains("panicked"), "{err}");
        assert!(err.contains("notice: only a software GPU was found") && err.contains("Faster R-CNN: Burn on the CPU (flex)"), "{err}");
        assert_eq!(std::fs::read_to_string(auto_dir.join("image_2/000107.txt")).unwrap(), cpu_file, "auto on a software GPU is the CPU");
    }
    if testdata::in_ci() {
        assert!(matches!(hardware, gpu::AdapterChoice::OnlySoftware(_)), "CI runs on lavapipe alone: {hardware:?}");
    } else if gpu::GpuContext::new().is_err() {
        eprintln!("SKIPPED the GPU comparison (no GPU adapter here)");
        return;
    }
    let o = rgb(Path::new("data/sample"), &gpu_dir, &["--view", "left", "--device", "gpu"]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("Faster R-CNN: Burn on the GPU (wgpu)"), "{err}");
    assert!(!err.contains("notice"), "the GPU path fell back: {err}");
    let read = |dir: &Path| kitti::read_objects(&dir.join("image_2/000107.txt"), kitti::ScoreColumn::Required).unwrap();
    let (g, c) = (read(&gpu_dir), read(&cpu_dir));
    assert!(!c.is_empty());
    assert_eq!(g.len(), c.len(), "GPU and CPU keep different numbers of boxes");
    // boxes at the 100-box cut may swap with a near-tie: those within 1e-4 of the last are skipped
    let cut = c.iter().map(|o| o.score.unwrap()).fold(f64::INFINITY, f64::min) + 1e-4;
    let kept: Vec<kitti::Object> = c.iter().filter(|a| a.score.unwrap() > cut).cloned().collect();
    let lost = geometry::unmatched_one_to_one(&kept, &g, |a, b| {
        let iou = geometry::iou_2d(&a.bbox, &b.bbox);
        (a.kind == b.kind && (a.score.unwrap() - b.score.unwrap()).abs() <= 1e-4 && iou > 0.99).then_some(iou)
    });
    assert!(lost.is_empty(), "CPU boxes without their own GPU box: {:?}", lost.iter().map(|&i| &kept[i]).collect::<Vec<_>>());
}

/// A model config (an untrusted file) that asks for absurd sizes is refused before anything is
/// allocated, naming the key and the file.
#[test]
fn an_oversized_model_config_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let cfg = d.path().join("huge.json");
    std::fs::write(&cfg, r#"{"base_channels": 100000000}"#).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_hlcf"))
        .current_dir(testdata::repo())
        .args(["rgb", "--data", "data/sample", "--device", "cpu", "--weights", &format!("{FX}/tiny.pth"), "--model-config"])
        .arg(&cfg)
        .arg("--out")
        .arg(d.path().join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("base_channels") && err.contains("huge.json"), "{err}");
}
