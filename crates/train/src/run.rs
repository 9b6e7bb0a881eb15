//! The training run: epochs over the training frustums (seeded shuffle, augmentation and point
//! draws), a validation after every epoch (IoU_3D of the decoded boxes against the ground truth),
//! the schedule, and the checkpoints (`last.safetensors` after every epoch, `best.safetensors` at
//! each best validation IoU_3D).
//!
//! Everything random is a function of (seed, epoch, index), so a run resumed from the checkpoint
//! of epoch k goes on exactly as the uninterrupted run would.

use crate::augment::{augment, AugmentConfig};
use crate::dataset::Sample;
use crate::schedule::{Schedule, ScheduleConfig};
use crate::{checkpoint, Error, LossKind, OptimConfig, Targets, Trainer};
use burn::module::Module;
use burn::tensor::Device;
use point_ops::sampling::SamplingOps;
use geometry::{iou_3d, Class};
use models::frustum_pointnet::{predictions, Batch, FrustumPointNetConfig, FrustumPointNetNet, PointDraws, SeededDraws};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything that decides a run (a resumed run must have the same).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    /// `release` or `tiny` (the layout of [`FrustumPointNetConfig`]).
    pub net: String,
    pub batch: usize,
    pub loss: String,
    pub seed: u64,
    pub augment: bool,
    pub schedule: ScheduleConfig,
}

impl RunConfig {
    pub fn net_config(&self) -> Result<FrustumPointNetConfig, Error> {
        match self.net.as_str() {
            "release" => Ok(FrustumPointNetConfig::release()),
            "tiny" => Ok(FrustumPointNetConfig::tiny()),
            other => Err(Error::Train(format!("unknown network layout {other:?} (release or tiny)"))),
        }
    }
    pub fn loss_kind(&self) -> Result<LossKind, Error> {
        match self.loss.as_str() {
            "fixed" => Ok(LossKind::Fixed),
            "release" => Ok(LossKind::Release),
            other => Err(Error::Train(format!("unknown loss {other:?} (fixed or release)"))),
        }
    }
}

/// Validation IoU_3D: the mean over all objects, and per class (Pedestrian, Cyclist, Car) the mean
/// and the share above the class's KITTI threshold (0.5, 0.5, 0.7). The records keep f32: they
/// go through JSON in checkpoints, and serde_json reads f32 back exactly (not every f64).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ValMetrics {
    pub mean_iou_3d: f32,
    pub objects: usize,
    pub class_mean_iou_3d: [Option<f32>; 3],
    pub class_hit_rate: [Option<f32>; 3],
    pub class_objects: [usize; 3],
}

/// IoU_3D thresholds per class index.
pub const IOU_THRESHOLDS: [f64; 3] = [0.5, 0.5, 0.7];

impl ValMetrics {
    pub fn from_ious(ious: &[(Class, f64)]) -> ValMetrics {
        let mut m = ValMetrics { objects: ious.len(), ..Default::default() };
        if ious.is_empty() {
            return m;
        }
        m.mean_iou_3d = (ious.iter().map(|(_, v)| v).sum::<f64>() / ious.len() as f64) as f32;
        for c in 0..3 {
            let v: Vec<f64> = ious.iter().filter(|(k, _)| k.index() == c).map(|(_, v)| *v).collect();
            m.class_objects[c] = v.len();
            if !v.is_empty() {
                m.class_mean_iou_3d[c] = Some((v.iter().sum::<f64>() / v.len() as f64) as f32);
                m.class_hit_rate[c] = Some((v.iter().filter(|&&x| x > IOU_THRESHOLDS[c]).count() as f64 / v.len() as f64) as f32);
            }
        }
        m
    }
}

/// One epoch's record (a line of `metrics.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    /// Iterations done at the end of the epoch.
    pub iters: u64,
    /// The rate of the epoch's last iteration.
    pub lr: f32,
    /// Mean of the total loss over the epoch's batches, and of each term.
    pub loss: f32,
    pub terms: Vec<(String, f32)>,
    pub frustums: usize,
    pub seconds: f64,
    pub frustums_per_s: f64,
    pub val: ValMetrics,
    /// The same metrics on one unjittered copy of each training object (how well the network
    /// fits what it trains on), when [`Run::fit_check`] holds them.
    #[serde(default)]
    pub fit: Option<ValMetrics>,
    /// Whether this epoch's weights became `best.safetensors`.
    pub best: bool,
}

