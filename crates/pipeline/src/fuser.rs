//! The fusion of one frame, whatever produced its detections: the frame's calibration, image
//! sizes and (where needed) points, the three steps of `fusion::pipeline`, and the fused boxes as
//! KITTI objects (LiDAR boxes keep their input line with the fused class and score; recovered
//! boxes get their projection into image_2 as their 2D box).

use crate::inputs::LidarFrame;
use anyhow::{bail, Result};
use fusion::config::FusionConfig;
use fusion::localizer::Localizer;
use fusion::pipeline::{FrameInput, FrameStats, Origin};
use geometry::{Calib, Det2d, ImageSize, View};
use kitti::{KittiRoot, Object};

/// The 2D box written for LiDAR boxes (`hlcf fuse --bbox`).
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum BboxOut {
    /// The 3D box's clamped projection into image_2, as for recovered boxes.
    Projected,
    /// The LiDAR result file's own (the line passes through with the fused class and score).
    Input,
    /// The matched left 2D detection's box where there is one, else projected.
    Rgb,
}


/// The points the fusion uses (Detection Recovery, the score model's counts): the sweep cropped
/// to the LiDAR range and to image_2's field of view.
pub fn fusion_points(raw: &[[f32; 4]], calib: &Calib, left_size: ImageSize) -> Vec<[f32; 4]> {
    kitti::fov_filter(&kitti::range_filter(raw, &kitti::POINT_CLOUD_RANGE), calib, left_size)
}

/// KITTI's image_2 size per recording day, recognised by P2's focal length.
const SIZE_BY_FOCAL: [(f64, u32, u32); 4] =
    [(721.5377, 1242, 375), (707.0493, 1224, 370), (718.3351, 1238, 374), (718.856, 1241, 376)];

pub fn size_from_focal(calib: &Calib) -> Option<ImageSize> {
    let f = calib.p_of(View::Left)[(0, 0)];
    SIZE_BY_FOCAL.iter().find(|(ff, _, _)| (f - ff).abs() < 1e-3).map(|&(_, w, h)| ImageSize::new(w, h))
}

/// Frame `id`'s image_2 size: its PNG header, or where image_2 is absent, KITTI's size for the
/// recording day of P2's focal length (`true` then); an unknown focal length is an error naming
/// the calibration file.
pub fn left_size(root: &KittiRoot, id: &str, calib: &Calib) -> Result<(ImageSize, bool)> {
    let img2 = root.path("image_2", id, "png");
    if img2.exists() {
        return Ok((root.left_size(id)?, false));
    }
    let s = size_from_focal(calib).ok_or_else(|| {
        anyhow::anyhow!(
            "{}: no {} and P2's focal length {} is not one of KITTI's (721.5377, 707.0493, 718.3351, 718.856): cannot tell the image size",
            root.path("calib", id, "txt").display(),
            img2.display(),
            calib.p_of(View::Left)[(0, 0)]
        )
    })?;
    Ok((s, true))
}

/// One frame's detections from the two branches: read from the input files (`hlcf fuse`), or
/// the networks' own outputs (`hlcf detect`). `None`: the input has nothing for the frame.
pub struct BranchDets {
    pub lidar: LidarFrame,
    pub left: Option<Vec<Det2d>>,
    pub right: Option<Vec<Det2d>>,
}

/// A frame read ahead: its calibration, image sizes and point cloud.
pub struct Preloaded {
    pub calib: Calib,
    pub left_size: ImageSize,
    pub right_size: Option<ImageSize>,
    pub points: Vec<[f32; 4]>,
}

/// What the fusion of one frame found besides its objects.
pub struct FrameReport {
    pub stats: FrameStats,
    /// image_2 was absent: the size came from P2's focal length.
    pub size_from_focal: bool,
    /// Each module's wall time.
    pub times: fusion::pipeline::StageTimes,
}

/// The fusion of single frames: one configuration, point ops and localizer for all of them.
pub struct Fuser<'a> {
    pub root: &'a KittiRoot,
    pub cfg: &'a FusionConfig,
    pub model: Option<&'a fusion::score_model::ScoreModel>,
    pub ops: &'a dyn point_ops::PointOps,
    pub loc: &'a dyn Localizer,
    pub bbox: BboxOut,
    /// Whether there is a right-image input at all (a frame without right detections then
    /// still counts the view).
    pub right_input: bool,
}

