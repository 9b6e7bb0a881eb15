//! Contracts: the exact list of state_dict keys and shapes a model's checkpoint must have.
//!
//! Format (one tensor a line, the format of `../shared/reference/*_keys.tsv`):
//! `key<TAB>[d0, d1, ...]`, `[]` for a scalar; blank lines and `#` comments are ignored.

use std::path::Path;

use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ContractEntry {
    pub key: String,
    pub shape: Vec<usize>,
}

/// Expected keys and shapes of one model's checkpoint.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Contract {
    /// Short name, written into the safetensors metadata (`model`).
    pub name: String,
    /// What the model is, for messages ("mmdet3d PointPillars ...").
    pub description: String,
    pub entries: Vec<ContractEntry>,
}

impl Contract {
    /// Parses a TSV contract.
    pub fn parse(name: &str, description: &str, text: &str) -> Result<Self> {
        let err = |line: usize, msg: String| Error::Contract {
            name: name.to_string(),
            line,
            msg,
        };
        let mut entries: Vec<ContractEntry> = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim_end_matches('\r');
            if line.trim().is_empty() || line.trim_start().starts_with('#') {
                continue;
            }
            let (key, shape) = line
                .split_once('\t')
                .ok_or_else(|| err(i + 1, format!("expected `key<TAB>[dims]`, got {line:?}")))?;
            let key = key.trim();
            let shape = shape.trim();
            let inner = shape
                .strip_prefix('[')
                .and_then(|s| s.strip_suffix(']'))
                .ok_or_else(|| err(i + 1, format!("shape {shape:?} is not `[d0, d1, ...]`")))?;
            let dims = if inner.trim().is_empty() {
                Vec::new()
            } else {
                inner
                    .split(',')
                    .map(|d| d.trim().parse::<usize>())
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|_| {
                        err(
                            i + 1,
                            format!("shape {shape:?} has a non-integer dimension"),
                        )
                    })?
            };
            if key.is_empty() {
                return Err(err(i + 1, "empty key".into()));
            }
            if !seen.insert(key.to_string()) {
                return Err(err(i + 1, format!("key `{key}` listed twice")));
            }
            entries.push(ContractEntry {
                key: key.to_string(),
                shape: dims,
            });
        }
        if entries.is_empty() {
            return Err(err(0, "no keys".into()));
        }
        Ok(Contract {
            name: name.to_string(),
            description: description.to_string(),
            entries,
        })
    }

    /// Reads a TSV contract file; `name`/`description` say which model it is for.
    pub fn from_file(path: impl AsRef<Path>, name: &str, description: &str) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(name, description, &text)
    }

    pub fn get(&self, key: &str) -> Option<&ContractEntry> {
        self.entries.iter().find(|e| e.key == key)
    }

    /// Number of tensors.
    pub fn num_tensors(&self) -> usize {
        self.entries.len()
    }

    /// Number of trainable parameters: all values except BatchNorm running statistics and
    /// `num_batches_tracked` (4,834,888 for the KITTI 3-class PointPillars).
    pub fn num_parameters(&self) -> u64 {
        self.entries
            .iter()
            .filter(|e| !is_buffer(&e.key))
            .map(|e| e.shape.iter().product::<usize>() as u64)
            .sum()
    }
}

/// BatchNorm buffers (not trainable parameters).
pub(crate) fn is_buffer(key: &str) -> bool {
    key.ends_with(".running_mean")
        || key.ends_with(".running_var")
        || key.ends_with(".num_batches_tracked")
}

/// The models hlcf converts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    /// mmdet3d `hv_pointpillars_secfpn_6x8_160e_kitti-3d-3class`.
    PointPillarsKitti3Class,
    /// mmdet Faster R-CNN R101-FPN with 3 classes (Car, Pedestrian, Cyclist).
    FasterRcnnR101Fpn3Class,
}

const POINTPILLARS_TSV: &str =
    include_str!("../contracts/mmdet3d_pointpillars_kitti3class_keys.tsv");
const FASTER_RCNN_TSV: &str =
    include_str!("../contracts/mmdet_faster_rcnn_r101_fpn_3class_keys.tsv");

impl Model {
    pub const ALL: [Model; 2] = [
        Model::PointPillarsKitti3Class,
        Model::FasterRcnnR101Fpn3Class,
    ];

    /// The `--model` name.
    pub fn cli_name(self) -> &'static str {
        match self {
            Model::PointPillarsKitti3Class => "pointpillars-kitti-3class",
            Model::FasterRcnnR101Fpn3Class => "faster-rcnn-r101-fpn-3class",
        }
    }

    pub fn from_cli_name(name: &str) -> Option<Model> {
        Model::ALL.into_iter().find(|m| m.cli_name() == name)
    }

    pub fn description(self) -> &'static str {
        match self {
            Model::PointPillarsKitti3Class => {
                "mmdet3d PointPillars (hv_pointpillars_secfpn_6x8_160e_kitti-3d-3class)"
            }
            Model::FasterRcnnR101Fpn3Class => "mmdet Faster R-CNN R101-FPN (3 classes)",
        }
    }

    /// The built-in contract (embedded key list).
    pub fn contract(self) -> Contract {
        let tsv = match self {
            Model::PointPillarsKitti3Class => POINTPILLARS_TSV,
            Model::FasterRcnnR101Fpn3Class => FASTER_RCNN_TSV,
        };
        Contract::parse(self.cli_name(), self.description(), tsv).expect("embedded contract parses")
    }

    /// The same model with shapes from a file (e.g. a tiny-channel test variant).
    pub fn contract_from_file(self, path: impl AsRef<Path>) -> Result<Contract> {
        Contract::from_file(path, self.cli_name(), self.description())
    }
}
