//! An allow-list pickle *decoder* for the subset of the pickle protocol that `torch.save` emits.
//!
//! # Why hand-written
//! A pickle is a program for a stack machine whose `GLOBAL`/`STACK_GLOBAL` opcodes import any
//! Python callable and whose `REDUCE`/`NEWOBJ`/`BUILD` opcodes call it. A checkpoint downloaded
//! from the internet is untrusted, so the security decision has to be taken *at the opcode that
//! names the global*, before anything else is decoded, and it has to name the global in the error.
//! `serde-pickle` (the well-kept crate for pickles) decodes plain-data pickles, but offers no
//! per-name allow-list at the opcode that imports a global and no hook for torch's persistent ids
//! (how tensors name their storages); burn-store's reader silently drops what it cannot read.
//! So this module interprets the opcodes itself (a few hundred lines) and:
//! - never executes anything: an allowed global is a *tag* ([`Global`]); `REDUCE` on a tag builds a
//!   plain value (a tensor reference, a dict, a set, bytes) by rules written here, nothing else;
//! - refuses every global that is not on the allow-list, by `module.name`, at the `GLOBAL` opcode;
//! - checks every length against the remaining input, so a truncated or hostile pickle gives an
//!   error, never a panic or a huge allocation.
//!
//! # What is allowed (see [`classify_global`])
//! - tensor rebuild: `torch._utils._rebuild_tensor_v2`, `torch._utils._rebuild_tensor`,
//!   `torch._utils._rebuild_parameter`, `torch._utils._rebuild_parameter_with_state`;
//! - storage types named in persistent ids: `torch.{Float,Half,BFloat16,Double,Long,Int,Short,Char,
//!   Byte,Bool}Storage`, `torch.UntypedStorage`, `torch.storage.UntypedStorage`;
//! - dtype objects: `torch.float32`, `torch.int64`, ... (they pickle as globals);
//! - containers: `collections.OrderedDict`, `builtins.set`, `builtins.frozenset`, and
//!   `_codecs.encode` / `builtins.bytes` / `builtins.bytearray` (how protocol 2 writes bytes);
//! - *inert* meta classes ([`INERT_GLOBALS`], plus any the caller adds): numpy scalars/arrays/dtypes
//!   and mmengine's `HistoryBuffer` (via `copyreg._reconstructor` + `builtins.object`), which
//!   mmcv/mmengine checkpoints carry in `meta`/`message_hub`. They become [`Value::Opaque`]
//!   placeholders holding their arguments; they are never called and can never become tensors.
//!
//! # Hostile input
//! Every decode runs under explicit [`Limits`] (nesting depth, opcodes, containers, stored values,
//! decoded bytes); going over one is a [`PickleError::Budget`] naming it. Nothing walks a decoded
//! value recursively: formatting ([`describe`], `Debug`) is depth-capped, dropping is iterative
//! (see `impl Drop for Value`), dict keys are hashed ([`Dict`]: constant-time insertion, keys of
//! at most [`MAX_KEY_NODES`] nodes), and the readers traverse with explicit work lists.

use std::cell::RefCell;
use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::rc::Rc;

/// Element types of torch storages.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TorchDtype {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl TorchDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            TorchDtype::F64 | TorchDtype::I64 => 8,
            TorchDtype::F32 | TorchDtype::I32 => 4,
            TorchDtype::F16 | TorchDtype::BF16 | TorchDtype::I16 => 2,
            TorchDtype::I8 | TorchDtype::U8 | TorchDtype::Bool => 1,
        }
    }
    /// torch's name (`torch.float32` -> "float32").
    pub fn torch_name(self) -> &'static str {
        match self {
            TorchDtype::F32 => "float32",
            TorchDtype::F16 => "float16",
            TorchDtype::BF16 => "bfloat16",
            TorchDtype::F64 => "float64",
            TorchDtype::I64 => "int64",
            TorchDtype::I32 => "int32",
            TorchDtype::I16 => "int16",
            TorchDtype::I8 => "int8",
            TorchDtype::U8 => "uint8",
            TorchDtype::Bool => "bool",
        }
    }
    /// Floating-point types (converted to f32).
    pub fn is_float(self) -> bool {
        matches!(
            self,
            TorchDtype::F32 | TorchDtype::F16 | TorchDtype::BF16 | TorchDtype::F64
        )
    }
    fn from_storage_class(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => TorchDtype::F32,
            "HalfStorage" => TorchDtype::F16,
            "BFloat16Storage" => TorchDtype::BF16,
            "DoubleStorage" => TorchDtype::F64,
            "LongStorage" => TorchDtype::I64,
            "IntStorage" => TorchDtype::I32,
            "ShortStorage" => TorchDtype::I16,
            "CharStorage" => TorchDtype::I8,
            "ByteStorage" => TorchDtype::U8,
            "BoolStorage" => TorchDtype::Bool,
            _ => return None,
        })
    }
    fn from_dtype_name(name: &str) -> Option<Self> {
        Some(match name {
            "float32" | "float" => TorchDtype::F32,
            "float16" | "half" => TorchDtype::F16,
            "bfloat16" => TorchDtype::BF16,
            "float64" | "double" => TorchDtype::F64,
            "int64" | "long" => TorchDtype::I64,
            "int32" | "int" => TorchDtype::I32,
            "int16" | "short" => TorchDtype::I16,
            "int8" => TorchDtype::I8,
            "uint8" => TorchDtype::U8,
            "bool" => TorchDtype::Bool,
            _ => return None,
        })
    }
}

/// Meta classes that are kept as inert placeholders (never called): what mmcv / mmengine
/// checkpoints carry next to the state_dict. `numpy._core` is numpy 2's module name.
pub const INERT_GLOBALS: &[&str] = &[
    "numpy.core.multiarray._reconstruct",
    "numpy.core.multiarray.scalar",
    "numpy._core.multiarray._reconstruct",
    "numpy._core.multiarray.scalar",
    "numpy.ndarray",
    "numpy.dtype",
    "copyreg._reconstructor",
    "builtins.object",
    "mmengine.logging.history_buffer.HistoryBuffer",
    // `torch.__version__` as mmengine and plain torch.save write it into meta (a str subclass).
    "torch.torch_version.TorchVersion",
];

/// An allowed global: a tag, never a callable.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Global {
    RebuildTensorV2,
    RebuildTensorLegacy,
    RebuildParameter,
    RebuildParameterWithState,
    /// `torch.FloatStorage` etc.; `None` = untyped (bytes).
    StorageType(Option<TorchDtype>),
    OrderedDict,
    Set,
    FrozenSet,
    CodecsEncode,
    Bytes,
    /// An inert class/function, by its `module.name`.
    Inert(Rc<str>),
}

