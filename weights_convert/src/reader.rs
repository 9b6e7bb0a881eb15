//! Reading `torch.save` files.
//!
//! Zip format (torch >= 1.6, the default): an uncompressed zip whose entries all sit under one
//! folder `<prefix>/` (the file's stem in torch < 2.1, `archive` since): `data.pkl` (the pickle),
//! `data/<key>` (one raw little-endian storage per key), `version` ("3"), and in newer torch
//! `byteorder` ("little"), `.format_version`, `.storage_alignment`, `.data/serialization_id`.
//! Tensors in the pickle are `torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
//! requires_grad, backward_hooks[, metadata])` where `storage` is a persistent id
//! `('storage', torch.FloatStorage, '<key>', 'cpu', numel)`.
//!
//! Legacy format (torch < 1.6, or `_use_new_zipfile_serialization=False`, as mmdet's
//! `publish_model.py` writes): pickles back to back -- the magic number 0x1950a86a20f9469cfc6c,
//! the protocol version 1001, `sys_info` (`little_endian`, type sizes), the object (persistent ids
//! `('storage', type, root_key, location, numel, view_metadata)`), the sorted list of storage keys
//! -- then, for each key in that order, an 8-byte little-endian element count and the raw data.
//!
//! Both readers work under [`ReadLimits`]: the pickle decoder's budgets, the inflated size of
//! each zip entry (never more than its header declares; no buffer is sized from a header), and
//! the total bytes materialised (inflated entries plus tensor values), a multiple of the file's
//! size. A zip whose entries overlap or repeat a name is refused.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use sha2::{Digest, Sha256};

use crate::pickle::{self, describe, StorageRef, TensorRef, TorchDtype, Value};
use crate::{Error, Result};

/// Budgets of one read; over one is an error naming it (see [`Error::Budget`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReadLimits {
    /// The pickle decoder's budgets (each pickle of the file is decoded under them).
    pub pickle: pickle::Limits,
    /// Inflated size of any one zip entry (default 2 GiB; the largest tensor of the models
    /// converted is 51 MB).
    pub max_entry_bytes: u64,
    /// Total bytes materialised (zip entries inflated, then tensor values as f32 / i64) may be
    /// this many times the file's size (default 10: a stored file's entries take 1x, its tensors
    /// up to 8x when uint8 / bool are widened to int64)...
    pub materialise_factor: u64,
    /// ... or this many bytes, whichever is larger (default 64 MiB), so that small files may
    /// still broadcast a value (stride 0) to a modest tensor.
    pub materialise_floor: u64,
}

impl Default for ReadLimits {
    fn default() -> Self {
        ReadLimits {
            pickle: pickle::Limits::default(),
            max_entry_bytes: 2 << 30,
            materialise_factor: 10,
            materialise_floor: 64 << 20,
        }
    }
}

/// Options for [`read_checkpoint_with`].
#[derive(Clone, Debug, Default)]
pub struct ReadOptions {
    /// More globals (`module.name`) to accept as inert meta placeholders (never called, never
    /// tensors), for checkpoints whose `meta` holds classes not in [`pickle::INERT_GLOBALS`].
    pub extra_inert_globals: Vec<String>,
    pub limits: ReadLimits,
}

/// How the source file was stored.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SourceFormat {
    /// `torch.save` zip format; `prefix` is the archive's folder, `version` its `version` entry.
    TorchZip {
        prefix: String,
        version: Option<String>,
    },
    /// The legacy (pre-1.6) sequential format.
    TorchLegacy,
}

impl std::fmt::Display for SourceFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceFormat::TorchZip { prefix, version } => write!(
                f,
                "pytorch zip ({prefix}/data.pkl, version {})",
                version.as_deref().unwrap_or("?")
            ),
            SourceFormat::TorchLegacy => write!(f, "pytorch legacy (pre-1.6 sequential pickle)"),
        }
    }
}

