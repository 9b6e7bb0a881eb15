//! A minimal safetensors reader and writer for tests (the format: u64 header length, JSON
//! header, raw little-endian data): fixtures from the reference generators, edited checkpoints.

use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct St {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

impl St {
    pub fn f32(shape: &[usize], v: &[f32]) -> St {
        St { dtype: "F32".into(), shape: shape.to_vec(), bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// Values as f32 (F32, F64, I32, I64 accepted).
    pub fn to_f32(&self) -> Vec<f32> {
        match self.dtype.as_str() {
            "F32" => self.bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(),
            "F64" => self.bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "I32" => self.bytes.chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "I64" => self.bytes.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            d => panic!("dtype {d}"),
        }
    }
    /// Values as f64 (F64 exactly; F32 widened).
    pub fn to_f64(&self) -> Vec<f64> {
        match self.dtype.as_str() {
            "F64" => self.bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect(),
            _ => self.to_f32().into_iter().map(f64::from).collect(),
        }
    }
    /// Values as i64 (integer dtypes only).
    pub fn to_i64(&self) -> Vec<i64> {
        match self.dtype.as_str() {
            "I32" => self.bytes.chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().unwrap()) as i64).collect(),
            "I64" => self.bytes.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect(),
            d => panic!("dtype {d} is not an integer"),
        }
    }
}

pub fn read_safetensors(path: &Path) -> BTreeMap<String, St> {
    parse_safetensors(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

/// The tensors of a safetensors file's bytes (a checkpoint made in memory).
pub fn parse_safetensors(data: &[u8]) -> BTreeMap<String, St> {
    let n = u64::from_le_bytes(data[0..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&data[8..8 + n]).unwrap();
    let body = &data[8 + n..];
    let mut out = BTreeMap::new();
    for (k, v) in header.as_object().unwrap() {
        if k == "__metadata__" {
            continue;
        }
        let off = v["data_offsets"].as_array().unwrap();
        let (a, b) = (off[0].as_u64().unwrap() as usize, off[1].as_u64().unwrap() as usize);
        out.insert(
            k.clone(),
            St {
                dtype: v["dtype"].as_str().unwrap().to_string(),
                shape: v["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect(),
                bytes: body[a..b].to_vec(),
            },
        );
    }
    out
}

pub fn safetensors_bytes(tensors: &BTreeMap<String, St>) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut body = Vec::new();
    for (k, t) in tensors {
        let a = body.len();
        body.extend_from_slice(&t.bytes);
        header.insert(
            k.clone(),
            serde_json::json!({"dtype": t.dtype, "shape": t.shape, "data_offsets": [a, body.len()]}),
        );
    }
    let mut h = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap();
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend(body);
    out
}

