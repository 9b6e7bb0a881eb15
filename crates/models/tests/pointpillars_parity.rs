//! Numerical parity with mmdet3d 1.4.0 on the committed tiny fixture (tests/fixtures/pointpillars,
//! made by tools/mmdet3d_reference): the same weights and points through the host engine (CPU),
//! the Burn model on flex (CPU) and the Burn model on wgpu give
//! - voxels, point counts and (z, y, x) coordinates: exactly equal;
//! - pfn_out, canvas, backbone_out_i, neck_out, cls_score, bbox_pred, dir_cls_pred: relative error
//!   max|a - b| / max|b| over each tensor <= 1e-4;
//! - final boxes: the same number, each reference box has a Rust box of the same label with 3D
//!   IoU > 0.99, yaw within 1e-3 (mod 2 pi) and score within 1e-4.
//!
//! The full-size stock model (/work/pp_full, not committed) is the #[ignore]d `full_size_parity`:
//!     CARGO_TARGET_DIR=/var/cache/hlcf/target cargo test --release -p hlcf-models --test pointpillars_parity -- --ignored --nocapture

mod common;
use burn::tensor::Device;
use common::*;
use models::pointpillars::{PointPillars, PointPillarsConfig, RawBox};
use models::{to_vec, Engine};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const FEATURE_TOL: f64 = 1e-4;

pub struct Fixture {
    pub name: String,
    pub cfg: PointPillarsConfig,
    pub io: BTreeMap<String, St>,
    pub weights: PathBuf,
    _tmp: Option<tempfile::TempDir>,
}

fn tiny_dir() -> PathBuf {
    testdata::repo().join("tests/fixtures/pointpillars")
}

/// The tiny fixture, or None (a loud failure in CI) when it is not there.
fn tiny() -> Option<Fixture> {
    let dir = tiny_dir();
    let need = ["tiny.pth", "tiny_config.json", "tiny_io.safetensors"];
    if let Some(missing) = need.iter().find(|f| !dir.join(f).is_file()) {
        assert!(std::env::var_os("CI").is_none(), "{} is absent", dir.join(missing).display());
        eprintln!("SKIPPED: {} is absent", dir.join(missing).display());
        return None;
    }
    Some(load_fixture("tiny", &dir, "tiny"))
}

fn load_fixture(name: &str, dir: &Path, stem: &str) -> Fixture {
    let cfg = PointPillarsConfig::from_json_file(&dir.join(format!("{stem}_config.json"))).expect("config");
    let io = read_safetensors(&dir.join(format!("{stem}_io.safetensors")));
    let (weights, tmp) = weights_for(dir, stem);
    Fixture { name: name.into(), cfg, io, weights, _tmp: tmp }
}