/// A storage named by a persistent id.
#[derive(Clone, Debug, PartialEq)]
pub struct StorageRef {
    /// The storage's key: its file name under `data/` (zip) or its root key (legacy format).
    pub key: String,
    pub dtype: TorchDtype,
    /// Number of elements that torch recorded.
    pub numel: u64,
    /// Element offset into the root storage (legacy views only; 0 otherwise).
    pub view_offset: u64,
    pub location: String,
}

/// A tensor as rebuilt from the pickle: a view into a storage.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    /// Shared, not copied: many tensors may name one storage.
    pub storage: Rc<StorageRef>,
    pub offset: u64,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

/// Tensor ranks above this are refused (torch itself stops at 64).
pub const MAX_RANK: usize = 64;

/// Decoded pickle values. `Debug` is [`describe`]'s bounded form; dropping is iterative.
#[derive(Clone)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer wider than 64 bits, as little-endian two's-complement bytes.
    BigInt(Rc<[u8]>),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    List(Rc<RefCell<Vec<Value>>>),
    Tuple(Rc<Vec<Value>>),
    Dict(Rc<RefCell<Dict>>),
    Set(Rc<RefCell<Vec<Value>>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
    Dtype(TorchDtype),
    /// An instance of an inert class: its class name (and the arguments it was built with, which
    /// are kept only so that nested values stay decodable; they are never interpreted).
    Opaque(Rc<Opaque>),
}

pub struct Opaque {
    pub class: Rc<str>,
    pub args: Vec<Value>,
    pub state: RefCell<Option<Value>>,
}

impl std::fmt::Debug for Opaque {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}(<{} argument(s)>)", self.class, self.args.len())
    }
}

impl std::fmt::Debug for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&describe(self))
    }
}

impl Drop for Value {
    /// A hostile pickle can nest a million containers (or make one contain itself): the derived
    /// drop would recurse once per level. Here the containers this value solely owns are emptied
    /// onto a work list instead, so each drop recurses one level at most. (A container that
    /// contains itself is never freed: a bounded leak, see [`Limits`].)
    fn drop(&mut self) {
        let mut todo: Vec<Value> = Vec::new();
        take_children(self, &mut todo);
        while let Some(mut v) = todo.pop() {
            take_children(&mut v, &mut todo);
        }
    }
}

fn take_children(v: &mut Value, out: &mut Vec<Value>) {
    match v {
        Value::List(l) | Value::Set(l) => {
            if let Some(c) = Rc::get_mut(l) {
                out.append(c.get_mut());
            }
        }
        Value::Tuple(t) => {
            if let Some(c) = Rc::get_mut(t) {
                out.append(c);
            }
        }
        Value::Dict(d) => {
            if let Some(c) = Rc::get_mut(d) {
                for (k, v) in c.get_mut().take_items() {
                    out.push(k);
                    out.push(v);
                }
            }
        }
        Value::Opaque(o) => {
            if let Some(o) = Rc::get_mut(o) {
                out.append(&mut o.args);
                if let Some(s) = o.state.get_mut().take() {
                    out.push(s);
                }
            }
        }
        _ => {}
    }
}

impl Value {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    /// A short description for error messages.
    pub fn kind(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(_) => "bool".into(),
            Value::Int(_) | Value::BigInt(_) => "int".into(),
            Value::Float(_) => "float".into(),
            Value::Str(_) => "str".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::List(_) => "list".into(),
            Value::Tuple(_) => "tuple".into(),
            Value::Dict(_) => "dict".into(),
            Value::Set(_) => "set".into(),
            Value::Global(g) => format!("global {g:?}"),
            Value::Storage(_) => "storage".into(),
            Value::Tensor(_) => "tensor".into(),
            Value::Dtype(_) => "dtype".into(),
            Value::Opaque(o) => format!("instance of {}", o.class),
        }
    }
    /// The address of a container (for identity, depth bookkeeping and visited sets).
    pub fn container_id(&self) -> Option<usize> {
        Some(match self {
            Value::List(l) | Value::Set(l) => Rc::as_ptr(l) as *const () as usize,
            Value::Tuple(t) => Rc::as_ptr(t) as *const () as usize,
            Value::Dict(d) => Rc::as_ptr(d) as *const () as usize,
            Value::Opaque(o) => Rc::as_ptr(o) as *const () as usize,
            _ => return None,
        })
    }
}

/// A bounded description of a value for error messages: three levels deep, eight items per
/// container, strings cut at 60 characters (values may be cyclic or nested a million deep, so
/// the recursion is capped by a constant, never by the input).
pub fn describe(v: &Value) -> String {
    let mut out = String::new();
    describe_into(v, 3, &mut out);
    out
}

fn describe_into(v: &Value, depth: u32, out: &mut String) {
    use std::fmt::Write;
    fn seq<'a>(
        items: impl ExactSizeIterator<Item = &'a Value>,
        depth: u32,
        open: &str,
        close: &str,
        out: &mut String,
    ) {
        let n = items.len();
        out.push_str(open);
        if depth == 0 {
            let _ = write!(out, "<{n} item(s)>");
        } else {
            for (i, x) in items.take(8).enumerate() {
                if i > 0 {
                    out.push_str(", ");
                }
                describe_into(x, depth - 1, out);
            }
            if n > 8 {
                let _ = write!(out, ", ... ({n} items)");
            }
        }
        out.push_str(close);
    }
    match v {
        Value::None => out.push_str("None"),
        Value::Bool(b) => out.push_str(if *b { "True" } else { "False" }),
        Value::Int(i) => {
            let _ = write!(out, "{i}");
        }
        Value::BigInt(b) => {
            let _ = write!(out, "<int of {} bytes>", b.len());
        }
        Value::Float(f) => {
            let _ = write!(out, "{f:?}");
        }
        Value::Str(s) => {
            let cut: String = s.chars().take(60).collect();
            let _ = write!(out, "{cut:?}");
            if cut.len() < s.len() {
                let _ = write!(out, "... ({} bytes)", s.len());
            }
        }
        Value::Bytes(b) => {
            let _ = write!(out, "<{} bytes>", b.len());
        }
        Value::List(l) => match l.try_borrow() {
            Ok(l) => seq(l.iter(), depth, "[", "]", out),
            Err(_) => out.push_str("[...]"),
        },
        Value::Set(l) => match l.try_borrow() {
            Ok(l) => seq(l.iter(), depth, "{", "}", out),
            Err(_) => out.push_str("{...}"),
        },
        Value::Tuple(t) => seq(t.iter(), depth, "(", ")", out),
        Value::Dict(d) => match d.try_borrow() {
            Ok(d) if depth > 0 => {
                out.push('{');
                for (i, (k, v)) in d.items.iter().take(8).enumerate() {
                    if i > 0 {
                        out.push_str(", ");
                    }
                    describe_into(k, depth - 1, out);
                    out.push_str(": ");
                    describe_into(v, depth - 1, out);
                }
                if d.len() > 8 {
                    let _ = write!(out, ", ... ({} items)", d.len());
                }
                out.push('}');
            }
            Ok(d) => {
                let _ = write!(out, "{{<{} item(s)>}}", d.len());
            }
            Err(_) => out.push_str("{...}"),
        },
        Value::Global(g) => {
            let _ = write!(out, "global {g:?}");
        }
        Value::Storage(s) => {
            let _ = write!(
                out,
                "<storage {} of {} elements>",
                s.dtype.torch_name(),
                s.numel
            );
        }
        Value::Tensor(t) => {
            let _ = write!(
                out,
                "<tensor {} {:?}>",
                t.storage.dtype.torch_name(),
                t.shape
            );
        }
        Value::Dtype(d) => {
            let _ = write!(out, "torch.{}", d.torch_name());
        }
        Value::Opaque(o) => {
            let _ = write!(out, "<{} instance>", o.class);
        }
    }
}

