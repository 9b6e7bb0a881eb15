//! Checking a checkpoint against a contract, and writing safetensors.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::contract::{is_buffer, Contract, Model};
use crate::reader::{read_checkpoint_with, Checkpoint, ReadOptions, Tensor, TensorData};
use crate::{Error, Result};

/// The key mapping besides identity (our Burn module paths mirror the mmdet/mmdet3d keys):
/// checkpoint keys ending with the suffix are checked (shape) if present, optional, and not written.
pub const KEY_RULES: &[(&str, &str)] = &[(
    ".num_batches_tracked",
    "BatchNorm's step counter: training-only, Burn's BatchNorm has none",
)];

/// A wrapper prefix stripped when *every* key has it (`torch.nn.DataParallel` checkpoints).
const STRIP_PREFIXES: &[&str] = &["module."];

fn dropped(key: &str) -> bool {
    KEY_RULES.iter().any(|(suffix, _)| key.ends_with(suffix))
}

/// A checkpoint tensor under its output name.
#[derive(Clone, Debug)]
pub struct MappedTensor<'a> {
    pub name: String,
    pub tensor: &'a Tensor,
}

/// Every way a checkpoint differs from a contract.
#[derive(Clone, Debug, Default)]
pub struct MismatchReport {
    pub source: PathBuf,
    /// The contract's model.
    pub expected_model: String,
    /// "this looks like <other model> (keys ...), not <expected>" when the keys fit another model.
    pub looks_like: Option<String>,
    /// Contract keys absent from the checkpoint, with their expected shapes.
    pub missing: Vec<(String, Vec<usize>)>,
    /// Checkpoint keys the contract does not have, with their shapes.
    pub unexpected: Vec<(String, Vec<usize>)>,
    /// (key, expected shape, found shape).
    pub misshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
}

fn dims(s: &[usize]) -> String {
    format!("{s:?}")
}

impl std::fmt::Display for MismatchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{}: does not match {}: {} missing, {} unexpected, {} mis-shaped key(s)",
            self.source.display(),
            self.expected_model,
            self.missing.len(),
            self.unexpected.len(),
            self.misshaped.len()
        )?;
        if let Some(l) = &self.looks_like {
            writeln!(f, "{l}")?;
        }
        if !self.missing.is_empty() {
            writeln!(f, "missing ({}):", self.missing.len())?;
            for (k, s) in &self.missing {
                writeln!(f, "  {k}\t{}", dims(s))?;
            }
        }
        if !self.unexpected.is_empty() {
            writeln!(f, "unexpected ({}):", self.unexpected.len())?;
            for (k, s) in &self.unexpected {
                writeln!(f, "  {k}\t{}", dims(s))?;
            }
        }
        if !self.misshaped.is_empty() {
            writeln!(f, "mis-shaped ({}):", self.misshaped.len())?;
            for (k, want, got) in &self.misshaped {
                writeln!(f, "  {k}\texpected {}, found {}", dims(want), dims(got))?;
            }
        }
        Ok(())
    }
}

/// The checkpoint's key names after stripping a wrapper prefix.
fn normalised_names(ckpt: &Checkpoint) -> Vec<(String, &Tensor)> {
    let prefix = STRIP_PREFIXES
        .iter()
        .find(|p| !ckpt.tensors.is_empty() && ckpt.tensors.iter().all(|t| t.name.starts_with(**p)));
    ckpt.tensors
        .iter()
        .map(|t| {
            let name = match prefix {
                Some(p) => t.name[p.len()..].to_string(),
                None => t.name.clone(),
            };
            (name, t)
        })
        .collect()
}

