//! The GPU check: each network on the GPU against the CPU engine on one frame, with seeded random
//! weights (no checkpoint needed). Per network, the largest relative error of each output map,
//! whether the boxes are the same one for one, and the cold, warm and CPU times.

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use models::faster_rcnn::{FasterRcnn, ImageU8};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// The bar for a map: its largest difference at most this fraction of its largest value. The
/// models' own parity tests hold 1e-4 on lavapipe; a GPU may sum in another order or use
/// tensor-core precision, so the check reports the figure and fails only past 1e-3.
pub const MAP_TOL: f64 = 1e-3;

/// What the check runs.
#[derive(Debug, Clone)]
pub struct CheckSettings {
    /// The frame to run (its sweep, both images, its ground-truth frustums).
    pub frame: String,
    /// Seed of the random weights.
    pub seed: u64,
    pub lidar_model_config: Option<PathBuf>,
    pub lidar_keys: Option<PathBuf>,
    pub rgb_model_config: Option<PathBuf>,
    pub rgb_keys: Option<PathBuf>,
    /// Frustum PointNet layout: `release` or `tiny`.
    pub localizer_net: String,
    /// Warm runs per network and device (the medians are reported).
    pub warm_runs: usize,
}

/// Largest |a - b| over the largest |b|.
fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs() as f64)).max(1e-30);
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((*x as f64 - *y as f64).abs())) / scale
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// One network's figures.
pub struct Report {
    name: &'static str,
    maps: Vec<(String, f64)>,
    boxes: (usize, usize, usize),
    /// Whether the boxes are part of the verdict (see [`faster_rcnn`] for when they are not).
    boxes_judged: bool,
    cold_ms: f64,
    warm_ms: f64,
    cpu_ms: f64,
}

impl Report {
    pub fn passed(&self) -> bool {
        let boxes = self.boxes.2 == 0 && self.boxes.0 == self.boxes.1;
        self.maps.iter().all(|(_, e)| *e <= MAP_TOL) && (boxes || !self.boxes_judged)
    }
    pub fn print(&self) {
        println!("## {}", self.name);
        println!("| output | max relative error |");
        println!("| --- | --- |");
        for (m, e) in &self.maps {
            println!("| {m} | {e:.2e} |");
        }
        let (c, g, u) = self.boxes;
        let note = if self.boxes_judged { "" } else { " (reported, not judged: see tools/README.md)" };
        println!("boxes: CPU {c}, GPU {g}, CPU boxes without a GPU twin {u}{note}");
        println!(
            "time: GPU first call {:.0} ms (cold), GPU warm {:.1} ms, CPU {:.1} ms: {}",
            self.cold_ms,
            self.warm_ms,
            self.cpu_ms,
            if self.passed() { "PASS" } else { "FAIL" }
        );
    }
    pub fn json(&self) -> serde_json::Value {
        json!({
            "network": self.name,
            "max_rel_err": self.maps.iter().map(|(m, e)| (m.clone(), json!(e))).collect::<serde_json::Map<_, _>>(),
            "boxes_cpu": self.boxes.0, "boxes_gpu": self.boxes.1, "boxes_without_twin": self.boxes.2, "boxes_judged": self.boxes_judged,
            "gpu_first_call_ms": self.cold_ms, "gpu_warm_ms": self.warm_ms, "cpu_ms": self.cpu_ms,
            "passed": self.passed(),
        })
    }
}

