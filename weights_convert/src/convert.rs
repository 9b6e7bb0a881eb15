//! Checking a checkpoint against a contract, and writing safetensors.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::contract::{builtin_contracts, is_buffer, Contract};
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

pub(crate) fn dropped(key: &str) -> bool {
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
    /// "this looks like <other model> (keys ...), not <expected>" when the keys fit another model
    /// (or its shapes fit another variant of the same keys), "this looks like none of the known
    /// models" when the keys fit no model.
    pub looks_like: Option<String>,
    /// The names ([`Contract::name`], the `--model` names for the built-in ones) of the models
    /// `looks_like` names: one, or several the checkpoint fits equally well; empty if none.
    pub looks_like_models: Vec<String>,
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

/// Distinct two-segment key groups, in order ("backbone.layer1", "rpn_head.rpn_conv", ...).
fn key_groups(names: &[String], n: usize) -> String {
    let mut groups: Vec<String> = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    for k in names {
        let g: Vec<&str> = k.split('.').take(2).collect();
        let g = g.join(".");
        if seen.insert(g.clone()) {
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

/// Tensors holding NaN or infinite values, refused by [`check`]: such weights silently poison
/// every output.
#[derive(Clone, Debug, Default)]
pub struct NonFinite {
    pub source: PathBuf,
    /// (output key, number of non-finite values, number of values, index of the first, that
    /// value), in contract order.
    pub tensors: Vec<(String, usize, usize, usize, f32)>,
}

impl std::fmt::Display for NonFinite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} tensor(s) hold NaN or infinite values (they would silently poison every \
             output); refusing:",
            self.source.display(),
            self.tensors.len()
        )?;
        for (k, bad, n, first, v) in self.tensors.iter().take(20) {
            write!(
                f,
                "\n  {k}: {bad} of {n} value(s), the first at element {first} ({v})"
            )?;
        }
        if self.tensors.len() > 20 {
            write!(f, "\n  ... and {} more", self.tensors.len() - 20)?;
        }
        Ok(())
    }
}

/// Checks every key and shape of `ckpt` against `contract`, then that every floating-point
/// tensor to write is finite; on success, the tensors to write under their output names, in
/// contract order. A refusal names the built-in model the checkpoint fits instead, if one does
/// ([`MismatchReport::looks_like`]).
pub fn check<'a>(ckpt: &'a Checkpoint, contract: &Contract) -> Result<Vec<MappedTensor<'a>>> {
    check_among(ckpt, contract, builtin_contracts())
}

/// [`check`], with the models a refused checkpoint is compared with given as `known` instead of
/// the built-in ones (e.g. shape-reduced variants of them). A `known` contract with the name of
/// `contract` is skipped.
pub fn check_among<'a>(
    ckpt: &'a Checkpoint,
    contract: &Contract,
    known: &[Contract],
) -> Result<Vec<MappedTensor<'a>>> {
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
    let contract_keys: HashSet<&str> = contract.entries.iter().map(|e| e.key.as_str()).collect();
    for (n, t) in &names {
        if !contract_keys.contains(n.as_str()) {
            report.unexpected.push((n.clone(), t.shape.clone()));
        }
    }
    if report.missing.is_empty() && report.unexpected.is_empty() && report.misshaped.is_empty() {
        let mut bad = NonFinite {
            source: ckpt.path.clone(),
            tensors: Vec::new(),
        };
        for m in &out {
            let Some(v) = m.tensor.f32_data() else {
                continue;
            };
            let mut count = 0;
            let mut first = None;
            for (i, x) in v.iter().enumerate() {
                if !x.is_finite() {
                    count += 1;
                    first.get_or_insert((i, *x));
                }
            }
            if let Some((i, x)) = first {
                bad.tensors.push((m.name.clone(), count, v.len(), i, x));
            }
        }
        if !bad.tensors.is_empty() {
            return Err(Error::NonFinite(Box::new(bad)));
        }
        return Ok(out);
    }
    let (looks_like, models) = identify(&names, contract, known);
    report.looks_like = looks_like;
    report.looks_like_models = models;
    Err(Error::Mismatch(Box::new(report)))
}

/// How well a checkpoint's keys and shapes fit one contract.
struct Fit<'c> {
    contract: &'c Contract,
    /// Jaccard similarity of the two key sets.
    keys: f64,
    /// How many of the contract's keys the checkpoint has with the contract's shape.
    shapes: usize,
}

fn fit<'c>(ck: &HashMap<&str, &[usize]>, contract: &'c Contract) -> Fit<'c> {
    let mut common = 0usize;
    let mut shapes = 0usize;
    for e in &contract.entries {
        if let Some(s) = ck.get(e.key.as_str()) {
            common += 1;
            shapes += usize::from(*s == e.shape.as_slice());
        }
    }
    let union = ck.len() + contract.entries.len() - common;
    Fit {
        contract,
        keys: if union == 0 {
            0.0
        } else {
            common as f64 / union as f64
        },
        shapes,
    }
}

