//! Parity with the real mmdet 3.3 Faster R-CNN (the release's config: 4 anchors, 3 classes,
//! soft-NMS) on identical random weights, BN statistics calibrated on a crop of real KITTI
//! image_2 000107 (tests/fixtures/faster_rcnn, written by
//! tools/mmdet_reference/make_faster_rcnn_fixtures.py). The model is ResNet-101's depth at a
//! reduced width; its checkpoint goes through weights_convert as a user's would. On Burn's CPU
//! backend and on wgpu.

mod common;

use burn::tensor::Device;
use common::{parse_safetensors, read_safetensors, rel_err, St};
use models::faster_rcnn::preprocess::{self, ImageU8, NetInput};
use models::faster_rcnn::{Detection, FasterRcnn, FasterRcnnConfig, Neck};
use models::Engine;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Feature maps: within 1e-4 of the reference, relative to the map's largest value.
const TOL: f64 = 1e-4;

fn dir() -> PathBuf {
    testdata::repo().join("tests/fixtures/faster_rcnn")
}

struct Fixture {
    io: BTreeMap<String, St>,
    config: FasterRcnnConfig,
    weights: Vec<u8>,
}

fn fixture() -> Fixture {
    let model = weights_convert::Model::FasterRcnnR101FpnKitti3Class;
    let contract = model.contract_from_file(dir().join("tiny_keys.tsv")).expect("key list");
    let (weights, _) = weights_convert::convert_to_bytes(&dir().join("tiny.pth"), &contract).expect("convert the fixture");
    Fixture {
        io: read_safetensors(&dir().join("tiny_io.safetensors")),
        config: FasterRcnnConfig::from_json_file(&dir().join("tiny_config.json")).expect("config"),
        weights,
    }
}

fn read_png(path: &std::path::Path) -> ImageU8 {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8();
    ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() }
}

/// A [H, W, 3] BGR uint8 tensor (cv2's order) as an RGB image.
fn bgr_to_rgb(t: &St) -> ImageU8 {
    let (h, w) = (t.shape[0], t.shape[1]);
    assert_eq!(t.dtype, "U8");
    let mut data = t.bytes.clone();
    for px in data.chunks_exact_mut(3) {
        px.swap(0, 2);
    }
    ImageU8 { width: w, height: h, channels: 3, data }
}

fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let i = w * h;
    i / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - i)
}

fn boxes(v: &[f32]) -> Vec<[f32; 4]> {
    v.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect()
}

/// The model's input from the reference's own resized image (so the network is compared on
/// the same pixels; the resize has its own test).
fn reference_input(f: &Fixture) -> NetInput {
    let sf = f.io["scale_factor"].to_f64();
    preprocess::normalise_and_pad(&bgr_to_rgb(&f.io["resized"]), (sf[0], sf[1]))
}

fn check_map(name: &str, got: &[f32], want: &St, dev: &str) {
    let (rel, abs) = rel_err(got, &want.to_f32());
    eprintln!("{dev}: {name} rel {rel:.2e} (abs {abs:.2e})");
    assert!(rel < TOL, "{dev}: {name} differs from mmdet by {rel:.2e} relative");
}

/// Every reference detection above the cut (its score more than 1e-4 over the last kept one,
/// so no near-tie can swap it out) is one of ours: the same label, IoU > 0.99, score within
/// 1e-4; and ours are as many.
fn check_detections(got: &[Detection], f: &Fixture, what: &str) {
    let rb = boxes(&f.io["det_bboxes"].to_f32());
    let rs = f.io["det_scores"].to_f32();
    let rl = f.io["det_labels"].to_i64();
    assert_eq!(got.len(), rb.len(), "{what}: number of detections");
    let cut = rs.iter().copied().fold(f32::INFINITY, f32::min) + 1e-4;
    let mut used = vec![false; got.len()];
    let mut worst = (1.0f32, 0.0f32);
    let mut checked = 0;
    for i in 0..rb.len() {
        if rs[i] <= cut {
            continue;
        }
        let hit = (0..got.len())
            .filter(|&j| !used[j] && got[j].label as i64 == rl[i] && (got[j].score - rs[i]).abs() < 1e-4)
            .max_by(|&a, &b| iou(&got[a].bbox, &rb[i]).total_cmp(&iou(&got[b].bbox, &rb[i])));
        let j = hit.unwrap_or_else(|| panic!("{what}: reference detection {i} {:?} {} label {} has no match", rb[i], rs[i], rl[i]));
        let o = iou(&got[j].bbox, &rb[i]);
        assert!(o > 0.99, "{what}: detection {i}: IoU {o} with ours");
        used[j] = true;
        worst = (worst.0.min(o), worst.1.max((got[j].score - rs[i]).abs()));
        checked += 1;
    }
    eprintln!("{what}: {checked} of {} detections matched, worst IoU {}, worst score diff {:.1e}", rb.len(), worst.0, worst.1);
    assert!(checked * 10 >= rb.len() * 9, "{what}: only {checked} detections above the cut");
}