/// What a checkpoint carries besides the tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunState {
    pub config: RunConfig,
    pub epochs_done: usize,
    pub iters: u64,
    pub schedule: Schedule,
    pub best_iou_3d: Option<f32>,
    pub history: Vec<EpochRecord>,
}

/// What the loop reports as it goes.
pub enum Event<'a> {
    EpochStart { epoch: usize, batches: usize },
    Step { epoch: usize, batch: usize, loss: f32, frustums_per_s: f64 },
    Epoch(&'a EpochRecord),
}

fn mix(seed: u64, a: u64, b: u64) -> u64 {
    // splitmix64 over the three words: independent streams per (seed, epoch, index)
    let mut z = seed ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Records the first draw's indices (the segmentation targets follow the drawn points).
struct Recording<'a> {
    inner: &'a mut dyn PointDraws,
    initial: Vec<Vec<u32>>,
}

impl PointDraws for Recording<'_> {
    fn initial(&mut self, frustum: usize, n: usize, target: usize) -> Vec<u32> {
        let v = self.inner.initial(frustum, n, target);
        self.initial.push(v.clone());
        v
    }
    fn object(&mut self, frustum: usize, positives: &[u32], s: usize) -> Vec<u32> {
        self.inner.object(frustum, positives, s)
    }
}

/// One training batch from `samples` (augmented when `aug` is given): the network's batch after
/// the first draw, and its targets.
pub fn training_batch(
    cfg: &FrustumPointNetConfig,
    samples: &[&Sample],
    aug: Option<(&AugmentConfig, u64, usize)>,
    draws: &mut dyn PointDraws,
) -> Result<(Batch, Targets), Error> {
    let mut pts = Vec::with_capacity(samples.len());
    let mut segs = Vec::with_capacity(samples.len());
    let mut boxes = Vec::with_capacity(samples.len());
    for (j, s) in samples.iter().enumerate() {
        let (p, seg, b) = match aug {
            Some((a, seed, first)) => {
                let mut rng = rand::rngs::StdRng::seed_from_u64(mix(seed, 1, (first + j) as u64));
                augment(s, a, &mut rng)
            }
            None => (s.points.clone(), s.seg.clone(), s.target),
        };
        pts.push(p);
        segs.push(seg);
        boxes.push(b.to_f32());
    }
    let one_hot = samples.iter().map(|s| s.class.one_hot()).collect();
    let frustums: Vec<&[[f32; 5]]> = pts.iter().map(|p| p.as_slice()).collect();
    let mut rec = Recording { inner: draws, initial: Vec::new() };
    let batch = Batch::draw(&frustums, one_hot, cfg.max_points, &mut rec)?;
    let seg = rec.initial.iter().zip(&segs).flat_map(|(idx, s)| idx.iter().map(|&k| s[k as usize]).collect::<Vec<_>>()).collect();
    Ok((batch, Targets { seg, boxes, labels: samples.iter().map(|s| s.class.index()).collect() }))
}

/// Each sample's IoU_3D with the network in eval mode (batches of `batch`, fixed draws).
pub fn evaluate(
    cfg: &FrustumPointNetConfig,
    net: &FrustumPointNetNet,
    samples: &[Sample],
    batch: usize,
    seed: u64,
    ops: &dyn SamplingOps,
    device: &Device,
) -> Result<Vec<(Class, f64)>, Error> {
    let mut out = Vec::with_capacity(samples.len());
    for (k, chunk) in samples.chunks(batch.max(1)).enumerate() {
        let frustums: Vec<&[[f32; 5]]> = chunk.iter().map(|s| s.points.as_slice()).collect();
        let mut draws = SeededDraws::new(mix(seed, 2, k as u64));
        let b = Batch::draw(&frustums, chunk.iter().map(|s| s.class.one_hot()).collect(), cfg.max_points, &mut draws)?;
        let f = net.forward(cfg, &b, &mut draws, models::frustum_pointnet::Sampler::Host(ops), device)?;
        for (s, p) in chunk.iter().zip(predictions(cfg, f, chunk.len())?) {
            let iou = if p.bbox.is_finite() { iou_3d(&p.bbox, &s.target) } else { 0.0 };
            out.push((s.class, iou));
        }
    }
    Ok(out)
}

