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

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use sha2::{Digest, Sha256};

use crate::pickle::{self, dict_get, StorageRef, TensorRef, TorchDtype, Value};
use crate::{Error, Result};

/// Options for [`read_checkpoint_with`].
#[derive(Clone, Debug, Default)]
pub struct ReadOptions {
    /// More globals (`module.name`) to accept as inert meta placeholders (never called, never
    /// tensors), for checkpoints whose `meta` holds classes not in [`pickle::INERT_GLOBALS`].
    pub extra_inert_globals: Vec<String>,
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
    let path = path.as_ref().to_path_buf();
    let bytes = std::fs::read(&path).map_err(|source| Error::Io {
        path: path.clone(),
        source,
    })?;
    let sha256 = hex(&Sha256::digest(&bytes));
    let fmt_err = |msg: String| Error::Format {
        path: path.clone(),
        msg,
    };
    if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06") {
        read_zip(&path, &bytes, sha256, opts)
    } else if bytes.first() == Some(&0x80) {
        read_legacy(&path, &bytes, sha256, opts)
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

fn read_zip(path: &Path, bytes: &[u8], sha256: String, opts: &ReadOptions) -> Result<Checkpoint> {
    let zip_err = |e: zip::result::ZipError| Error::Zip {
        path: path.to_path_buf(),
        msg: e.to_string(),
    };
    let mut archive = zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(zip_err)?;
    let names: Vec<String> = archive.file_names().map(str::to_string).collect();
    let pkls: Vec<&String> = names
        .iter()
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let pkl_name = match pkls.as_slice() {
        [one] => (*one).clone(),
        [] => {
            return Err(Error::Format {
                path: path.to_path_buf(),
                msg: format!(
                    "zip archive without `<folder>/data.pkl`: not a torch.save file (entries: {})",
                    preview(&names, 8)
                ),
            })
        }
        many => {
            return Err(Error::Format {
                path: path.to_path_buf(),
                msg: format!("zip archive with several pickles: {}", preview(many, 8)),
            })
        }
    };
    let prefix = pkl_name.trim_end_matches("/data.pkl").to_string();
    let read_entry = |archive: &mut zip::ZipArchive<std::io::Cursor<&[u8]>>,
                      name: &str|
     -> Result<Option<Vec<u8>>> {
        let mut f = match archive.by_name(name) {
            Ok(f) => f,
            Err(zip::result::ZipError::FileNotFound) => return Ok(None),
            Err(e) => return Err(zip_err(e)),
        };
        let mut buf = Vec::with_capacity(f.size().min(1 << 32) as usize);
        f.read_to_end(&mut buf).map_err(|e| Error::Zip {
            path: path.to_path_buf(),
            msg: format!("entry `{name}`: {e}"),
        })?;
        Ok(Some(buf))
    };
    if let Some(order) = read_entry(&mut archive, &format!("{prefix}/byteorder"))? {
        let order = String::from_utf8_lossy(&order).trim().to_string();
        if order != "little" {
            return Err(Error::Format {
                path: path.to_path_buf(),
                msg: format!("`{prefix}/byteorder` says {order:?}: only little-endian checkpoints are supported"),
            });
        }
    }
    let version = read_entry(&mut archive, &format!("{prefix}/version"))?
        .map(|v| String::from_utf8_lossy(&v).trim().to_string());
    let pkl = read_entry(&mut archive, &pkl_name)?.expect("listed entry");
    let decoded =
        pickle::decode(&pkl, 0, &opts.extra_inert_globals).map_err(|err| Error::Pickle {
            path: path.to_path_buf(),
            entry: pkl_name.clone(),
            err,
        })?;
    let (sd, wrapped, top_level_keys, meta) = split_top(path, &decoded.value)?;

    let mut cache: HashMap<String, Rc<Vec<u8>>> = HashMap::new();
    let mut notes = Notes::default();
    let mut tensors = Vec::with_capacity(sd.len());
    for (key, t) in sd {
        let entry = format!("{prefix}/data/{}", t.storage.key);
        let data = match cache.get(&t.storage.key) {
            Some(d) => d.clone(),
            None => {
                let d = read_entry(&mut archive, &entry)?.ok_or_else(|| Error::MissingStorage {
                    path: path.to_path_buf(),
                    entry: entry.clone(),
                    key: key.clone(),
                })?;
                let d = Rc::new(d);
                cache.insert(t.storage.key.clone(), d.clone());
                d
            }
        };
        tensors.push(materialise(path, &entry, &key, &t, &data, 0, &mut notes)?);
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
) -> Result<Checkpoint> {
    let fmt = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let pk = |what: &str, start: usize| {
        pickle::decode(bytes, start, &opts.extra_inert_globals).map_err(|err| Error::Pickle {
            path: path.to_path_buf(),
            entry: format!("legacy {what} pickle"),
            err,
        })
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
            "legacy protocol version {:?}, expected 1001",
            proto.value
        )));
    }
    let sys = pk("sys_info", proto.end)?;
    if let Value::Dict(d) = &sys.value {
        if let Some(Value::Bool(false)) = dict_get(&d.borrow(), "little_endian") {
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
        if bytes.len() - pos < 8 {
            return Err(fmt(format!(
                "truncated file: the record of storage `{k}` is missing"
            )));
        }
        let n = u64::from_le_bytes(bytes[pos..pos + 8].try_into().unwrap());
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
        match &v {
            Value::Storage(s) => f(s),
            Value::Tensor(t) => f(&t.storage),
            Value::List(l) | Value::Set(l) if seen.insert(Rc::as_ptr(l) as *const () as usize) => {
                todo.extend(l.borrow().iter().cloned());
            }
            Value::Tuple(t) if seen.insert(Rc::as_ptr(t) as *const () as usize) => {
                todo.extend(t.iter().cloned());
            }
            Value::Dict(d) if seen.insert(Rc::as_ptr(d) as *const () as usize) => {
                for (k, v) in d.borrow().iter() {
                    todo.push(k.clone());
                    todo.push(v.clone());
                }
            }
            Value::Opaque(o) if seen.insert(Rc::as_ptr(o) as *const () as usize) => {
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
    let top_keys: Vec<String> = items
        .iter()
        .map(|(k, _)| {
            k.as_str()
                .map(str::to_string)
                .unwrap_or_else(|| format!("{k:?}"))
        })
        .collect();
    let (sd_value, wrapped) = match dict_get(&items, "state_dict") {
        Some(sd) => (sd, true),
        None => {
            let all_tensors =
                !items.is_empty() && items.iter().all(|(_, v)| matches!(v, Value::Tensor(_)));
            if !all_tensors {
                return Err(fmt(format!(
                    "no `state_dict` in the checkpoint, and its top level is not a state_dict \
                     (top-level keys: {})",
                    preview(&top_keys, 10)
                )));
            }
            (top.clone(), false)
        }
    };
    let meta = if wrapped {
        dict_get(&items, "meta").map(|m| to_meta(&m))
    } else {
        None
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
            return Err(fmt(format!("state_dict key {k:?} is not a string")));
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
    Ok((
        out,
        wrapped,
        if wrapped { top_keys } else { Vec::new() },
        meta,
    ))
}

/// Plain-data view of a meta value; bounded (depth 32, 200k nodes) so that hostile nesting or
/// sharing cannot blow up.
fn to_meta(v: &Value) -> MetaValue {
    fn go(v: &Value, depth: usize, budget: &mut usize) -> MetaValue {
        if depth > 32 || *budget == 0 {
            return MetaValue::Opaque("<nested too deep>".into());
        }
        *budget -= 1;
        match v {
            Value::None => MetaValue::None,
            Value::Bool(b) => MetaValue::Bool(*b),
            Value::Int(i) => MetaValue::Int(*i),
            Value::BigInt(_) => MetaValue::Opaque("big integer".into()),
            Value::Float(f) => MetaValue::Float(*f),
            Value::Str(s) => MetaValue::Str(s.to_string()),
            Value::Bytes(b) => MetaValue::Bytes(b.to_vec()),
            Value::List(l) | Value::Set(l) => MetaValue::List(
                l.borrow()
                    .iter()
                    .map(|x| go(x, depth + 1, budget))
                    .collect(),
            ),
            Value::Tuple(t) => {
                MetaValue::List(t.iter().map(|x| go(x, depth + 1, budget)).collect())
            }
            Value::Dict(d) => MetaValue::Dict(
                d.borrow()
                    .iter()
                    .map(|(k, v)| (go(k, depth + 1, budget), go(v, depth + 1, budget)))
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
    let mut budget = 200_000;
    go(v, 0, &mut budget)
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

/// Copies a tensor view out of its storage bytes (little-endian), widening to f32 / i64.
fn materialise(
    path: &Path,
    entry: &str,
    key: &str,
    t: &TensorRef,
    data: &[u8],
    view_offset: u64,
    notes: &mut Notes,
) -> Result<Tensor> {
    let dtype = t.storage.dtype;
    let es = dtype.size() as u64;
    let base = view_offset + t.offset;
    let Some(numel) = t.shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b)) else {
        return Err(Error::Format {
            path: path.to_path_buf(),
            msg: format!("tensor `{key}`: shape {:?} overflows", t.shape),
        });
    };
    // A view may repeat elements (stride 0), but not without bound: a hostile file must not make
    // us allocate terabytes from a few bytes of storage.
    if numel as u64 > (data.len() as u64 / es) * 64 + 4096 {
        return Err(Error::Format {
            path: path.to_path_buf(),
            msg: format!(
                "tensor `{key}`: {numel} elements from a storage `{entry}` of {} bytes: refusing so \
                 large a repeating view",
                data.len()
            ),
        });
    }
    let too_short = |need: u64| Error::StorageTooShort {
        path: path.to_path_buf(),
        entry: entry.to_string(),
        key: key.to_string(),
        shape: t.shape.clone(),
        dtype,
        need,
        have: data.len() as u64,
    };
    // Element indices of the view, in row-major order.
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
    let idx: Box<dyn Iterator<Item = usize>> = if numel == 0 {
        Box::new(std::iter::empty())
    } else if contiguous {
        Box::new(base as usize..base as usize + numel)
    } else {
        notes.strided += 1;
        let mut out = Vec::with_capacity(numel);
        let mut counter = vec![0usize; t.shape.len()];
        for _ in 0..numel {
            out.push(
                base as usize
                    + counter
                        .iter()
                        .zip(&t.stride)
                        .map(|(c, s)| c * s)
                        .sum::<usize>(),
            );
            for d in (0..counter.len()).rev() {
                counter[d] += 1;
                if counter[d] < t.shape[d] {
                    break;
                }
                counter[d] = 0;
            }
        }
        Box::new(out.into_iter())
    };
    let es = es as usize;
    let at = |i: usize| &data[i * es..(i + 1) * es];
    let values = match dtype {
        TorchDtype::F32 => TensorData::F32(
            idx.map(|i| f32::from_le_bytes(at(i).try_into().unwrap()))
                .collect(),
        ),
        TorchDtype::F64 => TensorData::F32(
            idx.map(|i| f64::from_le_bytes(at(i).try_into().unwrap()) as f32)
                .collect(),
        ),
        TorchDtype::F16 => TensorData::F32(
            idx.map(|i| half::f16::from_le_bytes(at(i).try_into().unwrap()).to_f32())
                .collect(),
        ),
        TorchDtype::BF16 => TensorData::F32(
            idx.map(|i| half::bf16::from_le_bytes(at(i).try_into().unwrap()).to_f32())
                .collect(),
        ),
        TorchDtype::I64 => TensorData::I64(
            idx.map(|i| i64::from_le_bytes(at(i).try_into().unwrap()))
                .collect(),
        ),
        TorchDtype::I32 => TensorData::I64(
            idx.map(|i| i32::from_le_bytes(at(i).try_into().unwrap()) as i64)
                .collect(),
        ),
        TorchDtype::I16 => TensorData::I64(
            idx.map(|i| i16::from_le_bytes(at(i).try_into().unwrap()) as i64)
                .collect(),
        ),
        TorchDtype::I8 => TensorData::I64(idx.map(|i| data[i] as i8 as i64).collect()),
        TorchDtype::U8 | TorchDtype::Bool => TensorData::I64(idx.map(|i| data[i] as i64).collect()),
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
