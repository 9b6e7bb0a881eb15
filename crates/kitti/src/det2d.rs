//! The one-line-per-box 2D detection format of Frustum PointNets' released detections:
//! `<image path> <class id> <score> <xmin> <ymin> <xmax> <ymax>`, class ids 1 Pedestrian,
//! 2 Car, 3 Cyclist. The frame id is the image file's stem.

use crate::error::parse_f64;
use crate::{Error, Result};
use geometry::{Box2d, Class, Det2d};
use std::collections::BTreeMap;
use std::path::Path;

/// Detections grouped by frame id (zero-padded, as the image file stem).
pub type Det2dFrame = BTreeMap<String, Vec<Det2d>>;

pub fn read_det2d_lines(path: &Path) -> Result<Det2dFrame> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    parse_det2d_lines(&text, path)
}

/// Parse such a file's text; `path` names it in errors.
pub fn parse_det2d_lines(text: &str, path: &Path) -> Result<Det2dFrame> {
    let mut out: Det2dFrame = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.is_empty() {
            continue;
        }
        if tok.len() != 7 {
            return Err(Error::line(path, ln, format!("{} fields, expected 7: <image> <class id> <score> <xmin> <ymin> <xmax> <ymax>", tok.len())));
        }
        let id = Path::new(tok[0])
            .file_stem()
            .map(|s| s.to_string_lossy())
            .filter(|s| !s.is_empty() && s.chars().all(|c| c.is_ascii_digit()))
            .and_then(|s| s.parse::<u64>().ok())
            .map(|n| format!("{n:06}"))
            .ok_or_else(|| Error::line(path, ln, format!("'{}' does not name a frame image", tok[0])))?;
        let class = match tok[1] {
            "1" => Class::Pedestrian,
            "2" => Class::Car,
            "3" => Class::Cyclist,
            other => return Err(Error::line(path, ln, format!("class id '{other}' is not 1 (Pedestrian), 2 (Car) or 3 (Cyclist)"))),
        };
        let f = |k: usize, name: &str| parse_f64(tok[k], name, path, ln);
        let score = f(2, "score")?;
        let bbox = Box2d::new(f(3, "xmin")?, f(4, "ymin")?, f(5, "xmax")?, f(6, "ymax")?);
        out.entry(id).or_default().push(Det2d { bbox, class, score });
    }
    Ok(out)
}
