//! Training frustums from KITTI ground truth, by the release's recipe: for each object of the
//! three classes, copies whose left box is the label_2 box and whose right box is the ground-truth
//! box projected into image_3, each view's box jittered (centre shifted by up to 5% of its width
//! and height, size scaled by 0.95..1.05); the points come through the same frustum crop as
//! Detection Recovery (both boxes enlarged by 5%, [`PointOps::frustum_crop`]) and carry the same
//! channels (`(x, y, z, intensity, L)` in the frustum frame); the segmentation label is "inside the
//! ground-truth box" ([`PointOps::points_in_boxes`]); frustums with at most `min_points` points are
//! dropped. Validation takes one copy without jitter.

use point_ops::crop::PointOps;
use fusion::recovery::frustum::{frustum_points, frustum_yaw, to_frustum_frame};
use geometry::{Box2d, Box3d, Calib, Class, ImageSize, View};
use rand::{Rng, SeedableRng};

/// One training frustum.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub frame: String,
    /// Index of the object in the frame's label file.
    pub object: usize,
    pub class: Class,
    /// `(x, y, z, intensity, L)` in the frustum frame.
    pub points: Vec<[f32; 5]>,
    /// Per point: 1 inside the ground-truth box.
    pub seg: Vec<u8>,
    /// The ground-truth box in the frustum frame (bottom centre, l, w, h, yaw).
    pub target: Box3d,
    /// The frustum frame's yaw (LiDAR frame).
    pub yaw: f64,
    /// The (jittered) left and right image boxes the frustum was cut with (not enlarged).
    pub left: Box2d,
    pub right: Box2d,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DatasetConfig {
    /// Copies per object (the release: 10 for training, 1 for validation).
    pub copies: usize,
    /// Jitter the two boxes (training) or not (validation).
    pub jitter: bool,
    /// Largest centre shift, as a fraction of the box's width and height.
    pub centre_shift: f64,
    /// Size scale range.
    pub scale: (f64, f64),
    /// Enlargement of both boxes for the crop (Detection Recovery's `e`).
    pub enlarge: f64,
    /// Frustums need MORE than this many points.
    pub min_points: usize,
    pub seed: u64,
}

impl DatasetConfig {
    pub fn train() -> Self {
        DatasetConfig { copies: 10, jitter: true, centre_shift: 0.05, scale: (0.95, 1.05), enlarge: 0.05, min_points: 10, seed: 0 }
    }
    pub fn val() -> Self {
        DatasetConfig { copies: 1, jitter: false, ..Self::train() }
    }
}

fn jitter(b: &Box2d, cfg: &DatasetConfig, rng: &mut impl Rng) -> Box2d {
    if !cfg.jitter {
        return *b;
    }
    let (w, h) = (b.width(), b.height());
    let cx = (b.x1 + b.x2) * 0.5 + rng.random_range(-cfg.centre_shift..=cfg.centre_shift) * w;
    let cy = (b.y1 + b.y2) * 0.5 + rng.random_range(-cfg.centre_shift..=cfg.centre_shift) * h;
    let sw = w * rng.random_range(cfg.scale.0..=cfg.scale.1) * 0.5;
    let sh = h * rng.random_range(cfg.scale.0..=cfg.scale.1) * 0.5;
    Box2d { x1: cx - sw, y1: cy - sh, x2: cx + sw, y2: cy + sh }
}

/// The training frustums of one frame. `points` is the sweep as Detection Recovery sees it
/// (range- and FOV-filtered); `objects` are the frame's labels with their 2D (label_2) and 3D
/// boxes. The draws are seeded by `cfg.seed` and the frame id, so a frame gives the same samples
/// whatever else is extracted.
pub fn frame_samples(
    frame: &str,
    calib: &Calib,
    points: &[[f32; 4]],
    objects: &[(Class, Box2d, Box3d)],
    right_size: ImageSize,
    cfg: &DatasetConfig,
    ops: &dyn PointOps,
) -> Vec<Sample> {
    let seed = frame.bytes().fold(cfg.seed ^ 0x9e37_79b9_7f4a_7c15, |h, b| h.rotate_left(5) ^ b as u64);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut views = Vec::new();
    for (k, (class, left, gt)) in objects.iter().enumerate() {
        let Some(right) = calib.project_box(View::Right, gt, right_size) else { continue };
        for _ in 0..cfg.copies {
            let (l, r) = (jitter(left, cfg, &mut rng), jitter(&right, cfg, &mut rng));
            if l.is_nonempty() && r.is_nonempty() {
                views.push((k, *class, l, r, *gt));
            }
        }
    }
    let pairs: Vec<(Box2d, Box2d)> = views.iter().map(|v| (v.2.enlarge(cfg.enlarge), v.3.enlarge(cfg.enlarge))).collect();
    let crops = ops.frustum_crop(points, calib, &pairs);
    let mut out = Vec::new();
    for ((k, class, l, r, gt), idx) in views.into_iter().zip(crops) {
        if idx.len() <= cfg.min_points {
            continue;
        }
        let cropped: Vec<[f32; 4]> = idx.iter().map(|&i| points[i as usize]).collect();
        let (_, inside) = ops.points_in_boxes(&cropped, std::slice::from_ref(&gt));
        let yaw = frustum_yaw(calib, &l);
        out.push(Sample {
            frame: frame.to_string(),
            object: k,
            class,
            points: frustum_points(calib, points, &idx, &l, &r, yaw),
            seg: inside.iter().map(|&b| (b >= 0) as u8).collect(),
            target: to_frustum_frame(&gt, yaw),
            yaw,
            left: l,
            right: r,
        });
    }
    out
}

/// The frustums of a split's frames.
#[derive(Debug, Default)]
pub struct SplitSamples {
    pub samples: Vec<Sample>,
    /// Frames that gave samples (or none, having no object of the three classes).
    pub frames: usize,
    /// Frames of the split without a point cloud in the root (a KITTI subset): skipped.
    pub absent: usize,
    /// Frames that could not be read (a corrupt cloud, a malformed label or calib line), with why.
    pub failed: Vec<(String, String)>,
}

/// The training frustums of the frames `ids` of `root` (the sweep range- and FOV-filtered as
/// Detection Recovery sees it; the right image's size is the left's when image_3 is absent:
/// KITTI's two colour cameras have the same size).
pub fn root_samples(root: &kitti::KittiRoot, ids: &[String], cfg: &DatasetConfig, ops: &dyn PointOps) -> SplitSamples {
    let mut out = SplitSamples::default();
    for id in ids {
        if !root.path("velodyne", id, "bin").exists() {
            out.absent += 1;
            continue;
        }
        let frame = (|| -> kitti::Result<Vec<Sample>> {
            let Some(labels) = root.labels(id)? else { return Ok(Vec::new()) };
            let calib = root.calib(id)?;
            let left = root.left_size(id)?;
            let right = root.right_size(id)?.unwrap_or(left);
            let points = root.points(id)?;
            let points = kitti::fov_filter(&kitti::range_filter(&points, &kitti::POINT_CLOUD_RANGE), &calib, left);
            let objects: Vec<(Class, Box2d, Box3d)> = labels.iter().filter_map(|o| Some((o.class()?, o.bbox, o.box3d(&calib)))).collect();
            Ok(frame_samples(id, &calib, &points, &objects, right, cfg, ops))
        })();
        match frame {
            Ok(s) => {
                out.frames += 1;
                out.samples.extend(s);
            }
            Err(e) => out.failed.push((id.clone(), e.to_string())),
        }
    }
    out
}