/// Time `f` once (the first call) and then `runs` times; (first ms, median ms, last result).
fn timed<T>(runs: usize, mut f: impl FnMut(usize) -> Result<T>) -> Result<(f64, f64, T)> {
    let t = Instant::now();
    let mut last = f(0)?;
    let first = t.elapsed().as_secs_f64() * 1e3;
    let mut times = Vec::new();
    for k in 1..=runs {
        let t = Instant::now();
        last = f(k)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok((first, median(times), last))
}

pub fn pointpillars(a: &CheckSettings, root: &kitti::KittiRoot, gpu: &Device) -> Result<Report> {
    let cfg = crate::weights::pointpillars_config(a.lidar_model_config.as_deref())?;
    let bytes = crate::weights::random_weights(weights_convert::Model::PointPillarsKitti3Class, a.lidar_keys.as_deref(), a.seed)?;
    let (calib, size) = (root.calib(&a.frame)?, root.left_size(&a.frame)?);
    let points = kitti::range_filter(&kitti::fov_filter(&root.points(&a.frame)?, &calib, size), &cfg.point_cloud_range);
    let load = |d: &Device| models::PointPillars::load_bytes(cfg.clone(), bytes.clone(), d).map_err(|e| crate::panics::with_quiet(e.into()));
    let (cpu, gpu) = (load(&Device::flex())?, load(gpu)?);
    // distinct inputs per run (one point left out), so that no run repeats the previous one
    let input = |k: usize| -> Vec<[f32; 4]> { points.iter().enumerate().filter(|(i, _)| *i != k).map(|(_, p)| *p).collect() };
    let (cold, warm, _) = timed(a.warm_runs, |k| gpu.detect_raw(&input(k + 1)).map_err(|e| crate::panics::with_quiet(e.into())))?;
    let (_, cpu_ms, _) = timed(a.warm_runs, |k| cpu.detect_raw(&input(k + 1)).map_err(anyhow::Error::from))?;
    let vox = cpu.voxelize(&points);
    let (x, y) = (cpu.forward_all(&vox)?, gpu.forward_all(&gpu.voxelize(&points))?);
    let v = models::to_vec;
    let maps = vec![
        ("cls_score".to_string(), rel_err(&v(y.head.cls_score)?, &v(x.head.cls_score)?)),
        ("bbox_pred".to_string(), rel_err(&v(y.head.bbox_pred)?, &v(x.head.bbox_pred)?)),
        ("dir_cls_pred".to_string(), rel_err(&v(y.head.dir_cls_pred)?, &v(x.head.dir_cls_pred)?)),
    ];
    let (c, g) = (cpu.detect_raw(&points)?, gpu.detect_raw(&points)?);
    // boxes within 1e-4 of the last kept score may trade places with a near-tie at the cut
    let cut = c.iter().map(|b| b.score).fold(f32::INFINITY, f32::min) + 1e-4;
    let kept: Vec<_> = c.iter().filter(|b| b.score > cut).cloned().collect();
    let lost = geometry::unmatched_one_to_one(&kept, &g, |p, q| {
        let iou = geometry::iou_3d(&geometry::Box3d::from_f32(p.bbox), &geometry::Box3d::from_f32(q.bbox));
        (p.label == q.label && (p.score - q.score).abs() <= 1e-4 && iou > 0.99).then_some(iou)
    })
    .len();
    Ok(Report { name: "PointPillars", maps, boxes: (c.len(), g.len(), lost), boxes_judged: true, cold_ms: cold, warm_ms: warm, cpu_ms })
}

pub fn faster_rcnn(a: &CheckSettings, root: &kitti::KittiRoot, gpu: &Device) -> Result<Report> {
    let cfg = crate::weights::faster_rcnn_config(a.rgb_model_config.as_deref())?;
    let bytes = crate::weights::random_weights(crate::weights::contract_of(&cfg), a.rgb_keys.as_deref(), a.seed)?;
    let image = |folder: &str| -> Result<ImageU8> {
        let p = root.path(folder, &a.frame, "png");
        let img = kitti::read_image(&p)?;
        Ok(ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() })
    };
    let views = [image("image_2")?, image("image_3")?];
    let what = format!("random weights (seed {})", a.seed);
    let load = |d: &Device| FasterRcnn::load_bytes(cfg.clone(), bytes.clone(), &what, d).map_err(|e| crate::panics::with_quiet(e.into()));
    let (cpu, gpu) = (load(&Device::flex())?, load(gpu)?);
    let pair = [&views[0], &views[1]];
    let both = |m: &FasterRcnn| -> Result<Vec<Vec<models::faster_rcnn::Detection>>> {
        m.detect_many(&pair).into_iter().map(|r| r.map_err(|e| crate::panics::with_quiet(e.into()))).collect()
    };
    let (cold, warm, g) = timed(a.warm_runs, |_| both(&gpu))?;
    let (_, cpu_ms, c) = timed(a.warm_runs, |_| both(&cpu))?;
    // the maps of the left view, and the RoI head on the CPU's own proposals (so that both
    // devices classify the same boxes)
    let input = models::faster_rcnn::preprocess::prepare(&views[0], cfg.resize_scale).1;
    let (_, x) = cpu.run(&input, true)?;
    let (_, y) = gpu.run(&input, true)?;
    let (x, y) = (x.context("CPU intermediates")?, y.context("GPU intermediates")?);
    let mut maps = Vec::new();
    for (i, (p, q)) in x.neck.iter().zip(&y.neck).enumerate() {
        maps.push((format!("neck.{i} (left)"), rel_err(&q.to_chw(), &p.to_chw())));
    }
    for (i, ((pc, pr), (qc, qr))) in x.rpn.iter().zip(&y.rpn).enumerate() {
        maps.push((format!("rpn_cls.{i} (left)"), rel_err(&qc.to_chw(), &pc.to_chw())));
        maps.push((format!("rpn_reg.{i} (left)"), rel_err(&qr.to_chw(), &pr.to_chw())));
    }
    let neck = gpu.stage_one(&input, false)?.1;
    let (_, cls, reg) = gpu.roi_stage(&neck, &x.proposals, false)?;
    maps.push(("cls_score (left, CPU proposals)".into(), rel_err(&cls, &x.cls_score)));
    maps.push(("bbox_pred (left, CPU proposals)".into(), rel_err(&reg, &x.bbox_pred)));
    let (mut n_c, mut n_g, mut lost) = (0, 0, 0);
    for (cv, gv) in c.iter().zip(&g) {
        let cut = cv.iter().map(|d| d.score).fold(f32::INFINITY, f32::min) + 1e-4;
        let kept: Vec<_> = cv.iter().filter(|d| d.score > cut).cloned().collect();
        let b = |d: &models::faster_rcnn::Detection| geometry::Box2d::new(d.bbox[0] as f64, d.bbox[1] as f64, d.bbox[2] as f64, d.bbox[3] as f64);
        lost += geometry::unmatched_one_to_one(&kept, gv, |p, q| {
            let iou = geometry::iou_2d(&b(p), &b(q));
            (p.label == q.label && (p.score - q.score).abs() <= 1e-4 && iou > 0.99).then_some(iou)
        })
        .len();
        (n_c, n_g) = (n_c + cv.len(), n_g + gv.len());
    }
    // With random weights the class scores of thousands of candidates crowd together, so the
    // devices' rounding differences (about 1e-6) reorder near-ties, and soft-NMS (which decays
    // each box by those ranked above it) carries a swap on to other boxes. The boxes are
    // reported; the verdict rests on the maps, which hold everything the GPU computes (the RoI
    // head compared on the same proposals).
    Ok(Report { name: "Faster R-CNN (both views)", maps, boxes: (n_c, n_g, lost), boxes_judged: false, cold_ms: cold, warm_ms: warm, cpu_ms })
}