impl Fuser<'_> {
    /// The frame's calibration and image sizes, then (with `dets`) its fused objects.
    pub fn fuse(&self, id: &str, dets: impl FnOnce(&Calib) -> Result<BranchDets>) -> Result<(Vec<Object>, FrameReport)> {
        self.fuse_frame(id, None, dets)
    }

    /// [`Fuser::fuse`] on a frame already read (`hlcf detect` reads it ahead).
    pub fn fuse_frame(&self, id: &str, pre: Option<&Preloaded>, dets: impl FnOnce(&Calib) -> Result<BranchDets>) -> Result<(Vec<Object>, FrameReport)> {
        if let Some(p) = pre {
            return self.fuse_read(id, &p.calib, (p.left_size, false), p.right_size, Some(&p.points), dets);
        }
        let root = self.root;
        let calib = root.calib(id)?;
        let (left_size, size_from_focal) = left_size(root, id, &calib)?;
        let right_size = root.right_size(id)?;
        self.fuse_read(id, &calib, (left_size, size_from_focal), right_size, None, dets)
    }

    /// The fusion of a frame whose calibration and sizes are known; `raw_points` is its point
    /// cloud when already read (else it is read here where needed).
    fn fuse_read(
        &self,
        id: &str,
        calib: &Calib,
        (left_size, size_from_focal): (ImageSize, bool),
        right_size: Option<ImageSize>,
        raw_points: Option<&[[f32; 4]]>,
        dets: impl FnOnce(&Calib) -> Result<BranchDets>,
    ) -> Result<(Vec<Object>, FrameReport)> {
        let root = self.root;
        let BranchDets { lidar: LidarFrame { objects, lidar, det_obj, .. }, left, right } = dets(calib)?;
        let velo = root.path("velodyne", id, "bin");
        let has_points = raw_points.is_some() || velo.exists();
        let model_points = self.model.is_some_and(|m| m.uses_points());
        if model_points && !has_points {
            bail!("{}: missing, and the score model counts the points inside the boxes", velo.display());
        }
        let points = if (self.cfg.modules.recovery && self.right_input || model_points) && has_points {
            let read;
            let p = match raw_points {
                Some(p) => p,
                None => {
                    read = root.points(id)?;
                    &read
                }
            };
            Some(fusion_points(p, calib, left_size))
        } else {
            None
        };
        let input = FrameInput {
            calib: &calib,
            left_size,
            right_size,
            lidar: &lidar,
            left: left.as_deref().unwrap_or(&[]),
            // A right input without this frame: no right detections (matching in image_3
            // still counts the view; recovery finds nothing to pair).
            right: self.right_input.then(|| right.as_deref().unwrap_or(&[])),
            points: points.as_deref(),
        };
        let (out, times) = fusion::pipeline::fuse_frame_timed(&input, self.cfg, self.model, self.ops, self.loc);
        if let Some(e) = &out.stats.localizer_error {
            anyhow::bail!("localizer: {e}");
        }
        let objects: Vec<Object> = out
            .dets
            .iter()
            .map(|f| match f.origin {
                Origin::Lidar { index, left: matched, .. } => {
                    let mut o = objects[det_obj[index]].clone();
                    o.kind = f.det.class.name().to_string();
                    o.score = Some(f.det.score);
                    let projected = || calib.project_box(View::Left, &f.det.bbox, left_size);
                    match self.bbox {
                        BboxOut::Input => {}
                        BboxOut::Projected => o.bbox = projected().unwrap_or(o.bbox),
                        BboxOut::Rgb => {
                            let l = left.as_deref().unwrap_or(&[]);
                            o.bbox = match matched {
                                Some(k) => l[k].bbox.clamp(left_size.w(), left_size.h()),
                                None => projected().unwrap_or(o.bbox),
                            }
                        }
                    }
                    o
                }
                Origin::Recovered => kitti::object_from_det3d(&f.det, &calib, left_size),
            })
            .collect();
        Ok((objects, FrameReport { stats: out.stats, size_from_focal, times }))
    }
}
