//! TRAINING parity with the release: from the same initial weights, on the same fixed batch of 8
//! real frustums (dropout off, the reference's point draws replayed), with the release's loss
//! unchanged and with the fixed loss, the first step gives PyTorch's forward, loss terms and
//! gradients, and five steps at the release's warm-up rates give its losses at every step, its
//! update of the weights and its BatchNorm statistics
//! (tests/fixtures/frustum_pointnet/train_release.safetensors, written by
//! tools/frustum_pointnet_reference/make_frustum_pointnet_fixtures.py). On Burn's CPU backend.

use burn::tensor::Device;
use point_ops::sampling::CpuSamplingOps;
use models::frustum_pointnet::weights::release_name;
use models::frustum_pointnet::{Batch, FrustumPointNet, FrustumPointNetConfig, FrustumPointNetNet, ReplayDraws};
use std::path::PathBuf;
use std::sync::Arc;
use burn::module::Module;
use testdata::rel_err;
use testdata::safetensors::{parse_safetensors, read_safetensors, St};
use train::{LossKind, OptimConfig, Targets, Trainer};

/// The bar: losses and weights within 1e-4 relative.
const TOL: f64 = 1e-4;

fn dir() -> PathBuf {
    testdata::repo().join("tests/fixtures/frustum_pointnet")
}

fn release_config() -> FrustumPointNetConfig {
    // dropout off, as the reference run
    FrustumPointNetConfig { seg_dropout: 0.0, ..FrustumPointNetConfig::release() }
}

fn initial_net(cfg: &FrustumPointNetConfig) -> FrustumPointNetNet {
    let model = weights_convert::Model::FrustumPointNetRelease;
    let (bytes, _) = weights_convert::convert_to_bytes(&dir().join("release_random.pth"), &model.contract()).expect("convert");
    let loc = FrustumPointNet::load_bytes(cfg.clone(), bytes, "release_random.pth", &Device::flex(), Arc::new(CpuSamplingOps)).expect("load");
    loc.net().clone()
}

fn rows_u32(t: &St) -> Vec<Vec<u32>> {
    let w = t.shape[1];
    t.to_i64().chunks(w).map(|r| r.iter().map(|&v| v as u32).collect()).collect()
}

/// Parameters whose exact gradient is zero in training mode: the bias of a conv or linear layer
/// followed by a BatchNorm on batch statistics (the mean subtraction cancels it). Their computed
/// gradients are rounding noise in PyTorch and here alike.
fn cancelled_by_batch_norm(key: &str) -> bool {
    let conv_bias_before_bn = key.ends_with(".conv.bias") && !key.starts_with("seg_decode_head.conv_seg");
    let tnet = ["tnet.conv1.bias", "tnet.conv2.bias", "tnet.conv3.bias", "tnet.fc1.bias", "tnet.fc2.bias"].contains(&key);
    let fc = key.starts_with("fc_layers.") && key.ends_with(".bias");
    conv_bias_before_bn || tnet || fc
}

/// The first training step against the release's: the training-mode forward, all eight loss
/// terms, and every parameter's gradient norm (the five-step check below sees gradients only
/// through the updates AdamW makes of them).
///
/// Measured (this machine, flex): loss terms within 1.3e-6 of PyTorch's; gradients within 7e-4
/// relative per parameter (the worst a BatchNorm weight of the first set abstraction); the
/// global norm within 1.3e-5.
#[test]
fn the_first_adamw_step_matches_the_release() {
    first_step(LossKind::Release, "step1");
}

/// The same step under the FIXED loss, against the generator's PyTorch implementation of it
/// (`fixed_loss` in the generator, written from its specification; autograd for the gradients).
#[test]
fn the_first_step_of_the_fixed_loss_matches_pytorch() {
    first_step(LossKind::Fixed, "fixed_step1");
}

/// The fixture's batch: its frustums and targets, as the trainer takes them.
struct FixtureBatch {
    raw: Vec<Vec<[f32; 5]>>,
    masks: Vec<Vec<i64>>,
    one_hot: Vec<[f32; 3]>,
    boxes: Vec<[f32; 7]>,
    labels: Vec<usize>,
}

