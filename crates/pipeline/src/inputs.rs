//! The fusion's inputs read from files: any LiDAR detector's KITTI result files, any RGB
//! detector's 2D boxes (a folder of KITTI-format files, or one file in Frustum PointNets'
//! one-line format), and the fusion configuration.

use anyhow::{bail, Result};
use fusion::config::{FusionConfig, ScoreMap};
use geometry::{Calib, Det2d, Det3d};
use kitti::{Object, ScoreColumn};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The defaults, then the TOML file, then the paper's rules, then the `--set` overrides.
pub fn fusion_config(file: Option<&Path>, paper: bool, set: &[String]) -> Result<FusionConfig> {
    let mut cfg = match file {
        Some(p) => FusionConfig::from_file(p)?,
        None => FusionConfig::default(),
    };
    if paper {
        // The release's behaviour where hlcf's defaults differ from it.
        let paper = FusionConfig::paper();
        cfg.matching.unmatched = paper.matching.unmatched;
        cfg.recovery.clamp_projection = paper.recovery.clamp_projection;
    }
    for s in set {
        cfg.set(s)?;
    }
    Ok(cfg)
}

/// The configuration keys the user gave (in the `--config` file or by `--set`), not left to the
/// defaults.
pub fn given_keys(file: Option<&Path>, set: &[String]) -> Result<Vec<String>> {
    let text = match file {
        Some(p) => Some(std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", p.display()))?),
        None => None,
    };
    Ok(fusion::config::given_keys(text.as_deref(), set))
}

/// 2D detections of one view: a folder of per-frame files, or all frames read from one file.
pub enum Rgb {
    Dir(PathBuf),
    Lines(BTreeMap<String, Vec<Det2d>>),
}

impl Rgb {
    pub fn open(path: &Path) -> Result<Rgb> {
        if path.is_dir() {
            Ok(Rgb::Dir(path.to_path_buf()))
        } else if path.is_file() {
            Ok(Rgb::Lines(kitti::read_det2d_lines(path)?))
        } else {
            bail!("{}: no such file or folder", path.display())
        }
    }

    /// The frame's detections, `None` when the input has none for it.
    pub fn frame(&self, id: &str) -> Result<Option<Vec<Det2d>>> {
        match self {
            Rgb::Lines(m) => Ok(m.get(id).cloned()),
            Rgb::Dir(d) => {
                let p = d.join(format!("{id}.txt"));
                if !p.exists() {
                    return Ok(None);
                }
                Ok(Some(det2d_of(&kitti::read_objects(&p, ScoreColumn::Required)?)))
            }
        }
    }

    /// The frame ids the input has detections for.
    pub fn ids(&self) -> Result<BTreeSet<String>> {
        match self {
            Rgb::Lines(m) => Ok(m.keys().cloned().collect()),
            Rgb::Dir(d) => txt_ids(d),
        }
    }
}

/// A KITTI-format 2D result file's lines of our classes as detections (a missing score counts
/// as 1).
pub fn det2d_of(objects: &[Object]) -> Vec<Det2d> {
    objects.iter().filter_map(|o| Some(Det2d { bbox: o.bbox, class: o.class()?, score: o.score.unwrap_or(1.0) })).collect()
}

/// The frame ids of a folder's `<id>.txt` files.
pub fn txt_ids(dir: &Path) -> Result<BTreeSet<String>> {
    Ok(kitti::list_ids(dir)?.into_iter().collect())
}

/// Fill `score_min` / `score_max` of `min_max` score maps from the whole set.
pub fn fill_min_max(cfg: &mut FusionConfig, ctx_ids: &[String], lidar_dir: &Path, left: &Rgb, right: Option<&Rgb>) -> Result<Vec<String>> {
    let mut notes = Vec::new();
    let range = |v: &mut dyn Iterator<Item = f64>| -> Option<(f64, f64)> {
        v.fold(None, |acc, s| match acc {
            None => Some((s, s)),
            Some((lo, hi)) => Some((lo.min(s), hi.max(s))),
        })
    };
    if cfg.lidar.score_map == ScoreMap::MinMax && (cfg.lidar.score_min.is_none() || cfg.lidar.score_max.is_none()) {
        let mut scores = Vec::new();
        for id in ctx_ids {
            let p = lidar_dir.join(format!("{id}.txt"));
            if p.exists() {
                // Malformed files fail their frame later; here they only do not count.
                if let Ok(objs) = kitti::read_objects(&p, ScoreColumn::Required) {
                    scores.extend(objs.iter().filter(|o| o.class().is_some()).filter_map(|o| o.score));
                }
            }
        }
        if let Some((lo, hi)) = range(&mut scores.into_iter()) {
            cfg.lidar.score_min.get_or_insert(lo);
            cfg.lidar.score_max.get_or_insert(hi);
            notes.push(format!("lidar min_max score range from the set: [{lo}, {hi}]"));
        }
    }
    if cfg.rgb.score_map == ScoreMap::MinMax && (cfg.rgb.score_min.is_none() || cfg.rgb.score_max.is_none()) {
        let mut scores = Vec::new();
        for id in ctx_ids {
            for v in std::iter::once(left).chain(right) {
                if let Ok(Some(d)) = v.frame(id) {
                    scores.extend(d.iter().map(|d| d.score));
                }
            }
        }
        if let Some((lo, hi)) = range(&mut scores.into_iter()) {
            cfg.rgb.score_min.get_or_insert(lo);
            cfg.rgb.score_max.get_or_insert(hi);
            notes.push(format!("rgb min_max score range from the set: [{lo}, {hi}]"));
        }
    }
    Ok(notes)
}

/// One frame of the LiDAR detector's result file: its lines, and the boxes of our classes as
/// detections with the line each came from. A missing file is a frame without detections.
pub struct LidarFrame {
    pub objects: Vec<Object>,
    pub lidar: Vec<Det3d>,
    /// `lidar[i]` came from `objects[det_obj[i]]`.
    pub det_obj: Vec<usize>,
    pub missing: bool,
}

pub fn read_lidar(dir: &Path, id: &str, calib: &Calib) -> Result<LidarFrame> {
    let path = dir.join(format!("{id}.txt"));
    let missing = !path.exists();
    let objects = if missing { Vec::new() } else { kitti::read_objects(&path, ScoreColumn::Required)? };
    Ok(lidar_frame(objects, calib, missing))
}

/// A LiDAR result file's lines as the fusion's input.
pub fn lidar_frame(objects: Vec<Object>, calib: &Calib, missing: bool) -> LidarFrame {
    let (mut lidar, mut det_obj) = (Vec::with_capacity(objects.len()), Vec::with_capacity(objects.len()));
    for (k, o) in objects.iter().enumerate() {
        if let Some(d) = o.det3d(calib) {
            lidar.push(d);
            det_obj.push(k);
        }
    }
    LidarFrame { objects, lidar, det_obj, missing }
}