fn run(f: &Fixture, dev: &Device, engine: Engine, name: &str) {
    run_on(f, dev, engine, name, Some([3, 256, 480]))
}

fn run_on(f: &Fixture, dev: &Device, engine: Engine, name: &str, padded: Option<[usize; 3]>) {
    let m = FasterRcnn::load_bytes(f.config.clone(), f.weights.clone(), "tiny.safetensors", dev)
        .and_then(|m| m.with_engine(engine))
        .expect("load");
    assert_eq!(m.engine(), engine);
    let input = reference_input(f);
    // the normalised, padded input
    let (ph, pw) = input.padded_hw;
    if let Some(p) = padded {
        assert_eq!([3, ph, pw], p);
    }

    let (backbone, neck, rpn) = m.stage_one(&input, true).expect("stage one");
    for (i, c) in backbone.iter().enumerate() {
        check_map(&format!("backbone.{i}"), &c.to_chw(), &f.io[&format!("backbone.{i}")], name);
    }
    for (i, p) in neck.to_host().expect("neck").iter().enumerate() {
        check_map(&format!("neck.{i}"), &p.to_chw(), &f.io[&format!("neck.{i}")], name);
    }
    for (i, (c, r)) in rpn.iter().enumerate() {
        check_map(&format!("rpn_cls.{i}"), &c.to_chw(), &f.io[&format!("rpn_cls.{i}")], name);
        check_map(&format!("rpn_reg.{i}"), &r.to_chw(), &f.io[&format!("rpn_reg.{i}")], name);
    }

    // proposals: each of mmdet's top 100 is one of ours (IoU > 0.99, score within 1e-4), found
    // among our first 110 (scores that tie to float noise may swap ranks)
    let (props, scores) = m.proposals(&rpn, input.img_hw).expect("proposals");
    let rp = boxes(&f.io["proposals"].to_f32());
    let rs = f.io["proposal_scores"].to_f32();
    assert_eq!(props.len(), rp.len(), "{name}: number of proposals");
    let mut used = vec![false; props.len()];
    let mut worst = 1.0f32;
    for i in 0..100 {
        let j = (0..110.min(props.len()))
            .filter(|&j| !used[j] && (scores[j] - rs[i]).abs() < 1e-4)
            .max_by(|&a, &b| iou(&props[a], &rp[i]).total_cmp(&iou(&props[b], &rp[i])))
            .unwrap_or_else(|| panic!("{name}: proposal {i} {:?} (score {}): none of ours has its score", rp[i], rs[i]));
        let o = iou(&props[j], &rp[i]);
        assert!(o > 0.99, "{name}: proposal {i}: {:?} vs mmdet's {:?} (IoU {o})", props[j], rp[i]);
        used[j] = true;
        worst = worst.min(o);
    }
    let same = props.iter().zip(&rp).filter(|(a, b)| iou(a, b) > 0.99).count();
    eprintln!("{name}: top-100 proposals worst IoU {worst}; {same} of {} the same rank for rank", rp.len());

    // the RoI head on mmdet's own proposals: RoIAlign, the FC layers, the final detections
    let (feats, cls, reg) = m.roi_stage(&neck, &rp, true).expect("roi stage");
    let first = f.io["roi_feats_first64"].to_f32();
    // Burn's RoIAlign (on the device) and its host twin agree on the same maps, all 1000 boxes
    if let Neck::Device(_) = &neck {
        let host = Neck::Host(neck.to_host().unwrap());
        let (twin, _, _) = m.roi_stage(&host, &rp, true).expect("host RoIAlign");
        let (rel, abs) = rel_err(&feats, &twin);
        eprintln!("{name}: RoIAlign on the device vs its host twin rel {rel:.2e} (abs {abs:.2e})");
        assert!(rel < 1e-5, "{name}: device RoIAlign differs from the host twin by {rel:.2e}");
    }
    check_map("roi_feats (first 64)", &feats[..first.len()], &f.io["roi_feats_first64"], name);
    check_map("cls_score", &cls, &f.io["cls_score"], name);
    check_map("bbox_pred", &reg, &f.io["bbox_pred"], name);
    let dets = m.detections(&rp, &f.io["cls_score"].to_f32(), &f.io["bbox_pred"].to_f32(), &input).expect("detections");
    check_detections(&dets, f, &format!("{name}: post-processing of mmdet's head outputs"));
    let dets = m.detections(&rp, &cls, &reg, &input).expect("detections");
    check_detections(&dets, f, &format!("{name}: RoI head on mmdet's proposals"));

    // the whole chain on our own proposals
    let (dets, _) = m.run(&input, false).expect("run");
    check_detections(&dets, f, &format!("{name}: end to end"));
}

