use crate::{Error, Result};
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
    let mut ids = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let n: u64 = t.parse().map_err(|_| Error::line(path, i + 1, format!("'{t}' is not a frame id")))?;
        ids.push(format!("{n:06}"));
    }
    Ok(ids)
}
