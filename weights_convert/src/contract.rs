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
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Model {
    /// mmdet3d `hv_pointpillars_secfpn_6x8_160e_kitti-3d-3class`.
    PointPillarsKitti3Class,
    /// The HybridLateCascadeFusion release's Faster R-CNN R101-FPN (mmdet, Car / Pedestrian /
    /// Cyclist): FOUR anchors per location (ratios 0.5, 1, 2, 3), so `rpn_head.rpn_cls` has 4
    /// outputs and `rpn_head.rpn_reg` 16.
    FasterRcnnR101FpnKitti3Class,
    /// mmdet's stock Faster R-CNN R101-FPN with 3 classes: three anchors per location (ratios
    /// 0.5, 1, 2), `rpn_cls` 3 outputs and `rpn_reg` 12. Otherwise the same keys and shapes as
    /// [`Model::FasterRcnnR101FpnKitti3Class`].
    FasterRcnnR101FpnKitti3ClassStock,
    /// The HybridLateCascadeFusion release's frustum localizer: a PointNet++ (v2-style) Frustum
    /// PointNet (segmentation, T-Net, box estimation).
    FrustumPointNetRelease,
}

const POINTPILLARS_TSV: &str =
    include_str!("../contracts/mmdet3d_pointpillars_kitti3class_keys.tsv");
const FASTER_RCNN_RELEASE_TSV: &str =
    include_str!("../contracts/mmdet_faster_rcnn_r101_fpn_3class_release_keys.tsv");
const FASTER_RCNN_STOCK_TSV: &str =
    include_str!("../contracts/mmdet_faster_rcnn_r101_fpn_3class_keys.tsv");
const FRUSTUM_POINTNET_RELEASE_TSV: &str =
    include_str!("../contracts/release_frustum_pointnet_keys.tsv");

impl Model {
    /// Every model, in the order `--help` lists them.
    pub const ALL: [Model; 4] = [
        Model::PointPillarsKitti3Class,
        Model::FasterRcnnR101FpnKitti3Class,
        Model::FasterRcnnR101FpnKitti3ClassStock,
        Model::FrustumPointNetRelease,
    ];

    /// The stock 3-anchor Faster R-CNN under its former name.
    #[allow(non_upper_case_globals)]
    #[deprecated(
        note = "renamed `Model::FasterRcnnR101FpnKitti3ClassStock` (mmdet's stock \
                         3-anchor variant); the release's 4-anchor one is \
                         `Model::FasterRcnnR101FpnKitti3Class`"
    )]
    pub const FasterRcnnR101Fpn3Class: Model = Model::FasterRcnnR101FpnKitti3ClassStock;

    /// The `--model` name (also the `model` entry of the safetensors metadata).
    pub fn cli_name(self) -> &'static str {
        match self {
            Model::PointPillarsKitti3Class => "pointpillars-kitti-3class",
            Model::FasterRcnnR101FpnKitti3Class => "faster-rcnn-r101-fpn-kitti3class",
            Model::FasterRcnnR101FpnKitti3ClassStock => "faster-rcnn-r101-fpn-kitti3class-stock",
            Model::FrustumPointNetRelease => "frustum-pointnet-release",
        }
    }

    /// Former `--model` names still accepted for this model.
    pub fn aliases(self) -> &'static [&'static str] {
        match self {
            // the name of the stock variant before the release's variant was added
            Model::FasterRcnnR101FpnKitti3ClassStock => &["faster-rcnn-r101-fpn-3class"],
            _ => &[],
        }
    }

    /// The model of a `--model` name or alias.
    pub fn from_cli_name(name: &str) -> Option<Model> {
        Model::ALL
            .into_iter()
            .find(|m| m.cli_name() == name || m.aliases().contains(&name))
    }

    pub fn description(self) -> &'static str {
        match self {
            Model::PointPillarsKitti3Class => {
                "mmdet3d PointPillars (hv_pointpillars_secfpn_6x8_160e_kitti-3d-3class)"
            }
            Model::FasterRcnnR101FpnKitti3Class => {
                "Faster R-CNN R101-FPN of the HybridLateCascadeFusion release (mmdet, KITTI 3 \
                 classes, 4 anchors per location: ratios 0.5, 1, 2, 3)"
            }
            Model::FasterRcnnR101FpnKitti3ClassStock => {
                "mmdet Faster R-CNN R101-FPN, stock 3 anchors per location (ratios 0.5, 1, 2; \
                 KITTI 3 classes)"
            }
            Model::FrustumPointNetRelease => {
                "Frustum PointNet localizer of the HybridLateCascadeFusion release (PointNet++ \
                 v2-style: segmentation, T-Net, box estimation)"
            }
        }
    }

    fn tsv(self) -> &'static str {
        match self {
            Model::PointPillarsKitti3Class => POINTPILLARS_TSV,
            Model::FasterRcnnR101FpnKitti3Class => FASTER_RCNN_RELEASE_TSV,
            Model::FasterRcnnR101FpnKitti3ClassStock => FASTER_RCNN_STOCK_TSV,
            Model::FrustumPointNetRelease => FRUSTUM_POINTNET_RELEASE_TSV,
        }
    }

    /// The built-in contract (embedded key list).
    pub fn contract(self) -> Contract {
        builtin_contracts()[self.index()].clone()
    }

    fn index(self) -> usize {
        Model::ALL
            .iter()
            .position(|m| *m == self)
            .expect("every model is in Model::ALL")
    }

    /// The same model with shapes from a file (e.g. a tiny-channel test variant).
    pub fn contract_from_file(self, path: impl AsRef<Path>) -> Result<Contract> {
        Contract::from_file(path, self.cli_name(), self.description())
    }
}

/// The built-in contracts, in [`Model::ALL`]'s order, parsed once.
pub fn builtin_contracts() -> &'static [Contract] {
    static PARSED: std::sync::OnceLock<Vec<Contract>> = std::sync::OnceLock::new();
    PARSED.get_or_init(|| {
        Model::ALL
            .iter()
            .map(|m| {
                Contract::parse(m.cli_name(), m.description(), m.tsv())
                    .expect("embedded contract parses")
            })
            .collect()
    })
}