impl FixtureBatch {
    fn read(t: &std::collections::BTreeMap<String, St>) -> Self {
        let b = t["one_hot"].shape[0];
        FixtureBatch {
            raw: (0..b)
                .map(|j| t[&format!("raw_points.{j}")].to_f32().chunks_exact(5).map(|c| [c[0], c[1], c[2], c[3], c[4]]).collect())
                .collect(),
            masks: (0..b).map(|j| t[&format!("pts_semantic_mask.{j}")].to_i64()).collect(),
            one_hot: t["one_hot"].to_f32().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            boxes: t["gt_bboxes_3d"].to_f32().chunks_exact(7).map(|c| c.try_into().unwrap()).collect(),
            labels: t["gt_labels_3d"].to_i64().iter().map(|&v| v as usize).collect(),
        }
    }

    /// One step's batch, targets and draws, replaying the reference's draws under `key(name)`.
    fn step(
        &self,
        t: &std::collections::BTreeMap<String, St>,
        cfg: &FrustumPointNetConfig,
        key: impl Fn(&str) -> String,
    ) -> (Batch, Targets, ReplayDraws) {
        let frustums: Vec<&[[f32; 5]]> = self.raw.iter().map(|v| v.as_slice()).collect();
        let initial = rows_u32(&t[&key("sampled_indices")]);
        let mut draws = ReplayDraws { initial: initial.clone(), object: rows_u32(&t[&key("seg_choice")]) };
        let batch = Batch::draw(&frustums, self.one_hot.clone(), cfg.max_points, &mut draws).unwrap();
        let seg: Vec<u8> = initial
            .iter()
            .enumerate()
            .flat_map(|(j, idx)| idx.iter().map(|&k| self.masks[j][k as usize] as u8).collect::<Vec<_>>())
            .collect();
        (batch, Targets { seg, boxes: self.boxes.clone(), labels: self.labels.clone() }, draws)
    }
}

fn first_step(kind: LossKind, prefix: &str) {
    let t = read_safetensors(&dir().join("train_release.safetensors"));
    let cfg = release_config();
    let fb = FixtureBatch::read(&t);
    let mut trainer = Trainer::new(cfg.clone(), initial_net(&cfg), OptimConfig::default(), &Device::flex());
    trainer.record_grad_norms = true;
    // the draws (and so the forward) are the release's first step's in both cases
    let d = |k: &str| format!("step1.{k}");
    let p = |k: &str| format!("{prefix}.{k}");
    let (batch, targets, mut draws) = fb.step(&t, &cfg, &d);
    let r = trainer.step(&batch, &targets, kind, 5e-4, &mut draws, &CpuSamplingOps).expect("step");

    // the training-mode forward (BatchNorm on batch statistics)
    assert_eq!(r.forward.s, t[&d("num_seg_points")].to_i64()[0] as usize, "points drawn for the box net");
    for (name, ours) in [("seg_center", &r.forward.seg_center), ("tnet_center", &r.forward.tnet_center), ("outputs", &r.forward.outputs)] {
        let v = ours.clone().into_data().try_to_vec::<f32>().unwrap();
        let (rel, abs) = rel_err(&v, &t[&d(name)].to_f32());
        eprintln!("{name}: rel {rel:.2e} abs {abs:.2e}");
        assert!(rel <= TOL, "{name}: relative error {rel:.2e}");
    }
    // the loss, term by term
    for (name, ours) in r.terms.iter().chain(std::iter::once(&("loss_total", r.total))) {
        let theirs = t[&p(name)].to_f32()[0];
        let rel = ((*ours - theirs) as f64).abs() / (theirs as f64).abs().max(1e-12);
        eprintln!("{name}: ours {ours:.6} release {theirs:.6} rel {rel:.2e}");
        assert!(rel <= TOL, "{name}: ours {ours}, release {theirs} (rel {rel:.2e})");
    }
    // the gradients: the global norm, each parameter's norm, and zero where it is zero
    const GRAD_TOL: f64 = 5e-3;
    let theirs = t[&p("grad_norm")].to_f32()[0];
    let rel = ((r.grad_norm - theirs) as f64).abs() / theirs as f64;
    eprintln!("gradient norm: ours {} release {theirs} rel {rel:.2e}", r.grad_norm);
    assert!(rel <= GRAD_TOL, "gradient norm {} vs {theirs}", r.grad_norm);
    let mut worst = (0.0f64, String::new());
    let (mut compared, mut cancelled) = (0, 0);
    for (path, g) in &r.param_grad_norms {
        let key = release_name(path);
        let th = t.get(&p(&format!("grad_norm.{key}"))).unwrap_or_else(|| panic!("{key}: no gradient in the release")).to_f32()[0];
        if cancelled_by_batch_norm(&key) {
            assert!(*g < 1e-3 * r.grad_norm.max(1.0) && th < 1e-3, "{key}: should be ~0, ours {g:e} release {th:e}");
            cancelled += 1;
            continue;
        }
        let rel = ((g - th) as f64).abs() / (th as f64).abs().max(1e-12);
        if rel > worst.0 {
            worst = (rel, key.clone());
        }
        compared += 1;
    }
    eprintln!("per-parameter gradient norms: {compared} compared, worst relative error {:.2e} ({})", worst.0, worst.1);
    // every parameter the release has a gradient for, and no other
    let theirs = t.keys().filter(|k| k.starts_with(&p("grad_norm."))).count();
    assert_eq!(compared + cancelled, theirs, "{compared} compared + {cancelled} cancelled by BatchNorm");
    assert!(worst.0 <= GRAD_TOL, "gradient of {}: relative error {:.2e}", worst.1, worst.0);
}