/// The most nodes a dict key may have (a tuple key counts its items, recursively): torch and
/// mmdet keys are strings and ints; this bounds the work (and recursion) of hashing one key.
pub const MAX_KEY_NODES: usize = 64;

/// A dict key as Python compares it: `True == 1 == 1.0`; tensors, storages and inert instances
/// by identity. NaN keys equal nothing (they are not indexed).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum DictKey {
    None,
    Int(i64),
    BigInt(Rc<[u8]>),
    Float(u64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Vec<DictKey>),
    Global(Global),
    Dtype(TorchDtype),
    Identity(usize),
}

/// `Ok(None)`: a key equal to no other (NaN inside).
fn dict_key(v: &Value, nodes: &mut usize) -> Result<Option<DictKey>, String> {
    *nodes += 1;
    if *nodes > MAX_KEY_NODES {
        return Err(format!(
            "a dict key with more than {MAX_KEY_NODES} nodes (nested tuples): not supported"
        ));
    }
    Ok(Some(match v {
        Value::None => DictKey::None,
        Value::Bool(b) => DictKey::Int(*b as i64),
        Value::Int(i) => DictKey::Int(*i),
        Value::BigInt(b) => DictKey::BigInt(b.clone()),
        Value::Float(f) if f.is_nan() => return Ok(None),
        Value::Float(f) if f.fract() == 0.0 && f.abs() < 9.0e18 => DictKey::Int(*f as i64),
        Value::Float(f) => DictKey::Float(f.to_bits()),
        Value::Str(s) => DictKey::Str(s.clone()),
        Value::Bytes(b) => DictKey::Bytes(b.clone()),
        Value::Tuple(t) => {
            let mut ks = Vec::with_capacity(t.len().min(MAX_KEY_NODES));
            for x in t.iter() {
                match dict_key(x, nodes)? {
                    Some(k) => ks.push(k),
                    None => return Ok(None),
                }
            }
            DictKey::Tuple(ks)
        }
        Value::Global(g) => DictKey::Global(g.clone()),
        Value::Dtype(d) => DictKey::Dtype(*d),
        Value::Storage(s) => DictKey::Identity(Rc::as_ptr(s) as *const () as usize),
        Value::Tensor(t) => DictKey::Identity(Rc::as_ptr(t) as *const () as usize),
        Value::Opaque(o) => DictKey::Identity(Rc::as_ptr(o) as *const () as usize),
        Value::List(_) | Value::Dict(_) | Value::Set(_) => {
            return Err(format!(
                "a {} as a dict key (unhashable in Python)",
                v.kind()
            ))
        }
    }))
}

/// An insertion-ordered dict with a hash index: constant-time insertion, Python's semantics
/// (a key keeps its first position and object, the last value written wins). Derefs to its
/// `(key, value)` pairs in order.
#[derive(Default)]
pub struct Dict {
    items: Vec<(Value, Value)>,
    index: HashMap<DictKey, usize>,
}

impl Dict {
    pub fn new() -> Self {
        Self::default()
    }
    /// `self[key] = value`; an error for a key Python could not hash (or one too large).
    pub fn insert(&mut self, key: Value, value: Value) -> Result<(), String> {
        match dict_key(&key, &mut 0)? {
            Some(k) => match self.index.entry(k) {
                Entry::Occupied(e) => self.items[*e.get()].1 = value,
                Entry::Vacant(e) => {
                    e.insert(self.items.len());
                    self.items.push((key, value));
                }
            },
            None => self.items.push((key, value)),
        }
        Ok(())
    }
    /// `self[key]` for a string key.
    pub fn get_str(&self, key: &str) -> Option<&Value> {
        let k = DictKey::Str(key.into());
        self.index.get(&k).map(|&i| &self.items[i].1)
    }
    pub fn items(&self) -> &[(Value, Value)] {
        &self.items
    }
    fn take_items(&mut self) -> Vec<(Value, Value)> {
        self.index.clear();
        std::mem::take(&mut self.items)
    }
}

impl std::ops::Deref for Dict {
    type Target = [(Value, Value)];
    fn deref(&self) -> &Self::Target {
        &self.items
    }
}

impl std::fmt::Debug for Dict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "<dict of {} item(s)>", self.items.len())
    }
}

/// Looks a string key up in a dict's pairs (a linear scan; [`Dict::get_str`] uses the index).
pub fn dict_get(items: &[(Value, Value)], key: &str) -> Option<Value> {
    items
        .iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v.clone())
}

