//! The released localizer's training step on the CPU (flex + autodiff) at batch 32, against its
//! arithmetic: per step the products' FLOPs (forward and backward,
//! `FrustumPointNetConfig::forward_flops` x 3, the products as the release computes them: on the
//! CPU backend the grouped first convs take their features' part once per point, about 55 GFLOP
//! a step fewer), the time, and the time those FLOPs take at the `gemm` rate measured in the same
//! run (before the steps and after each; the fastest counts, as this kind of shared VM's rate
//! moves from minute to minute).
//!
//! `cargo bench --workspace --bench train_step`: the frustums of the shared KITTI frames of the
//! train split (`../shared` beside the checkout, or `HLCF_SHARED`), cut as `hlcf train-localizer`
//! cuts them (10 jittered copies per object), without augmentation; one warm-up step, then
//! `HLCF_TRAIN_STEPS` (default 4) timed ones, each on its own batch, seeded.

#[path = "../../models/benches/common/roofline.rs"]
mod roofline;

use burn::tensor::Device;
use models::frustum_pointnet::{FrustumPointNetConfig, FrustumPointNetNet, SeededDraws};
use point_ops::sampling::CpuSamplingOps;
use std::time::Instant;
use train::dataset::{root_samples, DatasetConfig, Sample};
use train::loss::LossKind;
use train::{OptimConfig, Trainer};

fn main() {
    // as `hlcf train-localizer` runs (train::memory)
    train::memory::keep_freed_memory();
    let Some(data) = testdata::shared("data/kitti") else { return };
    let root = kitti::KittiRoot::new(&data).expect("the shared KITTI root");
    let split = std::fs::read_to_string(data.join("ImageSets/train.txt")).expect("ImageSets/train.txt");
    let ids: Vec<String> = split.lines().map(str::trim).filter(|id| root.path("velodyne", id, "bin").exists()).map(String::from).collect();
    let set = root_samples(&root, &ids, &DatasetConfig::train(), &point_ops::CpuPointOps);
    let steps: usize = std::env::var("HLCF_TRAIN_STEPS").ok().and_then(|v| v.parse().ok()).unwrap_or(4);
    let batch = 32;
    let samples: Vec<&Sample> = set.samples.iter().collect();
    assert!(samples.len() >= batch * (steps + 1), "{} frustums for {} batches of {batch}", samples.len(), steps + 1);
    println!("{} frustums of {} frames; batch {batch}, 1 warm-up + {steps} steps", samples.len(), ids.len());

    let cfg = FrustumPointNetConfig::release();
    let flex = Device::flex();
    flex.seed(3);
    let mut trainer = Trainer::new(cfg.clone(), FrustumPointNetNet::init(&cfg, &flex), OptimConfig::default(), &flex);
    let mut rate = roofline::gemm_roofline();
    let mut rows = Vec::new();
    for (k, chunk) in samples.chunks(batch).take(steps + 1).enumerate() {
        let mut draws = SeededDraws::new(k as u64);
        let (b, targets) = train::run::training_batch(&cfg, chunk, None, &mut draws).expect("batch");
        let t = Instant::now();
        let r = trainer.step(&b, &targets, LossKind::Release, 5e-4, &mut draws, &CpuSamplingOps).expect("step");
        let s = t.elapsed().as_secs_f64();
        let flops = 3.0 * cfg.forward_flops(b.n, r.forward.s) * b.batch as f64;
        if k > 0 {
            rows.push((s, flops, b.n, r.forward.s));
        }
        rate = rate.max(roofline::gemm_roofline());
    }
    println!("gemm roofline (same run): {rate:.1} GFLOP/s");
    println!("| step | points n | box-net points s | GFLOP | time ms | at the roofline ms | time / arithmetic |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for (i, (s, flops, n, bs)) in rows.iter().enumerate() {
        let ideal = flops / (rate * 1e9);
        println!("| {} | {n} | {bs} | {:.1} | {:.0} | {:.0} | {:.2}x |", i + 1, flops / 1e9, s * 1e3, ideal * 1e3, s / ideal);
    }
    let (t, f): (f64, f64) = rows.iter().fold((0.0, 0.0), |(t, f), r| (t + r.0, f + r.1));
    let n = rows.len() as f64;
    println!(
        "mean: {:.1} GFLOP, {:.0} ms a step ({:.2} frustums/s), {:.2}x the arithmetic at the roofline",
        f / n / 1e9,
        t / n * 1e3,
        batch as f64 * n / t,
        t / (f / (rate * 1e9))
    );
}
