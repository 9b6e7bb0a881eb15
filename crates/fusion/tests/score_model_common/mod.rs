//! The DEV frames with real published detections, read for the score model's benchmark
//! (benches/score_model.rs).
//!
//! Pairs: hxb_car_3d (probability scores) and pointgnn_car_3d (`lidar.score_map = exp`), each
//! with cascade_rcnn_car_2d and Frustum PointNets' 2D set; left view only (no right-image
//! detections exist); hlcf's default fusion with `lidar.score_thresholds = [0, 0, 0]`, so every
//! input box reaches the fusion, as in the LiDAR-only row it is compared with.
#![allow(dead_code)]

use fusion::config::FusionConfig;
use fusion::pipeline::{lidar_evidence, FrameInput, FrameOutput, Origin};
use fusion::score_model::{target, GtObject, Sample};
use geometry::{Calib, Det2d, Det3d, ImageSize, View};
use kitti::eval::{evaluate, Difficulty, EvalFrame, EvalOptions, Metric, OverlapSet};
use kitti::{KittiRoot, Object, ScoreColumn};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const PAIRS: [(&str, &str); 4] = [
    ("hxb_car_3d", "cascade_rcnn_car_2d"),
    ("hxb_car_3d", "fpointnet_2d"),
    ("pointgnn_car_3d", "cascade_rcnn_car_2d"),
    ("pointgnn_car_3d", "fpointnet_2d"),
];

/// `../shared/data` (the testdata locator: absent outside CI -> `None`, in CI a failure).
pub fn data_root() -> Option<PathBuf> {
    testdata::shared("data/detections_dev")?;
    testdata::shared("data")
}

pub struct DevFrame {
    pub id: String,
    pub calib: Calib,
    pub size: ImageSize,
    /// The LiDAR result file's lines, and per 3D detection the index of its line.
    pub objects: Vec<Object>,
    pub det_obj: Vec<usize>,
    pub lidar: Vec<Det3d>,
    pub left: Vec<Det2d>,
    pub labels: Vec<Object>,
    pub gt: Vec<GtObject>,
}

impl DevFrame {
    pub fn input(&self) -> FrameInput<'_> {
        FrameInput {
            calib: &self.calib,
            left_size: self.size,
            right_size: None,
            lidar: &self.lidar,
            left: &self.left,
            right: None,
            points: None,
        }
    }

    /// The fit rows of this frame under `cfg`.
    pub fn samples(&self, cfg: &FusionConfig) -> Vec<Sample> {
        lidar_evidence(&self.input(), cfg, None)
            .into_iter()
            .filter_map(|(i, e)| {
                let t = target(&self.lidar[i], &self.objects[self.det_obj[i]].bbox, &self.gt)?;
                Some(Sample { evidence: e, target: t })
            })
            .collect()
    }

    /// The fused result lines, as `hlcf fuse --bbox input` writes them.
    pub fn result(&self, out: &FrameOutput) -> Vec<Object> {
        out.dets
            .iter()
            .filter_map(|f| match f.origin {
                Origin::Lidar { index, .. } => {
                    let mut o = self.objects[self.det_obj[index]].clone();
                    o.kind = f.det.class.name().to_string();
                    o.score = Some(f.det.score);
                    Some(o)
                }
                Origin::Recovered => None,
            })
            .collect()
    }
}

/// KITTI's image_2 size for the recording day, from P2's focal length (DEV has no images).
fn size_from_focal(c: &Calib) -> ImageSize {
    let f = c.p_of(View::Left)[(0, 0)];
    for (ff, w, h) in [(721.5377, 1242, 375), (707.0493, 1224, 370), (718.3351, 1238, 374), (718.856, 1241, 376)] {
        if (f - ff).abs() < 1e-3 {
            return ImageSize::new(w, h);
        }
    }
    panic!("unknown focal length {f}")
}

pub fn load(root: &Path, lidar_set: &str, rgb_set: &str) -> Vec<DevFrame> {
    let kr = KittiRoot::new(&root.join("kitti_val_dev")).expect("kitti_val_dev root");
    let ids = kitti::read_split(&root.join("kitti_val_dev/ImageSets/dev.txt")).unwrap();
    let det = root.join("detections_dev");
    let lines: Option<BTreeMap<String, Vec<Det2d>>> = (rgb_set == "fpointnet_2d")
        .then(|| kitti::read_det2d_lines(&det.join("fpointnet_2d/rgb_detection_dev.txt")).unwrap());
    ids.iter()
        .map(|id| {
            let calib = kr.calib(id).unwrap();
            let size = size_from_focal(&calib);
            let read = |set: &str| {
                let p = det.join(set).join(format!("{id}.txt"));
                if p.exists() {
                    kitti::read_objects(&p, ScoreColumn::Required).unwrap()
                } else {
                    Vec::new()
                }
            };
            let objects = read(lidar_set);
            let (mut lidar, mut det_obj) = (Vec::new(), Vec::new());
            for (k, o) in objects.iter().enumerate() {
                if let Some(d) = o.det3d(&calib) {
                    lidar.push(d);
                    det_obj.push(k);
                }
            }
            let left = match &lines {
                Some(m) => m.get(id).cloned().unwrap_or_default(),
                None => read(rgb_set)
                    .iter()
                    .filter_map(|o| Some(Det2d { bbox: o.bbox, class: o.class()?, score: o.score? }))
                    .collect(),
            };
            let labels = kr.labels(id).unwrap().unwrap_or_default();
            let gt = labels.iter().filter_map(|o| GtObject::from_kind(&o.kind, o.box3d(&calib), o.bbox)).collect();
            DevFrame { id: id.clone(), calib, size, objects, det_obj, lidar, left, labels, gt }
        })
        .collect()
}