/// Budgets of one [`decode_with`]. Together they bound the decoder's memory (about
/// `max_values * 150 + max_containers * 200 + max_bytes` bytes: about 130 MB with the defaults,
/// whatever the input) and time (`max_opcodes`, each opcode doing bounded work). The defaults
/// are over ten times what torch checkpoints need: a state_dict tensor costs about 27 values and
/// 5 containers, so the Faster R-CNN R101 checkpoint with its optimizer state needs about 40k
/// values and 7k containers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Containers nested in containers, as built. (A list mutated after it was nested can end up
    /// deeper, or contain itself; nothing downstream recurses, so that is harmless.)
    pub max_depth: u32,
    /// Opcodes executed.
    pub max_opcodes: u64,
    /// Lists, tuples, dicts, sets and inert instances created.
    pub max_containers: u64,
    /// Values stored in containers and the memo, arguments copied by calls, and the stack's
    /// (plus marks') length at any time.
    pub max_values: u64,
    /// Bytes of strings, bytes, big integers, global names and tensor shapes decoded, copies
    /// included.
    pub max_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_depth: 256,
            max_opcodes: 10_000_000,
            max_containers: 100_000,
            max_values: 500_000,
            max_bytes: 32 << 20,
        }
    }
}

/// Why a pickle could not be decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum PickleError {
    /// A global outside the allow-list (`module.name`), refused before anything used it.
    Forbidden { global: String, offset: usize },
    /// Malformed, truncated or unsupported input.
    Malformed { offset: usize, msg: String },
    /// Over one of the [`Limits`]: `budget` names it, `limit` is its value.
    Budget {
        budget: &'static str,
        limit: u64,
        offset: usize,
    },
}

impl std::fmt::Display for PickleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PickleError::Forbidden { global, offset } => write!(
                f,
                "refusing global `{global}` (opcode at byte {offset}): it is not on the allow-list \
                 of tensor-rebuild, container and inert meta globals; nothing was executed (if it only \
                 appears in meta and is plain data, `--allow-inert {global}` keeps it as an opaque \
                 value)"
            ),
            PickleError::Malformed { offset, msg } => write!(f, "at byte {offset}: {msg}"),
            PickleError::Budget {
                budget,
                limit,
                offset,
            } => write!(
                f,
                "at byte {offset}: over the pickle's {budget} budget ({limit}): refusing a pickle \
                 this large or deep (no torch checkpoint needs it)"
            ),
        }
    }
}

/// Decides what a global is. `extra_inert` adds caller-trusted inert classes (`module.name`).
pub fn classify_global(module: &str, name: &str, extra_inert: &[String]) -> Option<Value> {
    let full = format!("{module}.{name}");
    let g = match (module, name) {
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_tensor") => Global::RebuildTensorLegacy,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch._utils", "_rebuild_parameter_with_state") => Global::RebuildParameterWithState,
        ("torch", "UntypedStorage") | ("torch.storage", "UntypedStorage") => {
            Global::StorageType(None)
        }
        ("torch", n) if TorchDtype::from_storage_class(n).is_some() => {
            Global::StorageType(TorchDtype::from_storage_class(n))
        }
        ("torch", n) if TorchDtype::from_dtype_name(n).is_some() => {
            return TorchDtype::from_dtype_name(n).map(Value::Dtype)
        }
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("builtins", "set") | ("__builtin__", "set") => Global::Set,
        ("builtins", "frozenset") | ("__builtin__", "frozenset") => Global::FrozenSet,
        ("_codecs", "encode") => Global::CodecsEncode,
        ("builtins", "bytes") | ("builtins", "bytearray") | ("__builtin__", "bytearray") => {
            Global::Bytes
        }
        _ if INERT_GLOBALS.contains(&full.as_str()) || extra_inert.contains(&full) => {
            Global::Inert(full.into())
        }
        _ => return None,
    };
    Some(Value::Global(g))
}

/// The running counts of one decode against its [`Limits`], and the nesting depth of every
/// container built (by address; tuples are exact, mutable containers as of their last insert).
struct Budget<'l> {
    limits: &'l Limits,
    containers: u64,
    values: u64,
    bytes: u64,
    depths: HashMap<usize, u32>,
}

impl Budget<'_> {
    fn over(&self, budget: &'static str, limit: u64, offset: usize) -> PickleError {
        PickleError::Budget {
            budget,
            limit,
            offset,
        }
    }
    fn values(&mut self, n: usize, at: usize) -> Result<(), PickleError> {
        self.values = self.values.saturating_add(n as u64);
        if self.values > self.limits.max_values {
            return Err(self.over("stored values", self.limits.max_values, at));
        }
        Ok(())
    }
    fn bytes(&mut self, n: usize, at: usize) -> Result<(), PickleError> {
        self.bytes = self.bytes.saturating_add(n as u64);
        if self.bytes > self.limits.max_bytes {
            return Err(self.over("decoded bytes", self.limits.max_bytes, at));
        }
        Ok(())
    }
    fn depth_of(&self, v: &Value) -> u32 {
        v.container_id()
            .and_then(|id| self.depths.get(&id).copied())
            .unwrap_or(0)
    }
    fn check_depth(&self, depth: u32, at: usize) -> Result<(), PickleError> {
        if depth > self.limits.max_depth {
            return Err(self.over("nesting depth", self.limits.max_depth as u64, at));
        }
        Ok(())
    }
    /// Registers a new container holding `children` (counted as stored values).
    fn container<'v>(
        &mut self,
        v: &Value,
        children: impl Iterator<Item = &'v Value>,
        at: usize,
    ) -> Result<(), PickleError> {
        self.containers += 1;
        if self.containers > self.limits.max_containers {
            return Err(self.over("containers", self.limits.max_containers, at));
        }
        let mut n = 0usize;
        let mut depth = 0u32;
        for c in children {
            n += 1;
            depth = depth.max(self.depth_of(c));
        }
        self.values(n, at)?;
        let depth = depth + 1;
        self.check_depth(depth, at)?;
        if let Some(id) = v.container_id() {
            self.depths.insert(id, depth);
        }
        Ok(())
    }
    /// Accounts for `children` inserted into the existing container `target`.
    fn insert<'v>(
        &mut self,
        target: &Value,
        children: impl Iterator<Item = &'v Value>,
        at: usize,
    ) -> Result<(), PickleError> {
        let mut n = 0usize;
        let mut depth = self.depth_of(target);
        for c in children {
            n += 1;
            depth = depth.max(self.depth_of(c) + 1);
        }
        self.values(n, at)?;
        self.check_depth(depth, at)?;
        if let Some(id) = target.container_id() {
            self.depths.insert(id, depth);
        }
        Ok(())
    }
}

