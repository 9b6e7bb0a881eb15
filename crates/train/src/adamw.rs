//! AdamW as PyTorch computes it (`torch.optim.AdamW`, the single-tensor path it takes on the CPU),
//! with its state keyed by module PATH.
//!
//! Why not Burn's `AdamW`: its state is keyed by `ParamId`, which a module loaded again from a
//! safetensors checkpoint does not keep, and it saves to burnpack; a checkpoint here is one
//! safetensors file that holds the weights and this state by name (see [`crate::checkpoint`]).
//! The order of operations is PyTorch's, every scalar in f32 as PyTorch's kernels use them:
//!
//! ```text
//! p      = p * (1 - lr * wd)
//! m      = m + (1 - b1) * (g - m)                  (lerp)
//! v      = v * b2 + ((1 - b2) * g) * g             (addcmul)
//! denom  = sqrt(v) / sqrt(1 - b2^t) + eps
//! p      = p + ((-lr / (1 - b1^t)) * m) / denom    (addcdiv)
//! ```

use crate::OptimConfig;
use burn::module::{Module, ModuleMapper, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use std::collections::BTreeMap;

/// The two moments of one parameter, flattened (the parameter's element order).
#[derive(Debug, Clone)]
pub struct Moments {
    pub exp_avg: Tensor<1>,
    pub exp_avg_sq: Tensor<1>,
}

/// The optimiser: its settings, the step count, and the moments by parameter path.
#[derive(Debug, Clone)]
pub struct AdamW {
    pub config: OptimConfig,
    /// Steps taken (PyTorch's `state['step']`, the same for every parameter here).
    pub step: u64,
    pub state: BTreeMap<String, Moments>,
}

impl AdamW {
    pub fn new(config: OptimConfig) -> Self {
        AdamW { config, step: 0, state: BTreeMap::new() }
    }

    /// One update of every parameter of `module` that has a gradient in `grads`, at `lr`.
    pub fn step<M: Module>(&mut self, lr: f64, module: M, grads: &mut GradientsParams) -> M {
        self.step += 1;
        let mut mapper = Update { optim: self, grads, lr, path: Vec::new() };
        module.map(&mut mapper)
    }
}

struct Update<'a> {
    optim: &'a mut AdamW,
    grads: &'a mut GradientsParams,
    lr: f64,
    path: Vec<String>,
}

impl ModuleMapper for Update<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let c = &self.optim.config;
        let t = self.optim.step as i32;
        let require_grad = tensor.is_require_grad();
        let shape = tensor.shape();
        let p = tensor.inner();
        let g = grad.to_device(&p.device()).reshape([shape.num_elements()]);
        let flat = p.reshape([shape.num_elements()]);
        let key = self.path.join(".");
        let (b1, b2) = (c.beta_1, c.beta_2);
        let prev = self.optim.state.remove(&key);
        let (m, v) = match prev {
            Some(Moments { exp_avg, exp_avg_sq }) => (exp_avg, exp_avg_sq),
            None => (g.zeros_like(), g.zeros_like()),
        };
        let bc1 = 1.0 - (b1 as f64).powi(t);
        let bc2_sqrt = (1.0 - (b2 as f64).powi(t)).sqrt();
        let k = Factors {
            decay: (1.0 - self.lr * c.weight_decay as f64) as f32,
            one_minus_b1: 1.0 - b1,
            b2,
            one_minus_b2: 1.0 - b2,
            bc2_sqrt: bc2_sqrt as f32,
            epsilon: c.epsilon,
            step: (-self.lr / bc1) as f32,
        };
        let (updated, m, v) = if models::batch_norm_relu::supported(&flat.device()) {
            update_on_host(flat, g, m, v, k)
        } else {
            let decayed = flat.mul_scalar(k.decay);
            let m = m.clone() + (g.clone() - m).mul_scalar(k.one_minus_b1);
            let v = v.mul_scalar(k.b2) + g.clone().mul_scalar(k.one_minus_b2) * g;
            let denom = v.clone().sqrt().div_scalar(k.bc2_sqrt).add_scalar(k.epsilon);
            (decayed + m.clone().mul_scalar(k.step) / denom, m, v)
        };
        self.optim.state.insert(key, Moments { exp_avg: m, exp_avg_sq: v });
        let mut out = Tensor::from_inner(updated.reshape(shape));
        if require_grad {
            out = out.require_grad();
        }
        Param::from_mapped_value(id, out, mapper)
    }
}