/// The configuration of the README's "hlcf default" row of a LiDAR set (Point-GNN: `exp` scores,
/// no LiDAR score threshold), with `semantic.relabel = false` when `keep_labels`.
pub fn config(lidar_set: &str, keep_labels: bool) -> FusionConfig {
    let mut cfg = FusionConfig::default();
    if lidar_set == "pointgnn_car_3d" {
        cfg.set("lidar.score_thresholds=[0,0,0]").unwrap();
        cfg.set("lidar.score_map=exp").unwrap();
    }
    cfg.semantic.relabel = !keep_labels;
    cfg
}

/// 5-fold cross-validation over frames: each frame fused by the model fitted on the other folds.
/// Returns the fused frames (in `frames` order) and the fit time in seconds.
pub fn cross_validate(frames: &[DevFrame], cfg: &FusionConfig, folds: usize, seed: u64) -> (Vec<EvalFrame>, f64) {
    use fusion::pipeline::match_and_fuse_scored;
    use fusion::score_model::{cv_folds, FitOptions, ScoreModel};
    let fold = cv_folds(frames.len(), folds, seed);
    let samples: Vec<Vec<Sample>> = frames.iter().map(|f| f.samples(cfg)).collect();
    let mut fused: Vec<Option<EvalFrame>> = (0..frames.len()).map(|_| None).collect();
    let mut fit_s = 0.0;
    for k in 0..folds {
        let fit_idx: Vec<usize> = (0..frames.len()).filter(|&i| fold[i] != k).collect();
        let ids: Vec<String> = fit_idx.iter().map(|&i| frames[i].id.clone()).collect();
        let rows: Vec<Sample> = fit_idx.iter().flat_map(|&i| samples[i].iter().copied()).collect();
        let t = std::time::Instant::now();
        let model = ScoreModel::fit(&rows, &ids, cfg, &FitOptions::default()).unwrap();
        fit_s += t.elapsed().as_secs_f64();
        let held: Vec<usize> = (0..frames.len()).filter(|&i| fold[i] == k).collect();
        let held_ids: Vec<String> = held.iter().map(|&i| frames[i].id.clone()).collect();
        // The fit never sees the frames it is scored on.
        model.check_disjoint(&held_ids).unwrap();
        for &i in &held {
            let f = &frames[i];
            let out = match_and_fuse_scored(&f.input(), cfg, &model);
            fused[i] = Some(EvalFrame { id: f.id.clone(), gt: f.labels.clone(), det: f.result(&out) });
        }
    }
    (fused.into_iter().map(|f| f.expect("every frame is held out once")).collect(), fit_s)
}

/// Car R40 AP, strict overlaps: key "3d_moderate" etc.
pub fn car_ap(frames: &[EvalFrame]) -> BTreeMap<String, f64> {
    let opts = EvalOptions { classes: vec![geometry::Class::Car], overlaps: vec![OverlapSet::Strict] };
    let mut aps = BTreeMap::new();
    for r in evaluate(frames, &opts) {
        let m = match r.metric {
            Metric::Bbox => "2d",
            Metric::Bev => "bev",
            Metric::Box3d => "3d",
            Metric::Aos => continue,
        };
        let d = match r.difficulty {
            Difficulty::Easy => "easy",
            Difficulty::Moderate => "moderate",
            Difficulty::Hard => "hard",
        };
        aps.insert(format!("{m}_{d}"), r.ap_r40);
    }
    aps
}

pub const KEYS: [&str; 9] =
    ["3d_easy", "3d_moderate", "3d_hard", "bev_easy", "bev_moderate", "bev_hard", "2d_easy", "2d_moderate", "2d_hard"];

pub fn row(aps: &BTreeMap<String, f64>) -> String {
    KEYS.chunks(3)
        .map(|c| c.iter().map(|k| format!("{:.2}", aps[*k])).collect::<Vec<_>>().join(" / "))
        .collect::<Vec<_>>()
        .join(" | ")
}
