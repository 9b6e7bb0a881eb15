//! `fuse`'s loop: each frame of a split fused from the detectors' result files into a KITTI
//! result file, with what the summary counts (frames missing from an input, recovery runs, the
//! fusion's statistics).

use crate::batch::{Batch, Failure};
use crate::fuser::{BranchDets, Fuser};
use crate::inputs::{read_lidar, Rgb};
use anyhow::Result;
use fusion::pipeline::FrameStats;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;

/// The detectors' files of a `fuse` run.
pub struct FuseInputs<'a> {
    /// The LiDAR detector's `<id>.txt` result files.
    pub lidar: &'a Path,
    pub left: &'a Rgb,
    pub right: Option<&'a Rgb>,
}

/// What a `fuse` run did.
#[derive(Default)]
pub struct FuseRun {
    pub total: FrameStats,
    pub per_frame: Vec<serde_json::Value>,
    pub failed: Vec<Failure>,
    /// Frames without a file (or lines) in each input: lidar, rgb-left, rgb-right.
    pub missing: [usize; 3],
    /// How often each recovery outcome occurred.
    pub recovery_runs: BTreeMap<String, usize>,
    pub notices: Vec<String>,
}

/// Fuse `ids` from `inputs` into `out/<id>.txt`.
pub fn run_fuse(fuser: &Fuser<'_>, inputs: &FuseInputs<'_>, ids: &[String], out: &Path) -> FuseRun {
    let mut run = FuseRun::default();
    let mut batch = Batch::new(ids.len(), "fuse {bar:40} {pos}/{len} frames [{elapsed_precise} < {eta_precise}] {msg}");
    let mut size_notice = false;
    for id in ids {
        let result = out.join(format!("{id}.txt"));
        let missing = &mut run.missing;
        let stats = batch.unit(id, Some(&result), |b| {
            let (objects, report) = fuser.fuse(id, |calib| {
                let d = BranchDets {
                    lidar: read_lidar(inputs.lidar, id, calib)?,
                    left: inputs.left.frame(id)?,
                    right: inputs.right.map(|r| r.frame(id)).transpose()?.flatten(),
                };
                missing[0] += d.lidar.missing as usize;
                missing[1] += d.left.is_none() as usize;
                missing[2] += (inputs.right.is_some() && d.right.is_none()) as usize;
                Ok(d)
            })?;
            if report.size_from_focal && !size_notice {
                size_notice = true;
                let n = format!(
                    "no image_2 in {}: image sizes from P2's focal length (KITTI's size per recording day)",
                    fuser.root.split_dir.display()
                );
                b.say(&format!("notice: {n}"));
                run.notices.push(n);
            }
            kitti::write_objects_atomic(&result, &objects)?;
            Ok::<FrameStats, anyhow::Error>(report.stats)
        });
        if let Some(st) = stats {
            run.total += &st;
            *run.recovery_runs.entry(json!(st.recovery).as_str().unwrap_or("?").to_string()).or_default() += 1;
            run.per_frame.push(json!({ "id": id, "stats": st }));
        }
    }
    run.failed = batch.finish();
    run
}

/// Count the ids of a set that are not in the split.
pub fn outside_split(split: &[String], set: &std::collections::BTreeSet<String>) -> usize {
    let s: std::collections::BTreeSet<&str> = split.iter().map(String::as_str).collect();
    set.iter().filter(|i| !s.contains(i.as_str())).count()
}

/// Whether a `fuse` result folder is plausible: `--lidar` must be a folder of result files.
pub fn check_lidar_dir(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        anyhow::bail!("{}: --lidar must be a folder of <id>.txt result files", dir.display());
    }
    Ok(())
}
