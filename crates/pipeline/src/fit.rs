//! `fuse-fit`'s training rows: per LiDAR box of a labelled split, the evidence that the fusion
//! gathers (`fusion::pipeline::lidar_evidence`) and its target against the ground truth.

use crate::fuse::FuseInputs;
use crate::fuser::{fusion_points, left_size};
use crate::inputs::{read_lidar, LidarFrame};
use anyhow::{Context, Result};
use fusion::config::FusionConfig;
use fusion::pipeline::{lidar_evidence, FrameInput};
use fusion::score_model::{target, GtObject, Sample};
use kitti::KittiRoot;
use point_ops::{CpuPointOps, PointOps};

/// Frame `id`'s rows, and the count of boxes left out (on ignored neighbour objects). With
/// `points`, the points-inside-the-box feature from velodyne/.
pub fn frame_samples(root: &KittiRoot, id: &str, inputs: &FuseInputs<'_>, cfg: &FusionConfig, points: bool) -> Result<(Vec<Sample>, usize)> {
    let calib = root.calib(id)?;
    let (left_size, _) = left_size(root, id, &calib)?;
    let right_size = root.right_size(id)?;
    let labels = root
        .labels(id)?
        .with_context(|| format!("{}: no label file: fuse-fit needs a labelled split", root.path("label_2", id, "txt").display()))?;
    let gt: Vec<GtObject> = labels.iter().filter_map(|o| GtObject::from_kind(&o.kind, o.box3d(&calib), o.bbox)).collect();
    let LidarFrame { objects, lidar, det_obj, .. } = read_lidar(inputs.lidar, id, &calib)?;
    let l = inputs.left.frame(id)?.unwrap_or_default();
    let r = inputs.right.map(|r| r.frame(id)).transpose()?.map(Option::unwrap_or_default);
    let pts = if points { Some(fusion_points(&root.points(id)?, &calib, left_size)) } else { None };
    let input = FrameInput { calib: &calib, left_size, right_size, lidar: &lidar, left: &l, right: r.as_deref(), points: pts.as_deref() };
    let (mut samples, mut left_out) = (Vec::new(), 0usize);
    for (i, e) in lidar_evidence(&input, cfg, points.then_some(&CpuPointOps as &dyn PointOps)) {
        // The 2D box the evaluation sees: the result line's own (`hlcf fuse --bbox input`).
        match target(&lidar[i], &objects[det_obj[i]].bbox, &gt) {
            Some(t) => samples.push(Sample { evidence: e, target: t }),
            None => left_out += 1,
        }
    }
    Ok((samples, left_out))
}
