//! Crafting `torch.save`-style files in tests: a protocol-2 pickle writer that emits exactly the
//! opcodes torch's pickler uses for a state_dict (see `tests/fixtures/*.pth` from the real torch),
//! and the zip layout `<prefix>/data.pkl`, `<prefix>/data/<key>`, `<prefix>/version`.
#![allow(dead_code)]

use std::io::Write;
use std::path::Path;

#[derive(Default)]
pub struct Pickle(pub Vec<u8>);

impl Pickle {
    pub fn new() -> Self {
        Pickle(vec![0x80, 2])
    }
    pub fn op(&mut self, b: &[u8]) -> &mut Self {
        self.0.extend_from_slice(b);
        self
    }
    pub fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.0.push(b'c');
        self.0
            .extend_from_slice(format!("{module}\n{name}\n").as_bytes());
        self
    }
    pub fn stack_global(&mut self, module: &str, name: &str) -> &mut Self {
        self.str(module).str(name).op(&[0x93])
    }
    pub fn str(&mut self, s: &str) -> &mut Self {
        self.0.push(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
        self
    }
    pub fn int(&mut self, v: i64) -> &mut Self {
        self.0.push(b'J');
        self.0.extend_from_slice(&(v as i32).to_le_bytes());
        self
    }
    pub fn ints(&mut self, v: &[usize]) -> &mut Self {
        self.op(b"(");
        for &x in v {
            self.int(x as i64);
        }
        self.op(b"t")
    }
    pub fn mark(&mut self) -> &mut Self {
        self.op(b"(")
    }
    pub fn stop(&mut self) -> Vec<u8> {
        self.0.push(b'.');
        std::mem::take(&mut self.0)
    }
    /// `torch._utils._rebuild_tensor_v2(('storage', torch.<class>, key, 'cpu', numel), offset,
    /// shape, stride, False, OrderedDict())`
    pub fn tensor(&mut self, t: &CraftTensor) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.mark();
        self.mark()
            .str("storage")
            .global("torch", t.class)
            .str(&t.key)
            .str("cpu")
            .int(t.numel as i64);
        self.op(b"t").op(b"Q");
        self.int(t.offset as i64)
            .ints(&t.shape)
            .ints(&t.stride)
            .op(&[0x89]);
        self.global("collections", "OrderedDict").op(b")R");
        self.op(b"tR")
    }
}

/// A tensor to craft: storage `key` of `numel` elements of `class` (e.g. "FloatStorage").
#[derive(Clone, Debug)]
pub struct CraftTensor {
    pub name: String,
    pub class: &'static str,
    pub key: String,
    pub numel: usize,
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

impl CraftTensor {
    /// A contiguous f32 tensor with its own storage.
    pub fn f32(name: &str, key: &str, shape: &[usize]) -> Self {
        let mut stride = vec![1; shape.len()];
        for i in (0..shape.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * shape[i + 1];
        }
        CraftTensor {
            name: name.into(),
            class: "FloatStorage",
            key: key.into(),
            numel: shape.iter().product(),
            offset: 0,
            shape: shape.to_vec(),
            stride,
        }
    }
}

/// The pickle of `{"meta": {...}, "state_dict": OrderedDict(tensors)}` (or a bare OrderedDict).
pub fn state_dict_pickle(tensors: &[CraftTensor], wrapped: bool) -> Vec<u8> {
    let mut p = Pickle::new();
    if wrapped {
        p.op(b"}(")
            .str("meta")
            .op(b"}")
            .str("epoch")
            .int(12)
            .op(b"s")
            .str("state_dict");
    }
    p.global("collections", "OrderedDict").op(b")R(");
    for t in tensors {
        p.str(&t.name).tensor(t);
    }
    p.op(b"u");
    if wrapped {
        p.op(b"u");
    }
    p.stop()
}

/// Writes a torch-style zip: `<prefix>/data.pkl`, `<prefix>/data/<key>` ..., `<prefix>/version`.
pub fn write_zip(path: &Path, prefix: &str, pkl: &[u8], storages: &[(String, Vec<u8>)]) {
    let f = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(f);
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file(format!("{prefix}/data.pkl"), opts).unwrap();
    z.write_all(pkl).unwrap();
    z.start_file(format!("{prefix}/byteorder"), opts).unwrap();
    z.write_all(b"little").unwrap();
    for (k, data) in storages {
        z.start_file(format!("{prefix}/data/{k}"), opts).unwrap();
        z.write_all(data).unwrap();
    }
    z.start_file(format!("{prefix}/version"), opts).unwrap();
    z.write_all(b"3\n").unwrap();
    z.finish().unwrap();
}

/// A checkpoint whose tensors are filled with `value_of(tensor index, element index)`.
pub fn write_checkpoint(path: &Path, tensors: &[CraftTensor], wrapped: bool) {
    let pkl = state_dict_pickle(tensors, wrapped);
    let storages: Vec<(String, Vec<u8>)> = tensors
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let data: Vec<u8> = (0..t.numel)
                .flat_map(|j| (i as f32 + j as f32 * 0.5).to_le_bytes())
                .collect();
            (t.key.clone(), data)
        })
        .collect();
    write_zip(path, "archive", &pkl, &storages);
}

/// Copies a zip, letting `edit` drop (None) or replace entries.
pub fn rewrite_zip(src: &Path, dst: &Path, edit: impl Fn(&str, Vec<u8>) -> Option<Vec<u8>>) {
    use std::io::Read;
    let mut a = zip::ZipArchive::new(std::fs::File::open(src).unwrap()).unwrap();
    let mut z = zip::ZipWriter::new(std::fs::File::create(dst).unwrap());
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..a.len() {
        let mut f = a.by_index(i).unwrap();
        let name = f.name().to_string();
        let mut buf = Vec::new();
        f.read_to_end(&mut buf).unwrap();
        if let Some(data) = edit(&name, buf) {
            z.start_file(name, opts).unwrap();
            z.write_all(&data).unwrap();
        }
    }
    z.finish().unwrap();
}

/// Keys and shapes of a TSV contract.
pub fn tsv_keys(text: &str) -> Vec<(String, Vec<usize>)> {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (k, s) = l.split_once('\t').unwrap();
            let dims = s
                .trim_matches(|c| c == '[' || c == ']')
                .split(',')
                .filter(|d| !d.trim().is_empty())
                .map(|d| d.trim().parse().unwrap())
                .collect();
            (k.to_string(), dims)
        })
        .collect()
}
