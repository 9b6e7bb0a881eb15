//! Weight loading from safetensors with mmdet3d's names.
//!
//! burn-store skips what it cannot place without complaint when partial loading is allowed,
//! and reports only missing Burn parameters otherwise. Here its full [`ApplyResult`] is checked:
//! any missing parameter, mis-shaped or mis-typed tensor, or unused tensor in the file
//! (BatchNorm's `num_batches_tracked` counters aside) is an error that names the keys.

use super::network::PointPillarsNet;
use crate::Error;
use burn::store::{ApplyError, ApplyResult, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use std::path::Path;

fn store_options(store: SafetensorsStore) -> SafetensorsStore {
    store
        .with_from_adapter(PyTorchToBurnAdapter)
        .skip_enum_variants(true)
        .allow_partial(true)
        .validate(false)
}

/// Load `path` into `net`, checking that every key is accounted for.
pub fn load_safetensors(net: &mut PointPillarsNet, path: &Path) -> Result<ApplyResult, Error> {
    if !path.is_file() {
        return Err(Error::Weights(format!("{}: no such file", path.display())));
    }
    let mut store = store_options(SafetensorsStore::from_file(path));
    let result = net
        .load_from(&mut store)
        .map_err(|e| Error::Weights(format!("{}: {e}", path.display())))?;
    check(&result, &path.display().to_string())?;
    Ok(result)
}

/// Load safetensors bytes into `net` (same checks as [`load_safetensors`]).
pub fn load_safetensors_bytes(net: &mut PointPillarsNet, bytes: Vec<u8>, what: &str) -> Result<ApplyResult, Error> {
    let mut store = store_options(SafetensorsStore::from_bytes(Some(bytes)));
    let result = net.load_from(&mut store).map_err(|e| Error::Weights(format!("{what}: {e}")))?;
    check(&result, what)?;
    Ok(result)
}

/// Burn paths back to mmdet3d names for messages (BatchNorm's gamma/beta are weight/bias).
pub fn torch_name(path: &str) -> String {
    if let Some(p) = path.strip_suffix(".gamma") {
        format!("{p}.weight")
    } else if let Some(p) = path.strip_suffix(".beta") {
        format!("{p}.bias")
    } else {
        path.to_string()
    }
}

/// Turn every gap in a load into an error naming the keys.
pub fn check(result: &ApplyResult, what: &str) -> Result<(), Error> {
    check_named(result, what, torch_name)
}

/// [`check`], with the model's own map from Burn paths back to the checkpoint's names.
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