/// Resolves persistent ids (`BINPERSID`): torch's `('storage', type, key, location, numel[, view])`.
fn persistent_load(pid: &Value, offset: usize, b: &mut Budget) -> Result<Value, PickleError> {
    let bad = |msg: String| PickleError::Malformed { offset, msg };
    let Value::Tuple(t) = pid else {
        return Err(bad(format!(
            "persistent id is a {}, expected a tuple",
            pid.kind()
        )));
    };
    if t.first().and_then(Value::as_str) != Some("storage") || t.len() < 5 {
        return Err(bad(format!("unsupported persistent id {}", describe(pid))));
    }
    let dtype = match &t[1] {
        Value::Global(Global::StorageType(Some(d))) => *d,
        Value::Global(Global::StorageType(None)) => TorchDtype::U8,
        Value::Dtype(d) => *d,
        other => {
            return Err(bad(format!(
                "persistent id storage type is a {}",
                other.kind()
            )))
        }
    };
    let mut key = match &t[2] {
        Value::Str(s) => s.to_string(),
        Value::Int(i) => i.to_string(),
        other => return Err(bad(format!("persistent id key is a {}", other.kind()))),
    };
    let location = t[3].as_str().unwrap_or("").to_string();
    b.bytes(
        key.len() + location.len() + std::mem::size_of::<StorageRef>(),
        offset,
    )?;
    let numel = match &t[4] {
        Value::Int(n) if *n >= 0 => *n as u64,
        other => return Err(bad(format!("persistent id numel is {}", describe(other)))),
    };
    let mut view_offset = 0;
    // Legacy format: (view_key, offset, view_size) when the tensor's storage was a view.
    if let Some(Value::Tuple(view)) = t.get(5) {
        if let [Value::Str(_) | Value::Int(_), Value::Int(off), _] = view.as_slice() {
            if *off < 0 {
                return Err(bad("negative storage view offset".into()));
            }
            view_offset = *off as u64;
            if let Some(s) = t[2].as_str() {
                key = s.to_string();
            }
        } else {
            return Err(bad(format!("unsupported storage view {}", describe(&t[5]))));
        }
    }
    Ok(Value::Storage(Rc::new(StorageRef {
        key,
        dtype,
        numel,
        view_offset,
        location,
    })))
}

fn to_usize_vec(v: &Value, what: &str, offset: usize) -> Result<Vec<usize>, PickleError> {
    let bad = |msg: String| PickleError::Malformed { offset, msg };
    let list;
    let items: &[Value] = match v {
        Value::Tuple(t) => t,
        Value::List(l) => {
            list = l.borrow();
            &list
        }
        other => {
            return Err(bad(format!(
                "tensor {what} is a {}, expected a tuple",
                other.kind()
            )))
        }
    };
    if items.len() > MAX_RANK {
        return Err(bad(format!(
            "tensor {what} has {} dimensions (at most {MAX_RANK})",
            items.len()
        )));
    }
    items
        .iter()
        .map(|x| match x {
            Value::Int(i) if *i >= 0 => Ok(*i as usize),
            other => Err(bad(format!("tensor {what} holds {}", describe(other)))),
        })
        .collect()
}

/// `REDUCE` / `NEWOBJ`: builds a value from an allowed tag and its arguments. Nothing is called.
fn apply(
    callable: &Value,
    args: &Value,
    offset: usize,
    b: &mut Budget,
) -> Result<Value, PickleError> {
    let bad = |msg: String| PickleError::Malformed { offset, msg };
    let Value::Tuple(args_v) = args else {
        return Err(bad(format!(
            "call arguments are a {}, expected a tuple",
            args.kind()
        )));
    };
    let opaque = |class: Rc<str>, b: &mut Budget| -> Result<Value, PickleError> {
        let v = Value::Opaque(Rc::new(Opaque {
            class,
            args: args_v.as_ref().clone(),
            state: RefCell::new(None),
        }));
        b.container(&v, args_v.iter(), offset)?;
        Ok(v)
    };
    let g = match callable {
        Value::Global(g) => g,
        // Calling an inert placeholder (e.g. an inert class object) gives another placeholder.
        Value::Opaque(o) => return opaque(o.class.clone(), b),
        other => return Err(bad(format!("cannot call a {}", other.kind()))),
    };
    match g {
        Global::RebuildTensorV2 | Global::RebuildTensorLegacy => {
            if args_v.len() < 4 {
                return Err(bad(format!(
                    "_rebuild_tensor with {} arguments",
                    args_v.len()
                )));
            }
            let Value::Storage(storage) = &args_v[0] else {
                return Err(bad(format!("tensor storage is a {}", args_v[0].kind())));
            };
            let offset_el = match &args_v[1] {
                Value::Int(i) if *i >= 0 => *i as u64,
                other => return Err(bad(format!("tensor storage offset is {}", describe(other)))),
            };
            let shape = to_usize_vec(&args_v[2], "size", offset)?;
            let stride = to_usize_vec(&args_v[3], "stride", offset)?;
            if shape.len() != stride.len() {
                return Err(bad(format!(
                    "tensor size {shape:?} and stride {stride:?} differ in rank"
                )));
            }
            b.bytes(
                (shape.len() + stride.len()) * 8 + std::mem::size_of::<TensorRef>(),
                offset,
            )?;
            Ok(Value::Tensor(Rc::new(TensorRef {
                storage: storage.clone(),
                offset: offset_el,
                shape,
                stride,
            })))
        }
        Global::RebuildParameter | Global::RebuildParameterWithState => match args_v.first() {
            Some(t @ Value::Tensor(_)) => Ok(t.clone()),
            other => Err(bad(format!(
                "_rebuild_parameter of {}",
                other.map(describe).unwrap_or_else(|| "nothing".into())
            ))),
        },
        Global::OrderedDict => {
            let mut d = Dict::new();
            if let Some(init) = args_v.first() {
                let list;
                let pairs: &[Value] = match init {
                    Value::List(l) => {
                        list = l.borrow();
                        &list
                    }
                    Value::Tuple(t) => t,
                    other => return Err(bad(format!("OrderedDict({})", other.kind()))),
                };
                for p in pairs {
                    match p {
                        Value::Tuple(kv) if kv.len() == 2 => {
                            d.insert(kv[0].clone(), kv[1].clone()).map_err(bad)?
                        }
                        _ => return Err(bad("OrderedDict item is not a pair".into())),
                    }
                }
            }
            let v = Value::Dict(Rc::new(RefCell::new(d)));
            {
                let Value::Dict(d) = &v else { unreachable!() };
                let d = d.borrow();
                b.container(&v, d.iter().flat_map(|(k, x)| [k, x]), offset)?;
            }
            Ok(v)
        }
        Global::Set | Global::FrozenSet => {
            let items = match args_v.first() {
                None => Vec::new(),
                Some(Value::List(l)) | Some(Value::Set(l)) => l.borrow().clone(),
                Some(Value::Tuple(t)) => t.as_ref().clone(),
                Some(other) => return Err(bad(format!("set({})", other.kind()))),
            };
            let v = Value::Set(Rc::new(RefCell::new(items)));
            {
                let Value::Set(s) = &v else { unreachable!() };
                let s = s.borrow();
                b.container(&v, s.iter(), offset)?;
            }
            Ok(v)
        }
        Global::CodecsEncode => match args_v.as_slice() {
            [Value::Str(s), Value::Str(enc)] if matches!(&**enc, "latin1" | "latin-1") => {
                b.bytes(s.len(), offset)?;
                let mut out = Vec::with_capacity(s.len());
                for c in s.chars() {
                    let c = c as u32;
                    if c > 255 {
                        return Err(bad("_codecs.encode: character outside latin-1".into()));
                    }
                    out.push(c as u8);
                }
                Ok(Value::Bytes(out.into()))
            }
            _ => Err(bad(format!(
                "_codecs.encode{}: only latin-1 strings are decoded",
                describe(args)
            ))),
        },
        Global::Bytes => match args_v.as_slice() {
            [] => Ok(Value::Bytes(Rc::from(Vec::new()))),
            [Value::Bytes(b)] => Ok(Value::Bytes(b.clone())),
            _ => Err(bad(format!(
                "bytes{}: only empty or bytes arguments are decoded",
                describe(args)
            ))),
        },
        Global::Inert(class) => opaque(class.clone(), b),
        Global::StorageType(_) => Err(bad("calling a storage type".into())),
    }
}