/// Tensor values, widened: every floating type becomes f32, every integer type i64.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// One state_dict tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// The key as in the checkpoint.
    pub name: String,
    pub shape: Vec<usize>,
    /// The dtype the checkpoint stored (before widening).
    pub dtype: TorchDtype,
    pub data: TensorData,
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// The values, if floating point (f32, or widened from f16/bf16/f64).
    pub fn f32_data(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            TensorData::I64(_) => None,
        }
    }
}

/// A decoded meta value (mmdet's `meta`: config text, versions, CLASSES, epoch, ...).
#[derive(Clone, Debug, PartialEq)]
pub enum MetaValue {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<MetaValue>),
    Dict(Vec<(MetaValue, MetaValue)>),
    /// A tensor inside meta: described, not loaded.
    Tensor {
        dtype: TorchDtype,
        shape: Vec<usize>,
    },
    /// Something kept opaque (an inert class instance, a big integer, a dtype, ...), by name.
    Opaque(String),
}

impl MetaValue {
    /// `meta[key]` for dicts with string keys.
    pub fn get(&self, key: &str) -> Option<&MetaValue> {
        match self {
            MetaValue::Dict(items) => items
                .iter()
                .find(|(k, _)| matches!(k, MetaValue::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }
}

/// A read checkpoint.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub path: PathBuf,
    /// sha256 of the file, lowercase hex.
    pub sha256: String,
    pub format: SourceFormat,
    /// Whether the tensors came from a `state_dict` entry of a wrapping dict.
    pub wrapped: bool,
    /// The top-level keys of a wrapping dict (e.g. `meta`, `state_dict`, `optimizer`).
    pub top_level_keys: Vec<String>,
    /// The state_dict, in its order.
    pub tensors: Vec<Tensor>,
    /// The wrapping dict's `meta`, decoded as far as it is plain data.
    pub meta: Option<MetaValue>,
    /// Conversions done while reading (e.g. "12 float16 tensors widened to float32").
    pub notes: Vec<String>,
}

impl Checkpoint {
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.iter().find(|t| t.name == name)
    }
}

/// Reads a checkpoint with the default allow-list.
pub fn read_checkpoint(path: impl AsRef<Path>) -> Result<Checkpoint> {
    read_checkpoint_with(path, &ReadOptions::default())
}

/// Reads a checkpoint.
pub fn read_checkpoint_with(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<Checkpoint> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_checkpoint_bytes(path, &bytes, opts)
}

/// Reads a checkpoint held in memory; `path` names it in messages and in [`Checkpoint::path`].
pub fn read_checkpoint_bytes(path: &Path, bytes: &[u8], opts: &ReadOptions) -> Result<Checkpoint> {
    let sha256 = hex(&Sha256::digest(bytes));
    let fmt_err = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let mut spend = Spend::new(path, bytes.len(), &opts.limits);
    if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06") {
        read_zip(path, bytes, sha256, opts, &mut spend)
    } else if bytes.first() == Some(&0x80) {
        read_legacy(path, bytes, sha256, opts, &mut spend)
    } else if bytes.is_empty() {
        Err(fmt_err("empty file, not a PyTorch checkpoint".into()))
    } else {
        Err(fmt_err(
            "not a PyTorch checkpoint: neither a zip archive (torch >= 1.6) nor a pickle (legacy format)"
                .into(),
        ))
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The materialised-bytes budget of one read.
struct Spend {
    path: PathBuf,
    used: u64,
    limit: u64,
    why: String,
}

impl Spend {
    fn new(path: &Path, file_len: usize, l: &ReadLimits) -> Self {
        let limit = (file_len as u64)
            .saturating_mul(l.materialise_factor)
            .max(l.materialise_floor);
        Spend {
            path: path.to_path_buf(),
            used: 0,
            limit,
            why: format!(
                "materialised-bytes budget of {limit} bytes ({}x the file's {file_len} bytes, at \
                 least {})",
                l.materialise_factor, l.materialise_floor
            ),
        }
    }
    fn remaining(&self) -> u64 {
        self.limit - self.used
    }
    fn over(&self, what: String) -> Error {
        Error::Budget {
            path: self.path.clone(),
            what,
            budget: format!("{} ({} already used)", self.why, self.used),
        }
    }
    fn charge(&mut self, n: u64, what: impl FnOnce() -> String) -> Result<()> {
        if n > self.remaining() {
            return Err(self.over(what()));
        }
        self.used += n;
        Ok(())
    }
}

/// One zip entry's place in the file.
struct ZipEntry {
    name: String,
    /// Local header start .. end of its compressed data.
    span: (u64, u64),
}

fn read_zip(
    path: &Path,
    bytes: &[u8],
    sha256: String,
    opts: &ReadOptions,
    spend: &mut Spend,
) -> Result<Checkpoint> {
    let zip_err = |msg: String| Error::Zip {
        path: path.to_path_buf(),
        msg,
    };
    let fmt_err = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let mut archive =
        zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(|e| zip_err(e.to_string()))?;
    // The entry table: every name once, every entry inside the file, no two overlapping (one
    // stretch of data read under many names is how zip bombs multiply; torch never does it).
    let mut entries: Vec<ZipEntry> = Vec::with_capacity(archive.len());
    let mut by_name: HashMap<String, usize> = HashMap::with_capacity(archive.len());
    for i in 0..archive.len() {
        let f = archive
            .by_index_raw(i)
            .map_err(|e| zip_err(format!("entry #{i}: {e}")))?;
        let name = f.name().to_string();
        let span = (
            f.header_start(),
            f.data_start().saturating_add(f.compressed_size()),
        );
        if span.1 > bytes.len() as u64 {
            return Err(zip_err(format!(
                "entry `{name}` runs past the end of the file (its data ends at byte {}, the file \
                 has {})",
                span.1,
                bytes.len()
            )));
        }
        if by_name.insert(name.clone(), i).is_some() {
            return Err(fmt_err(format!(
                "zip entry `{name}` appears twice: not a torch.save archive"
            )));
        }
        entries.push(ZipEntry { name, span });
    }
    let mut order: Vec<usize> = (0..entries.len()).collect();
    order.sort_by_key(|&i| entries[i].span);
    for w in order.windows(2) {
        let (a, b) = (&entries[w[0]], &entries[w[1]]);
        if b.span.0 < a.span.1 {
            return Err(fmt_err(format!(
                "zip entries `{}` (bytes {}..{}) and `{}` (bytes {}..{}) overlap: not a \
                 torch.save archive",
                a.name, a.span.0, a.span.1, b.name, b.span.0, b.span.1
            )));
        }
    }

    let pkls: Vec<&String> = entries
        .iter()
        .map(|e| &e.name)
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let names: Vec<&String> = entries.iter().map(|e| &e.name).collect();
    let pkl_name = match pkls.as_slice() {
        [one] => (*one).clone(),
        [] => {
            return Err(fmt_err(format!(
                "zip archive without `<folder>/data.pkl`: not a torch.save file (entries: {})",
                preview(&names, 8)
            )))
        }
        many => {
            return Err(fmt_err(format!(
                "zip archive with several pickles: {}",
                preview(many, 8)
            )))
        }
    };
    let prefix = pkl_name.trim_end_matches("/data.pkl").to_string();
    let limits = &opts.limits;
    // An entry's bytes: at most what its header declares, the entry budget and what is left of
    // the materialised budget; buffers grow as data arrives, never sized from a header.
    let mut read_entry = |name: &str, spend: &mut Spend| -> Result<Option<Vec<u8>>> {
        let Some(&i) = by_name.get(name) else {
            return Ok(None);
        };
        let mut f = archive
            .by_index(i)
            .map_err(|e| zip_err(format!("entry `{name}`: {e}")))?;
        let declared = f.size();
        if declared > limits.max_entry_bytes {
            return Err(Error::Budget {
                path: path.to_path_buf(),
                what: format!("zip entry `{name}` declares {declared} bytes"),
                budget: format!(
                    "zip-entry budget of {} bytes (inflated size of one entry)",
                    limits.max_entry_bytes
                ),
            });
        }
        spend.charge(declared, || {
            format!("zip entry `{name}` declares {declared} bytes")
        })?;
        let mut buf = Vec::new();
        (&mut f)
            .take(declared + 1)
            .read_to_end(&mut buf)
            .map_err(|e| zip_err(format!("entry `{name}`: {e}")))?;
        if buf.len() as u64 != declared {
            return Err(zip_err(format!(
                "entry `{name}` inflates to {} {} bytes, its header declares {declared}",
                if buf.len() as u64 > declared {
                    "more than"
                } else {
                    "only"
                },
                buf.len().min(declared as usize)
            )));
        }
        Ok(Some(buf))
    };
    if let Some(order) = read_entry(&format!("{prefix}/byteorder"), spend)? {
        let order = String::from_utf8_lossy(&order).trim().to_string();
        if order != "little" {
            let cut: String = order.chars().take(40).collect();
            return Err(fmt_err(format!(
                "`{prefix}/byteorder` says {cut:?}: only little-endian checkpoints are supported"
            )));
        }
    }
    let version = read_entry(&format!("{prefix}/version"), spend)?.map(|v| {
        let v = String::from_utf8_lossy(&v);
        v.trim().chars().take(40).collect::<String>()
    });
    let pkl = read_entry(&pkl_name, spend)?
        .ok_or_else(|| zip_err(format!("entry `{pkl_name}` vanished")))?;
    let decoded =
        pickle::decode_with(&pkl, 0, &opts.extra_inert_globals, &limits.pickle).map_err(|err| {
            Error::Pickle {
                path: path.to_path_buf(),
                entry: pkl_name.clone(),
                err,
            }
        })?;
    drop(pkl);
    let (sd, wrapped, top_level_keys, meta) = split_top(path, &decoded.value)?;
    drop(decoded);

    let mut cache: HashMap<String, Rc<Vec<u8>>> = HashMap::new();
    let mut notes = Notes::default();
    let mut tensors = Vec::with_capacity(sd.len());
    for (key, t) in sd {
        let entry = format!("{prefix}/data/{}", t.storage.key);
        let data = match cache.get(&t.storage.key) {
            Some(d) => d.clone(),
            None => {
                let d = read_entry(&entry, spend)?.ok_or_else(|| Error::MissingStorage {
                    path: path.to_path_buf(),
                    entry: entry.clone(),
                    key: key.clone(),
                })?;
                let d = Rc::new(d);
                cache.insert(t.storage.key.clone(), d.clone());
                d
            }
        };
        tensors.push(materialise(
            path, &entry, &key, &t, &data, 0, &mut notes, spend,
        )?);
    }
    Ok(Checkpoint {
        path: path.to_path_buf(),
        sha256,
        format: SourceFormat::TorchZip { prefix, version },
        wrapped,
        top_level_keys,
        tensors,
        meta,
        notes: notes.finish(),
    })
}

const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

fn read_legacy(
    path: &Path,
    bytes: &[u8],
    sha256: String,
    opts: &ReadOptions,
    spend: &mut Spend,
) -> Result<Checkpoint> {
    let fmt = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let pk = |what: &str, start: usize| {
        pickle::decode_with(bytes, start, &opts.extra_inert_globals, &opts.limits.pickle).map_err(
            |err| Error::Pickle {
                path: path.to_path_buf(),
                entry: format!("legacy {what} pickle"),
                err,
            },
        )
    };
    let magic = pk("magic-number", 0)?;
    match &magic.value {
        Value::BigInt(b) if **b == LEGACY_MAGIC => {}
        _ => {
            return Err(fmt(
                "a pickle, but not a PyTorch checkpoint (no legacy magic number); the zip format \
                 starts with `PK`"
                    .into(),
            ))
        }
    }
    let proto = pk("protocol-version", magic.end)?;
    if !matches!(proto.value, Value::Int(1001)) {
        return Err(fmt(format!(
            "legacy protocol version {}, expected 1001",
            describe(&proto.value)
        )));
    }
    let sys = pk("sys_info", proto.end)?;
    if let Value::Dict(d) = &sys.value {
        if let Some(Value::Bool(false)) = d.borrow().get_str("little_endian") {
            return Err(fmt(
                "the checkpoint was saved big-endian: only little-endian is supported".into(),
            ));
        }
    }
    let main = pk("checkpoint", sys.end)?;
    let keys = pk("storage-keys", main.end)?;
    let key_list: Vec<String> = match &keys.value {
        Value::List(l) => l
            .borrow()
            .iter()
            .map(|k| match k {
                Value::Str(s) => Ok(s.to_string()),
                Value::Int(i) => Ok(i.to_string()),
                other => Err(fmt(format!("storage key is a {}", other.kind()))),
            })
            .collect::<Result<_>>()?,
        other => return Err(fmt(format!("storage key list is a {}", other.kind()))),
    };
    let dtypes: HashMap<String, TorchDtype> = {
        let mut m = HashMap::new();
        collect_storages(&main.value, &mut |s| {
            m.insert(s.key.clone(), s.dtype);
        });
        m
    };
    // Storage records: 8-byte element count, then the data.
    let mut ranges: HashMap<String, (usize, usize)> = HashMap::new();
    let mut pos = keys.end;
    for k in &key_list {
        let dtype = *dtypes
            .get(k)
            .ok_or_else(|| fmt(format!("storage `{k}` is listed but no tensor uses it")))?;
        let Some(count) = bytes.get(pos..pos + 8) else {
            return Err(fmt(format!(
                "truncated file: the record of storage `{k}` is missing"
            )));
        };
        let mut n8 = [0u8; 8];
        n8.copy_from_slice(count);
        let n = u64::from_le_bytes(n8);
        pos += 8;
        let len = n
            .checked_mul(dtype.size() as u64)
            .filter(|&l| l <= (bytes.len() - pos) as u64);
        let Some(len) = len else {
            return Err(fmt(format!(
                "truncated file: storage `{k}` declares {n} {} elements, only {} bytes are left",
                dtype.torch_name(),
                bytes.len() - pos
            )));
        };
        ranges.insert(k.clone(), (pos, len as usize));
        pos += len as usize;
    }
    let (sd, wrapped, top_level_keys, meta) = split_top(path, &main.value)?;
    drop((magic, proto, sys, main, keys));
    let mut notes = Notes::default();
    let mut tensors = Vec::with_capacity(sd.len());
    for (key, t) in sd {
        let entry = format!("storage `{}`", t.storage.key);
        let &(start, len) = ranges
            .get(&t.storage.key)
            .ok_or_else(|| Error::MissingStorage {
                path: path.to_path_buf(),
                entry: entry.clone(),
                key: key.clone(),
            })?;
        let data = &bytes[start..start + len];
        tensors.push(materialise(
            path,
            &entry,
            &key,
            &t,
            data,
            t.storage.view_offset,
            &mut notes,
            spend,
        )?);
    }
    Ok(Checkpoint {
        path: path.to_path_buf(),
        sha256,
        format: SourceFormat::TorchLegacy,
        wrapped,
        top_level_keys,
        tensors,
        meta,
        notes: notes.finish(),
    })
}

/// Visits every storage referenced in a value (iteratively; shared and cyclic values once).
fn collect_storages(v: &Value, f: &mut dyn FnMut(&StorageRef)) {
    let mut seen = std::collections::HashSet::new();
    let mut todo = vec![v.clone()];
    while let Some(v) = todo.pop() {
        if let Some(id) = v.container_id() {
            if !seen.insert(id) {
                continue;
            }
        }
        match &v {
            Value::Storage(s) => f(s),
            Value::Tensor(t) => f(&t.storage),
            Value::List(l) | Value::Set(l) => todo.extend(l.borrow().iter().cloned()),
            Value::Tuple(t) => todo.extend(t.iter().cloned()),
            Value::Dict(d) => {
                for (k, v) in d.borrow().iter() {
                    todo.push(k.clone());
                    todo.push(v.clone());
                }
            }
            Value::Opaque(o) => {
                todo.extend(o.args.iter().cloned());
                if let Some(s) = o.state.borrow().as_ref() {
                    todo.push(s.clone());
                }
            }
            _ => {}
        }
    }
}

type Top = (
    Vec<(String, Rc<TensorRef>)>,
    bool,
    Vec<String>,
    Option<MetaValue>,
);

/// A dict key for messages and [`Checkpoint::top_level_keys`].
fn key_name(k: &Value) -> String {
    k.as_str()
        .map(str::to_string)
        .unwrap_or_else(|| describe(k))
}

/// Finds the state_dict: `obj["state_dict"]` of a wrapping dict, or `obj` itself.
fn split_top(path: &Path, top: &Value) -> Result<Top> {
    let fmt = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let Value::Dict(items) = top else {
        return Err(fmt(format!(
            "the checkpoint is a {}, not a dict of tensors",
            top.kind()
        )));
    };
    let items = items.borrow();
    let (sd_value, wrapped) = match items.get_str("state_dict") {
        Some(sd) => (sd.clone(), true),
        None => {
            let all_tensors =
                !items.is_empty() && items.iter().all(|(_, v)| matches!(v, Value::Tensor(_)));
            if !all_tensors {
                let first: Vec<String> = items.iter().take(11).map(|(k, _)| key_name(k)).collect();
                return Err(fmt(format!(
                    "no `state_dict` in the checkpoint, and its top level is not a state_dict \
                     (top-level keys: {})",
                    preview(&first, 10)
                )));
            }
            (top.clone(), false)
        }
    };
    let (top_keys, meta) = if wrapped {
        (
            items.iter().map(|(k, _)| key_name(k)).collect(),
            items.get_str("meta").map(to_meta),
        )
    } else {
        (Vec::new(), None)
    };
    let Value::Dict(sd) = &sd_value else {
        return Err(fmt(format!(
            "`state_dict` is a {}, not a dict",
            sd_value.kind()
        )));
    };
    let mut out = Vec::new();
    for (k, v) in sd.borrow().iter() {
        let Value::Str(name) = k else {
            return Err(fmt(format!(
                "state_dict key {} is not a string",
                describe(k)
            )));
        };
        match v {
            Value::Tensor(t) => out.push((name.to_string(), t.clone())),
            other => {
                return Err(fmt(format!(
                    "state_dict entry `{name}` is a {}, not a tensor",
                    other.kind()
                )))
            }
        }
    }
    Ok((out, wrapped, top_keys, meta))
}

/// Plain-data view of a meta value; bounded (depth 32, 200k nodes, 16 MiB of strings) so that
/// hostile nesting or sharing cannot blow up: what is over a bound becomes an opaque marker.
fn to_meta(v: &Value) -> MetaValue {
    struct Left {
        nodes: usize,
        bytes: usize,
    }
    fn go(v: &Value, depth: usize, left: &mut Left) -> MetaValue {
        if depth > 32 || left.nodes == 0 {
            return MetaValue::Opaque("<nested too deep>".into());
        }
        left.nodes -= 1;
        let mut copy = |n: usize| {
            let ok = n <= left.bytes;
            if ok {
                left.bytes -= n;
            }
            ok
        };
        match v {
            Value::None => MetaValue::None,
            Value::Bool(b) => MetaValue::Bool(*b),
            Value::Int(i) => MetaValue::Int(*i),
            Value::BigInt(_) => MetaValue::Opaque("big integer".into()),
            Value::Float(f) => MetaValue::Float(*f),
            Value::Str(s) if copy(s.len()) => MetaValue::Str(s.to_string()),
            Value::Bytes(b) if copy(b.len()) => MetaValue::Bytes(b.to_vec()),
            Value::Str(_) | Value::Bytes(_) => MetaValue::Opaque("<too large>".into()),
            Value::List(l) | Value::Set(l) => {
                MetaValue::List(l.borrow().iter().map(|x| go(x, depth + 1, left)).collect())
            }
            Value::Tuple(t) => MetaValue::List(t.iter().map(|x| go(x, depth + 1, left)).collect()),
            Value::Dict(d) => MetaValue::Dict(
                d.borrow()
                    .iter()
                    .map(|(k, v)| (go(k, depth + 1, left), go(v, depth + 1, left)))
                    .collect(),
            ),
            Value::Tensor(t) => MetaValue::Tensor {
                dtype: t.storage.dtype,
                shape: t.shape.clone(),
            },
            Value::Storage(s) => MetaValue::Opaque(format!("storage {}", s.dtype.torch_name())),
            Value::Dtype(d) => MetaValue::Opaque(format!("torch.{}", d.torch_name())),
            Value::Global(g) => MetaValue::Opaque(format!("{g:?}")),
            Value::Opaque(o) => MetaValue::Opaque(o.class.to_string()),
        }
    }
    let mut left = Left {
        nodes: 200_000,
        bytes: 16 << 20,
    };
    go(v, 0, &mut left)
}

#[derive(Default)]
struct Notes {
    widened: HashMap<TorchDtype, usize>,
    strided: usize,
}

impl Notes {
    fn finish(self) -> Vec<String> {
        let mut out: Vec<String> = self
            .widened
            .iter()
            .map(|(d, n)| format!("{n} {} tensor(s) widened to float32", d.torch_name()))
            .collect();
        out.sort();
        if self.strided > 0 {
            out.push(format!(
                "{} non-contiguous tensor(s) made contiguous",
                self.strided
            ));
        }
        out
    }
}

fn le<const N: usize>(b: &[u8]) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&b[..N]);
    a
}

