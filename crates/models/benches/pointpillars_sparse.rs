//! PointPillars on the CPU engine, the dense backbone against the sparse one
//! ([`models::cpu_engine::sparse`]) in the same run, on the 14 full frames of ../shared/data/kitti
//! (FOV- and range-cropped as `hlcf lidar` does), full-size KITTI 3-class network.
//!
//! Per frame, alternating the two paths for `HLCF_PP_SPARSE_ROUNDS` rounds (default 3) after a
//! warm-up: the median network time of each (pillar net, backbone, neck, head; voxelization and
//! decoding are the same code on both and left out), their ratio, and the largest difference of
//! the head's maps and of the decoded boxes. Then per backbone conv, over the frames: the fraction
//! of its output its pillars reach and the fraction the sparse path computed (whole tiles).
//! Last, the dense limit: the dense network's multiply-adds at the `gemm` roofline measured in the
//! same run, against the sparse path's time.
//!
//! Weights: `HLCF_PP_WEIGHTS=<file.safetensors>` (mmdet3d names), else random ones with random
//! BatchNorm shifts. Neither path's time depends on the values (the sparse path's work depends on
//! where the pillars are alone), but the comparison of their outputs does: a fresh network's
//! BatchNorms are identities, whose folded biases are zero and make every empty-canvas map zero,
//! which would hide a wrong copy; a trained network's are not zero, nor are the shifted ones.
//!
//!     CARGO_TARGET_DIR=/var/cache/hlcf/target cargo bench --workspace --bench pointpillars_sparse

#[path = "common/roofline.rs"]
mod roofline;

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use models::layers::Layer;
use models::pointpillars::host::Profile;
use models::pointpillars::postprocess::RawBox;
use models::pointpillars::{PointPillars, PointPillarsConfig, PointPillarsNet};
use models::Engine;
use std::path::PathBuf;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Random shifts in [-0.5, 0.5) for the backbone's and neck's BatchNorms.
fn shift_norms(net: &mut PointPillarsNet, device: &Device) {
    let layers = net.backbone.blocks.iter_mut().flatten().chain(net.neck.deblocks.iter_mut().flatten());
    for (i, layer) in layers.enumerate() {
        if let Layer::Norm(bn) = layer {
            let c = bn.beta.val().dims()[0];
            let v: Vec<f32> = testdata::uniform(c, i as u64).iter().map(|v| 0.5 * v).collect();
            bn.beta = Param::from_tensor(Tensor::<1>::from_data(TensorData::new(v, [c]), device));
        }
    }
}

fn model() -> PointPillars {
    let cfg = PointPillarsConfig::kitti_3class();
    let device = Device::flex();
    let m = match std::env::var_os("HLCF_PP_WEIGHTS") {
        Some(p) => PointPillars::load(cfg, PathBuf::from(p).as_path(), &device).expect("load weights"),
        None => {
            let mut net = PointPillarsNet::init(&cfg, &device);
            shift_norms(&mut net, &device);
            PointPillars::from_modules(cfg, net, &device).expect("model")
        }
    };
    m.with_engine(Engine::Host).expect("the CPU engine")
}

fn total(p: &Profile) -> f64 {
    p.pfn_ms + p.convs.iter().map(|c| c.ms).sum::<f64>() + p.neck_ms + p.head_ms
}

