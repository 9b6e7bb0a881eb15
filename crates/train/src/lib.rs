//! Training of the Frustum PointNet localizer in Rust, with Burn's autodiff over the same modules
//! that run inference ([`models::frustum_pointnet`]).
//!
//! - [`dataset`]: training frustums from KITTI ground truth (the release's recipe).
//! - [`loss`]: the eight-term loss, fixed (default) or the release's bug for bug.
//! - [`Step`]: one optimisation step as the release's mmengine loop does it: forward in training
//!   mode (BatchNorm on batch statistics), the summed loss, backward, gradient clipping by the
//!   GLOBAL norm (PyTorch's `clip_grad_norm_`, not Burn's per-parameter clipping), AdamW
//!   ([`adamw`], PyTorch's order of operations).
//! - [`augment`], [`schedule`], [`checkpoint`]: the release's augmentation and learning-rate
//!   schedule; checkpoints as one safetensors file with the optimiser state.
//! - [`run`]: epochs, validation IoU_3D, checkpoints and metrics (`hlcf train-localizer`).

pub mod adamw;
pub mod augment;
pub mod checkpoint;
pub mod dataset;
pub mod loss;
pub mod memory;
pub mod run;
pub mod schedule;

pub use loss::{LossKind, LossTerms, Targets};

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use point_ops::sampling::SamplingOps;
use models::frustum_pointnet::{Batch, Forward, FrustumPointNetConfig, FrustumPointNetNet, PointDraws};

/// Errors of training.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Model(#[from] models::Error),
    #[error("training: {0}")]
    Train(String),
}

/// The optimiser's settings (the release's: AdamW lr 5e-4, betas (0.95, 0.99), eps 1e-8,
/// weight decay 0.01, gradients clipped to a global norm of 10).
#[derive(Debug, Clone, PartialEq)]
pub struct OptimConfig {
    pub lr: f64,
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    pub weight_decay: f32,
    pub max_grad_norm: f32,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig { lr: 5e-4, beta_1: 0.95, beta_2: 0.99, epsilon: 1e-8, weight_decay: 0.01, max_grad_norm: 10.0 }
    }
}

/// Sums the squares of every gradient on the device (pass 1: one read-back per step, not one
/// per parameter) or scales them (pass 2).
struct GradNorm<'a> {
    grads: &'a mut GradientsParams,
    sum_sq: Option<Tensor<1>>,
    scale: Option<f32>,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        match self.scale {
            None => {
                if let Some(g) = self.grads.get::<D>(param.id) {
                    let s = g.powi_scalar(2).sum();
                    self.sum_sq = Some(match self.sum_sq.take() {
                        Some(acc) => acc + s,
                        None => s,
                    });
                }
            }
            Some(k) => {
                if let Some(g) = self.grads.remove::<D>(param.id) {
                    self.grads.register::<D>(param.id, g.mul_scalar(k));
                }
            }
        }
    }
}

/// PyTorch's `clip_grad_norm_(max_norm, norm_type=2)`: every gradient times
/// `min(1, max_norm / (total_norm + 1e-6))`. Returns the total norm before clipping.
pub fn clip_grad_norm(module: &impl Module, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    let mut v = GradNorm { grads, sum_sq: None, scale: None };
    module.visit(&mut v);
    let total = v.sum_sq.map_or(0.0, |s| s.into_scalar::<f32>().sqrt());
    let coef = (max_norm / (total + 1e-6)).min(1.0);
    let mut v = GradNorm { grads, sum_sq: None, scale: Some(coef) };
    module.visit(&mut v);
    total
}

/// Each parameter's gradient norm, by module path (Burn's names: BN's `gamma`/`beta`).
struct PathNorms<'a> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    out: Vec<(String, f32)>,
}

impl ModuleVisitor for PathNorms<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s: f32 = g.powi_scalar(2).sum().into_scalar();
            self.out.push((self.path.join("."), s.sqrt()));
        }
    }
}