/// The shared CPU engine (BatchNorm folded): the CPU's default.
#[test]
fn tiny_parity_cpu_engine() {
    run(&fixture(), &Device::flex(), Engine::Host, "cpu engine");
}

/// Burn's own modules on its CPU backend.
#[test]
fn tiny_parity_flex() {
    run(&fixture(), &Device::flex(), Engine::Burn, "flex");
}

#[test]
fn tiny_parity_wgpu() {
    let f = fixture();
    let Some(dev) = common::wgpu_device() else { return };
    run(&f, &dev, Engine::Burn, "wgpu");
}


/// Our resize equals mmcv's (cv2 bilinear, 8 bits) on the crop the fixture model saw, and at
/// the release's scale on the real 1242x375 image_2 and image_3 of 000107 (every 4th row).
#[test]
fn resize_matches_mmcv() {
    let f = fixture();
    let crop = read_png(&dir().join("tiny_crop.png"));
    let (resized, input) = preprocess::prepare(&crop, f.config.resize_scale);
    let want = bgr_to_rgb(&f.io["resized"]);
    assert_eq!((resized.width, resized.height), (want.width, want.height));
    let sf = f.io["scale_factor"].to_f64();
    assert_eq!(input.scale_factor, (sf[0], sf[1]));
    let diff = |a: &[u8], b: &[u8]| -> (usize, u8) {
        let n = a.iter().zip(b).filter(|(x, y)| x != y).count();
        (n, a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0))
    };
    let (n, max) = diff(&resized.data, &want.data);
    eprintln!("crop {}x{}: {n} of {} values differ, by at most {max}", want.width, want.height, want.data.len());
    assert_eq!((n, max), (0, 0), "crop: the resize differs from mmcv's");

    let rows = read_safetensors(&dir().join("resize_release.safetensors"));
    for view in ["image_2", "image_3"] {
        let img = read_png(&testdata::sample_root().join(format!("training/{view}/000107.png")));
        let (resized, input) = preprocess::prepare(&img, FasterRcnnConfig::release().resize_scale);
        let shape = rows[&format!("{view}.shape")].to_i64();
        assert_eq!([resized.height as i64, resized.width as i64, 3], [shape[0], shape[1], shape[2]]);
        let sf = rows[&format!("{view}.scale_factor")].to_f64();
        assert_eq!(input.scale_factor, (sf[0], sf[1]));
        let want = bgr_to_rgb(&rows[&format!("{view}.rows_every_4")]);
        let ours: Vec<u8> = resized
            .data
            .chunks_exact(resized.width * 3)
            .step_by(4)
            .flatten()
            .copied()
            .collect();
        let (n, max) = diff(&ours, &want.data);
        eprintln!("{view} {}x{}: {n} of {} values differ, by at most {max}", resized.width, resized.height, ours.len());
        assert_eq!((n, max), (0, 0), "{view}: the resize differs from mmcv's");
    }
}