fn main() {
    let Some(root) = testdata::shared("data/kitti") else {
        eprintln!("no ../shared/data/kitti (set HLCF_SHARED): nothing to benchmark");
        return;
    };
    let kitti = kitti::KittiRoot::new(&root).expect("kitti root");
    let rounds: usize = std::env::var("HLCF_PP_SPARSE_ROUNDS").ok().and_then(|s| s.parse().ok()).unwrap_or(3);
    let mut ids: Vec<String> = std::fs::read_dir(root.join("training/velodyne"))
        .expect("velodyne/")
        .filter_map(|e| e.ok()?.file_name().to_str()?.strip_suffix(".bin").map(String::from))
        .collect();
    ids.sort();
    // one network (the same weights), its backbone switched between the two paths
    let mut net = model();
    let cfg = PointPillarsConfig::kitti_3class();
    println!(
        "PointPillars KITTI 3-class, CPU engine, {} threads, {} frames, {rounds} rounds each; weights: {}",
        rayon::current_num_threads(),
        ids.len(),
        std::env::var("HLCF_PP_WEIGHTS").unwrap_or_else(|_| "random, BatchNorm shifts random".into())
    );
    println!("frame   pillars  dense ms  sparse ms  ratio  head maps max |diff| / max  boxes (dense, sparse, dense with a sparse twin, the rest tied, neither)");
    let (mut all_dense, mut all_sparse) = (Vec::new(), Vec::new());
    // pfn, backbone, neck + head (the sparse path computes the two fused, by rows)
    let mut stage: [(Vec<f64>, Vec<f64>); 3] = std::array::from_fn(|_| (Vec::new(), Vec::new()));
    let mut layers: Vec<(f64, f64, f64, f64)> = Vec::new(); // active, computed, dense ms, sparse ms (sums)
    let mut dense_macs = 0u64;
    let mut head_active = 0.0;
    for id in &ids {
        let calib = kitti.calib(id).expect("calib");
        let size = kitti.left_size(id).expect("image size");
        let points = kitti::range_filter(&kitti::fov_filter(&kitti.points(id).expect("points"), &calib, size), &cfg.point_cloud_range);
        let vox = net.voxelize(&points);
        let mut run = |sparse: bool| {
            net.set_sparse_backbone(sparse);
            net.run_profiled(&vox).expect("forward").expect("the CPU engine")
        };
        run(false);
        run(true);
        let (mut td, mut ts) = (Vec::new(), Vec::new());
        let (mut pd, mut ps) = (Vec::new(), Vec::new());
        for _ in 0..rounds {
            let (_, p) = run(false);
            td.push(total(&p));
            pd.push(p);
            let (_, p) = run(true);
            ts.push(total(&p));
            ps.push(p);
        }
        let (md, ms) = (run(false).0, run(true).0);
        let scale = md.cls_score.iter().chain(&md.bbox_pred).fold(0.0f32, |m, v| m.max(v.abs()));
        let diff = [(&md.cls_score, &ms.cls_score), (&md.bbox_pred, &ms.bbox_pred), (&md.dir_cls_pred, &ms.dir_cls_pred)]
            .iter()
            .flat_map(|(a, b)| a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs()))
            .fold(0.0f32, f32::max);
        let (bd, bs) = (net.postprocess(&md), net.postprocess(&ms));
        // a dense box's twin: same label, score within 1e-5, every coordinate within 1e-4 (random
        // weights give runs of equal scores, whose order rounding may change)
        let same_score = |a: &RawBox, b: &RawBox| a.label == b.label && (a.score - b.score).abs() < 1e-5;
        let (twinned, rest): (Vec<_>, Vec<_>) =
            bd.iter().partition(|a| bs.iter().any(|b| same_score(a, b) && a.bbox.iter().zip(&b.bbox).all(|(p, q)| (p - q).abs() < 1e-4)));
        let twins = twinned.len();
        // the rest, tied: another dense box of its label has its score, and the sparse path
        // kept a box of that label and score (equal scores leave top-k and NMS free to keep
        // either box, and rounding decides which)
        let tied = rest.iter().filter(|a| bd.iter().filter(|b| same_score(a, b)).count() > 1 && bs.iter().any(|b| same_score(a, b))).count();
        let neither = rest.len() - tied;
        let (d, s) = (median(td), median(ts));
        println!(
            "{id}  {:7}  {d:8.1}  {s:9.1}  {:5.2}  {diff:.2e} / {scale:.2e}  {} {} {twins} {tied} {neither}",
            vox.len(),
            d / s,
            bd.len(),
            bs.len()
        );
        all_dense.push(d);
        all_sparse.push(s);
        for (p, i) in pd.iter().map(|p| (p, 0)).chain(ps.iter().map(|p| (p, 1))) {
            let blocks: f64 = p.convs.iter().map(|c| c.ms).sum();
            for (k, v) in [p.pfn_ms, blocks, p.neck_ms + p.head_ms].into_iter().enumerate() {
                if i == 0 { stage[k].0.push(v) } else { stage[k].1.push(v) }
            }
        }
        if layers.is_empty() {
            layers = vec![(0.0, 0.0, 0.0, 0.0); ps[0].convs.len()];
            dense_macs = pd[0].convs.iter().map(|c| c.dense_macs).sum::<u64>() + pd[0].neck_macs + pd[0].head_macs;
        }
        head_active += ps[0].head_active;
        for (l, (c_d, c_s)) in layers.iter_mut().zip(pd[0].convs.iter().zip(&ps[0].convs)) {
            l.0 += c_s.active;
            l.1 += c_s.computed;
            l.2 += c_d.ms;
            l.3 += c_s.ms;
        }
    }
    let n = ids.len() as f64;
    let (d, s) = (median(all_dense.clone()), median(all_sparse.clone()));
    println!(
        "median over frames: dense {d:.1} ms, sparse {s:.1} ms, {:.2}x; means {:.1} / {:.1} ms, {:.2}x; median of the frames' ratios {:.2}x",
        d / s,
        all_dense.iter().sum::<f64>() / n,
        all_sparse.iter().sum::<f64>() / n,
        all_dense.iter().sum::<f64>() / all_sparse.iter().sum::<f64>(),
        median(all_dense.iter().zip(&all_sparse).map(|(a, b)| a / b).collect())
    );
    for (name, (a, b)) in ["pillar net", "backbone", "neck + head"].iter().zip(stage) {
        let (a, b) = (median(a), median(b));
        println!("  {name:11}  dense {a:7.1} ms  sparse {b:7.1} ms  {:.2}x", a / b.max(1e-9));
    }
    println!("backbone conv: output its pillars reach (may differ from the empty canvas's) / computed by the sparse path, mean over frames; ms dense / sparse (first round)");
    for (i, l) in layers.iter().enumerate() {
        println!("  conv {i:2}  active {:5.1}%  computed {:5.1}%  {:6.1} / {:6.1} ms", 100.0 * l.0 / n, 100.0 * l.1 / n, l.2 / n, l.3 / n);
    }
    println!("  neck and head: {:.1}% of the head's pixels reached by the pillars, mean over frames", 100.0 * head_active / n);
    let rate = roofline::gemm_roofline();
    let limit = 2.0 * dense_macs as f64 / (rate * 1e9) * 1e3;
    println!(
        "dense network: {:.1} GFLOP; gemm roofline {rate:.0} GFLOP/s in this run: dense limit {limit:.1} ms; sparse median {s:.1} ms = {:.2} of the limit",
        2.0 * dense_macs as f64 / 1e9,
        s / limit
    );
}