/// A decoded pickle: its value and where it ended.
pub struct Decoded {
    pub value: Value,
    /// Byte offset just past `STOP` (legacy files have several pickles back to back).
    pub end: usize,
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn err(&self, msg: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            offset: self.pos,
            msg: msg.into(),
        }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if self.data.len() - self.pos < n {
            return Err(self.err(format!(
                "truncated pickle: needs {n} more bytes, {} left",
                self.data.len() - self.pos
            )));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u16(&mut self) -> Result<u16, PickleError> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    fn len64(&mut self) -> Result<usize, PickleError> {
        let n = self.u64()?;
        usize::try_from(n).map_err(|_| self.err("length overflows"))
    }
    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(self.err("truncated pickle: unterminated line"));
        };
        let s = std::str::from_utf8(&rest[..nl]).map_err(|_| self.err("non-UTF-8 line"))?;
        self.pos += nl + 1;
        Ok(s)
    }
    fn utf8(&mut self, n: usize) -> Result<Value, PickleError> {
        let at = self.pos;
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| PickleError::Malformed {
            offset: at,
            msg: "string is not UTF-8".into(),
        })?;
        Ok(Value::Str(s.into()))
    }
}

/// A global's name for a refusal, cut so that a hostile megabyte-long name stays readable.
fn global_name(module: &str, name: &str) -> String {
    let full = format!("{module}.{name}");
    if full.len() <= 200 {
        return full;
    }
    let cut: String = full.chars().take(200).collect();
    format!("{cut}... ({} bytes)", full.len())
}

/// Decodes one pickle starting at `start` with the default [`Limits`].
pub fn decode(data: &[u8], start: usize, extra_inert: &[String]) -> Result<Decoded, PickleError> {
    decode_with(data, start, extra_inert, &Limits::default())
}