/// The checkpoint `<stem>.pth` converted to safetensors with mmdet3d names by weights_convert,
/// into a temporary folder. `HLCF_PP_WEIGHTS_DIR=<dir>` takes `<dir>/<stem>.safetensors` instead
/// (weights converted by other means).
fn weights_for(dir: &Path, stem: &str) -> (PathBuf, Option<tempfile::TempDir>) {
    if let Some(d) = std::env::var_os("HLCF_PP_WEIGHTS_DIR") {
        let p = PathBuf::from(d).join(format!("{stem}.safetensors"));
        eprintln!("NOTE: weights from {} (HLCF_PP_WEIGHTS_DIR), not converted by weights_convert", p.display());
        return (p, None);
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join(format!("{stem}.safetensors"));
    convert_pth(&dir.join(format!("{stem}.pth")), &dir.join(format!("{stem}_keys.tsv")), &out);
    (out, Some(tmp))
}

/// weights_convert's library: the key list next to the checkpoint (a reduced model), else the
/// stock contract.
fn convert_pth(pth: &Path, keys: &Path, out: &Path) {
    let model = weights_convert::Model::PointPillarsKitti3Class;
    let contract = if keys.is_file() { model.contract_from_file(keys).expect("key list") } else { model.contract() };
    // The generator's meta holds `torch.__version__` (a TorchVersion), an inert meta class the
    // converter accepts by default.
    weights_convert::convert(pth, &contract, out).expect("convert");
}

fn check_features(f: &Fixture, m: &PointPillars, dev_name: &str) {
    let points: Vec<[f32; 4]> = f.io["points"].to_f32().chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let vox = m.voxelize(&points);

    // voxels: exact
    let ref_np: Vec<i64> = f.io["num_points"].to_i64();
    let ref_coors: Vec<i64> = f.io["coors"].to_i64();
    let ref_vox = f.io["voxels"].to_f32();
    assert_eq!(vox.len(), ref_np.len(), "{}: number of pillars", f.name);
    assert_eq!(vox.num_points.iter().map(|&n| n as i64).collect::<Vec<_>>(), ref_np, "num_points");
    let cols = f.io["coors"].shape[1];
    for (v, c) in vox.coors.iter().enumerate() {
        let r = &ref_coors[v * cols + cols - 3..v * cols + cols];
        assert_eq!([c[0] as i64, c[1] as i64, c[2] as i64], [r[0], r[1], r[2]], "coors of pillar {v}");
    }
    assert_eq!(f.io["voxels"].shape[1], m.config.max_num_points);
    assert!(vox.features == ref_vox, "voxel point features differ");
    println!("[{} {dev_name}] voxels: {} pillars, {} points, coordinates and features identical", f.name, vox.len(), points.len());

    // intermediates
    let it = m.forward_all(&vox).unwrap();
    let mut worst = 0.0f64;
    let mut cmp = |key: &str, t: Vec<f32>, shape: Vec<usize>| {
        let Some(r) = f.io.get(key) else {
            println!("[{} {dev_name}] {key}: not in the fixture", f.name);
            return;
        };
        let rs: Vec<usize> = r.shape.clone();
        assert_eq!(shape.iter().product::<usize>(), rs.iter().product::<usize>(), "{key}: shape {shape:?} vs {rs:?}");
        let (rel, abs) = rel_err(&t, &r.to_f32());
        println!("[{} {dev_name}] {key:14} {rs:?}: max|d| {abs:.3e}, max|d|/max|ref| {rel:.3e}", f.name);
        worst = worst.max(rel);
        assert!(rel <= FEATURE_TOL, "{key}: relative error {rel:.3e} > {FEATURE_TOL:e}");
    };
    let dims = |s: [usize; 4]| s.to_vec();
    cmp("pfn_out", to_vec(it.pfn_out.clone()).unwrap(), it.pfn_out.dims().to_vec());
    cmp("canvas", to_vec(it.canvas.clone()).unwrap(), dims(it.canvas.dims()));
    for (i, b) in it.backbone_out.iter().enumerate() {
        cmp(&format!("backbone_out_{i}"), to_vec(b.clone()).unwrap(), dims(b.dims()));
    }
    cmp("neck_out", to_vec(it.neck_out.clone()).unwrap(), dims(it.neck_out.dims()));
    cmp("cls_score", to_vec(it.head.cls_score.clone()).unwrap(), dims(it.head.cls_score.dims()));
    cmp("bbox_pred", to_vec(it.head.bbox_pred.clone()).unwrap(), dims(it.head.bbox_pred.dims()));
    cmp("dir_cls_pred", to_vec(it.head.dir_cls_pred.clone()).unwrap(), dims(it.head.dir_cls_pred.dims()));
    println!("[{} {dev_name}] worst relative error of the features: {worst:.3e}", f.name);

    if let Some(a) = f.io.get("anchors") {
        let ra = a.to_f32();
        let mine: Vec<f32> = m.anchors().iter().flatten().copied().collect();
        let (rel, abs) = rel_err(&mine, &ra);
        println!("[{} {dev_name}] anchors {:?}: max|d| {abs:.3e} (rel {rel:.3e})", f.name, a.shape);
        assert!(abs <= 1e-4, "anchors differ by {abs}");
    }

    // final boxes, from the intermediates' head outputs and from the user's call
    let dets = m.postprocess(&m.head_maps(it.head).unwrap());
    check_boxes(f, &dets, dev_name);
    let first = m.detect_raw(&points).unwrap();
    check_boxes(f, &first, dev_name);
    // buffers kept between frames (host engine) change nothing
    assert_eq!(m.detect_raw(&points).unwrap(), first, "a second frame on the same model differs");
}

fn check_boxes(f: &Fixture, dets: &[RawBox], dev_name: &str) {
    let rb = f.io["boxes"].to_f32();
    let rs = f.io["scores"].to_f32();
    let rl = f.io["labels"].to_i64();
    let k = rs.len();
    let mut used = vec![false; dets.len()];
    let mut worst_iou = 1.0f64;
    let mut worst_score = 0.0f64;
    for i in 0..k {
        let b = &rb[i * 7..i * 7 + 7];
        let rbox = geometry::Box3d::from_f32(b.try_into().unwrap());
        let best = dets
            .iter()
            .enumerate()
            .filter(|(j, d)| !used[*j] && d.label as i64 == rl[i])
            .map(|(j, d)| (j, geometry::iou_3d(&rbox, &d.to_det3d().unwrap().bbox), d))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let Some((j, iou, d)) = best else { panic!("reference box {i} (label {}) has no Rust box", rl[i]) };
        used[j] = true;
        let dyaw = geometry::wrap_angle(d.bbox[6] as f64 - b[6] as f64).abs();
        let ds = (d.score as f64 - rs[i] as f64).abs();
        worst_iou = worst_iou.min(iou);
        worst_score = worst_score.max(ds);
        assert!(iou > 0.99 && dyaw < 1e-3 && ds <= 1e-4, "box {i}: IoU {iou}, yaw diff {dyaw}, score diff {ds}: ref {b:?} {} vs {:?}", rs[i], d);
    }
    assert_eq!(dets.len(), k, "{} Rust boxes vs {k} reference boxes", dets.len());
    println!("[{} {dev_name}] boxes: {k} reference, {} Rust; worst 3D IoU {worst_iou:.6}, worst |score diff| {worst_score:.2e}", f.name, dets.len());
}

fn run(f: &Fixture, dev: &Device, engine: Engine, dev_name: &str) {
    let m = PointPillars::load(f.cfg.clone(), &f.weights, dev).expect("load the converted weights");
    let m = m.with_engine(engine).expect("engine");
    check_features(f, &m, dev_name);
}

#[test]
fn tiny_parity_host() {
    let Some(f) = tiny() else { return };
    let m = PointPillars::load(f.cfg.clone(), &f.weights, &Device::flex()).unwrap();
    assert_eq!(m.engine(), Engine::Host, "the CPU device runs the host engine by default");
    run(&f, &Device::flex(), Engine::Host, "host");
}

#[test]
fn tiny_parity_flex() {
    let Some(f) = tiny() else { return };
    run(&f, &Device::flex(), Engine::Burn, "flex");
}

#[test]
fn tiny_parity_wgpu() {
    let Some(f) = tiny() else { return };
    let Some(dev) = wgpu_device() else { return };
    run(&f, &dev, Engine::Burn, "wgpu");
    let m = PointPillars::load(f.cfg.clone(), &f.weights, &dev).unwrap();
    assert_eq!(m.engine(), Engine::Burn);
    let err = m.with_engine(Engine::Host).unwrap_err().to_string();
    assert!(err.contains("CPU device"), "{err}");
}

/// The stock model on /work/pp_full (or $HLCF_PP_FULL): prints the same comparisons.
#[test]
#[ignore]
fn full_size_parity() {
    let dir = std::env::var_os("HLCF_PP_FULL").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/work/pp_full"));
    if !dir.is_dir() {
        eprintln!("SKIPPED: {} is absent", dir.display());
        return;
    }
    let f = load_fixture("full", &dir, "full");
    run(&f, &Device::flex(), Engine::Host, "host");
    run(&f, &Device::flex(), Engine::Burn, "flex");
    if let Some(dev) = wgpu_device() {
        run(&f, &dev, Engine::Burn, "wgpu");
    }
}

/// Folding BatchNorm into the layers and the neck/head rewrites keep the function: the modules'
/// own forward (mmdet3d's layer order, BatchNorm as such) against both engines, on the tiny
/// fixture's weights (BatchNorm statistics calibrated on a real frame, so far from identity).
/// The two executors (the CPU engine and Burn on flex) agree on every stage of the folded
/// network, each of which the fixture tests hold to mmdet3d.
#[test]
fn the_executors_agree_on_every_stage() {
    let Some(f) = tiny() else { return };
    let dev = Device::flex();
    let points: Vec<[f32; 4]> = f.io["points"].to_f32().chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let host = PointPillars::load(f.cfg.clone(), &f.weights, &dev).unwrap();
    let burn = PointPillars::load(f.cfg.clone(), &f.weights, &dev).unwrap().with_engine(Engine::Burn).unwrap();
    let vox = host.voxelize(&points);
    let (got, want) = (host.forward_all(&vox).unwrap(), burn.forward_all(&vox).unwrap());
    let mut pairs = vec![
        ("pfn_out".to_string(), to_vec(got.pfn_out).unwrap(), to_vec(want.pfn_out).unwrap()),
        ("canvas".into(), to_vec(got.canvas).unwrap(), to_vec(want.canvas).unwrap()),
        ("neck_out".into(), to_vec(got.neck_out).unwrap(), to_vec(want.neck_out).unwrap()),
        ("cls_score".into(), to_vec(got.head.cls_score).unwrap(), to_vec(want.head.cls_score).unwrap()),
        ("bbox_pred".into(), to_vec(got.head.bbox_pred).unwrap(), to_vec(want.head.bbox_pred).unwrap()),
        ("dir_cls_pred".into(), to_vec(got.head.dir_cls_pred).unwrap(), to_vec(want.head.dir_cls_pred).unwrap()),
    ];
    for (i, (g, w)) in got.backbone_out.into_iter().zip(want.backbone_out).enumerate() {
        pairs.push((format!("backbone_out_{i}"), to_vec(g).unwrap(), to_vec(w).unwrap()));
    }
    for (name, g, w) in pairs {
        assert_eq!(g.len(), w.len(), "{name}: sizes");
        let (rel, _) = rel_err(&g, &w);
        assert!(rel <= 1e-5, "{name}: CPU engine vs Burn relative error {rel:.3e}");
    }
}

/// The CPU engine's sparse backbone (its default) against its dense one on the fixture's real
/// points, after a frame of other points: every stage equal within the parity tolerance
/// (rounding apart), and the sparse path skipped part of the work (the fixture's frame leaves most of its 64 x 64 canvas empty).
#[test]
fn the_sparse_backbone_equals_the_dense_one() {
    let Some(f) = tiny() else { return };
    let points: Vec<[f32; 4]> = f.io["points"].to_f32().chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let mut m = PointPillars::load(f.cfg.clone(), &f.weights, &Device::flex()).unwrap();
    let vox = m.voxelize(&points);
    // a frame of other pillars first: the second reuses its maps (only what it wrote is restored)
    let other: Vec<[f32; 4]> = points.iter().step_by(3).copied().collect();
    m.run(&m.voxelize(&other)).unwrap();
    let (sparse, profile) = m.run_profiled(&vox).unwrap().expect("the CPU engine");
    let sparse_all = m.forward_all(&vox).unwrap();
    m.set_sparse_backbone(false);
    let dense = m.run(&vox).unwrap();
    let dense_all = m.forward_all(&vox).unwrap();
    for (i, (g, w)) in sparse_all.backbone_out.into_iter().zip(dense_all.backbone_out).enumerate() {
        let (rel, _) = rel_err(&to_vec(g).unwrap(), &to_vec(w).unwrap());
        assert!(rel <= 1e-5, "backbone_out_{i}: sparse vs dense relative error {rel:.3e}");
    }
    for (name, g, w) in [("cls_score", &sparse.cls_score, &dense.cls_score), ("bbox_pred", &sparse.bbox_pred, &dense.bbox_pred), ("dir_cls_pred", &sparse.dir_cls_pred, &dense.dir_cls_pred)] {
        let (rel, _) = rel_err(g, w);
        assert!(rel <= 1e-5, "{name}: sparse vs dense relative error {rel:.3e}");
    }
    assert_eq!(m.postprocess(&sparse).len(), m.postprocess(&dense).len());
    // The fixture's 64 x 64 canvas fills up by the second block; its first convs skip most of it.
    let computed: f64 = profile.convs.iter().map(|c| c.computed * c.dense_macs as f64).sum::<f64>() / profile.convs.iter().map(|c| c.dense_macs as f64).sum::<f64>();
    assert!(profile.convs[0].computed < 0.5 && computed < 0.9, "{:?}", profile.convs);
}

/// A PFN of two layers (mmdet3d's non-last PFNLayer concatenates each point's features with the
/// pillar's max; the stock model has one layer): both engines agree on random weights.
#[test]
fn two_layer_pfn_engines_agree() {
    let Some(f) = tiny() else { return };
    let mut cfg = f.cfg.clone();
    cfg.feat_channels = vec![32, cfg.feat_channels[0]];
    let dev = Device::flex();
    let points: Vec<[f32; 4]> = f.io["points"].to_f32().chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let host = PointPillars::new_random(cfg.clone(), &dev).unwrap();
    let vox = host.voxelize(&points);
    // the same random weights in the Burn engine
    let burn = PointPillars::from_modules(cfg, host.net().clone(), &dev).unwrap().with_engine(Engine::Burn).unwrap();
    let (a, b) = (host.forward_all(&vox).unwrap(), burn.forward_all(&vox).unwrap());
    for (name, x, y) in [
        ("pfn_out", to_vec(a.pfn_out).unwrap(), to_vec(b.pfn_out).unwrap()),
        ("cls_score", to_vec(a.head.cls_score).unwrap(), to_vec(b.head.cls_score).unwrap()),
    ] {
        let (rel, _) = rel_err(&x, &y);
        assert!(rel <= 1e-5, "{name}: host vs Burn relative error {rel:.3e}");
    }
}

/// A layout the CPU engine does not run (a stride-3 backbone conv) runs on Burn on the CPU
/// device, and the load says so; the stock layouts run on the CPU engine and say nothing.
#[test]
fn a_layout_the_cpu_engine_cannot_run_is_reported_not_switched_silently() {
    let Some(f) = tiny() else { return };
    let dev = Device::flex();
    let stock = PointPillars::new_random(f.cfg.clone(), &dev).unwrap();
    assert_eq!((stock.engine(), stock.engine_fallback()), (Engine::Host, None));
    let mut cfg = f.cfg.clone();
    cfg.layer_nums.truncate(1);
    cfg.layer_strides = vec![3];
    cfg.out_channels.truncate(1);
    cfg.upsample_strides = vec![3];
    cfg.neck_out_channels.truncate(1);
    let odd = PointPillars::new_random(cfg, &dev).unwrap();
    assert_eq!(odd.engine(), Engine::Burn);
    let why = odd.engine_fallback().expect("the load reports the fallback");
    assert!(why.contains("stride") && why.contains("Burn on the CPU"), "{why}");
    // choosing the engine is not a fallback
    assert_eq!(odd.with_engine(Engine::Burn).unwrap().engine_fallback(), None);
}

/// A sweep with no points in range (a blocked sensor, a cropped-away frame) runs on both engines
/// without a panic, and they agree on what the head makes of the empty canvas.
#[test]
fn empty_sweep_runs_on_both_engines() {
    let Some(f) = tiny() else { return };
    let dev = Device::flex();
    let host = PointPillars::load(f.cfg.clone(), &f.weights, &dev).unwrap();
    let burn = PointPillars::load(f.cfg.clone(), &f.weights, &dev).unwrap().with_engine(Engine::Burn).unwrap();
    let (a, b) = (host.detect_raw(&[]).unwrap(), burn.detect_raw(&[]).unwrap());
    assert_eq!(a.len(), b.len(), "host {} boxes, Burn {} boxes on an empty sweep", a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.label, y.label);
        assert!((x.score - y.score).abs() <= 1e-4, "{x:?} vs {y:?}");
    }
    // a point outside the range is dropped by the voxelizer: the same as no points
    assert_eq!(host.detect_raw(&[[1e3, 0.0, 0.0, 0.5]]).unwrap().len(), a.len());
}

