//! The loop every command runs over a split: the frames to do (a shard, those without a result
//! under `--resume`), a progress bar, and per-frame errors that are reported and recorded while
//! the other frames go on (a failed frame's stale result is removed, so that a file left by an
//! earlier run never passes for this run's output).

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use std::path::Path;

/// `K/N` of `--shard`: the K-th of N deterministic shares of the split.
pub fn parse_shard(s: &str) -> std::result::Result<(usize, usize), String> {
    let (k, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: expected K/N, e.g. 2/4"))?;
    let k: usize = k.trim().parse().map_err(|_| format!("{s:?}: K is not a number"))?;
    let n: usize = n.trim().parse().map_err(|_| format!("{s:?}: N is not a number"))?;
    if n == 0 || k == 0 || k > n {
        return Err(format!("{s:?}: need 1 <= K <= N"));
    }
    Ok((k, n))
}

/// The frames of shard K of N: positions K-1, K-1+N, ... of the split, so that N runs cover it
/// without coordination and their outputs merge by copying.
pub fn shard_ids(ids: &[String], shard: Option<(usize, usize)>) -> Vec<String> {
    match shard {
        None => ids.to_vec(),
        Some((k, n)) => ids.iter().enumerate().filter(|(i, _)| i % n == k - 1).map(|(_, id)| id.clone()).collect(),
    }
}

/// The ids of a split that a KITTI root's split file or its calib/ folder gives.
pub fn split_ids(root: &kitti::KittiRoot, split: Option<&Path>) -> Result<Vec<String>> {
    Ok(match split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    })
}

/// One frame (or one view of a frame) that failed.
#[derive(Debug, Clone)]
pub struct Failure {
    /// The frame id, with the view where the unit is one image (`000107 image_2`).
    pub unit: String,
    pub error: String,
    /// A result of an earlier run was removed.
    pub removed_stale_result: bool,
}

impl Failure {
    /// The summary's entry: `{id, error, removed_stale_result}`.
    pub fn json(&self) -> serde_json::Value {
        json!({ "id": self.unit, "error": self.error, "removed_stale_result": self.removed_stale_result })
    }
}

/// A progress bar over the units of a run and the failures met.
pub struct Batch {
    pb: ProgressBar,
    pub failures: Vec<Failure>,
}

impl Batch {
    /// A bar of `len` units; `template` is indicatif's (`{bar:40} {pos}/{len} frames ...`).
    pub fn new(len: usize, template: &str) -> Self {
        let pb = ProgressBar::new(len as u64);
        pb.set_style(ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()));
        Batch { pb, failures: Vec::new() }
    }

    /// Print a line without tearing the bar.
    pub fn say(&self, line: &str) {
        self.pb.suspend(|| eprintln!("{line}"));
    }

    /// Count `n` units done without running them (`--resume`'s skipped frames).
    pub fn skip(&self, n: usize) {
        self.pb.inc(n as u64);
    }

    /// Run one unit. An error is printed (`error: frame <unit>: ...`), `output` (the unit's
    /// result file) is removed if it exists, and the failure is recorded; `None` then.
    pub fn unit<T>(&mut self, unit: &str, output: Option<&Path>, f: impl FnOnce(&Self) -> Result<T>) -> Option<T> {
        let res = f(self);
        self.pb.inc(1);
        match res {
            Ok(v) => Some(v),
            Err(e) => {
                let error = format!("{e:#}");
                self.say(&format!("error: frame {unit}: {error}"));
                let removed_stale_result = output.is_some_and(|p| p.exists() && std::fs::remove_file(p).is_ok());
                self.failures.push(Failure { unit: unit.to_string(), error, removed_stale_result });
                None
            }
        }
    }

    /// Clear the bar; the failures of the run.
    pub fn finish(self) -> Vec<Failure> {
        self.pb.finish_and_clear();
        self.failures
    }
}

/// Remove the temporary files that a killed run's atomic writes may leave in `dir`
/// (`.<id>.txt.<random>.tmp`).
pub fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.ends_with(".tmp") && name.contains(".txt.") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}
