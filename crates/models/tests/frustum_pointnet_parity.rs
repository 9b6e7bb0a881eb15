//! Forward parity with the release's own Frustum PointNet (PyTorch, its mmdet3d fork) on
//! identical random weights and 19 real frustums of the shared KITTI frames
//! (tests/fixtures/frustum_pointnet, written by
//! tools/frustum_pointnet_reference/make_frustum_pointnet_fixtures.py). The checkpoint goes
//! through weights_convert as a user's would; the reference's two random draws are replayed.
//! Every intermediate is compared, on Burn's CPU backend and on wgpu.

mod common;

use burn::tensor::{Device, Tensor};
use common::{read_safetensors, rel_err, St};
use models::frustum_pointnet::PointOps;
use point_ops::sampling::{CpuSamplingOps, SamplingOps};
use models::frustum_pointnet::{decode, FrustumPointNet, FrustumPointNetConfig, ReplayDraws};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

/// The bar: every output within 1e-4 of the reference, relative to its largest value.
const TOL: f64 = 1e-4;

fn dir() -> PathBuf {
    testdata::repo().join("tests/fixtures/frustum_pointnet")
}

fn converted() -> Vec<u8> {
    let model = weights_convert::Model::FrustumPointNetRelease;
    let (bytes, _) = weights_convert::convert_to_bytes(&dir().join("release_random.pth"), &model.contract()).expect("convert the fixture");
    bytes
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// `[B, C, n]` (PyTorch's layout) to our `[B * n, C]`.
fn channels_last(t: &St) -> Vec<f32> {
    let (b, c, n) = (t.shape[0], t.shape[1], t.shape[2]);
    let v = t.to_f32();
    let mut out = vec![0.0; v.len()];
    for bi in 0..b {
        for ci in 0..c {
            for ni in 0..n {
                out[(bi * n + ni) * c + ci] = v[(bi * c + ci) * n + ni];
            }
        }
    }
    out
}

fn rows_u32(t: &St) -> Vec<Vec<u32>> {
    let w = t.shape[1];
    t.to_i64().chunks(w).map(|r| r.iter().map(|&v| v as u32).collect()).collect()
}

fn close(what: &str, ours: &[f32], theirs: &[f32], dev: &str) {
    let (rel, abs) = rel_err(ours, theirs);
    assert!(rel <= TOL, "{dev}: {what}: relative error {rel:.3e} (max abs {abs:.3e}) > {TOL:e}");
    eprintln!("{dev}: {what}: rel {rel:.2e}");
}

struct Fixture {
    t: BTreeMap<String, St>,
    frustums: Vec<Vec<[f32; 5]>>,
    one_hot: Vec<[f32; 3]>,
}

/// The batch entries `keep` of a `[B, ...]` tensor.
fn batch_rows(t: &St, keep: &[usize]) -> St {
    let b = t.shape[0];
    let row = t.bytes.len() / b;
    let bytes = keep.iter().flat_map(|&i| t.bytes[i * row..(i + 1) * row].to_vec()).collect();
    let mut shape = t.shape.clone();
    shape[0] = keep.len();
    St { dtype: t.dtype.clone(), shape, bytes }
}

/// The fixture, or the frustums `keep` of it. In eval mode each frustum's result depends on the
/// batch only through N (points per frustum) and S (object points drawn): a subset holding the
/// largest frustum and the one with the most object points has the same N and S.
fn fixture(keep: Option<&[usize]>) -> Fixture {
    let mut t = read_safetensors(&dir().join("forward.safetensors"));
    let b = t["one_hot"].shape[0];
    let keep: Vec<usize> = keep.map(|k| k.to_vec()).unwrap_or_else(|| (0..b).collect());
    let frustums = keep
        .iter()
        .map(|i| t[&format!("raw_points.{i}")].to_f32().chunks_exact(5).map(|c| [c[0], c[1], c[2], c[3], c[4]]).collect())
        .collect();
    for (_, v) in t.iter_mut().filter(|(k, v)| !k.starts_with("raw_points.") && v.shape.first() == Some(&b) && k.as_str() != "num_seg_points") {
        *v = batch_rows(v, &keep);
    }
    let one_hot = t["one_hot"].to_f32().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    Fixture { t, frustums, one_hot }
}

fn check(device: &Device, ops: Arc<dyn SamplingOps + Send + Sync>, dev: &str, keep: Option<&[usize]>) {
    let f = fixture(keep);
    let t = &f.t;
    let cfg = FrustumPointNetConfig::release();
    let model = FrustumPointNet::load_bytes(cfg.clone(), converted(), "release_random.pth", device, ops).expect("load");
    let mut draws = ReplayDraws { initial: rows_u32(&t["sampled_indices"]), object: rows_u32(&t["seg_choice"]) };
    let frustums: Vec<&[[f32; 5]]> = f.frustums.iter().map(|v| v.as_slice()).collect();
    let out = model.forward(&frustums, f.one_hot.clone(), &mut draws).expect("forward");
    let b = frustums.len();

    // Segmentation backbone: the sampled points exactly, the features within the tolerance.
    let mut composed: Vec<Vec<u32>> = (0..b).map(|_| (0..out.levels[0].n as u32).collect()).collect();
    for (k, lv) in out.levels.iter().enumerate() {
        let fps = lv.fps_indices().expect("fps indices");
        if k > 0 && !fps.is_empty() {
            let np = lv.n;
            for (bi, c) in composed.iter_mut().enumerate() {
                *c = fps[bi * np..(bi + 1) * np].iter().map(|&i| c[i as usize]).collect();
            }
            let theirs: Vec<u32> = rows_u32(&t[&format!("sa_indices.{k}")]).concat();
            assert_eq!(composed.concat(), theirs, "{dev}: level {k}: farthest point sampling chose other points");
        }
        if let Some(xyz) = &lv.xyz {
            let ours = host(xyz.t.clone());
            assert_eq!(ours, t[&format!("sa_xyz.{k}")].to_f32(), "{dev}: sa_xyz.{k}");
        }
        let ours = host(lv.feats.clone().unwrap());
        close(&format!("sa_features.{k}"), &ours, &channels_last(&t[&format!("sa_features.{k}")]), dev);
    }
    for (i, fp) in out.fp.iter().enumerate() {
        close(&format!("fp.{i}"), &host(fp.clone()), &channels_last(&t[&format!("fp.{i}")]), dev);
    }
    close("seg_logits", &host(out.seg_logits.clone()), &channels_last(&t["seg_logits"]), dev);
    let mask: Vec<bool> = t["mask"].to_i64().iter().map(|&v| v != 0).collect();
    assert_eq!(out.mask, mask, "{dev}: object mask");
    assert_eq!(out.s, t["num_seg_points"].to_i64()[0] as usize, "{dev}: points drawn for the box net");
    let seg_center = host(out.seg_center.clone());
    let tnet_center = host(out.tnet_center.clone());
    close("seg_center", &seg_center, &t["seg_center"].to_f32(), dev);
    close("tnet_center", &tnet_center, &t["tnet_center"].to_f32(), dev);
    close("box_input", &host(out.box_input.clone()), &t["box_input"].to_f32(), dev);
    close("box_features", &host(out.box_features.clone()), &t["box_features"].to_f32(), dev);
    let outputs = host(out.outputs.clone());
    let oc = cfg.output_channels();
    let theirs = t["outputs"].to_f32();
    // per head: centre, size and heading residuals and logits
    for (name, a, z) in [("centre residual", 0, 3), ("size residuals", 3, 12), ("size logits", 12, 15), ("heading residuals", 15, 27), ("heading logits", 27, 39)] {
        let pick = |v: &[f32]| -> Vec<f32> { v.chunks(oc).flat_map(|r| r[a..z].to_vec()).collect() };
        close(name, &pick(&outputs), &pick(&theirs), dev);
    }

    // Decoded boxes: the same bins, boxes within the tolerance.
    let bboxes = t["bboxes"].to_f32();
    let mut ours = Vec::new();
    for i in 0..b {
        let c3 = |v: &[f32]| [v[3 * i], v[3 * i + 1], v[3 * i + 2]];
        let p = decode(&cfg, c3(&seg_center), c3(&tnet_center), &outputs[i * oc..(i + 1) * oc]);
        let r = p.bbox;
        ours.extend([r.x, r.y, r.z, r.l, r.w, r.h, r.yaw].map(|v| v as f32));
    }
    close("decoded boxes", &ours, &bboxes, dev);
}

#[test]
fn forward_matches_the_release_on_the_cpu_backend() {
    check(&Device::flex(), Arc::new(CpuSamplingOps), "flex", None);
    // the subset the wgpu test uses gives the same answers as the whole batch
    check(&Device::flex(), Arc::new(CpuSamplingOps), "flex, 3 frustums", Some(&WGPU_SUBSET));
}

/// Frustums 1 (12 points: duplicates, FPS ties), 5 (the most object points, so S stays 89) and
/// 7 (2672 points, so N stays 128). lavapipe compiles and tunes a kernel per shape: three
/// frustums keep this test to minutes.
const WGPU_SUBSET: [usize; 3] = [1, 5, 7];

/// Maintainer-only (`cargo test --release --workspace --test frustum_pointnet_parity --
/// --ignored`): cubecl's matmul autotune of the release-width layers on lavapipe takes more than
/// ten minutes on a cold cache, which CI cannot spend. CI runs
/// `tiny_network_gives_the_same_outputs_on_wgpu_and_flex` instead.
#[test]
#[ignore]
fn forward_matches_the_release_on_wgpu() {
    // cubecl times every candidate matmul kernel per new shape; on lavapipe (software) that
    // took more than ten minutes for this network. The kernel chosen changes only the f32
    // rounding of the products, well inside the tolerance, so this test tunes minimally.
    // Safety: set before any thread reads cubecl's configuration (it is read once, at the
    // first GPU call, which this test makes below).
    unsafe { std::env::set_var("CUBECL_AUTOTUNE_LEVEL", "minimal") };
    let Some(device) = common::wgpu_device() else { return };
    check(&device, Arc::new(CpuSamplingOps), "wgpu", Some(&WGPU_SUBSET));
}

/// The converted checkpoint with one tensor removed, or one reshaped, is an error naming the
/// release's key (not a silent partial load).
#[test]
fn missing_or_misshaped_weights_are_named() {
    let all = common::parse_safetensors(&converted());
    let device = Device::flex();
    let load = |m: &BTreeMap<String, St>| {
        FrustumPointNet::load_bytes(FrustumPointNetConfig::release(), common::safetensors_bytes(m), "edited", &device, Arc::new(CpuSamplingOps))
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let key = "seg_backbone.SA_modules.1.mlps.2.layer1.bn.running_var";
    let mut m = all.clone();
    m.remove(key).expect("the key is in the converted file");
    let e = load(&m);
    assert!(e.contains("missing") && e.contains(key), "{e}");

    let key = "seg_decode_head.FP_modules.0.mlps.layer0.conv.weight";
    let mut m = all.clone();
    let mut w = m[key].clone();
    w.shape = vec![128, 1664, 1, 1];
    w.bytes.truncate(128 * 1664 * 4);
    m.insert(key.into(), w);
    let e = load(&m);
    assert!(e.contains(key) && e.contains("shape"), "{e}");

    // A tiny config cannot take the release's weights.
    let e = FrustumPointNet::load_bytes(FrustumPointNetConfig::tiny(), converted(), "release", &device, Arc::new(CpuSamplingOps))
        .unwrap_err()
        .to_string();
    assert!(e.contains("shape"), "{e}");
}

/// The same modules (the tiny layout, identical random weights, BatchNorm statistics set to
/// non-trivial values) on wgpu with the point kernels on Burn's device (as `hlcf fuse` runs
/// them) and on flex with their CPU twin, on the fixture's real frustums with seeded draws: the
/// same farthest-point choices (so the same masks and draws), every output within 1e-4, and two
/// reads of device memory for the boxes (the mask, the outputs). With the release parity on
/// flex above, this ties wgpu to the release.
#[test]
fn tiny_network_gives_the_same_outputs_on_wgpu_and_flex() {
    let Some((_ctx, device)) = common::wgpu_context() else { return };
    let cfg = FrustumPointNetConfig::tiny();
    let flex = Device::flex();
    let cpu = FrustumPointNet::new_random(cfg.clone(), &flex, Arc::new(CpuSamplingOps)).unwrap();
    // random BN statistics, so that the running-statistics path is exercised
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("tiny.safetensors");
    {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut store = SafetensorsStore::from_file(&path);
        cpu.net().save_into(&mut store).unwrap();
    }
    let mut tensors = read_safetensors(&path);
    let mut k = 0u32;
    for (name, t) in tensors.iter_mut() {
        if name.ends_with("running_var") || name.ends_with("running_mean") {
            let v: Vec<f32> = (0..t.numel())
                .map(|_| {
                    k = k.wrapping_mul(1664525).wrapping_add(1013904223);
                    let u = (k >> 8) as f32 / (1u32 << 24) as f32;
                    if name.ends_with("running_var") { 0.5 + u } else { u - 0.5 }
                })
                .collect();
            *t = St::f32(&t.shape.clone(), &v);
        }
    }
    std::fs::write(&path, common::safetensors_bytes(&tensors)).unwrap();
    let load = |d: &Device, ops: PointOps| {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut net = models::frustum_pointnet::FrustumPointNetNet::init(&cfg, d);
        let mut store = SafetensorsStore::from_file(&path);
        net.load_from(&mut store).unwrap();
        FrustumPointNet::from_modules(cfg.clone(), net, d, ops).unwrap()
    };
    // the GPU as a GPU user runs it: the network on wgpu, the PointNet++ point ops (farthest
    // point sampling, ball query, three-NN) in WGSL on the same device, on its tensors
    let (a, b) = (load(&flex, Arc::new(CpuSamplingOps).into()), load(&device, PointOps::Device));
    let f = fixture(Some(&WGPU_SUBSET));
    let frustums: Vec<&[[f32; 5]]> = f.frustums.iter().map(|v| v.as_slice()).collect();
    let run = |m: &FrustumPointNet| {
        let mut draws = models::frustum_pointnet::SeededDraws::new(7);
        m.forward(&frustums, f.one_hot.clone(), &mut draws).expect("forward")
    };
    let x = run(&a);
    let before = gpu::device_reads();
    let y = run(&b);
    let boxes = models::frustum_pointnet::predictions(&cfg, y.clone(), frustums.len()).expect("boxes");
    assert_eq!(gpu::device_reads() - before, 2, "device reads of one batch's boxes (the mask, the outputs)");
    assert_eq!(boxes.len(), frustums.len());
    for (k, (p, q)) in x.levels.iter().zip(&y.levels).enumerate() {
        assert_eq!(p.fps_indices().unwrap(), q.fps_indices().unwrap(), "level {k}: farthest point sampling chose other points on the GPU");
    }
    assert_eq!(x.mask, y.mask, "object masks");
    assert_eq!(x.object_points, y.object_points, "the same draws");
    for (name, p, q) in [
        ("seg_logits", &x.seg_logits, &y.seg_logits),
        ("seg_center", &x.seg_center, &y.seg_center),
        ("tnet_center", &x.tnet_center, &y.tnet_center),
        ("box_features", &x.box_features, &y.box_features),
        ("outputs", &x.outputs, &y.outputs),
    ] {
        close(name, &host(q.clone()), &host(p.clone()), "wgpu vs flex (tiny)");
    }
}