/// Decodes one pickle starting at `start`. Allowed globals are decided by [`classify_global`];
/// over any of `limits` is a [`PickleError::Budget`].
pub fn decode_with(
    data: &[u8],
    start: usize,
    extra_inert: &[String],
    limits: &Limits,
) -> Result<Decoded, PickleError> {
    let mut r = Reader {
        data,
        pos: start.min(data.len()),
    };
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    let mut b = Budget {
        limits,
        containers: 0,
        values: 0,
        bytes: 0,
        depths: HashMap::new(),
    };
    let mut opcodes = 0u64;

    macro_rules! malformed {
        ($at:expr, $($msg:tt)*) => {
            PickleError::Malformed { offset: $at, msg: format!($($msg)*) }
        };
    }
    macro_rules! pop {
        ($at:expr) => {
            stack
                .pop()
                .ok_or_else(|| malformed!($at, "stack underflow"))?
        };
    }
    macro_rules! pop_mark {
        ($at:expr) => {{
            let m = marks.pop().ok_or_else(|| malformed!($at, "MARK missing"))?;
            if m > stack.len() {
                return Err(malformed!($at, "MARK beyond stack"));
            }
            stack.split_off(m)
        }};
    }
    macro_rules! top {
        ($at:expr) => {
            stack
                .last()
                .ok_or_else(|| malformed!($at, "stack underflow"))?
        };
    }

    loop {
        let at = r.pos;
        opcodes += 1;
        if opcodes > limits.max_opcodes {
            return Err(b.over("opcodes", limits.max_opcodes, at));
        }
        if (stack.len() + marks.len()) as u64 > limits.max_values {
            return Err(b.over("stack length", limits.max_values, at));
        }
        let op = r.u8()?;
        match op {
            0x80 => {
                // PROTO
                let p = r.u8()?;
                if p > 5 {
                    return Err(malformed!(at, "pickle protocol {p}"));
                }
            }
            0x95 => {
                r.u64()?; // FRAME: a size hint only
            }
            b'.' => {
                // STOP
                let v = pop!(at);
                return Ok(Decoded {
                    value: v,
                    end: r.pos,
                });
            }
            b'(' => marks.push(stack.len()),
            b'0' => {
                pop!(at);
            }
            b'1' => {
                let _ = pop_mark!(at);
            }
            b'2' => {
                let v = top!(at).clone();
                stack.push(v);
            }
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'J' => {
                let v = r.u32()? as i32;
                stack.push(Value::Int(v as i64));
            }
            b'K' => {
                let v = r.u8()?;
                stack.push(Value::Int(v as i64));
            }
            b'M' => {
                let v = r.u16()?;
                stack.push(Value::Int(v as i64));
            }
            0x8a | 0x8b => {
                // LONG1 / LONG4
                let n = if op == 0x8a {
                    r.u8()? as usize
                } else {
                    r.u32()? as usize
                };
                let bytes = r.take(n)?;
                if n == 0 {
                    stack.push(Value::Int(0));
                } else if n <= 8 {
                    let neg = bytes[n - 1] & 0x80 != 0;
                    let mut buf = if neg { [0xffu8; 8] } else { [0u8; 8] };
                    buf[..n].copy_from_slice(bytes);
                    stack.push(Value::Int(i64::from_le_bytes(buf)));
                } else {
                    b.bytes(n, at)?;
                    stack.push(Value::BigInt(bytes.into()));
                }
            }
            b'I' => {
                // INT (text): also how protocol 0/1 write booleans
                let line = r.line()?;
                let v = match line {
                    "01" => Value::Bool(true),
                    "00" => Value::Bool(false),
                    s => Value::Int(s.trim().parse().map_err(|_| {
                        let cut: String = s.chars().take(40).collect();
                        malformed!(at, "bad INT {cut:?}")
                    })?),
                };
                stack.push(v);
            }
            b'G' => {
                let v = f64::from_be_bytes(r.array()?);
                stack.push(Value::Float(v));
            }
            b'X' | 0x8c | 0x8d => {
                let n = match op {
                    b'X' => r.u32()? as usize,
                    0x8c => r.u8()? as usize,
                    _ => r.len64()?,
                };
                b.bytes(n, at)?;
                let v = r.utf8(n)?;
                stack.push(v);
            }
            b'B' | b'C' | 0x8e | 0x96 => {
                // BINBYTES / SHORT_BINBYTES / BINBYTES8 / BYTEARRAY8
                let n = match op {
                    b'B' => r.u32()? as usize,
                    b'C' => r.u8()? as usize,
                    _ => r.len64()?,
                };
                b.bytes(n, at)?;
                let bytes = r.take(n)?;
                stack.push(Value::Bytes(bytes.into()));
            }
            b'}' => {
                let v = Value::Dict(Rc::new(RefCell::new(Dict::new())));
                b.container(&v, std::iter::empty(), at)?;
                stack.push(v);
            }
            b']' | 0x8f => {
                let l = Rc::new(RefCell::new(Vec::new()));
                let v = if op == b']' {
                    Value::List(l)
                } else {
                    Value::Set(l)
                };
                b.container(&v, std::iter::empty(), at)?;
                stack.push(v);
            }
            b')' => {
                let v = Value::Tuple(Rc::new(Vec::new()));
                b.container(&v, std::iter::empty(), at)?;
                stack.push(v);
            }
            b'l' | b't' | 0x91 | 0x85..=0x87 => {
                // LIST / TUPLE / FROZENSET from a mark, TUPLE1..3 from the stack
                let items = if (0x85..=0x87).contains(&op) {
                    let n = (op - 0x84) as usize;
                    if stack.len() < n {
                        return Err(malformed!(at, "stack underflow"));
                    }
                    stack.split_off(stack.len() - n)
                } else {
                    pop_mark!(at)
                };
                let v = match op {
                    b'l' => Value::List(Rc::new(RefCell::new(items))),
                    0x91 => Value::Set(Rc::new(RefCell::new(items))),
                    _ => Value::Tuple(Rc::new(items)),
                };
                match &v {
                    Value::List(l) | Value::Set(l) => b.container(&v, l.borrow().iter(), at)?,
                    Value::Tuple(t) => b.container(&v, t.iter(), at)?,
                    _ => unreachable!(),
                }
                stack.push(v);
            }
            b'd' => {
                let items = pop_mark!(at);
                if items.len() % 2 != 0 {
                    return Err(malformed!(at, "odd DICT"));
                }
                let mut d = Dict::new();
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.insert(k, v).map_err(|m| malformed!(at, "{m}"))?;
                }
                let v = Value::Dict(Rc::new(RefCell::new(d)));
                {
                    let Value::Dict(d) = &v else { unreachable!() };
                    let d = d.borrow();
                    b.container(&v, d.iter().flat_map(|(k, x)| [k, x]), at)?;
                }
                stack.push(v);
            }
            b'a' | b'e' | 0x90 => {
                // APPEND / APPENDS / ADDITEMS
                let items = if op == b'a' {
                    vec![pop!(at)]
                } else {
                    pop_mark!(at)
                };
                let target = top!(at);
                match (op, target) {
                    (b'a' | b'e', Value::List(l)) | (0x90, Value::Set(l)) => {
                        b.insert(target, items.iter(), at)?;
                        l.borrow_mut().extend(items);
                    }
                    (_, other) => {
                        let name = match op {
                            b'a' => "APPEND",
                            b'e' => "APPENDS",
                            _ => "ADDITEMS",
                        };
                        return Err(malformed!(at, "{name} to a {}", other.kind()));
                    }
                }
            }
            b's' | b'u' => {
                // SETITEM / SETITEMS
                let items = if op == b's' {
                    let v = pop!(at);
                    let k = pop!(at);
                    vec![k, v]
                } else {
                    pop_mark!(at)
                };
                if items.len() % 2 != 0 {
                    return Err(malformed!(at, "odd SETITEMS"));
                }
                let target = top!(at);
                let Value::Dict(d) = target else {
                    let name = if op == b's' { "SETITEM" } else { "SETITEMS" };
                    return Err(malformed!(at, "{name} on a {}", target.kind()));
                };
                b.insert(target, items.iter(), at)?;
                let mut d = d.borrow_mut();
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.insert(k, v).map_err(|m| malformed!(at, "{m}"))?;
                }
            }
            b'c' => {
                // GLOBAL: "module\nname\n" -- the allow-list is enforced here.
                let module = r.line()?;
                let name = r.line()?;
                b.bytes(module.len() + name.len(), at)?;
                let v = classify_global(module, name, extra_inert).ok_or_else(|| {
                    PickleError::Forbidden {
                        global: global_name(module, name),
                        offset: at,
                    }
                })?;
                stack.push(v);
            }
            0x93 => {
                // STACK_GLOBAL
                let name = pop!(at);
                let module = pop!(at);
                let (Value::Str(module), Value::Str(name)) = (&module, &name) else {
                    return Err(malformed!(at, "STACK_GLOBAL of non-strings"));
                };
                b.bytes(module.len() + name.len(), at)?;
                let v = classify_global(module, name, extra_inert).ok_or_else(|| {
                    PickleError::Forbidden {
                        global: global_name(module, name),
                        offset: at,
                    }
                })?;
                stack.push(v);
            }
            b'R' => {
                let args = pop!(at);
                let callable = pop!(at);
                let v = apply(&callable, &args, at, &mut b)?;
                stack.push(v);
            }
            0x81 | 0x92 => {
                // NEWOBJ: cls.__new__(cls, *args) -- only inert classes (and OrderedDict) get
                // here; NEWOBJ_EX's kwargs are dropped
                if op == 0x92 {
                    pop!(at);
                }
                let args = pop!(at);
                let cls = pop!(at);
                match &cls {
                    Value::Global(Global::Inert(_)) | Value::Opaque(_) => {}
                    Value::Global(Global::OrderedDict) if op == 0x81 => {}
                    other => {
                        let name = if op == 0x81 { "NEWOBJ" } else { "NEWOBJ_EX" };
                        return Err(malformed!(at, "{name} of a {}", other.kind()));
                    }
                }
                let v = apply(&cls, &args, at, &mut b)?;
                stack.push(v);
            }
            b'b' => {
                // BUILD: __setstate__ is never called; the state is kept on inert objects and
                // dropped elsewhere (an OrderedDict's `_metadata`, a tensor's python state).
                let state = pop!(at);
                let target = top!(at);
                match target {
                    Value::Opaque(o) => {
                        b.insert(target, std::iter::once(&state), at)?;
                        *o.state.borrow_mut() = Some(state);
                    }
                    Value::Dict(_) | Value::Tensor(_) | Value::Set(_) | Value::List(_) => {}
                    other => return Err(malformed!(at, "BUILD on a {}", other.kind())),
                }
            }
            b'Q' => {
                let pid = pop!(at);
                let v = persistent_load(&pid, at, &mut b)?;
                stack.push(v);
            }
            b'q' | b'r' | 0x94 | b'p' => {
                // BINPUT / LONG_BINPUT / MEMOIZE / PUT
                let idx = match op {
                    b'q' => r.u8()? as u32,
                    b'r' => r.u32()?,
                    0x94 => memo.len() as u32,
                    _ => r
                        .line()?
                        .trim()
                        .parse()
                        .map_err(|_| malformed!(at, "bad PUT"))?,
                };
                b.values(1, at)?;
                let v = top!(at).clone();
                memo.insert(idx, v);
            }
            b'h' | b'j' | b'g' => {
                let idx = match op {
                    b'h' => r.u8()? as u32,
                    b'j' => r.u32()?,
                    _ => r
                        .line()?
                        .trim()
                        .parse()
                        .map_err(|_| malformed!(at, "bad GET"))?,
                };
                let v = memo
                    .get(&idx)
                    .cloned()
                    .ok_or_else(|| malformed!(at, "memo {idx} not set"))?;
                stack.push(v);
            }
            other => return Err(malformed!(at, "unsupported pickle opcode 0x{other:02x}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(x: &str) -> Value {
        Value::Str(x.into())
    }

    #[test]
    fn dict_keeps_order_and_the_last_write() {
        let mut d = Dict::new();
        d.insert(s("a"), Value::Int(1)).unwrap();
        d.insert(s("b"), Value::Int(2)).unwrap();
        d.insert(s("a"), Value::Int(3)).unwrap();
        // Python: True == 1 == 1.0 is one key; the first key object stays
        d.insert(Value::Int(1), s("int")).unwrap();
        d.insert(Value::Bool(true), s("bool")).unwrap();
        d.insert(Value::Float(1.0), s("float")).unwrap();
        let tup = |a, b| Value::Tuple(Rc::new(vec![s(a), s(b)]));
        d.insert(tup("x", "y"), Value::Int(4)).unwrap();
        d.insert(tup("x", "y"), Value::Int(5)).unwrap();
        d.insert(Value::Float(f64::NAN), Value::Int(6)).unwrap();
        d.insert(Value::Float(f64::NAN), Value::Int(7)).unwrap();
        assert_eq!(d.len(), 6);
        let got: Vec<String> = d.iter().map(|(k, v)| format!("{k:?}={v:?}")).collect();
        assert_eq!(
            got,
            [
                "\"a\"=3",
                "\"b\"=2",
                "1=\"float\"",
                "(\"x\", \"y\")=5",
                "NaN=6",
                "NaN=7"
            ]
        );
        assert!(matches!(d.get_str("a"), Some(Value::Int(3))));
        assert!(d.get_str("c").is_none());
        let list = Value::List(Rc::new(RefCell::new(Vec::new())));
        assert!(d
            .insert(list, Value::None)
            .unwrap_err()
            .contains("unhashable"));
    }

    #[test]
    fn decoded_dicts_keep_python_semantics() {
        // {"a": 1, "b": 2, "a": 3} by SETITEMS, then d["b"] = 4 by SETITEM
        let pkl = b"\x80\x02}(\x8c\x01aK\x01\x8c\x01bK\x02\x8c\x01aK\x03u\x8c\x01bK\x04s.";
        let v = decode(pkl, 0, &[]).ok().unwrap().value;
        assert_eq!(describe(&v), "{\"a\": 3, \"b\": 4}");
        let Value::Dict(d) = &v else { panic!() };
        assert!(matches!(d.borrow().get_str("b"), Some(Value::Int(4))));
    }

    #[test]
    fn describe_is_bounded_on_cyclic_values() {
        let l = Rc::new(RefCell::new(Vec::new()));
        let v = Value::List(l.clone());
        l.borrow_mut().push(v.clone());
        l.borrow_mut().push(s(&"x".repeat(1000)));
        let d = describe(&v);
        assert!(d.len() < 400, "{d}");
        assert!(d.starts_with("[[[[<2 item(s)>]"), "{d}");
        // break the cycle so the test does not leak
        l.borrow_mut().clear();
    }

    #[test]
    fn a_million_nested_tuples_drop_without_recursion() {
        // with the depth budget lifted the value is built; the derived drop would recurse a
        // million frames deep (and overflow this thread's 2 MB stack), the iterative one does not
        let lim = Limits {
            max_depth: u32::MAX,
            max_containers: 2_000_000,
            max_values: 2_000_000,
            ..Limits::default()
        };
        let mut pkl = vec![0x80, 2, b'N'];
        pkl.extend(std::iter::repeat_n(0x85u8, 1_000_000));
        pkl.push(b'.');
        let v = decode_with(&pkl, 0, &[], &lim).ok().unwrap().value;
        assert_eq!(describe(&v), "((((<1 item(s)>))))");
        drop(v);
        // the default budget refuses it at the 257th level
        let err = decode(&pkl, 0, &[]).err().unwrap();
        assert!(
            matches!(
                err,
                PickleError::Budget {
                    budget: "nesting depth",
                    limit: 256,
                    offset: 259
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn limits_name_the_budget() {
        let lim = Limits {
            max_opcodes: 5,
            ..Limits::default()
        };
        let pkl = b"\x80\x02NNNNNNNN.";
        let err = decode_with(pkl, 0, &[], &lim).err().unwrap();
        assert!(
            matches!(
                err,
                PickleError::Budget {
                    budget: "opcodes",
                    limit: 5,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("opcodes budget (5)"), "{err}");
    }
}