/// Where a run writes.
pub struct Output {
    pub dir: PathBuf,
}

impl Output {
    pub fn last(&self) -> PathBuf {
        self.dir.join("last.safetensors")
    }
    pub fn best(&self) -> PathBuf {
        self.dir.join("best.safetensors")
    }
    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.jsonl")
    }
}

/// A run in progress: the trainer and the state that goes into checkpoints.
pub struct Run {
    pub trainer: Trainer,
    pub state: RunState,
    pub augment: AugmentConfig,
    /// Unjittered copies of the training objects, evaluated after every epoch (may be empty).
    pub fit_check: Vec<Sample>,
}

impl Run {
    /// A new run from `net`'s weights.
    pub fn new(config: RunConfig, net: FrustumPointNetNet, optim: OptimConfig, device: &Device) -> Result<Run, Error> {
        let net_cfg = config.net_config()?;
        config.loss_kind()?;
        let schedule = Schedule::new(config.schedule.clone());
        let trainer = Trainer::new(net_cfg, net, optim, device);
        let state = RunState { config, epochs_done: 0, iters: 0, schedule, best_iou_3d: None, history: Vec::new() };
        Ok(Run { trainer, state, augment: AugmentConfig::default(), fit_check: Vec::new() })
    }

    /// The run saved in `path` (a `last.safetensors`); `config` must be the one it was started with.
    pub fn resume(path: &Path, config: &RunConfig, optim: OptimConfig, device: &Device) -> Result<Run, Error> {
        let net_cfg = config.net_config()?;
        let fresh = FrustumPointNetNet::init(&net_cfg, &device.clone().inner());
        let loaded = checkpoint::load(path, fresh, &device.clone().inner())?;
        let state: RunState = serde_json::from_value(loaded.state.clone())
            .map_err(|e| Error::Train(format!("{}: the run state is not readable: {e}", path.display())))?;
        // compared as they come back from JSON (both sides), so that a decimal setting that JSON
        // does not give back bit for bit is not taken for a different one
        let as_saved = |c: &RunConfig| serde_json::to_value(c).ok().and_then(|v| serde_json::from_value::<RunConfig>(v).ok());
        if as_saved(&state.config) != as_saved(config) {
            return Err(Error::Train(format!(
                "{}: the run was started with {:?}, not {:?}; resume with the same settings or start a new --out",
                path.display(),
                state.config,
                config
            )));
        }
        let Some(step) = loaded.optim_step else {
            return Err(Error::Train(format!("{}: no optimizer state (a best.safetensors?); resume from last.safetensors", path.display())));
        };
        let mut trainer = Trainer::new(net_cfg, loaded.net, optim, device);
        trainer.optim.step = step;
        trainer.optim.state = loaded.moments;
        Ok(Run { trainer, state, augment: AugmentConfig::default(), fit_check: Vec::new() })
    }

    fn save(&self, path: &Path, with_optim: bool) -> Result<(), Error> {
        let state = serde_json::to_value(&self.state).map_err(|e| Error::Train(e.to_string()))?;
        checkpoint::save(path, &self.trainer.net().valid(), with_optim.then_some(&self.trainer.optim), &state)
    }

