use crate::{Error, Result};
use std::path::Path;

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