/// The fixed loss differs from the release's where the release is wrong: a heading just under
/// +pi falls in bin 0 (centred at -3.14), and the release's residual target there is about 24 bin
/// widths (not wrapped); the fixed target is the small residual across the wrap.
#[test]
fn the_fixed_loss_wraps_the_heading_target() {
    let cfg = FrustumPointNetConfig::release();
    let (cls_r, res_r) = train::loss::heading_targets(&cfg, 3.1, LossKind::Release);
    let (cls_f, res_f) = train::loss::heading_targets(&cfg, 3.1, LossKind::Fixed);
    assert_eq!((cls_r, cls_f), (0, 0));
    assert!(res_r[0] > 20.0, "{res_r:?}");
    assert!(res_f[0].abs() < 1.0, "{res_f:?}");
    assert!(res_f.iter().all(|v| v.abs() <= 12.0 + 1e-4), "{res_f:?}");
}

/// Five AdamW steps in lockstep with the release, as the release trains: its warm-up schedule
/// (mmengine's LinearLR from 0.001x, so the steps use 5e-7 .. 2.5e-6; the fixture records each
/// rate, and ours must be the same), the same batch, and each step's point draws replayed.
///
/// Why the check is stated this way (measured in PyTorch alone, float32 against float64 and
/// against a reordered batch; see tools/frustum_pointnet_reference/README.md):
/// - losses: two correct f32 runs agree to 2.6e-6 on every term at every step, while training
///   moves the terms by 1e-4 at step 2 and 1e-2 at step 3, so the bar is 2e-5 (the 1e-4
///   would barely see the first update);
/// - the weights themselves move by only 4e-5 in five warm-up steps, so a check of their values
///   cannot fail; the UPDATE (w5 - w0) is what training computed, and two correct f32 runs
///   agree on it to 2.8e-3 (L2 over the parameters with a gradient), an untrained model is 1.0
///   off and a rate off by one iteration 0.44: the bar is 1e-2, and 0.25 per tensor;
/// - the biases that feed a BatchNorm on batch statistics have an exact gradient of zero; they
///   move by rounding noise (by at most the summed rates), in PyTorch as here;
/// - the BatchNorm running statistics move by 3e-3 .. 0.26 and must agree to 1e-5 of their size.
/// At a constant rate of 5e-4 (not the release's) the same f32-vs-f32 comparison parts at step
/// 3 (single terms 1e-1 off, mask points flip): that is not a check two implementations can pass.
#[test]
fn five_adamw_steps_match_the_release() {
    five_steps(LossKind::Release, "");
}

/// The same five steps under the fixed loss, against the generator's PyTorch implementation.
#[test]
fn five_steps_of_the_fixed_loss_match_pytorch() {
    five_steps(LossKind::Fixed, "fixed.");
}

/// The checkpoint's tensors (release names, PyTorch layouts) of `net`.
fn release_tensors(net: &FrustumPointNetNet) -> std::collections::BTreeMap<String, St> {
    parse_safetensors(&train::checkpoint::to_bytes(net, None, &serde_json::json!({})).expect("checkpoint bytes"))
}