    /// Train until `epochs` epochs are done, writing checkpoints and metrics into `out`.
    pub fn train(
        &mut self,
        epochs: usize,
        train: &[Sample],
        val: &[Sample],
        out: &Output,
        ops: &dyn SamplingOps,
        on: &mut dyn FnMut(Event),
    ) -> Result<(), Error> {
        if train.is_empty() {
            return Err(Error::Train("no training frustums".into()));
        }
        let cfg = self.state.config.clone();
        let kind = cfg.loss_kind()?;
        let net_cfg = self.trainer.config.clone();
        while self.state.epochs_done < epochs {
            let epoch = self.state.epochs_done;
            let mut order: Vec<usize> = (0..train.len()).collect();
            order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(mix(cfg.seed, 3, epoch as u64)));
            let batches: Vec<&[usize]> = order.chunks(cfg.batch.max(1)).collect();
            on(Event::EpochStart { epoch, batches: batches.len() });
            let t0 = Instant::now();
            let (mut loss_sum, mut term_sums, mut lr) = (0.0f64, Vec::<(String, f64)>::new(), 0.0);
            for (k, idx) in batches.iter().enumerate() {
                let samples: Vec<&Sample> = idx.iter().map(|&i| &train[i]).collect();
                let iter = self.state.iters;
                let aug_seed = mix(cfg.seed, 4, iter);
                let mut draws = SeededDraws::new(mix(cfg.seed, 5, iter));
                let aug = cfg.augment.then_some((&self.augment, aug_seed, 0));
                let (batch, targets) = training_batch(&net_cfg, &samples, aug, &mut draws)?;
                lr = self.state.schedule.lr(iter);
                // dropout draws from the device's generator: seeded per iteration, as the rest
                self.trainer.device().seed(mix(cfg.seed, 6, iter));
                let r = self.trainer.step(&batch, &targets, kind, lr, &mut draws, ops)?;
                self.state.iters += 1;
                loss_sum += r.total as f64;
                if term_sums.is_empty() {
                    term_sums = r.terms.iter().map(|(n, _)| (n.to_string(), 0.0)).collect();
                }
                for (acc, (_, v)) in term_sums.iter_mut().zip(&r.terms) {
                    acc.1 += *v as f64;
                }
                let done: usize = batches[..=k].iter().map(|b| b.len()).sum();
                on(Event::Step { epoch, batch: k, loss: r.total, frustums_per_s: done as f64 / t0.elapsed().as_secs_f64() });
            }
            let seconds = t0.elapsed().as_secs_f64();
            let eval_net = self.trainer.net().valid();
            let ious = evaluate(&net_cfg, &eval_net, val, cfg.batch, cfg.seed, ops, &self.trainer.device().clone().inner())?;
            let val_metrics = ValMetrics::from_ious(&ious);
            let fit = match self.fit_check.is_empty() {
                true => None,
                false => {
                    let d = self.trainer.device().clone().inner();
                    Some(ValMetrics::from_ious(&evaluate(&net_cfg, &eval_net, &self.fit_check, cfg.batch, cfg.seed, ops, &d)?))
                }
            };
            let nb = batches.len() as f64;
            let best = !val.is_empty() && self.state.best_iou_3d.is_none_or(|b| val_metrics.mean_iou_3d > b);
            if !val.is_empty() {
                self.state.schedule.validated(val_metrics.mean_iou_3d);
            }
            if best {
                self.state.best_iou_3d = Some(val_metrics.mean_iou_3d);
            }
            let record = EpochRecord {
                epoch,
                iters: self.state.iters,
                lr: lr as f32,
                loss: (loss_sum / nb) as f32,
                terms: term_sums.into_iter().map(|(n, v)| (n, (v / nb) as f32)).collect(),
                frustums: train.len(),
                seconds,
                frustums_per_s: train.len() as f64 / seconds,
                val: val_metrics,
                fit,
                best,
            };
            self.state.history.push(record);
            self.state.epochs_done += 1;
            // the best weights first: a crash between the two writes leaves a last checkpoint
            // that still names the previous best, never a best newer than last
            if best {
                self.save(&out.best(), false)?;
            }
            self.save(&out.last(), true)?;
            let lines: String = self.state.history.iter().map(|r| serde_json::to_string(r).expect("plain data") + "\n").collect();
            kitti::write_atomic(&out.metrics(), lines.as_bytes()).map_err(|e| Error::Train(e.to_string()))?;
            on(Event::Epoch(self.state.history.last().expect("just pushed")));
        }
        Ok(())
    }
}

/// What a localizer needs of a frame besides the frustum: its calibration and image sizes.
pub type FrameGeometry = std::collections::HashMap<String, (geometry::Calib, geometry::ImageSize, geometry::ImageSize)>;