/// The view's elements in row-major order, converted by `conv` from their `es` bytes each.
/// The caller has checked that every element lies inside `data`.
fn gather<T>(
    data: &[u8],
    es: usize,
    base: usize,
    t: &TensorRef,
    numel: usize,
    contiguous: bool,
    conv: impl Fn(&[u8]) -> T,
) -> Vec<T> {
    let mut out = Vec::with_capacity(numel);
    if numel == 0 {
        return out;
    }
    if contiguous {
        out.extend(
            data[base * es..(base + numel) * es]
                .chunks_exact(es)
                .map(conv),
        );
        return out;
    }
    // An odometer over the indices; the offset moves by each stride (wrapping arithmetic: a
    // dimension of size 1 may carry any stride, and the sum comes back in range).
    let mut counter = vec![0usize; t.shape.len()];
    let mut off = base;
    for _ in 0..numel {
        out.push(conv(&data[off * es..off * es + es]));
        for d in (0..counter.len()).rev() {
            counter[d] += 1;
            off = off.wrapping_add(t.stride[d]);
            if counter[d] < t.shape[d] {
                break;
            }
            off = off.wrapping_sub(t.stride[d].wrapping_mul(t.shape[d]));
            counter[d] = 0;
        }
    }
    out
}

/// Copies a tensor view out of its storage bytes (little-endian), widening to f32 / i64.
#[allow(clippy::too_many_arguments)]
fn materialise(
    path: &Path,
    entry: &str,
    key: &str,
    t: &TensorRef,
    data: &[u8],
    view_offset: u64,
    notes: &mut Notes,
    spend: &mut Spend,
) -> Result<Tensor> {
    let dtype = t.storage.dtype;
    let es = dtype.size() as u64;
    let base = view_offset.saturating_add(t.offset);
    let Some(numel) = t.shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b)) else {
        return Err(Error::Format {
            path: path.to_path_buf(),
            msg: format!("tensor `{key}`: shape {:?} overflows", t.shape),
        });
    };
    let too_short = |need: u64| Error::StorageTooShort {
        path: path.to_path_buf(),
        entry: entry.to_string(),
        key: key.to_string(),
        shape: t.shape.clone(),
        dtype,
        need,
        have: data.len() as u64,
    };
    let mut contiguous = true;
    let mut expect = 1usize;
    for (&n, &s) in t.shape.iter().zip(&t.stride).rev() {
        if n > 1 && s != expect {
            contiguous = false;
        }
        expect = expect.saturating_mul(n);
    }
    let mut max_el: u64 = base;
    for (&n, &s) in t.shape.iter().zip(&t.stride) {
        if n > 0 {
            max_el = max_el.saturating_add((n as u64 - 1).saturating_mul(s as u64));
        }
    }
    let need = if numel == 0 {
        0
    } else {
        max_el.saturating_add(1).saturating_mul(es)
    };
    if need > data.len() as u64 {
        return Err(too_short(need));
    }
    // Repeating views (stride 0) need little storage for many values: the budget bounds them.
    let out_size: u64 = if dtype.is_float() { 4 } else { 8 };
    spend.charge((numel as u64).saturating_mul(out_size), || {
        format!(
            "tensor `{key}` (shape {:?}, {}, in `{entry}`) needs {} bytes",
            t.shape,
            dtype.torch_name(),
            (numel as u64).saturating_mul(out_size)
        )
    })?;
    if numel > 0 && !contiguous {
        notes.strided += 1;
    }
    let base = base as usize;
    let es = es as usize;
    let values = match dtype {
        TorchDtype::F32 => TensorData::F32(gather(data, es, base, t, numel, contiguous, |b| {
            f32::from_le_bytes(le(b))
        })),
        TorchDtype::F64 => TensorData::F32(gather(data, es, base, t, numel, contiguous, |b| {
            f64::from_le_bytes(le(b)) as f32
        })),
        TorchDtype::F16 => TensorData::F32(gather(data, es, base, t, numel, contiguous, |b| {
            half::f16::from_le_bytes(le(b)).to_f32()
        })),
        TorchDtype::BF16 => TensorData::F32(gather(data, es, base, t, numel, contiguous, |b| {
            half::bf16::from_le_bytes(le(b)).to_f32()
        })),
        TorchDtype::I64 => TensorData::I64(gather(data, es, base, t, numel, contiguous, |b| {
            i64::from_le_bytes(le(b))
        })),
        TorchDtype::I32 => TensorData::I64(gather(data, es, base, t, numel, contiguous, |b| {
            i32::from_le_bytes(le(b)) as i64
        })),
        TorchDtype::I16 => TensorData::I64(gather(data, es, base, t, numel, contiguous, |b| {
            i16::from_le_bytes(le(b)) as i64
        })),
        TorchDtype::I8 => TensorData::I64(gather(data, es, base, t, numel, contiguous, |b| {
            b[0] as i8 as i64
        })),
        TorchDtype::U8 | TorchDtype::Bool => {
            TensorData::I64(gather(data, es, base, t, numel, contiguous, |b| {
                b[0] as i64
            }))
        }
    };
    if matches!(dtype, TorchDtype::F64 | TorchDtype::F16 | TorchDtype::BF16) {
        *notes.widened.entry(dtype).or_default() += 1;
    }
    Ok(Tensor {
        name: key.to_string(),
        shape: t.shape.clone(),
        dtype,
        data: values,
    })
}

pub(crate) fn preview<S: AsRef<str>>(items: &[S], n: usize) -> String {
    let mut s: Vec<&str> = items.iter().take(n).map(|x| x.as_ref()).collect();
    if items.len() > n {
        s.push("...");
    }
    s.join(", ")
}
