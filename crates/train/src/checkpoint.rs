//! Training checkpoints: ONE safetensors file.
//! - The weights under the release's key names (PyTorch layouts, BN running statistics included),
//!   so `hlcf fuse --localizer` and the release's loader read the same tensors.
//! - With `optimizer`: AdamW's moments as `optimizer.exp_avg.<path>` / `optimizer.exp_avg_sq.<path>`
//!   (Burn module paths, flattened f32).
//! - The metadata `hlcf.checkpoint` (format version) and `hlcf.state` (JSON: the step count and
//!   whatever the caller keeps, e.g. the schedule and the epoch history).
//!
//! A checkpoint is read under a size budget and every tensor is checked against the network
//! (name, shape, dtype): a file from elsewhere is an error naming it, never a panic.

use crate::adamw::{AdamW, Moments};
use crate::Error;
use burn::module::{Module, ModuleVisitor, Param};
use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot};
use burn::tensor::{Device, Tensor, TensorData};
use models::frustum_pointnet::weights::{load_safetensors_bytes, release_name};
use models::frustum_pointnet::FrustumPointNetNet;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The format written here.
pub const FORMAT: &str = "hlcf-frustum-pointnet-checkpoint/1";
/// Largest checkpoint read (the release's network with its optimiser state is about 23 MB).
pub const MAX_BYTES: u64 = 1 << 30;
const OPT_AVG: &str = "optimizer.exp_avg.";
const OPT_SQ: &str = "optimizer.exp_avg_sq.";

fn err(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::Train(format!("{}: {what}", path.display()))
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The network's tensors under the release's names, with their shapes (f32 bytes).
fn model_tensors(net: &FrustumPointNetNet) -> Result<Vec<(String, Vec<usize>, Vec<u8>)>, Error> {
    let mut out = Vec::new();
    for t in net.collect(None, Some(Box::new(BurnToPyTorchAdapter)), true) {
        let (name, dtype, shape, _, bytes) = t.into_parts().map_err(|e| Error::Train(format!("reading the weights: {e}")))?;
        if dtype != burn::tensor::DType::F32 {
            return Err(Error::Train(format!("{name}: dtype {dtype:?}, checkpoints hold f32")));
        }
        out.push((release_name(&name), shape.iter().copied().collect(), bytes.to_vec()));
    }
    Ok(out)
}

/// Each trained parameter's element count, by module path.
struct Sizes(Vec<String>, BTreeMap<String, usize>);

impl ModuleVisitor for Sizes {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.0.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.0.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        // BatchNorm's running statistics are visited too, but are not trained
        let last = self.0.last().map(String::as_str);
        if !matches!(last, Some("running_mean" | "running_var")) {
            self.1.insert(self.0.join("."), param.shape().num_elements());
        }
    }
}

/// Write `net` (and the optimiser, if given) with `state` as JSON metadata, atomically.
pub fn save(path: &Path, net: &FrustumPointNetNet, optim: Option<&AdamW>, state: &serde_json::Value) -> Result<(), Error> {
    let bytes = to_bytes(net, optim, state)?;
    kitti::write_atomic(path, &bytes).map_err(|e| Error::Train(e.to_string()))
}

/// The checkpoint's bytes (see [`save`]).
pub fn to_bytes(net: &FrustumPointNetNet, optim: Option<&AdamW>, state: &serde_json::Value) -> Result<Vec<u8>, Error> {
    let mut tensors = model_tensors(net)?;
    if let Some(o) = optim {
        for (key, m) in &o.state {
            for (prefix, t) in [(OPT_AVG, &m.exp_avg), (OPT_SQ, &m.exp_avg_sq)] {
                let v = t.clone().into_data().try_into_vec::<f32>().map_err(|e| Error::Train(format!("{key}: {e:?}")))?;
                tensors.push((format!("{prefix}{key}"), vec![v.len()], f32_bytes(&v)));
            }
        }
    }
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<Result<_, _>>()
        .map_err(|e| Error::Train(format!("checkpoint: {e}")))?;
    let mut meta = HashMap::new();
    meta.insert("hlcf.checkpoint".to_string(), FORMAT.to_string());
    meta.insert("hlcf.state".to_string(), state.to_string());
    if let Some(o) = optim {
        meta.insert("hlcf.optimizer_step".to_string(), o.step.to_string());
    }
    safetensors::serialize(views, Some(meta)).map_err(|e| Error::Train(format!("checkpoint: {e}")))
}