/// Each sample's IoU_3D through the [`fusion::localizer::Localizer`] interface that Detection
/// Recovery uses (one batch per frame), for any localizer: the trained network or the geometric
/// baseline. No box counts as IoU 0.
pub fn localizer_ious(loc: &dyn fusion::localizer::Localizer, samples: &[Sample], frames: &FrameGeometry) -> Result<Vec<(Class, f64)>, Error> {
    let mut out = Vec::with_capacity(samples.len());
    let mut i = 0;
    while i < samples.len() {
        let frame = &samples[i].frame;
        let j = i + samples[i..].iter().take_while(|s| &s.frame == frame).count();
        let Some((calib, left_size, right_size)) = frames.get(frame) else {
            return Err(Error::Train(format!("frame {frame}: no calibration given")));
        };
        let fr: Vec<fusion::localizer::Frustum> = samples[i..j]
            .iter()
            .map(|s| fusion::localizer::Frustum {
                points: s.points.clone(),
                class: s.class,
                left: s.left,
                right: s.right,
                left_size: *left_size,
                right_size: *right_size,
                yaw: s.yaw,
                calib,
            })
            .collect();
        let boxes = loc.localize_batch(&fr).map_err(|e| Error::Train(format!("frame {frame}: {e}")))?;
        for (s, b) in samples[i..j].iter().zip(boxes) {
            out.push((s.class, b.map_or(0.0, |b| iou_3d(&b, &s.target))));
        }
        i = j;
    }
    Ok(out)
}

/// The trained localizer of checkpoint `best` against the geometric baseline, on `samples` (val
/// objects with jittered 2D boxes) through Detection Recovery's localizer interface: each one's
/// metrics, trained first.
pub fn baseline_comparison(
    root: &kitti::KittiRoot,
    best: &Path,
    net_cfg: &FrustumPointNetConfig,
    samples: &[Sample],
    device: &Device,
    ops: std::sync::Arc<dyn SamplingOps + Send + Sync>,
) -> Result<(ValMetrics, ValMetrics), Error> {
    let io = |e: kitti::Error| Error::Train(e.to_string());
    let mut frames = FrameGeometry::new();
    for s in samples {
        if !frames.contains_key(&s.frame) {
            let left = root.left_size(&s.frame).map_err(io)?;
            let right = root.right_size(&s.frame).map_err(io)?.unwrap_or(left);
            frames.insert(s.frame.clone(), (root.calib(&s.frame).map_err(io)?, left, right));
        }
    }
    let what = best.display().to_string();
    let raw = std::fs::read(best).map_err(|e| Error::Train(format!("{what}: {e}")))?;
    let bytes = checkpoint::strip_optimizer(raw, &what)?;
    let trained = models::frustum_pointnet::FrustumPointNet::load_bytes(net_cfg.clone(), bytes, &what, &device.clone().inner(), ops)?;
    let baseline = fusion::localizer::GeometricBaseline::default();
    let a = ValMetrics::from_ious(&localizer_ious(&trained, samples, &frames)?);
    let b = ValMetrics::from_ious(&localizer_ious(&baseline, samples, &frames)?);
    Ok((a, b))
}

impl EpochRecord {
    /// The epoch as one line for the terminal.
    pub fn summary_line(&self) -> String {
        let r = self;
        let class = |c: usize| match r.val.class_mean_iou_3d[c] {
            Some(v) => format!("{v:.3}"),
            None => "-".into(),
        };
        let fit = match &r.fit {
            Some(f) => format!("  train objects IoU_3D {:.4} (Car {})", f.mean_iou_3d, f.class_mean_iou_3d[2].map_or("-".into(), |v| format!("{v:.3}"))),
            None => String::new(),
        };
        format!(
            "epoch {:>3}: loss {:.4}  lr {:.2e}  {:.1} frustums/s  val IoU_3D {:.4} (Ped {} Cyc {} Car {}){fit}{}",
            r.epoch + 1,
            r.loss,
            r.lr,
            r.frustums_per_s,
            r.val.mean_iou_3d,
            class(0),
            class(1),
            class(2),
            if r.best { "  best" } else { "" }
        )
    }
}