/// The candidates that fit best by `rank` (all of them when several tie).
fn best<'f, 'c, K: PartialOrd + Copy>(
    candidates: &[&'f Fit<'c>],
    rank: impl Fn(&Fit<'c>) -> K,
) -> Vec<&'f Fit<'c>> {
    let mut top: Vec<&'f Fit<'c>> = Vec::new();
    for &f in candidates {
        match top.first().map(|t| rank(f).partial_cmp(&rank(t))) {
            None => top.push(f),
            Some(Some(std::cmp::Ordering::Greater)) => top = vec![f],
            Some(Some(std::cmp::Ordering::Equal)) => top.push(f),
            _ => {}
        }
    }
    top
}

fn joined(fits: &[&Fit<'_>], part: impl Fn(&Contract) -> String) -> String {
    let parts: Vec<String> = fits.iter().map(|f| part(f.contract)).collect();
    parts.join(" or ")
}

/// Which model a refused checkpoint belongs to, among `known`: the line for
/// [`MismatchReport::looks_like`] and the models it names.
///
/// - Another network: a model with most of the checkpoint's keys (Jaccard >= 0.5) and clearly
///   more than the requested one (by 0.25); ties go to the one whose shapes fit more keys.
/// - Another variant of the same network: a model whose keys fit at least as well as the
///   requested one's and whose shapes fit more keys (the release's 4-anchor Faster R-CNN given
///   with the stock 3-anchor contract: 654 against 650).
/// - Neither, and under half the requested model's keys: none of the known models.
fn identify(
    names: &[(String, &Tensor)],
    contract: &Contract,
    known: &[Contract],
) -> (Option<String>, Vec<String>) {
    let ck: HashMap<&str, &[usize]> = names
        .iter()
        .map(|(n, t)| (n.as_str(), t.shape.as_slice()))
        .collect();
    let own = fit(&ck, contract);
    let others: Vec<Fit<'_>> = known
        .iter()
        .filter(|c| c.name != contract.name)
        .map(|c| fit(&ck, c))
        .collect();
    let ck_names: Vec<String> = names.iter().map(|(n, _)| n.clone()).collect();
    let model_names = |fits: &[&Fit<'_>]| -> Vec<String> {
        fits.iter().map(|f| f.contract.name.clone()).collect()
    };

    let by_keys: Vec<&Fit<'_>> = others
        .iter()
        .filter(|f| f.keys >= 0.5 && f.keys >= own.keys + 0.25)
        .collect();
    let top = best(&by_keys, |f| (f.keys, f.shapes));
    if !top.is_empty() {
        let line = format!(
            "this looks like {} (keys {}; {:.0}% of its keys match), not {}: wrong checkpoint \
             for this model? (--model {})",
            joined(&top, |c| c.description.clone()),
            key_groups(&ck_names, 6),
            100.0 * top[0].keys,
            contract.description,
            joined(&top, |c| c.name.clone()),
        );
        return (Some(line), model_names(&top));
    }

    let by_shapes: Vec<&Fit<'_>> = others
        .iter()
        .filter(|f| f.keys >= 0.5 && f.keys >= own.keys && f.shapes > own.shapes)
        .collect();
    let top = best(&by_shapes, |f| (f.shapes, f.keys));
    if !top.is_empty() {
        // keys whose checkpoint shape is the candidate's and not the requested model's
        let wanted: HashMap<&str, &[usize]> = contract
            .entries
            .iter()
            .map(|e| (e.key.as_str(), e.shape.as_slice()))
            .collect();
        let examples: Vec<String> = top[0]
            .contract
            .entries
            .iter()
            .filter_map(|e| {
                let found = *ck.get(e.key.as_str())?;
                let own_shape = *wanted.get(e.key.as_str())?;
                (found == e.shape.as_slice() && found != own_shape)
                    .then(|| format!("{} is {}, not {}", e.key, dims(found), dims(own_shape)))
            })
            .take(2)
            .collect();
        let line = format!(
            "this looks like {}, not {}: its shapes fit {} of that model's {} keys, against {} of \
             this one's {}{}{}: a checkpoint of the other variant? (--model {})",
            joined(&top, |c| c.description.clone()),
            contract.description,
            top[0].shapes,
            top[0].contract.entries.len(),
            own.shapes,
            contract.entries.len(),
            if examples.is_empty() { "" } else { "; " },
            examples.join("; "),
            joined(&top, |c| c.name.clone()),
        );
        return (Some(line), model_names(&top));
    }

    if own.keys < 0.5 {
        let line = format!(
            "this looks like none of the known models (keys {}), not {}",
            key_groups(&ck_names, 6),
            contract.description
        );
        return (Some(line), Vec::new());
    }
    (None, Vec::new())
}

/// What [`convert`] (or [`convert_to_bytes`]) did.
#[derive(Clone, Debug)]
pub struct Summary {
    pub source: PathBuf,
    /// The file written; `None` for [`convert_to_bytes`].
    pub output: Option<PathBuf>,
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
        match &self.output {
            Some(o) => write!(f, "output:       {}", o.display()),
            None => write!(f, "output:       (in memory)"),
        }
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
    let (bytes, mut summary) = convert_to_bytes_with(input.as_ref(), contract, opts)?;
    write_atomic(output, &bytes)?;
    summary.output = Some(output.to_path_buf());
    Ok(summary)
}

/// Reads and checks `input` (.pth) like [`convert`], and returns the safetensors file's bytes
/// (the same bytes `convert` writes) instead of writing them: for callers that load the weights
/// directly. Nothing is written anywhere; [`Summary::output`] is `None`.
pub fn convert_to_bytes(input: &Path, contract: &Contract) -> Result<(Vec<u8>, Summary)> {
    convert_to_bytes_with(input, contract, &ReadOptions::default())
}

/// [`convert_to_bytes`] with reading options.
pub fn convert_to_bytes_with(
    input: &Path,
    contract: &Contract,
    opts: &ReadOptions,
) -> Result<(Vec<u8>, Summary)> {
    let ckpt = read_checkpoint_with(input, opts)?;
    let mapped = check(&ckpt, contract)?;
    let names = normalised_names(&ckpt);
    let dropped_keys: Vec<String> = names
        .iter()
        .filter(|(n, _)| dropped(n))
        .map(|(n, _)| n.clone())
        .collect();

    let mut dtypes: Vec<&str> = Vec::new();
    let mut values = 0u64;
    let mut parameters = 0u64;
    let buffers: Vec<(safetensors::Dtype, Cow<'_, [u8]>)> = mapped
        .iter()
        .map(|m| match &m.tensor.data {
            TensorData::F32(v) => (safetensors::Dtype::F32, le_bytes_f32(v)),
            TensorData::I64(v) => (safetensors::Dtype::I64, le_bytes_i64(v)),
        })
        .collect();
    let mut views: Vec<(String, safetensors::tensor::TensorView<'_>)> = Vec::new();
    for (m, (dt, bytes)) in mapped.iter().zip(&buffers) {
        let t = m.tensor;
        if !dtypes.contains(&t.dtype.torch_name()) {
            dtypes.push(t.dtype.torch_name());
        }
        values += t.numel() as u64;
        if !is_buffer(&m.name) {
            parameters += t.numel() as u64;
        }
        let view =
            safetensors::tensor::TensorView::new(*dt, t.shape.clone(), bytes).map_err(|e| {
                Error::Format {
                    path: ckpt.path.clone(),
                    msg: format!("tensor `{}`: cannot be written as safetensors: {e}", m.name),
                }
            })?;
        views.push((m.name.clone(), view));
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
    let bytes =
        safetensors::serialize(views, Some(metadata.clone())).map_err(|e| Error::Format {
            path: ckpt.path.clone(),
            msg: format!("cannot serialise as safetensors: {e}"),
        })?;
    let summary = Summary {
        source: ckpt.path.clone(),
        output: None,
        sha256: ckpt.sha256.clone(),
        model: contract.description.clone(),
        source_format: ckpt.format.to_string(),
        tensors: mapped.len(),
        values,
        parameters,
        dropped: dropped_keys,
        notes: ckpt.notes.clone(),
        metadata,
    };
    Ok((bytes, summary))
}

/// The values' little-endian bytes: borrowed on little-endian hosts (no copy of the weights).
fn le_bytes_f32(v: &[f32]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        Cow::Borrowed(bytemuck::cast_slice(v))
    } else {
        Cow::Owned(v.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
}

fn le_bytes_i64(v: &[i64]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        Cow::Borrowed(bytemuck::cast_slice(v))
    } else {
        Cow::Owned(v.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
}

/// Writes `bytes` to a temporary file beside `output`, syncs, then renames it over `output`.
/// The temporary is created exclusively (`O_EXCL`, so never through a planted symlink, never
/// truncating anything) under a random name; it is removed on failure. Its mode is 0666 before
/// the umask, like any new file (not the private 0600 of temporaries, nor safetensors' writer).
fn write_atomic(output: &Path, bytes: &[u8]) -> Result<()> {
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
    let prefix = format!(".{}.", name.to_string_lossy());
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let mut tmp = builder.tempfile_in(&dir).map_err(|e| {
        out_err(format!(
            "cannot create a temporary file in {}: {e}",
            dir.display()
        ))
    })?;
    std::io::Write::write_all(&mut tmp, bytes)
        .and_then(|_| tmp.as_file().sync_all())
        .map_err(|e| out_err(e.to_string()))?;
    tmp.persist(output)
        .map_err(|e| out_err(e.error.to_string()))?;
    Ok(())
}