/// `bytes` (a safetensors file named `what`) without the optimiser state of a training
/// checkpoint: the weights alone, as inference loads them. Unchanged when there is none.
pub fn strip_optimizer(bytes: Vec<u8>, what: &str) -> Result<Vec<u8>, Error> {
    // a weights file's problem, whichever command reads it (fuse's --localizer too)
    let weights = |m: String| Error::Model(models::Error::Weights(m));
    let st = SafeTensors::deserialize(&bytes).map_err(|e| weights(format!("{what}: not a safetensors file: {e}")))?;
    let is_optim = |n: &str| n.starts_with(OPT_AVG) || n.starts_with(OPT_SQ);
    if !st.names().iter().any(|n| is_optim(n)) {
        return Ok(bytes);
    }
    let keep: Vec<(String, TensorView)> = st.tensors().into_iter().filter(|(n, _)| !is_optim(n)).collect();
    safetensors::serialize(keep, None).map_err(|e| weights(format!("{what}: {e}")))
}

/// What a checkpoint gave back.
pub struct Loaded {
    pub net: FrustumPointNetNet,
    /// With the moments, when the file holds them (never partially: all or an error).
    pub optim_step: Option<u64>,
    pub moments: BTreeMap<String, Moments>,
    pub state: serde_json::Value,
}

/// Read `path` into `net` (which fixes the layout), on `device`.
pub fn load(path: &Path, mut net: FrustumPointNetNet, device: &Device) -> Result<Loaded, Error> {
    let len = std::fs::metadata(path).map_err(|e| err(path, format!("cannot read: {e}")))?.len();
    if len > MAX_BYTES {
        return Err(err(path, format!("{len} bytes, more than a checkpoint's budget of {MAX_BYTES}")));
    }
    let bytes = std::fs::read(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(path, format!("not a safetensors file: {e}")))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| err(path, format!("not a safetensors file: {e}")))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    match meta.get("hlcf.checkpoint") {
        Some(f) if f == FORMAT => {}
        Some(f) => return Err(err(path, format!("checkpoint format {f:?}, this build reads {FORMAT:?}"))),
        None => return Err(err(path, "no hlcf.checkpoint metadata: not a training checkpoint of hlcf")),
    }
    let state: serde_json::Value = serde_json::from_str(meta.get("hlcf.state").map_or("null", |s| s.as_str()))
        .map_err(|e| err(path, format!("hlcf.state is not JSON: {e}")))?;

    // the weights: every non-optimizer tensor, through the same checked loader as inference
    let mut model: Vec<(String, TensorView)> = Vec::new();
    let mut optim: BTreeMap<String, (Option<Vec<f32>>, Option<Vec<f32>>)> = BTreeMap::new();
    for (name, view) in st.tensors() {
        let slot = if let Some(k) = name.strip_prefix(OPT_AVG) {
            Some((k.to_string(), 0))
        } else {
            name.strip_prefix(OPT_SQ).map(|k| (k.to_string(), 1))
        };
        match slot {
            None => model.push((name, view)),
            Some((key, which)) => {
                if view.dtype() != Dtype::F32 || view.shape().len() != 1 {
                    return Err(err(path, format!("{name}: {:?} {:?}, expected a flat f32 tensor", view.dtype(), view.shape())));
                }
                let v: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                let e = optim.entry(key).or_default();
                if which == 0 {
                    e.0 = Some(v);
                } else {
                    e.1 = Some(v);
                }
            }
        }
    }
    let model_bytes = safetensors::serialize(model, None).map_err(|e| err(path, e))?;
    load_safetensors_bytes(&mut net, model_bytes, &path.display().to_string()).map_err(|e| Error::Train(e.to_string()))?;

    let optim_step = match meta.get("hlcf.optimizer_step") {
        None => None,
        Some(s) => Some(s.parse::<u64>().map_err(|_| err(path, format!("hlcf.optimizer_step {s:?} is not a count")))?),
    };
    let mut moments = BTreeMap::new();
    if optim_step.is_some() || !optim.is_empty() {
        let mut sizes = Sizes(Vec::new(), BTreeMap::new());
        net.visit(&mut sizes);
        for key in optim.keys() {
            if !sizes.1.contains_key(key) {
                return Err(err(path, format!("optimizer state for {key}, which the network does not have")));
            }
        }
        for (key, n) in &sizes.1 {
            let Some((Some(avg), Some(sq))) = optim.remove(key) else {
                return Err(err(path, format!("no optimizer state (exp_avg and exp_avg_sq) for {key}")));
            };
            if avg.len() != *n || sq.len() != *n {
                return Err(err(path, format!("optimizer state for {key} has {} / {} values, the parameter {n}", avg.len(), sq.len())));
            }
            let t = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [*n]), device);
            moments.insert(key.clone(), Moments { exp_avg: t(avg), exp_avg_sq: t(sq) });
        }
        if optim_step.is_none() {
            return Err(err(path, "optimizer state without hlcf.optimizer_step"));
        }
    }
    Ok(Loaded { net, optim_step, moments, state })
}