/// A checkpoint with a tensor missing or of the wrong shape is an error that names the key.
#[test]
fn bad_weights_are_named() {
    let f = fixture();
    let mut tensors = parse_safetensors(&f.weights);
    tensors.remove("rpn_head.rpn_cls.weight");
    let err = FasterRcnn::load_bytes(f.config.clone(), common::safetensors_bytes(&tensors), "cut.safetensors", &Device::flex())
        .expect_err("a missing tensor must fail");
    assert!(err.to_string().contains("rpn_head.rpn_cls.weight") && err.to_string().contains("cut.safetensors"), "{err}");
    // the stock 3-anchor config on the release's 4-anchor weights
    let mut stock = f.config.clone();
    stock.anchor_ratios = vec![0.5, 1.0, 2.0];
    let err = FasterRcnn::load_bytes(stock, f.weights.clone(), "tiny.safetensors", &Device::flex()).expect_err("3 anchors on 4");
    assert!(err.to_string().contains("rpn_head.rpn_cls.weight"), "{err}");
}

/// The release's full-size model (ResNet-101, 256-wide FPN, 1024-wide FCs; random weights,
/// BN calibrated) on the real image_2 and image_3 of 000107, from
/// `make_faster_rcnn_fixtures.py --full` in /work/frcnn_full (or $HLCF_FRCNN_FULL); its
/// checkpoint goes through weights_convert's built-in release contract. Prints every comparison.
#[test]
#[ignore]
fn full_size_parity() {
    let dir = std::env::var_os("HLCF_FRCNN_FULL").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/work/frcnn_full"));
    if !dir.is_dir() {
        eprintln!("SKIPPED: {} is absent", dir.display());
        return;
    }
    let model = weights_convert::Model::FasterRcnnR101FpnKitti3Class;
    let (weights, _) = weights_convert::convert_to_bytes(&dir.join("full.pth"), &model.contract()).expect("convert the full model");
    let config = FasterRcnnConfig::from_json_file(&dir.join("full_config.json")).expect("config");
    assert_eq!(config.resize_scale, FasterRcnnConfig::release().resize_scale);
    for view in ["image_2", "image_3"] {
        let f = Fixture { io: read_safetensors(&dir.join(format!("full_io_{view}.safetensors"))), config: config.clone(), weights: weights.clone() };
        run_on(&f, &Device::flex(), Engine::Host, &format!("{view} cpu engine"), Some([3, 416, 1344]));
        run_on(&f, &Device::flex(), Engine::Burn, &format!("{view} flex"), Some([3, 416, 1344]));
    }
}

/// mmdet's stock 3-anchor layout (ratios 0.5, 1, 2, scale 8) is the same code, its anchor count
/// taken from the config: a random tiny stock model, saved under mmdet's names and PyTorch's
/// layouts, loads back with the checks and gives the same detections.
#[test]
fn the_stock_three_anchor_layout_loads() {
    use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot};
    let f = fixture();
    let mut cfg = f.config.clone();
    cfg.anchor_ratios = vec![0.5, 1.0, 2.0];
    cfg.anchor_scales = vec![8.0];
    assert_eq!(cfg.num_anchors(), 3);
    let dev = Device::flex();
    let m = FasterRcnn::new_random(cfg.clone(), &dev).unwrap();
    let mut tensors = BTreeMap::new();
    for t in m.net().collect(None, Some(Box::new(BurnToPyTorchAdapter)), true) {
        let (name, dtype, shape, _, bytes) = t.into_parts().unwrap();
        assert_eq!(dtype, burn::tensor::DType::F32, "{name}");
        // Vec<Layer> entries carry their variant in Burn's path (downsample.0.Conv.weight)
        let name = name.replace(".Conv.", ".").replace(".Norm.", ".");
        tensors.insert(name, St { dtype: "F32".into(), shape: shape.iter().copied().collect(), bytes: bytes.to_vec() });
    }
    assert_eq!(tensors["rpn_head.rpn_cls.weight"].shape, vec![3, 16, 1, 1]);
    assert_eq!(tensors["rpn_head.rpn_reg.weight"].shape, vec![12, 16, 1, 1]);
    assert!(tensors.contains_key("backbone.layer3.22.bn3.running_var"), "ResNet-101's 23 bottlenecks in layer3");
    let loaded = FasterRcnn::load_bytes(cfg, common::safetensors_bytes(&tensors), "stock.safetensors", &dev).expect("stock layout loads");
    let input = reference_input(&f);
    let (want, got) = (m.run(&input, false).unwrap().0, loaded.run(&input, false).unwrap().0);
    assert!(!want.is_empty(), "the random stock model detects nothing: the comparison would be empty");
    assert_eq!(want, got);
}

