//! Weight files and model configs: a checkpoint (`.pth`, converted in memory under
//! `weights_convert`'s budgets and key checks) or safetensors, the key list it must match, seeded
//! random weights for timing, and the model config of a `--model-config` file.

use anyhow::{bail, Result};
use geometry::Class;
use models::faster_rcnn::FasterRcnnConfig;
use std::path::Path;

/// PointPillars weights as safetensors bytes: a file weights_convert wrote, or an mmdet3d `.pth`
/// checkpoint converted in memory with the same allow-list reader, budgets and key/shape checks.
pub fn pointpillars_weights(path: &Path, keys: Option<&Path>) -> Result<Vec<u8>> {
    weights_bytes(path, weights_convert::Model::PointPillarsKitti3Class, keys)
}

/// A model's weights as safetensors bytes (see [`pointpillars_weights`]).
pub fn weights_bytes(path: &Path, model: weights_convert::Model, keys: Option<&Path>) -> Result<Vec<u8>> {
    let is_pth = path.extension().is_some_and(|e| e == "pth" || e == "pt");
    if !is_pth {
        return std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: cannot read weights: {e}", path.display()));
    }
    let (bytes, _) = weights_convert::convert_to_bytes(path, &contract(model, keys)?).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(bytes)
}

/// `model`'s key list: the built-in one, or the file `keys` (a shape-reduced variant).
pub fn contract(model: weights_convert::Model, keys: Option<&Path>) -> Result<weights_convert::Contract> {
    match keys {
        Some(k) => model.contract_from_file(k).map_err(|e| anyhow::anyhow!("{e}")),
        None => Ok(model.contract()),
    }
}

/// Seeded random weights in `model`'s key list (or `keys`), as the safetensors bytes a converted
/// checkpoint gives (`weights_convert::random_weights`).
pub fn random_weights(model: weights_convert::Model, keys: Option<&Path>, seed: u64) -> Result<Vec<u8>> {
    Ok(weights_convert::random_weights(&contract(model, keys)?, seed))
}

/// The PointPillars config of a `--model-config` file, or mmdet3d's stock KITTI 3-class model.
pub fn pointpillars_config(file: Option<&Path>) -> Result<models::PointPillarsConfig> {
    Ok(match file {
        Some(p) => models::PointPillarsConfig::from_json_file(p)?,
        None => models::PointPillarsConfig::kitti_3class(),
    })
}

/// The Faster R-CNN config of a `--model-config` file, or the release's R101-FPN.
pub fn faster_rcnn_config(file: Option<&Path>) -> Result<models::faster_rcnn::FasterRcnnConfig> {
    Ok(match file {
        Some(p) => models::faster_rcnn::FasterRcnnConfig::from_json_file(p)?,
        None => models::faster_rcnn::FasterRcnnConfig::release(),
    })
}


/// Our class of each of the model's labels.
pub fn classes_of(config: &FasterRcnnConfig) -> Result<Vec<Class>> {
    config
        .classes
        .iter()
        .map(|n| Class::from_name(n).ok_or_else(|| anyhow::anyhow!("model config: class {n:?} is not Car, Pedestrian or Cyclist")))
        .collect()
}

/// The key list a .pth is checked against: the release's 4-anchor model, or mmdet's stock
/// 3-anchor one when the model config has three anchors per location.
pub fn contract_of(config: &FasterRcnnConfig) -> weights_convert::Model {
    if config.num_anchors() == 3 {
        weights_convert::Model::FasterRcnnR101FpnKitti3ClassStock
    } else {
        weights_convert::Model::FasterRcnnR101FpnKitti3Class
    }
}

/// Where the networks' weights come from: files, or seeded random values in each model's keys
/// and shapes (`hlcf bench --random-weights`: timing without checkpoints).
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum WeightSource<'a> {
    Files,
    /// The seed and the localizer's layout (`None`: the geometric baseline).
    Random(u64, Option<&'a str>),
}

/// A network's weights as safetensors bytes and a name for messages: the file given (checked
/// against `model`'s key list, or `keys`), or random ones in that key list. `flag` names the
/// file's option in errors.
pub fn net_weights(source: WeightSource<'_>, file: Option<&Path>, flag: &str, model: weights_convert::Model, keys: Option<&Path>) -> Result<(Vec<u8>, String)> {
    match (source, file) {
        (WeightSource::Files, Some(p)) => Ok((weights_bytes(p, model, keys)?, p.display().to_string())),
        (WeightSource::Files, None) => bail!("{flag} is required"),
        (WeightSource::Random(..), Some(p)) => bail!("--random-weights replaces {flag} ({} given)", p.display()),
        (WeightSource::Random(seed, _), None) => {
            Ok((random_weights(model, keys, seed)?, format!("random weights (seed {seed}) of {}", model.cli_name())))
        }
    }
}
