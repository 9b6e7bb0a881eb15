//! Loading a network's weights from safetensors with the checkpoint's own names (as
//! `weights_convert` writes them), for every model.
//!
//! burn-store skips what it cannot place without complaint when partial loading is allowed,
//! and reports only missing Burn parameters otherwise. Here its full [`ApplyResult`] is checked:
//! any missing parameter, mis-shaped or mis-typed tensor, or unused tensor in the file
//! (BatchNorm's `num_batches_tracked` counters aside) is an error that names the keys.

use crate::Error;
use burn::store::{ApplyError, ApplyResult, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use std::path::Path;

/// Where the weights come from.
pub enum Source<'a> {
    File(&'a Path),
    /// Bytes in memory, with the name errors give them.
    Bytes(Vec<u8>, &'a str),
}

impl Source<'_> {
    fn name(&self) -> String {
        match self {
            Source::File(p) => p.display().to_string(),
            Source::Bytes(_, what) => what.to_string(),
        }
    }
}

/// How a model's checkpoint keys differ from its Burn paths.
#[derive(Clone, Copy)]
pub struct Naming {
    /// A regex and its replacement applied to the file's keys before they are placed, if any.
    pub remap: Option<(&'static str, &'static str)>,
    /// A Burn path back to the checkpoint's key, for messages.
    pub checkpoint_name: fn(&str) -> String,
}

/// PyTorch's names as they are (BatchNorm's `weight` / `bias` are Burn's `gamma` / `beta`).
pub const TORCH: Naming = Naming { remap: None, checkpoint_name: torch_name };

/// Load `source` into `net`, checking that every key is accounted for.
pub fn load<M: ModuleSnapshot>(net: &mut M, source: Source<'_>, naming: Naming) -> Result<ApplyResult, Error> {
    let what = source.name();
    let store = match source {
        Source::File(path) => {
            if !path.is_file() {
                return Err(Error::Weights(format!("{what}: no such file")));
            }
            SafetensorsStore::from_file(path)
        }
        Source::Bytes(bytes, _) => SafetensorsStore::from_bytes(Some(bytes)),
    };
    let store = match naming.remap {
        Some((from, to)) => store.with_key_remapping(from, to),
        None => store,
    };
    let mut store = store.with_from_adapter(PyTorchToBurnAdapter).skip_enum_variants(true).allow_partial(true).validate(false);
    let result = net.load_from(&mut store).map_err(|e| Error::Weights(format!("{what}: {e}")))?;
    check_named(&result, &what, naming.checkpoint_name)?;
    Ok(result)
}

/// Burn paths back to PyTorch's names for messages (BatchNorm's gamma/beta are weight/bias).
pub fn torch_name(path: &str) -> String {
    if let Some(p) = path.strip_suffix(".gamma") {
        format!("{p}.weight")
    } else if let Some(p) = path.strip_suffix(".beta") {
        format!("{p}.bias")
    } else {
        path.to_string()
    }
}

/// Turn every gap in a load into an error naming the keys, by the model's own map from Burn paths
/// back to the checkpoint's names.
pub fn check_named(result: &ApplyResult, what: &str, torch_name: fn(&str) -> String) -> Result<(), Error> {
    let mut problems = Vec::new();
    if !result.missing.is_empty() {
        let keys: Vec<String> = result.missing.iter().map(|(p, _)| torch_name(p)).collect();
        problems.push(format!("{} missing: {}", keys.len(), keys.join(", ")));
    }
    for e in &result.errors {
        problems.push(match e {
            ApplyError::ShapeMismatch { path, expected, found } => {
                format!("{} has shape {:?}, the model needs {:?}", torch_name(path), found.as_slice(), expected.as_slice())
            }
            ApplyError::DTypeMismatch { path, expected, found } => {
                format!("{} has dtype {found:?}, the model needs {expected:?}", torch_name(path))
            }
            ApplyError::AdapterError { path, message } | ApplyError::LoadError { path, message } => {
                format!("{}: {message}", torch_name(path))
            }
        });
    }
    let unused: Vec<String> =
        result.unused.iter().filter(|k| !k.ends_with(".num_batches_tracked")).map(|k| torch_name(k)).collect();
    if !unused.is_empty() {
        problems.push(format!(
            "{} tensors in the file have no place in the model (wrong config?): {}",
            unused.len(),
            unused.join(", ")
        ));
    }
    if result.applied.is_empty() && problems.is_empty() {
        problems.push("no tensor was loaded".into());
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(Error::Weights(format!("{what}: {}", problems.join("; "))))
    }
}