/// The gradient norm of every parameter that has one, by module path.
pub fn grad_norms_by_path(module: &impl Module, grads: &GradientsParams) -> Vec<(String, f32)> {
    let mut v = PathNorms { grads, path: Vec::new(), out: Vec::new() };
    module.visit(&mut v);
    v.out
}

/// One optimisation step's record.
#[derive(Debug, Clone)]
pub struct StepReport {
    /// The loss terms in the release's order, and their sum.
    pub terms: Vec<(&'static str, f32)>,
    pub total: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// The step's forward (its tensors detached from the graph).
    pub forward: Forward,
    /// Per-parameter gradient norms (before clipping), when `Trainer::record_grad_norms`.
    pub param_grad_norms: Vec<(String, f32)>,
}

/// A network being trained, with its optimiser state.
pub struct Trainer {
    pub config: FrustumPointNetConfig,
    pub optim_config: OptimConfig,
    /// `None` only while a step moves it through the optimiser.
    net: Option<FrustumPointNetNet>,
    pub optim: adamw::AdamW,
    device: Device,
    /// Record every parameter's gradient norm in the step reports (diagnostics).
    pub record_grad_norms: bool,
}

impl Trainer {
    /// Train `net` on `device` (made an autodiff device here).
    pub fn new(config: FrustumPointNetConfig, net: FrustumPointNetNet, optim_config: OptimConfig, device: &Device) -> Self {
        let device = if device.is_autodiff() { device.clone() } else { device.clone().autodiff() };
        let net = net.fork(&device).train();
        let optim = adamw::AdamW::new(optim_config.clone());
        Trainer { config, optim_config, net: Some(net), optim, device, record_grad_norms: false }
    }

    /// The training (autodiff) device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn net(&self) -> &FrustumPointNetNet {
        self.net.as_ref().expect("the network is back after every step")
    }

    /// The trained modules, for inference (no autodiff).
    pub fn into_net(self) -> FrustumPointNetNet {
        self.net().valid()
    }

    /// One step on `batch` (with its targets) at learning rate `lr`.
    pub fn step(
        &mut self,
        batch: &Batch,
        targets: &Targets,
        kind: LossKind,
        lr: f64,
        draws: &mut dyn PointDraws,
        ops: &dyn SamplingOps,
    ) -> Result<StepReport, Error> {
        if targets.labels.len() != batch.batch || targets.seg.len() != batch.batch * batch.n {
            return Err(Error::Train(format!(
                "targets for {} frustums and {} points, the batch has {} x {}",
                targets.labels.len(),
                targets.seg.len(),
                batch.batch,
                batch.n
            )));
        }
        let f = self.net().forward(&self.config, batch, draws, models::frustum_pointnet::Sampler::Host(ops), &self.device)?;
        let terms = loss::loss(&self.config, &f, targets, kind);
        let scalar = |t: &Tensor<1>| -> f32 { t.clone().into_scalar() };
        let report_terms: Vec<(&'static str, f32)> = terms.named().iter().map(|(n, t)| (*n, scalar(t))).collect();
        let total = scalar(&terms.total);
        if !total.is_finite() {
            return Err(Error::Train(format!("the loss is not finite ({total}): {report_terms:?}")));
        }
        let grads = terms.total.backward();
        let mut grads = GradientsParams::from_grads(grads, self.net());
        let param_grad_norms = if self.record_grad_norms { grad_norms_by_path(self.net(), &grads) } else { Vec::new() };
        let grad_norm = clip_grad_norm(self.net(), &mut grads, self.optim_config.max_grad_norm);
        let net = self.net.take().expect("the network is back after every step");
        self.net = Some(self.optim.step(lr, net, &mut grads));
        let forward = Forward {
            seg_logits: f.seg_logits.detach(),
            seg_center: f.seg_center.detach(),
            tnet_center: f.tnet_center.detach(),
            box_input: f.box_input.detach(),
            box_features: f.box_features.detach(),
            outputs: f.outputs.detach(),
            levels: Vec::new(),
            fp: Vec::new(),
            ..f
        };
        Ok(StepReport { terms: report_terms, total, grad_norm, forward, param_grad_norms })
    }
}
