//! KITTI `label_2` files (15 columns) and result files (16 columns, score last).

use crate::error::parse_f64;
use crate::{write_atomic, Error, Result};
use geometry::{Box2d, Box3d, Calib, Class, Det3d, ImageSize, View};
use nalgebra::Vector3;
use std::path::Path;

/// One line of a KITTI label or result file, in KITTI's own camera convention.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// KITTI type string: Car, Van, Truck, Pedestrian, Person_sitting, Cyclist, Tram, Misc, DontCare.
    pub kind: String,
    pub truncated: f64,
    pub occluded: i32,
    pub alpha: f64,
    pub bbox: Box2d,
    /// Height, width, length in metres.
    pub hwl: [f64; 3],
    /// Bottom centre in the rectified camera frame.
    pub loc: [f64; 3],
    pub ry: f64,
    pub score: Option<f64>,
}

impl Object {
    pub fn class(&self) -> Option<Class> {
        Class::from_name(&self.kind)
    }
    /// The 3D box in the LiDAR frame.
    pub fn box3d(&self, calib: &Calib) -> Box3d {
        calib.box_from_camera(self.hwl, Vector3::from(self.loc), self.ry)
    }
    /// A 3D detection of one of the three classes; `None` for other types.
    pub fn det3d(&self, calib: &Calib) -> Option<Det3d> {
        Some(Det3d { bbox: self.box3d(calib), class: self.class()?, score: self.score.unwrap_or(1.0) })
    }
}

/// How many columns a file must have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScoreColumn {
    /// Ground-truth labels: exactly 15 columns (a 16th, if present, is read as a score).
    Label,
    /// Result files: exactly 16 columns, score last.
    Required,
    /// Results written without scores (`--no-score`): 15 columns, or 16.
    Optional,
}

/// Read a label or result file. A missing file is an error; blank lines are skipped.
pub fn read_objects(path: &Path, score: ScoreColumn) -> Result<Vec<Object>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    parse_objects(&text, path, score)
}

const FIELDS: [&str; 16] = [
    "type", "truncated", "occluded", "alpha", "bbox x1", "bbox y1", "bbox x2", "bbox y2", "height", "width", "length",
    "x", "y", "z", "rotation_y", "score",
];

pub fn parse_objects(text: &str, path: &Path, score: ScoreColumn) -> Result<Vec<Object>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.is_empty() {
            continue;
        }
        let ok = match score {
            ScoreColumn::Label | ScoreColumn::Optional => tok.len() == 15 || tok.len() == 16,
            ScoreColumn::Required => tok.len() == 16,
        };
        if !ok {
            let want = match score {
                ScoreColumn::Required => "16 (15 and a score; use --no-score for files without one)",
                _ => "15 (or 16 with a score)",
            };
            return Err(Error::line(path, ln, format!("{} fields, expected {want}", tok.len())));
        }
        let num = |k: usize| parse_f64(tok[k], FIELDS[k], path, ln);
        let occluded = num(2)?;
        if occluded.fract() != 0.0 || !(f64::from(i32::MIN)..=f64::from(i32::MAX)).contains(&occluded) {
            return Err(Error::line(path, ln, format!("occluded: '{}' is not an integer (of 32 bits)", tok[2])));
        }
        out.push(Object {
            kind: tok[0].to_string(),
            truncated: num(1)?,
            occluded: occluded as i32,
            alpha: num(3)?,
            bbox: Box2d::new(num(4)?, num(5)?, num(6)?, num(7)?),
            hwl: [num(8)?, num(9)?, num(10)?],
            loc: [num(11)?, num(12)?, num(13)?],
            ry: num(14)?,
            score: if tok.len() == 16 { Some(num(15)?) } else { None },
        });
    }
    Ok(out)
}

/// Decimals of a result file's truncation field.
const TRUNCATED_DECIMALS: usize = 2;
/// Decimals of a result file's geometry (alpha, 2D box, size, location, yaw).
const GEOMETRY_DECIMALS: usize = 4;

