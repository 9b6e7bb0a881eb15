//! PyTorch checkpoints (`.pth`) of the networks hlcf runs -> checked safetensors.
//!
//! - [`read_checkpoint`] reads a `torch.save` file (the zip format of torch >= 1.6, and the legacy
//!   non-zip format that mmdet's `publish_model.py` writes with `_use_new_zipfile_serialization=False`)
//!   with an allow-list pickle decoder ([`pickle`]) that never executes pickled code and refuses
//!   every unknown global by name. It unwraps mmdet/mmdet3d's `{"meta", "state_dict", ...}` (or takes
//!   a bare state_dict) and materialises every tensor (storage offsets, strides, f16/bf16/f64 -> f32).
//! - [`Contract`] is the list of expected keys and shapes (built-in for the two models, or a TSV
//!   file); [`check`] compares a checkpoint with it and lists *all* missing, unexpected and
//!   mis-shaped keys, and names the model the checkpoint looks like when it is the wrong one.
//! - [`convert`] writes the checked tensors as safetensors (atomically) with provenance metadata.
//!
//! Names and layouts stay PyTorch's (our Burn module paths mirror mmdet3d's state_dict keys; the
//! models crate loads with burn-store's `PyTorchToBurnAdapter`); the only renaming is [`KEY_RULES`].

pub mod contract;
mod convert;
pub mod pickle;
mod reader;

pub use contract::{Contract, ContractEntry, Model};
pub use convert::{check, convert, convert_with, MappedTensor, MismatchReport, Summary, KEY_RULES};
pub use pickle::TorchDtype;
pub use reader::{
    read_checkpoint, read_checkpoint_with, Checkpoint, MetaValue, ReadOptions, SourceFormat,
    Tensor, TensorData,
};

use std::path::PathBuf;

/// Everything that can go wrong; each variant names the file (and entry / key) concerned.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not a readable zip archive ({msg}); is the file truncated or corrupt?", path.display())]
    Zip { path: PathBuf, msg: String },
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    #[error("{}: {entry}: {err}", path.display())]
    Pickle {
        path: PathBuf,
        entry: String,
        err: pickle::PickleError,
    },
    #[error("{}: tensor `{key}`: its storage `{entry}` is missing from the archive", path.display())]
    MissingStorage {
        path: PathBuf,
        entry: String,
        key: String,
    },
    #[error(
        "{}: tensor `{key}` (shape {shape:?}, {}): storage `{entry}` holds {have} bytes, \
         the tensor needs {need}",
        path.display(),
        dtype.torch_name()
    )]
    StorageTooShort {
        path: PathBuf,
        entry: String,
        key: String,
        shape: Vec<usize>,
        dtype: pickle::TorchDtype,
        need: u64,
        have: u64,
    },
    #[error("contract {name}: line {line}: {msg}")]
    Contract {
        name: String,
        line: usize,
        msg: String,
    },
    #[error("{0}")]
    Mismatch(Box<MismatchReport>),
    #[error("{}: cannot write output: {msg}", path.display())]
    Output { path: PathBuf, msg: String },
}

impl Error {
    /// The refused global (`module.name`), if this is a refusal.
    pub fn forbidden_global(&self) -> Option<&str> {
        match self {
            Error::Pickle {
                err: pickle::PickleError::Forbidden { global, .. },
                ..
            } => Some(global),
            _ => None,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
