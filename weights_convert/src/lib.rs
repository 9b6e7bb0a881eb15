//! PyTorch checkpoints (`.pth`) of the networks hlcf runs -> checked safetensors.
//!
//! - [`read_checkpoint`] reads a `torch.save` file (the zip format of torch >= 1.6, and the legacy
//!   non-zip format that mmdet's `publish_model.py` writes with `_use_new_zipfile_serialization=False`)
//!   with an allow-list pickle decoder ([`pickle`]) that never executes pickled code and refuses
//!   every unknown global by name. It unwraps mmdet/mmdet3d's `{"meta", "state_dict", ...}` (or takes
//!   a bare state_dict) and materialises every tensor (storage offsets, strides, f16/bf16/f64 -> f32).
//! - [`Contract`] is the list of expected keys and shapes (built-in for each [`Model`], or a TSV
//!   file); [`check`] compares a checkpoint with it and lists *all* missing, unexpected and
//!   mis-shaped keys, and names the model the checkpoint looks like when it is the wrong one: by
//!   its keys (another network), or by its shapes where two variants share every key (the
//!   release's 4-anchor Faster R-CNN and mmdet's stock 3-anchor one).
//! - [`convert`] writes the checked tensors as safetensors (atomically, through a temporary file
//!   created exclusively under a random name beside the output) with provenance metadata;
//!   [`convert_to_bytes`] makes the same safetensors bytes in memory, with the same checks, for
//!   callers that load the weights directly (`hlcf lidar` on a `.pth`): no file is written.
//! - [`random_weights`] makes seeded random weights in a contract's keys and shapes (the same
//!   safetensors layout), to time a full-size network without a checkpoint.
//! - Non-finite (NaN / inf) weights are refused by [`check`], naming each tensor: they would
//!   silently poison every output.
//!
//! # Hostile files
//! Checkpoints come from the internet. Reading runs under explicit budgets ([`ReadLimits`], with
//! the pickle decoder's [`pickle::Limits`]): nesting depth 256, 10M opcodes, 100k containers,
//! 500k stored values and 32 MiB of decoded strings per pickle; one zip entry at most 2 GiB
//! inflated and never more than its header declares; all materialised bytes (inflated entries and
//! tensor values) at most 10x the file's size or 64 MiB, whichever is larger. Over a budget is
//! [`Error::Budget`] (or [`pickle::PickleError::Budget`]), naming it. No decoded structure is
//! walked recursively (formatting, dropping, comparing keys), dicts are hashed, and zips whose
//! entries overlap or repeat a name are refused. `tests/hostile.rs` runs the converter binary on
//! crafted files (a self-containing list, a million nested tuples, zip bombs, broadcast views, ...)
//! and checks each ends in an error within 2 s of CPU and 256 MB; `tests/fuzz.rs` mutates valid
//! files (`HLCF_FUZZ_CASES` for a long campaign).
//!
//! Names and layouts stay PyTorch's (our Burn module paths mirror mmdet3d's state_dict keys; the
//! models crate loads with burn-store's `PyTorchToBurnAdapter`); the only renaming is [`KEY_RULES`].

pub mod contract;
mod convert;
pub mod pickle;
mod random;
mod reader;

pub use contract::{builtin_contracts, Contract, ContractEntry, Model};
pub use convert::{
    check, check_among, convert, convert_to_bytes, convert_to_bytes_with, convert_with,
    MappedTensor, MismatchReport, NonFinite, Summary, KEY_RULES,
};
pub use pickle::TorchDtype;
pub use random::random_weights;
pub use reader::{
    read_checkpoint, read_checkpoint_bytes, read_checkpoint_with, Checkpoint, MetaValue,
    ReadLimits, ReadOptions, SourceFormat, Tensor, TensorData,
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
    /// Over one of the [`ReadLimits`]; `budget` names it and its value.
    #[error("{}: {what}: over the {budget}; refusing the file", path.display())]
    Budget {
        path: PathBuf,
        what: String,
        budget: String,
    },
    #[error("{0}")]
    Mismatch(Box<MismatchReport>),
    #[error("{0}")]
    NonFinite(Box<NonFinite>),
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
