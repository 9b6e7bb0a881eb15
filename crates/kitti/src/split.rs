use crate::{Error, Result};
use std::collections::HashMap;
use std::path::Path;

/// The frame ids of a folder of `<id>.txt` files, sorted.
pub fn list_ids(dir: &Path) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::file(dir, format!("cannot list: {e}")))?;
    let mut ids = Vec::new();
    for e in rd {
        let e = e.map_err(|e| Error::file(dir, format!("cannot list: {e}")))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(stem) = name.strip_suffix(".txt") {
            if e.path().is_file() {
                ids.push(stem.to_string());
            }
        }
    }
    ids.sort();
    Ok(ids)
}

/// An ImageSets split file: one frame id a line. Ids come back zero-padded to 6 digits.
pub fn read_split(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, format!("cannot read split file: {e}")))?;
    parse_split(&text, path)
}

/// Parse a split file's text; `path` names it in errors. A frame listed twice is an error: it
/// would count twice in an evaluation.
pub fn parse_split(text: &str, path: &Path) -> Result<Vec<String>> {
    let mut ids = Vec::new();
    let mut seen: HashMap<u64, usize> = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        // Digits only: `u64::from_str` would also take a sign ("+5").
        let n: u64 = Some(t)
            .filter(|t| t.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|t| t.parse().ok())
            .ok_or_else(|| Error::line(path, i + 1, format!("'{t}' is not a frame id")))?;
        if let Some(first) = seen.insert(n, i + 1) {
            return Err(Error::line(path, i + 1, format!("frame {n:06} is listed twice (first on line {first})")));
        }
        ids.push(format!("{n:06}"));
    }
    Ok(ids)
}
