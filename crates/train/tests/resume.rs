//! Resume is exact: training 4 epochs in one go equals training 2, stopping (the process's state
//! gone: only last.safetensors is left), and resuming for 2 more: the same losses at every epoch
//! and the same weights, bit for bit. With the augmentation and the seeded draws on, on Burn's CPU
//! backend, the tiny layout, real frustums of the shipped frame. And a checkpoint that is not one
//! (truncated, foreign, missing or mis-shaped optimizer state) is an error naming the file.

use burn::tensor::Device;
use point_ops::crop::CpuPointOps;
use point_ops::sampling::CpuSamplingOps;
use models::frustum_pointnet::{FrustumPointNetConfig, FrustumPointNetNet};
use std::path::Path;
use train::dataset::{root_samples, DatasetConfig, Sample};
use train::run::{Output, Run, RunConfig};
use train::schedule::ScheduleConfig;
use train::OptimConfig;

/// Dropout draws from the device's one generator, seeded at every iteration: two trainings in
/// parallel test threads would take each other's draws (one process trains one network).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn samples() -> (Vec<Sample>, Vec<Sample>) {
    let root = kitti::KittiRoot::new(&testdata::sample_root()).unwrap();
    let ids = vec!["000107".to_string()];
    let cfg = DatasetConfig { copies: 2, ..DatasetConfig::train() };
    let train = root_samples(&root, &ids, &cfg, &CpuPointOps);
    let val = root_samples(&root, &ids, &DatasetConfig::val(), &CpuPointOps);
    assert!(train.failed.is_empty() && train.samples.len() >= 8, "{:?}", train.failed);
    (train.samples, val.samples)
}

fn config() -> RunConfig {
    RunConfig {
        net: "tiny".into(),
        batch: 4,
        loss: "fixed".into(),
        seed: 7,
        augment: true,
        // a short warm-up so that the rate changes inside the run
        schedule: ScheduleConfig { warmup_iters: 5, ..ScheduleConfig::default() },
    }
}

fn start(net: &FrustumPointNetNet, dev: &Device) -> Run {
    Run::new(config(), net.clone(), OptimConfig::default(), dev).unwrap()
}

/// The checkpoint's tensors (name -> f32 bits).
fn tensors(path: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut v: Vec<(String, Vec<u8>)> = st.tensors().into_iter().map(|(n, t)| (n, t.data().to_vec())).collect();
    v.sort();
    v
}

#[test]
fn resuming_gives_the_uninterrupted_run_bit_for_bit() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (train_set, val_set) = samples();
    let dev = Device::flex();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (out_a, out_b) = (Output { dir: a.path().into() }, Output { dir: b.path().into() });

    let net = FrustumPointNetNet::init(&FrustumPointNetConfig::tiny(), &dev);
    let mut whole = start(&net, &dev);
    whole.train(4, &train_set, &val_set, &out_a, &CpuSamplingOps, &mut |_| {}).unwrap();

    let mut first = start(&net, &dev);
    first.train(2, &train_set, &val_set, &out_b, &CpuSamplingOps, &mut |_| {}).unwrap();
    drop(first);
    let mut second = Run::resume(&out_b.last(), &config(), OptimConfig::default(), &dev).unwrap();
    assert_eq!(second.state.epochs_done, 2);
    second.train(4, &train_set, &val_set, &out_b, &CpuSamplingOps, &mut |_| {}).unwrap();

    let (ha, hb) = (&whole.state.history, &second.state.history);
    assert_eq!(ha.len(), 4);
    assert_eq!(hb.len(), 4);
    for (x, y) in ha.iter().zip(hb) {
        eprintln!("epoch {}: loss {} / {}  val IoU_3D {:.4} / {:.4}  lr {:e}", x.epoch, x.loss, y.loss, x.val.mean_iou_3d, y.val.mean_iou_3d, x.lr);
        assert_eq!((x.loss, &x.terms, &x.val, x.lr, x.iters), (y.loss, &y.terms, &y.val, y.lr, y.iters), "epoch {}", x.epoch);
    }
    assert!(ha[0].lr < ha[3].lr, "the warm-up moved the rate");
    // the same weights and the same optimizer state
    assert_eq!(tensors(&out_a.last()), tensors(&out_b.last()));
    assert_eq!(second.trainer.optim.step, whole.trainer.optim.step);
    // the metrics file holds every epoch once
    let lines = std::fs::read_to_string(out_b.metrics()).unwrap();
    assert_eq!(lines.lines().count(), 4);
    // a different setting is refused
    let other = RunConfig { seed: 8, ..config() };
    let e = Run::resume(&out_b.last(), &other, OptimConfig::default(), &dev).err().expect("a different seed");
    assert!(e.to_string().contains("started with"), "{e}");
}

#[test]
fn bad_checkpoints_are_errors_naming_the_file() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (train_set, val_set) = samples();
    let dev = Device::flex();
    let d = tempfile::tempdir().unwrap();
    let out = Output { dir: d.path().into() };
    let mut run = start(&FrustumPointNetNet::init(&FrustumPointNetConfig::tiny(), &dev), &dev);
    run.train(1, &train_set[..4], &val_set, &out, &CpuSamplingOps, &mut |_| {}).unwrap();
    let good = std::fs::read(out.last()).unwrap();
    let resume = |bytes: &[u8]| {
        let p = d.path().join("bad.safetensors");
        std::fs::write(&p, bytes).unwrap();
        match Run::resume(&p, &config(), OptimConfig::default(), &dev) {
            Ok(_) => panic!("a bad checkpoint was accepted"),
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.contains("bad.safetensors"), "{msg}");
                msg
            }
        }
    };
    eprintln!("truncated: {}", resume(&good[..good.len() / 2]));
    eprintln!("empty: {}", resume(b""));
    // rewrite the file without one tensor / with a mis-shaped one
    let st = safetensors::SafeTensors::deserialize(&good).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&good).unwrap();
    let meta = meta.metadata().clone();
    let all = st.tensors();
    let without = |pred: &dyn Fn(&str) -> bool| -> Vec<u8> {
        safetensors::serialize(all.iter().filter(|(n, _)| !pred(n)).map(|(n, t)| (n.clone(), t.clone())), meta.clone()).unwrap()
    };
    let msg = resume(&without(&|n| n.starts_with("optimizer.exp_avg_sq.") && n.ends_with("fc_layers.0.weight")));
    assert!(msg.contains("no optimizer state"), "{msg}");
    let msg = resume(&without(&|n| n == "tnet.fc1.weight"));
    assert!(msg.contains("tnet.fc1.weight"), "{msg}");
    // the weights alone (best.safetensors) cannot be resumed from
    let msg = resume(&std::fs::read(out.best()).unwrap());
    assert!(msg.contains("no optimizer state"), "{msg}");
    // a plain weights file is not a training checkpoint
    let plain = safetensors::serialize(all.iter().map(|(n, t)| (n.clone(), t.clone())), None).unwrap();
    let msg = resume(&plain);
    assert!(msg.contains("not a training checkpoint"), "{msg}");
    // the weights of a checkpoint load for inference (the optimizer state left out)
    let w = train::checkpoint::strip_optimizer(good.clone(), "last").unwrap();
    let n = safetensors::SafeTensors::deserialize(&w).unwrap().names().len();
    assert!(n > 0 && n < all.len(), "{n} of {}", all.len());
}