fn five_steps(kind: LossKind, prefix: &str) {
    const LOSS_TOL: f64 = 2e-5;
    const UPDATE_TOL: f64 = 1e-2;
    const UPDATE_TENSOR_TOL: f64 = 0.25;
    const BN_STATS_TOL: f64 = 1e-5;
    let t = read_safetensors(&dir().join("train_release.safetensors"));
    let cfg = release_config();
    let fb = FixtureBatch::read(&t);

    let net0 = initial_net(&cfg);
    let w0 = release_tensors(&net0);
    let mut trainer = Trainer::new(cfg.clone(), net0, OptimConfig::default(), &Device::flex());
    let schedule = train::schedule::Schedule::new(train::schedule::ScheduleConfig::default());
    let mut lr_sum = 0.0;
    for s in 1..=5u64 {
        let k = |name: &str| format!("{prefix}step{s}.{name}");
        // the fixture stores the rate in f32; the step takes ours, in f64 as PyTorch's
        let recorded = t[&k("lr")].to_f64()[0];
        let lr = schedule.lr(s - 1);
        assert!((lr - recorded).abs() <= 1e-7 * recorded, "step {s}: our warm-up rate {lr:e}, the release's {recorded:e}");
        lr_sum += lr;
        let (batch, targets, mut draws) = fb.step(&t, &cfg, &k);
        let r = trainer.step(&batch, &targets, kind, lr, &mut draws, &CpuSamplingOps).expect("step");
        assert_eq!(r.forward.s, t[&k("num_seg_points")].to_i64()[0] as usize, "step {s}: points drawn for the box net");
        let theirs_mask: Vec<bool> = t[&k("mask")].to_i64().iter().map(|&v| v > 0).collect();
        assert!(r.forward.mask == theirs_mask, "step {s}: the segmentation masks differ");
        for (name, ours) in r.terms.iter().chain(std::iter::once(&("loss_total", r.total))) {
            let theirs = t[&k(name)].to_f32()[0];
            let rel = ((*ours - theirs) as f64).abs() / (theirs as f64).abs().max(1e-12);
            eprintln!("step {s} lr {lr:.2e} {name}: ours {ours:.6} pytorch {theirs:.6} rel {rel:.2e}");
            assert!(rel <= LOSS_TOL, "step {s}, {name}: ours {ours}, PyTorch {theirs} (rel {rel:.2e})");
        }
    }

    // after the fifth step: the update, and the BatchNorm statistics
    // read as the trainer's checkpoints are: through `valid()`, which syncs the statistics
    let w5 = release_tensors(&trainer.net().valid());
    let (mut num, mut den) = (0f64, 0f64);
    let mut worst = (0f64, String::new());
    let (mut updated, mut stats, mut noise) = (0, 0, 0);
    for (key, ours) in &w5 {
        let Some(theirs) = t.get(&format!("{prefix}final.{key}")) else { panic!("{key}: not in PyTorch's final state") };
        let (a, b, z) = (ours.to_f32(), theirs.to_f32(), w0[key].to_f32());
        if key.ends_with("running_mean") || key.ends_with("running_var") {
            let (rel, _) = rel_err(&a, &b);
            assert!(rel <= BN_STATS_TOL, "{key}: BatchNorm statistic {rel:.2e} off (relative)");
            stats += 1;
        } else if cancelled_by_batch_norm(key) {
            // moved by rounding noise only, by at most lr per step
            let moved = a.iter().zip(&z).fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
            assert!(moved <= 1.01 * lr_sum, "{key}: a bias whose gradient is zero moved by {moved:e}");
            noise += 1;
        } else {
            let (mut n, mut d) = (0f64, 0f64);
            for ((x, y), w) in a.iter().zip(&b).zip(&z) {
                let (du, dt) = ((x - w) as f64, (y - w) as f64);
                n += (du - dt) * (du - dt);
                d += dt * dt;
            }
            let rel = (n / d.max(1e-300)).sqrt();
            if rel > worst.0 {
                worst = (rel, key.clone());
            }
            assert!(rel <= UPDATE_TENSOR_TOL, "{key}: update {rel:.2e} off (relative L2)");
            num += n;
            den += d;
            updated += 1;
        }
    }
    let rel = (num / den).sqrt();
    eprintln!(
        "after 5 steps: update of {updated} tensors within {rel:.2e} (L2; worst tensor {:.2e}, {}); {stats} BatchNorm statistics; {noise} zero-gradient biases",
        worst.0, worst.1
    );
    assert!(rel <= UPDATE_TOL, "the five steps' update differs from PyTorch's by {rel:.2e} (relative L2)");
    assert!(updated > 100 && stats > 50 && noise > 20, "{updated} updated, {stats} statistics, {noise} biases");
}