pub fn localizer(a: &CheckSettings, root: &kitti::KittiRoot, _ctx: &Arc<gpu::GpuContext>, gpu: &Device) -> Result<Report> {
    use models::frustum_pointnet::{FrustumPointNet, SeededDraws};
    let cfg = crate::localizer::localizer_config(&a.localizer_net)?;
    let bytes = crate::localizer::random_localizer_bytes(&cfg, a.seed)?;
    let samples = train::dataset::root_samples(root, std::slice::from_ref(&a.frame), &train::dataset::DatasetConfig::val(), &point_ops::crop::CpuPointOps);
    if let Some((id, e)) = samples.failed.first() {
        bail!("frame {id}: {e}");
    }
    if samples.samples.is_empty() {
        bail!("frame {} has no labelled Car, Pedestrian or Cyclist to cut a frustum for", a.frame);
    }
    let frustums: Vec<&[[f32; 5]]> = samples.samples.iter().map(|s| s.points.as_slice()).collect();
    let one_hot: Vec<[f32; 3]> = samples.samples.iter().map(|s| s.class.one_hot()).collect();
    let what = format!("random weights (seed {})", a.seed);
    let cpu = FrustumPointNet::load_bytes(cfg.clone(), bytes.clone(), &what, &Device::flex(), Arc::new(point_ops::sampling::CpuSamplingOps))
        .map_err(|e| crate::panics::with_quiet(e.into()))?;
    // as `hlcf fuse` runs it on a GPU: the point kernels on the network's own device
    let gpu_net = FrustumPointNet::load_bytes(cfg.clone(), bytes, &what, gpu, models::frustum_pointnet::PointOps::Device)
        .map_err(|e| crate::panics::with_quiet(e.into()))?;
    let run = |m: &FrustumPointNet, seed: u64| m.forward(&frustums, one_hot.clone(), &mut SeededDraws::new(seed)).map_err(|e| crate::panics::with_quiet(e.into()));
    let (cold, warm, _) = timed(a.warm_runs, |k| run(&gpu_net, k as u64 + 1))?;
    let (_, cpu_ms, _) = timed(a.warm_runs, |k| run(&cpu, k as u64 + 1))?;
    let (x, y) = (run(&cpu, 0)?, run(&gpu_net, 0)?);
    let v = |t: &burn::tensor::Tensor<2>| models::to_vec(t.clone());
    let mut maps = vec![("object mask (points that differ)".to_string(), x.mask.iter().zip(&y.mask).filter(|(p, q)| p != q).count() as f64)];
    for (name, p, q) in [
        ("seg_logits", &x.seg_logits, &y.seg_logits),
        ("seg_center", &x.seg_center, &y.seg_center),
        ("tnet_center", &x.tnet_center, &y.tnet_center),
        ("box_features", &x.box_features, &y.box_features),
        ("outputs", &x.outputs, &y.outputs),
    ] {
        maps.push((name.to_string(), rel_err(&v(q)?, &v(p)?)));
    }
    let b = frustums.len();
    let (pc, pg) = (models::frustum_pointnet::predictions(&cfg, x, b)?, models::frustum_pointnet::predictions(&cfg, y, b)?);
    let lost = pc.iter().zip(&pg).filter(|(p, q)| geometry::iou_3d(&p.bbox, &q.bbox) <= 0.99).count();
    Ok(Report { name: "Frustum PointNet localizer", maps, boxes: (b, b, lost), boxes_judged: true, cold_ms: cold, warm_ms: warm, cpu_ms })
}