impl Object {
    /// The first field that is not finite (a result file's reader refuses it), if any.
    pub fn non_finite_field(&self) -> Option<&'static str> {
        let b = &self.bbox;
        let fields = [
            ("truncated", self.truncated),
            ("alpha", self.alpha),
            ("bbox", b.x1),
            ("bbox", b.y1),
            ("bbox", b.x2),
            ("bbox", b.y2),
            ("dimensions", self.hwl[0]),
            ("dimensions", self.hwl[1]),
            ("dimensions", self.hwl[2]),
            ("location", self.loc[0]),
            ("location", self.loc[1]),
            ("location", self.loc[2]),
            ("rotation_y", self.ry),
            ("score", self.score.unwrap_or(0.0)),
        ];
        fields.into_iter().find(|(_, v)| !v.is_finite()).map(|(n, _)| n)
    }

    /// The object as a reader of its result file sees it: every field at the precision that
    /// [`format_objects`] writes (the score, written in full, unchanged). Lets a pipeline hand
    /// its detections on in memory and still give exactly what a run through files gives.
    pub fn as_written(&self) -> Object {
        let at = |x: f64, d: usize| format!("{x:.d$}").parse::<f64>().unwrap_or(x);
        let g = |x: f64| at(x, GEOMETRY_DECIMALS);
        let b = &self.bbox;
        Object {
            kind: self.kind.clone(),
            truncated: at(self.truncated, TRUNCATED_DECIMALS),
            occluded: self.occluded,
            alpha: g(self.alpha),
            bbox: Box2d::new(g(b.x1), g(b.y1), g(b.x2), g(b.y2)),
            hwl: self.hwl.map(g),
            loc: self.loc.map(g),
            ry: g(self.ry),
            score: self.score,
        }
    }
}

/// Format objects as KITTI lines: geometry with 4 decimals, the score at full precision (it
/// ranks, and fused scores can be far from [0, 1]).
pub fn format_objects(objects: &[Object]) -> String {
    use std::fmt::Write;
    let (t, d) = (TRUNCATED_DECIMALS, GEOMETRY_DECIMALS);
    let mut s = String::new();
    for o in objects {
        let _ = write!(
            s,
            "{} {:.t$} {} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$} {:.d$}",
            o.kind, o.truncated, o.occluded, o.alpha, o.bbox.x1, o.bbox.y1, o.bbox.x2, o.bbox.y2, o.hwl[0], o.hwl[1],
            o.hwl[2], o.loc[0], o.loc[1], o.loc[2], o.ry
        );
        if let Some(sc) = o.score {
            let _ = write!(s, " {sc}");
        }
        s.push('\n');
    }
    s
}

/// Write a result file atomically.
pub fn write_objects_atomic(path: &Path, objects: &[Object]) -> Result<()> {
    write_atomic(path, format_objects(objects).as_bytes())
}

/// A LiDAR-frame detection as a KITTI result line: the 2D box is the clamped projection into
/// image_2 (zeros when it is out of view), alpha as mmdet3d computes it.
pub fn object_from_det3d(det: &Det3d, calib: &Calib, size: ImageSize) -> Object {
    let (hwl, loc, ry) = calib.box_to_camera(&det.bbox);
    let bbox = calib.project_box(View::Left, &det.bbox, size).unwrap_or(Box2d::new(0.0, 0.0, 0.0, 0.0));
    let alpha = geometry::wrap_angle(-(-det.bbox.y).atan2(det.bbox.x) + ry);
    Object {
        kind: det.class.name().to_string(),
        truncated: 0.0,
        occluded: 0,
        alpha,
        bbox,
        hwl,
        loc: [loc.x, loc.y, loc.z],
        ry,
        score: Some(det.score),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `as_written` is exactly a round trip through the file's text, for ordinary values, values
    /// on a rounding edge, negative zero and huge ones (the reader refuses non-finite values).
    #[test]
    fn as_written_equals_a_round_trip_through_the_text() {
        let vals = [0.0, -0.0, 1.0 / 3.0, -2.675, 0.00005, 0.000049999, 12345.678951, 1e300, 0.125, 1.00005, -7.25e-5];
        let mut objects = Vec::new();
        for (k, &v) in vals.iter().enumerate() {
            let w = vals[(k + 3) % vals.len()];
            objects.push(Object {
                kind: "Car".into(),
                truncated: w,
                occluded: k as i32 - 1,
                alpha: v,
                bbox: Box2d::new(v, w, v * 3.0, w - 1.0),
                hwl: [w, v, 0.125 * v],
                loc: [v + 0.5, w, -v],
                ry: w * 0.1,
                score: Some(v * 0.7),
            });
        }
        let text = format_objects(&objects);
        let back = parse_objects(&text, Path::new("<round trip>"), ScoreColumn::Required).unwrap();
        let bits = |o: &Object| {
            let b = &o.bbox;
            let mut v = vec![o.truncated, o.alpha, b.x1, b.y1, b.x2, b.y2, o.ry, o.score.unwrap()];
            v.extend(o.hwl);
            v.extend(o.loc);
            v.into_iter().map(f64::to_bits).collect::<Vec<u64>>()
        };
        for (o, r) in objects.iter().zip(&back) {
            let w = o.as_written();
            assert_eq!((w.kind.as_str(), w.occluded), (r.kind.as_str(), r.occluded));
            assert_eq!(bits(&w), bits(r), "{o:?}");
        }
    }
}