/// Jaccard similarity of two key sets.
fn similarity(a: &HashSet<&str>, b: &HashSet<&str>) -> f64 {
    let inter = a.intersection(b).count();
    let union = a.len() + b.len() - inter;
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

/// Distinct two-segment key groups, in order ("backbone.layer1", "rpn_head.rpn_conv", ...).
fn key_groups(names: &[String], n: usize) -> String {
    let mut groups: Vec<String> = Vec::new();
    for k in names {
        let g: Vec<&str> = k.split('.').take(2).collect();
        let g = g.join(".");
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    let shown: Vec<String> = groups.iter().take(n).map(|g| format!("{g}...")).collect();
    let mut s = shown.join(", ");
    if groups.len() > n {
        s.push_str(&format!(", and {} more groups", groups.len() - n));
    }
    s
}

/// Checks every key and shape of `ckpt` against `contract`; on success, the tensors to write
/// under their output names, in contract order.
pub fn check<'a>(ckpt: &'a Checkpoint, contract: &Contract) -> Result<Vec<MappedTensor<'a>>> {
    let names = normalised_names(ckpt);
    let by_name: HashMap<&str, &Tensor> = names.iter().map(|(n, t)| (n.as_str(), *t)).collect();
    let mut report = MismatchReport {
        source: ckpt.path.clone(),
        expected_model: contract.description.clone(),
        ..Default::default()
    };
    let mut out = Vec::new();
    for e in &contract.entries {
        match by_name.get(e.key.as_str()) {
            None if dropped(&e.key) => {}
            None => report.missing.push((e.key.clone(), e.shape.clone())),
            Some(t) if t.shape != e.shape => {
                report
                    .misshaped
                    .push((e.key.clone(), e.shape.clone(), t.shape.clone()))
            }
            Some(_) if dropped(&e.key) => {}
            Some(t) => out.push(MappedTensor {
                name: e.key.clone(),
                tensor: t,
            }),
        }
    }
    for (n, t) in &names {
        if contract.get(n).is_none() {
            report.unexpected.push((n.clone(), t.shape.clone()));
        }
    }
    if report.missing.is_empty() && report.unexpected.is_empty() && report.misshaped.is_empty() {
        return Ok(out);
    }
    // Which model do these keys belong to?
    let ck: HashSet<&str> = names.iter().map(|(n, _)| n.as_str()).collect();
    let own: HashSet<&str> = contract.entries.iter().map(|e| e.key.as_str()).collect();
    let own_sim = similarity(&ck, &own);
    let mut best: Option<(f64, Model)> = None;
    for m in Model::ALL {
        let c = m.contract();
        if c.name == contract.name {
            continue;
        }
        let keys: HashSet<&str> = c.entries.iter().map(|e| e.key.as_str()).collect();
        let s = similarity(&ck, &keys);
        // clearly another model: most of its keys, and clearly more than the requested one's
        if s >= 0.5 && s >= own_sim + 0.25 && best.is_none_or(|(b, _)| s > b) {
            best = Some((s, m));
        }
    }
    let ck_names: Vec<String> = names.iter().map(|(n, _)| n.clone()).collect();
    report.looks_like = match best {
        Some((s, m)) => Some(format!(
            "this looks like {} (keys {}; {:.0}% of its keys match), not {}: wrong checkpoint for \
             this model?",
            m.description(),
            key_groups(&ck_names, 6),
            100.0 * s,
            contract.description
        )),
        None if own_sim < 0.5 => Some(format!(
            "this looks like none of the known models (keys {}), not {}",
            key_groups(&ck_names, 6),
            contract.description
        )),
        None => None,
    };
    Err(Error::Mismatch(Box::new(report)))
}

/// What [`convert`] did.
#[derive(Clone, Debug)]
pub struct Summary {
    pub source: PathBuf,
    pub output: PathBuf,
    pub sha256: String,
    pub model: String,
    pub source_format: String,
    /// Tensors written.
    pub tensors: usize,
    /// Values written.
    pub values: u64,
    /// Trainable parameters written (values except BatchNorm running statistics).
    pub parameters: u64,
    /// Checkpoint keys checked but not written (see [`KEY_RULES`]).
    pub dropped: Vec<String>,
    pub notes: Vec<String>,
    /// The safetensors metadata written.
    pub metadata: HashMap<String, String>,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "model:        {}", self.model)?;
        writeln!(
            f,
            "source:       {} ({})",
            self.source.display(),
            self.source_format
        )?;
        writeln!(f, "sha256:       {}", self.sha256)?;
        writeln!(
            f,
            "tensors:      {} written, {} dropped (num_batches_tracked)",
            self.tensors,
            self.dropped.len()
        )?;
        writeln!(
            f,
            "parameters:   {} (plus {} BatchNorm running statistics)",
            self.parameters,
            self.values - self.parameters
        )?;
        for n in &self.notes {
            writeln!(f, "note:         {n}")?;
        }
        write!(f, "output:       {}", self.output.display())
    }
}

