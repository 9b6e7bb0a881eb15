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

use std::cell::RefCell;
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
#[derive(Clone, Debug, PartialEq)]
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
    pub storage: StorageRef,
    pub offset: u64,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

/// Decoded pickle values.
#[derive(Clone, Debug)]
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
    Dict(Rc<RefCell<Vec<(Value, Value)>>>),
    Set(Rc<RefCell<Vec<Value>>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
    Dtype(TorchDtype),
    /// An instance of an inert class: its class name (and the arguments it was built with, which
    /// are kept only so that nested values stay decodable; they are never interpreted).
    Opaque(Rc<Opaque>),
}

#[derive(Debug)]
pub struct Opaque {
    pub class: Rc<str>,
    pub args: Vec<Value>,
    pub state: RefCell<Option<Value>>,
}

impl Value {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    fn key_eq(&self, other: &Value) -> bool {
        match (self, other) {
            (Value::Str(a), Value::Str(b)) => a == b,
            (Value::Int(a), Value::Int(b)) => a == b,
            (Value::Bool(a), Value::Bool(b)) => a == b,
            (Value::None, Value::None) => true,
            (Value::Bytes(a), Value::Bytes(b)) => a == b,
            (Value::Tuple(a), Value::Tuple(b)) => {
                a.len() == b.len() && a.iter().zip(b.iter()).all(|(x, y)| x.key_eq(y))
            }
            _ => false,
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
}

/// Inserts or replaces `key` in an insertion-ordered dict.
pub fn dict_set(items: &mut Vec<(Value, Value)>, key: Value, value: Value) {
    if let Some(slot) = items.iter_mut().find(|(k, _)| k.key_eq(&key)) {
        slot.1 = value;
    } else {
        items.push((key, value));
    }
}

/// Looks a string key up in a dict value.
pub fn dict_get(items: &[(Value, Value)], key: &str) -> Option<Value> {
    items
        .iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v.clone())
}

/// Why a pickle could not be decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum PickleError {
    /// A global outside the allow-list (`module.name`), refused before anything used it.
    Forbidden { global: String, offset: usize },
    /// Malformed, truncated or unsupported input.
    Malformed { offset: usize, msg: String },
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
            return Some(Value::Dtype(TorchDtype::from_dtype_name(n).unwrap()))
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

/// Resolves persistent ids (`BINPERSID`): torch's `('storage', type, key, location, numel[, view])`.
fn persistent_load(pid: &Value, offset: usize) -> Result<Value, PickleError> {
    let bad = |msg: String| PickleError::Malformed { offset, msg };
    let Value::Tuple(t) = pid else {
        return Err(bad(format!(
            "persistent id is a {}, expected a tuple",
            pid.kind()
        )));
    };
    if t.first().and_then(Value::as_str) != Some("storage") || t.len() < 5 {
        return Err(bad(format!("unsupported persistent id {t:?}")));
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
    let key = match &t[2] {
        Value::Str(s) => s.to_string(),
        Value::Int(i) => i.to_string(),
        other => return Err(bad(format!("persistent id key is a {}", other.kind()))),
    };
    let location = t[3].as_str().unwrap_or("").to_string();
    let numel = match &t[4] {
        Value::Int(n) if *n >= 0 => *n as u64,
        other => return Err(bad(format!("persistent id numel is {other:?}"))),
    };
    let mut view_offset = 0;
    let mut key = key;
    // Legacy format: (view_key, offset, view_size) when the tensor's storage was a view.
    if let Some(Value::Tuple(view)) = t.get(5) {
        if let [Value::Str(_) | Value::Int(_), Value::Int(off), _] = view.as_slice() {
            if *off < 0 {
                return Err(bad("negative storage view offset".into()));
            }
            view_offset = *off as u64;
            key = t[2].as_str().map(str::to_string).unwrap_or(key);
        } else {
            return Err(bad(format!("unsupported storage view {view:?}")));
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
    let items: Vec<Value> = match v {
        Value::Tuple(t) => t.as_ref().clone(),
        Value::List(l) => l.borrow().clone(),
        other => {
            return Err(PickleError::Malformed {
                offset,
                msg: format!("tensor {what} is a {}, expected a tuple", other.kind()),
            })
        }
    };
    items
        .iter()
        .map(|x| match x {
            Value::Int(i) if *i >= 0 => Ok(*i as usize),
            other => Err(PickleError::Malformed {
                offset,
                msg: format!("tensor {what} holds {other:?}"),
            }),
        })
        .collect()
}

fn tuple_items(v: &Value) -> Option<Vec<Value>> {
    match v {
        Value::Tuple(t) => Some(t.as_ref().clone()),
        _ => None,
    }
}

/// `REDUCE` / `NEWOBJ`: builds a value from an allowed tag and its arguments. Nothing is called.
fn apply(callable: Value, args: Value, offset: usize) -> Result<Value, PickleError> {
    let bad = |msg: String| PickleError::Malformed { offset, msg };
    let args_v = tuple_items(&args).ok_or_else(|| {
        bad(format!(
            "call arguments are a {}, expected a tuple",
            args.kind()
        ))
    })?;
    let g = match callable {
        Value::Global(g) => g,
        Value::Opaque(o) => {
            // Calling an inert placeholder (e.g. an inert class object) gives another placeholder.
            return Ok(Value::Opaque(Rc::new(Opaque {
                class: o.class.clone(),
                args: args_v,
                state: RefCell::new(None),
            })));
        }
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
                other => return Err(bad(format!("tensor storage offset is {other:?}"))),
            };
            let shape = to_usize_vec(&args_v[2], "size", offset)?;
            let stride = to_usize_vec(&args_v[3], "stride", offset)?;
            if shape.len() != stride.len() {
                return Err(bad(format!(
                    "tensor size {shape:?} and stride {stride:?} differ in rank"
                )));
            }
            Ok(Value::Tensor(Rc::new(TensorRef {
                storage: storage.as_ref().clone(),
                offset: offset_el,
                shape,
                stride,
            })))
        }
        Global::RebuildParameter | Global::RebuildParameterWithState => match args_v.first() {
            Some(t @ Value::Tensor(_)) => Ok(t.clone()),
            other => Err(bad(format!("_rebuild_parameter of {other:?}"))),
        },
        Global::OrderedDict => {
            let mut items = Vec::new();
            if let Some(init) = args_v.first() {
                let pairs: Vec<Value> = match init {
                    Value::List(l) => l.borrow().clone(),
                    Value::Tuple(t) => t.as_ref().clone(),
                    other => return Err(bad(format!("OrderedDict({})", other.kind()))),
                };
                for p in pairs {
                    match tuple_items(&p).as_deref() {
                        Some([k, v]) => dict_set(&mut items, k.clone(), v.clone()),
                        _ => return Err(bad("OrderedDict item is not a pair".into())),
                    }
                }
            }
            Ok(Value::Dict(Rc::new(RefCell::new(items))))
        }
        Global::Set | Global::FrozenSet => {
            let items = match args_v.first() {
                None => Vec::new(),
                Some(Value::List(l)) => l.borrow().clone(),
                Some(Value::Tuple(t)) => t.as_ref().clone(),
                Some(Value::Set(s)) => s.borrow().clone(),
                Some(other) => return Err(bad(format!("set({})", other.kind()))),
            };
            Ok(Value::Set(Rc::new(RefCell::new(items))))
        }
        Global::CodecsEncode => match args_v.as_slice() {
            [Value::Str(s), Value::Str(enc)] if matches!(&**enc, "latin1" | "latin-1") => {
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
                "_codecs.encode{args_v:?}: only latin-1 strings are decoded"
            ))),
        },
        Global::Bytes => match args_v.as_slice() {
            [] => Ok(Value::Bytes(Rc::from(Vec::new()))),
            [Value::Bytes(b)] => Ok(Value::Bytes(b.clone())),
            _ => Err(bad(format!(
                "bytes{args_v:?}: only empty or bytes arguments are decoded"
            ))),
        },
        Global::Inert(class) => Ok(Value::Opaque(Rc::new(Opaque {
            class,
            args: args_v,
            state: RefCell::new(None),
        }))),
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
    fn u16(&mut self) -> Result<u16, PickleError> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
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

/// Decodes one pickle starting at `start`. Allowed globals are decided by [`classify_global`].
pub fn decode(data: &[u8], start: usize, extra_inert: &[String]) -> Result<Decoded, PickleError> {
    let mut r = Reader {
        data,
        pos: start.min(data.len()),
    };
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();

    macro_rules! pop {
        ($at:expr) => {
            stack.pop().ok_or_else(|| PickleError::Malformed {
                offset: $at,
                msg: "stack underflow".into(),
            })?
        };
    }
    macro_rules! pop_mark {
        ($at:expr) => {{
            let m = marks.pop().ok_or_else(|| PickleError::Malformed {
                offset: $at,
                msg: "MARK missing".into(),
            })?;
            if m > stack.len() {
                return Err(PickleError::Malformed {
                    offset: $at,
                    msg: "MARK beyond stack".into(),
                });
            }
            stack.split_off(m)
        }};
    }
    macro_rules! top {
        ($at:expr) => {
            stack.last().ok_or_else(|| PickleError::Malformed {
                offset: $at,
                msg: "stack underflow".into(),
            })?
        };
    }

    loop {
        let at = r.pos;
        let op = r.u8()?;
        match op {
            0x80 => {
                // PROTO
                let p = r.u8()?;
                if p > 5 {
                    return Err(PickleError::Malformed {
                        offset: at,
                        msg: format!("pickle protocol {p}"),
                    });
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
                let b = r.take(n)?;
                if n == 0 {
                    stack.push(Value::Int(0));
                } else if n <= 8 {
                    let neg = b[n - 1] & 0x80 != 0;
                    let mut buf = if neg { [0xffu8; 8] } else { [0u8; 8] };
                    buf[..n].copy_from_slice(b);
                    stack.push(Value::Int(i64::from_le_bytes(buf)));
                } else {
                    stack.push(Value::BigInt(b.into()));
                }
            }
            b'I' => {
                // INT (text): also how protocol 0/1 write booleans
                let line = r.line()?;
                let v = match line {
                    "01" => Value::Bool(true),
                    "00" => Value::Bool(false),
                    s => Value::Int(s.trim().parse().map_err(|_| PickleError::Malformed {
                        offset: at,
                        msg: format!("bad INT {s:?}"),
                    })?),
                };
                stack.push(v);
            }
            b'G' => {
                let v = f64::from_be_bytes(r.take(8)?.try_into().unwrap());
                stack.push(Value::Float(v));
            }
            b'X' => {
                let n = r.u32()? as usize;
                let v = r.utf8(n)?;
                stack.push(v);
            }
            0x8c => {
                let n = r.u8()? as usize;
                let v = r.utf8(n)?;
                stack.push(v);
            }
            0x8d => {
                let n = r.len64()?;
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
                let b = r.take(n)?;
                stack.push(Value::Bytes(b.into()));
            }
            b'}' => stack.push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
            b']' => stack.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
            b')' => stack.push(Value::Tuple(Rc::new(Vec::new()))),
            0x8f => stack.push(Value::Set(Rc::new(RefCell::new(Vec::new())))),
            b'l' => {
                let items = pop_mark!(at);
                stack.push(Value::List(Rc::new(RefCell::new(items))));
            }
            b't' => {
                let items = pop_mark!(at);
                stack.push(Value::Tuple(Rc::new(items)));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(PickleError::Malformed {
                        offset: at,
                        msg: "stack underflow".into(),
                    });
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(Rc::new(items)));
            }
            b'd' => {
                let items = pop_mark!(at);
                if items.len() % 2 != 0 {
                    return Err(PickleError::Malformed {
                        offset: at,
                        msg: "odd DICT".into(),
                    });
                }
                let mut d = Vec::new();
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    dict_set(&mut d, k, v);
                }
                stack.push(Value::Dict(Rc::new(RefCell::new(d))));
            }
            0x91 => {
                let items = pop_mark!(at);
                stack.push(Value::Set(Rc::new(RefCell::new(items))));
            }
            b'a' => {
                let v = pop!(at);
                match top!(at) {
                    Value::List(l) => l.borrow_mut().push(v),
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("APPEND to a {}", other.kind()),
                        })
                    }
                }
            }
            b'e' => {
                let items = pop_mark!(at);
                match top!(at) {
                    Value::List(l) => l.borrow_mut().extend(items),
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("APPENDS to a {}", other.kind()),
                        })
                    }
                }
            }
            0x90 => {
                let items = pop_mark!(at);
                match top!(at) {
                    Value::Set(s) => s.borrow_mut().extend(items),
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("ADDITEMS to a {}", other.kind()),
                        })
                    }
                }
            }
            b's' => {
                let v = pop!(at);
                let k = pop!(at);
                match top!(at) {
                    Value::Dict(d) => dict_set(&mut d.borrow_mut(), k, v),
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("SETITEM on a {}", other.kind()),
                        })
                    }
                }
            }
            b'u' => {
                let items = pop_mark!(at);
                if items.len() % 2 != 0 {
                    return Err(PickleError::Malformed {
                        offset: at,
                        msg: "odd SETITEMS".into(),
                    });
                }
                match top!(at) {
                    Value::Dict(d) => {
                        let mut d = d.borrow_mut();
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            dict_set(&mut d, k, v);
                        }
                    }
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("SETITEMS on a {}", other.kind()),
                        })
                    }
                }
            }
            b'c' => {
                // GLOBAL: "module\nname\n" -- the allow-list is enforced here.
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                let v =
                    classify_global(&module, &name, extra_inert).ok_or(PickleError::Forbidden {
                        global: format!("{module}.{name}"),
                        offset: at,
                    })?;
                stack.push(v);
            }
            0x93 => {
                // STACK_GLOBAL
                let name = pop!(at);
                let module = pop!(at);
                let (Value::Str(module), Value::Str(name)) = (&module, &name) else {
                    return Err(PickleError::Malformed {
                        offset: at,
                        msg: "STACK_GLOBAL of non-strings".into(),
                    });
                };
                let v =
                    classify_global(module, name, extra_inert).ok_or(PickleError::Forbidden {
                        global: format!("{module}.{name}"),
                        offset: at,
                    })?;
                stack.push(v);
            }
            b'R' => {
                let args = pop!(at);
                let callable = pop!(at);
                stack.push(apply(callable, args, at)?);
            }
            0x81 => {
                // NEWOBJ: cls.__new__(cls, *args) -- only inert classes get here
                let args = pop!(at);
                let cls = pop!(at);
                match cls {
                    Value::Global(Global::Inert(_)) | Value::Opaque(_) => {
                        stack.push(apply(cls, args, at)?)
                    }
                    Value::Global(Global::OrderedDict) => stack.push(apply(cls, args, at)?),
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("NEWOBJ of a {}", other.kind()),
                        })
                    }
                }
            }
            0x92 => {
                // NEWOBJ_EX
                let _kwargs = pop!(at);
                let args = pop!(at);
                let cls = pop!(at);
                match cls {
                    Value::Global(Global::Inert(_)) | Value::Opaque(_) => {
                        stack.push(apply(cls, args, at)?)
                    }
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("NEWOBJ_EX of a {}", other.kind()),
                        })
                    }
                }
            }
            b'b' => {
                // BUILD: __setstate__ is never called; the state is kept on inert objects and
                // dropped elsewhere (an OrderedDict's `_metadata`, a tensor's python state).
                let state = pop!(at);
                match top!(at) {
                    Value::Opaque(o) => *o.state.borrow_mut() = Some(state),
                    Value::Dict(_) | Value::Tensor(_) | Value::Set(_) | Value::List(_) => {}
                    other => {
                        return Err(PickleError::Malformed {
                            offset: at,
                            msg: format!("BUILD on a {}", other.kind()),
                        })
                    }
                }
            }
            b'Q' => {
                let pid = pop!(at);
                stack.push(persistent_load(&pid, at)?);
            }
            b'q' | b'r' | 0x94 => {
                let idx = match op {
                    b'q' => r.u8()? as u32,
                    b'r' => r.u32()?,
                    _ => memo.len() as u32,
                };
                let v = top!(at).clone();
                memo.insert(idx, v);
            }
            b'p' => {
                let idx: u32 = r
                    .line()?
                    .trim()
                    .parse()
                    .map_err(|_| PickleError::Malformed {
                        offset: at,
                        msg: "bad PUT".into(),
                    })?;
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
                        .map_err(|_| PickleError::Malformed {
                            offset: at,
                            msg: "bad GET".into(),
                        })?,
                };
                let v = memo.get(&idx).cloned().ok_or(PickleError::Malformed {
                    offset: at,
                    msg: format!("memo {idx} not set"),
                })?;
                stack.push(v);
            }
            other => {
                return Err(PickleError::Malformed {
                    offset: at,
                    msg: format!("unsupported pickle opcode 0x{other:02x}"),
                })
            }
        }
    }
}