/// The update's scalars, each in f32 as PyTorch's kernels take them.
#[derive(Clone, Copy)]
struct Factors {
    decay: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    bc2_sqrt: f32,
    epsilon: f32,
    step: f32,
}

/// Values per parallel task of [`update_on_host`].
const UPDATE_CHUNK: usize = 16 * 1024;

/// The update of one parameter on the CPU backend: the same f32 operations in the same order as
/// the tensor composition, in one parallel pass over the parameter, its gradient and moments
/// (the composition is thirteen ops, each a pass on one thread, over the 1.9M parameters).
fn update_on_host(p: Tensor<1>, g: Tensor<1>, m: Tensor<1>, v: Tensor<1>, k: Factors) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    use rayon::prelude::*;
    let device = p.device();
    let host = |t: Tensor<1>| -> Vec<f32> { t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 values") };
    let (mut p, g, mut m, mut v) = (host(p), host(g), host(m), host(v));
    let n = p.len();
    p.par_chunks_mut(UPDATE_CHUNK)
        .zip(m.par_chunks_mut(UPDATE_CHUNK))
        .zip(v.par_chunks_mut(UPDATE_CHUNK))
        .zip(g.par_chunks(UPDATE_CHUNK))
        .for_each(|(((p, m), v), g)| {
            for i in 0..p.len() {
                let decayed = p[i] * k.decay;
                m[i] += (g[i] - m[i]) * k.one_minus_b1;
                v[i] = v[i] * k.b2 + (g[i] * k.one_minus_b2) * g[i];
                let denom = v[i].sqrt() / k.bc2_sqrt + k.epsilon;
                p[i] = decayed + (m[i] * k.step) / denom;
            }
        });
    let back = |values: Vec<f32>| Tensor::<1>::from_data(TensorData::new(values, [n]), &device);
    (back(p), back(m), back(v))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[derive(Module, Debug)]
    struct One {
        w: Param<Tensor<1>>,
    }

    /// Three steps against torch.optim.AdamW (torch 2.1.2, CPU; the release's settings), bit for
    /// bit. The third element's gradient is 1e-9: AdamW still moves it by the whole rate (the
    /// reason five lockstep steps with the release are ill-conditioned); the fourth has none and
    /// only decays.
    #[test]
    fn three_steps_match_torch_bit_for_bit() {
        let dev = Device::flex().autodiff();
        let w = Tensor::<1>::from_data(TensorData::new(vec![0.5f32, -1.0, 2.0, 0.25], [4]), &dev).require_grad();
        let mut m = One { w: Param::from_tensor(w) };
        let mut opt = AdamW::new(OptimConfig::default());
        let grads = [[0.3f32, -2.0, 1e-9, 0.0], [-0.1, -1.5, 2e-9, 0.0], [0.2, 0.5, -1e-9, 0.0]];
        // torch's parameters after each step
        let want: [[f32; 4]; 3] = [
            [0.49949750304222107, -0.9994949698448181, 1.9999445676803589, 0.24999874830245972],
            [0.4992824196815491, -0.9989964365959167, 1.9998692274093628, 0.24999749660491943],
            [0.498974472284317, -0.9986653923988342, 1.9998315572738647, 0.24999624490737915],
        ];
        for (g, want) in grads.iter().zip(want) {
            let g = Tensor::<1>::from_data(TensorData::new(g.to_vec(), [4]), &dev);
            let loss = (m.w.val() * g).sum();
            let mut grads = GradientsParams::from_grads(loss.backward(), &m);
            m = opt.step(5e-4, m, &mut grads);
            let got: Vec<f32> = m.w.val().into_data().try_into_vec().unwrap();
            assert_eq!(got, want.to_vec());
        }
    }
}
