//! `fuse-fit`: a labelled split held in memory ([`FitFrame`]), its training rows (per LiDAR box
//! the fusion outputs, its evidence and its target against the ground truth) and the fused
//! objects a fusion writes for it; [`search`] chooses the fusion's settings on it by
//! cross-validation.

pub mod search;

use crate::fuse::FuseInputs;
use crate::fuser::{fusion_points, left_size};
use crate::inputs::{read_lidar, LidarFrame};
use anyhow::{Context, Result};
use fusion::config::FusionConfig;
use fusion::localizer::GeometricBaseline;
use fusion::pipeline::{fit_evidence, FrameInput, FrameOutput, Origin};
use fusion::recovered_model::RecoveredSample;
use fusion::score_model::{target, FitOptions, GtObject, ModelError, Sample, ScoreModel};
use geometry::{Calib, Det2d, ImageSize};
use kitti::{KittiRoot, Object};
use point_ops::{CpuPointOps, PointOps};

/// A frame's (or a split's) rows for a score model's fit.
#[derive(Debug, Clone, Default)]
pub struct FrameRows {
    pub lidar: Vec<Sample>,
    pub recovered: Vec<RecoveredSample>,
    /// Boxes left out (no true positive, on an ignored neighbour object).
    pub left_out: usize,
}

impl FrameRows {
    pub fn extend(&mut self, o: &FrameRows) {
        self.lidar.extend_from_slice(&o.lidar);
        self.recovered.extend_from_slice(&o.recovered);
        self.left_out += o.left_out;
    }

    /// The model fitted on these rows (its recovered-box part where there are enough recovered
    /// boxes), for `fit_frames` under `cfg`.
    pub fn fit(&self, fit_frames: &[String], cfg: &FusionConfig, opts: &FitOptions) -> Result<ScoreModel, ModelError> {
        let mut m = ScoreModel::fit(&self.lidar, fit_frames, cfg, opts)?;
        m.fit_recovered(&self.recovered, opts)?;
        Ok(m)
    }
}

/// One labelled frame with both detectors' outputs, read once for every fit and fusion the
/// search runs on it.
pub struct FitFrame {
    pub id: String,
    pub calib: Calib,
    pub left_size: ImageSize,
    pub right_size: Option<ImageSize>,
    pub lidar: LidarFrame,
    pub left: Vec<Det2d>,
    /// `None`: no right-image input.
    pub right: Option<Vec<Det2d>>,
    /// The fusion's points (FOV- and range-filtered) where the fit counts points in boxes or
    /// Detection Recovery runs.
    pub points: Option<Vec<[f32; 4]>>,
    /// label_2 as read, and as the fit's ground truth.
    pub labels: Vec<Object>,
    pub gt: Vec<GtObject>,
}

impl FitFrame {
    /// Read frame `id`: calibration, sizes, labels, both detectors' files and (`points`) the point
    /// cloud. Errors name the file.
    pub fn load(root: &KittiRoot, id: &str, inputs: &FuseInputs<'_>, points: bool) -> Result<FitFrame> {
        let calib = root.calib(id)?;
        let (left_size, _) = left_size(root, id, &calib)?;
        let right_size = root.right_size(id)?;
        let labels = root
            .labels(id)?
            .with_context(|| format!("{}: no label file: fuse-fit needs a labelled split", root.path("label_2", id, "txt").display()))?;
        let gt = labels.iter().filter_map(|o| GtObject::from_kind(&o.kind, o.box3d(&calib), o.bbox)).collect();
        let lidar = read_lidar(inputs.lidar, id, &calib)?;
        let left = inputs.left.frame(id)?.unwrap_or_default();
        let right = inputs.right.map(|r| r.frame(id)).transpose()?.map(Option::unwrap_or_default);
        let points = if points { Some(fusion_points(&root.points(id)?, &calib, left_size)) } else { None };
        Ok(FitFrame { id: id.to_string(), calib, left_size, right_size, lidar, left, right, points, labels, gt })
    }

    pub fn input(&self) -> FrameInput<'_> {
        FrameInput {
            calib: &self.calib,
            left_size: self.left_size,
            right_size: self.right_size,
            lidar: &self.lidar.lidar,
            left: &self.left,
            right: self.right.as_deref(),
            points: self.points.as_deref(),
        }
    }

    /// The frame's rows under `cfg`: its LiDAR boxes' and (where Detection Recovery runs: right
    /// detections and points, with the geometric baseline as `hlcf fuse` without `--localizer`)
    /// its recovered boxes'. `points`: with the points-inside-the-box feature (needs
    /// [`FitFrame::points`]).
    pub fn samples(&self, cfg: &FusionConfig, points: bool) -> FrameRows {
        let mut rows = FrameRows::default();
        let LidarFrame { objects, lidar, det_obj, .. } = &self.lidar;
        let baseline = GeometricBaseline::default();
        let rec = Some((&CpuPointOps as &dyn PointOps, &baseline as &dyn fusion::localizer::Localizer));
        let ev = fit_evidence(&self.input(), cfg, rec, points.then_some(&CpuPointOps as &dyn PointOps));
        for (i, e) in ev.lidar {
            // The 2D box the evaluation sees: the result line's own (`hlcf fuse --bbox input`).
            match target(&lidar[i], &objects[det_obj[i]].bbox, &self.gt) {
                Some(t) => rows.lidar.push(Sample { evidence: e, target: t }),
                None => rows.left_out += 1,
            }
        }
        for (d, e) in ev.recovered {
            // A recovered box's 2D box is its projection into image_2 (as written).
            let bbox = kitti::object_from_det3d(&d, &self.calib, self.left_size).bbox;
            match target(&d, &bbox, &self.gt) {
                Some(t) => rows.recovered.push(RecoveredSample { evidence: e, target: t }),
                None => rows.left_out += 1,
            }
        }
        rows
    }

    /// The frame fused under `cfg` with `model`, as `hlcf fuse --score-model` (default `--bbox
    /// input`, the geometric baseline for Detection Recovery) writes it.
    pub fn fused(&self, cfg: &FusionConfig, model: &ScoreModel) -> Vec<Object> {
        let out = fusion::pipeline::fuse_frame_scored(&self.input(), cfg, model, &CpuPointOps, &GeometricBaseline::default());
        self.objects(&out)
    }

    /// A fusion's output as result lines: LiDAR boxes keep their input line with the fused class
    /// and score, recovered boxes get their projection into image_2.
    pub fn objects(&self, out: &FrameOutput) -> Vec<Object> {
        out.dets
            .iter()
            .map(|f| match f.origin {
                Origin::Lidar { index, .. } => {
                    let mut o = self.lidar.objects[self.lidar.det_obj[index]].clone();
                    o.kind = f.det.class.name().to_string();
                    o.score = Some(f.det.score);
                    o
                }
                Origin::Recovered => kitti::object_from_det3d(&f.det, &self.calib, self.left_size),
            })
            .collect()
    }
}