/// Images the model cannot take are errors that say why, not panics.
#[test]
fn degenerate_images_are_errors() {
    let f = fixture();
    let m = FasterRcnn::load_bytes(f.config.clone(), f.weights.clone(), "tiny", &Device::flex()).unwrap();
    let img = |w: usize, h: usize, c: usize| ImageU8 { width: w, height: h, channels: c, data: vec![128; w * h * c] };
    let e = m.detect(&img(60_000, 1, 3)).unwrap_err().to_string();
    assert!(e.contains("too elongated"), "{e}");
    let e = m.detect(&img(0, 0, 3)).unwrap_err().to_string();
    assert!(e.contains("non-empty"), "{e}");
    let e = m.detect(&img(8, 8, 1)).unwrap_err().to_string();
    assert!(e.contains("3-channel"), "{e}");
    let mut short = img(8, 8, 3);
    short.data.truncate(10);
    let e = m.detect(&short).unwrap_err().to_string();
    assert!(e.contains("bytes"), "{e}");
    // a 1x1 image is tiny, not wrong
    m.detect(&img(1, 1, 3)).expect("a 1x1 image");
}

/// A stereo pair through `detect_many` (one batch on Burn's engine) gives each image's `detect`.
fn pair_as_one_batch(dev: &Device, engine: Engine, name: &str) {
    let f = fixture();
    let m = FasterRcnn::load_bytes(f.config.clone(), f.weights.clone(), "tiny", dev).unwrap().with_engine(engine).unwrap();
    let l = read_png(&testdata::sample_root().join("training/image_2/000107.png"));
    let r = read_png(&testdata::sample_root().join("training/image_3/000107.png"));
    let many = m.detect_many(&[&l, &r]);
    for (img, got) in [&l, &r].into_iter().zip(many) {
        let want = m.detect(img).unwrap();
        let got = got.unwrap();
        if engine == Engine::Host {
            // the two images run side by side on the threads: the same arithmetic as alone
            assert_eq!(format!("{got:?}"), format!("{want:?}"), "{name}: side by side differs from alone");
        }
        assert_eq!(got.len(), want.len(), "{name}");
        // each detection has its twin among the lone run's: the same label, score and box within
        // rounding (two scores apart by less than rounding may come out in either order)
        // (coordinates, not IoU: the tiny model clips some boxes to zero height)
        let mut used = vec![false; want.len()];
        for g in &got {
            let twin = want.iter().enumerate().position(|(j, w)| {
                let d = (0..4).map(|k| (g.bbox[k] - w.bbox[k]).abs()).fold(0.0f32, f32::max);
                !used[j] && g.label == w.label && (g.score - w.score).abs() < 1e-4 && d < 0.05
            });
            let Some(j) = twin else { panic!("{name}: {g:?} has no twin in {want:?}") };
            used[j] = true;
        }
        // and the order is the lone run's but for such near ties
        for (g, w) in got.iter().zip(&want) {
            assert!((g.score - w.score).abs() < 1e-4, "{name}: {g:?} vs {w:?}");
        }
    }
    // an image that cannot be taken fails alone
    let bad = ImageU8 { width: 60_000, height: 1, channels: 3, data: vec![0; 180_000] };
    let many = m.detect_many(&[&l, &bad]);
    assert!(many[0].is_ok() && many[1].is_err(), "{name}");
}

#[test]
fn pair_as_one_batch_flex() {
    pair_as_one_batch(&Device::flex(), Engine::Burn, "flex");
    pair_as_one_batch(&Device::flex(), Engine::Host, "cpu engine");
}

#[test]
fn pair_as_one_batch_wgpu() {
    let Some(dev) = common::wgpu_device() else { return };
    pair_as_one_batch(&dev, Engine::Burn, "wgpu");
}