/// Reads, checks and writes: `input` (.pth) -> `output` (.safetensors).
pub fn convert(
    input: impl AsRef<Path>,
    contract: &Contract,
    output: impl AsRef<Path>,
) -> Result<Summary> {
    convert_with(input, contract, output, &ReadOptions::default())
}

/// [`convert`] with reading options.
pub fn convert_with(
    input: impl AsRef<Path>,
    contract: &Contract,
    output: impl AsRef<Path>,
    opts: &ReadOptions,
) -> Result<Summary> {
    let output = output.as_ref();
    let ckpt = read_checkpoint_with(input, opts)?;
    let mapped = check(&ckpt, contract)?;
    let names = normalised_names(&ckpt);
    let dropped_keys: Vec<String> = names
        .iter()
        .filter(|(n, _)| dropped(n))
        .map(|(n, _)| n.clone())
        .collect();

    let mut buffers: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut dtypes: Vec<&str> = Vec::new();
    let mut values = 0u64;
    let mut parameters = 0u64;
    for m in &mapped {
        let t = m.tensor;
        let (dt, bytes) = match &t.data {
            TensorData::F32(v) => (
                safetensors::Dtype::F32,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            TensorData::I64(v) => (
                safetensors::Dtype::I64,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
        };
        if !dtypes.contains(&t.dtype.torch_name()) {
            dtypes.push(t.dtype.torch_name());
        }
        values += t.numel() as u64;
        if !is_buffer(&m.name) {
            parameters += t.numel() as u64;
        }
        buffers.push((m.name.clone(), dt, t.shape.clone(), bytes));
    }
    let widened = dtypes
        .iter()
        .any(|d| matches!(*d, "float16" | "bfloat16" | "float64"));
    let file_name = ckpt
        .path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let mut metadata: HashMap<String, String> = HashMap::new();
    metadata.insert("format".into(), "pt".into());
    metadata.insert("model".into(), contract.name.clone());
    metadata.insert("model_description".into(), contract.description.clone());
    metadata.insert("source_file".into(), file_name);
    metadata.insert("source_sha256".into(), ckpt.sha256.clone());
    metadata.insert("source_format".into(), ckpt.format.to_string());
    metadata.insert(
        "torch_dtype".into(),
        if widened {
            format!("{} (floats written as float32)", dtypes.join(","))
        } else {
            dtypes.join(",")
        },
    );
    metadata.insert(
        "converter".into(),
        format!("hlcf-weights-convert {}", env!("CARGO_PKG_VERSION")),
    );
    metadata.insert(
        "key_mapping".into(),
        "identity; dropped: *.num_batches_tracked".into(),
    );

    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = buffers
        .iter()
        .map(|(n, dt, shape, bytes)| {
            safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::Output {
                    path: output.to_path_buf(),
                    msg: e.to_string(),
                })
        })
        .collect::<Result<_>>()?;
    write_atomic(output, views, metadata.clone())?;
    Ok(Summary {
        source: ckpt.path.clone(),
        output: output.to_path_buf(),
        sha256: ckpt.sha256.clone(),
        model: contract.description.clone(),
        source_format: ckpt.format.to_string(),
        tensors: mapped.len(),
        values,
        parameters,
        dropped: dropped_keys,
        notes: ckpt.notes.clone(),
        metadata,
    })
}

/// Writes to a temporary file beside `output`, syncs, then renames over it.
fn write_atomic(
    output: &Path,
    views: Vec<(String, safetensors::tensor::TensorView<'_>)>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let out_err = |msg: String| Error::Output {
        path: output.to_path_buf(),
        msg,
    };
    let dir = match output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = output
        .file_name()
        .ok_or_else(|| out_err("no file name".into()))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        // serialize in memory and create the file ourselves: safetensors' own writer goes
        // through a private temporary file, which would leave the output readable by its
        // owner only (0600) instead of following the umask like every other file we write
        let bytes =
            safetensors::serialize(views, Some(metadata)).map_err(|e| out_err(e.to_string()))?;
        let mut f = std::fs::File::create(&tmp).map_err(|e| out_err(e.to_string()))?;
        std::io::Write::write_all(&mut f, &bytes)
            .and_then(|_| f.sync_all())
            .map_err(|e| out_err(e.to_string()))?;
        std::fs::rename(&tmp, output).map_err(|e| out_err(e.to_string()))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