/// Voxels built by hand must fit the model's grid: an error names the pillar, nothing panics.
#[test]
fn voxels_outside_the_grid_are_an_error() {
    let Some(f) = tiny() else { return };
    let m = PointPillars::load(f.cfg.clone(), &f.weights, &Device::flex()).unwrap();
    let mut vox = m.voxelize(&[[1.0, 0.0, 0.0, 0.5], [2.0, 1.0, 0.0, 0.5]]);
    assert_eq!(vox.len(), 2);
    let [nx, _, _] = m.config.grid_size();
    vox.coors[1][2] = nx as i32;
    let err = m.run(&vox).unwrap_err().to_string();
    assert!(err.contains("pillar 1") && err.contains("outside"), "{err}");
    vox.coors[1][2] = 0;
    vox.features.pop();
    assert!(m.run(&vox).unwrap_err().to_string().contains("feature values"));
}

/// A GPU failure inside Burn or cubecl is the call's error, naming the stage and the device,
/// never a panic that unwinds into the caller. Provoked the way the CLI once did it: a device
/// opened without the features cubecl reads off the adapter (timestamp queries).
#[test]
fn a_gpu_failure_is_an_error_not_a_panic() {
    let Some(f) = tiny() else { return };
    if wgpu_device().is_none() {
        return;
    }
    let ctx = gpu::GpuContext::open(gpu::AdapterPolicy::Any, Some(burn::tensor::wgpu::wgpu::Features::empty())).unwrap();
    if !ctx.adapter.features().contains(burn::tensor::wgpu::wgpu::Features::TIMESTAMP_QUERY) {
        eprintln!("SKIPPED: this adapter has no timestamp queries, so a featureless device does not fail");
        return;
    }
    let dev = models::burn_device_on(&ctx).unwrap();
    let points: Vec<[f32; 4]> = f.io["points"].to_f32().chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        PointPillars::load(f.cfg.clone(), &f.weights, &dev).and_then(|m| m.detect(&points))
    }));
    let res = res.expect("a panic unwound out of the models crate");
    let err = res.expect_err("Burn on a device without timestamp queries was expected to fail").to_string();
    assert!(err.contains("PointPillars") && err.contains("failed"), "{err}");
}
