//! `detect`'s frame: the branches on the sensors, then the fusion, with the networks' detections
//! handed on in memory exactly as a reader of the branches' result files would see them
//! ([`kitti::Object::as_written`]), so `hlcf detect` gives the files of `hlcf lidar` + `hlcf rgb`
//! + `hlcf fuse`. Also the loop over a split: frames read ahead on a second thread while the
//! networks run, `--resume`, the branches' files, and the summary's counts.

use crate::batch::{remove_stale_temporaries, Batch};
use crate::branches::{lidar_input, lidar_kept, read_rgb, rgb_objects};
use crate::fuser::{BboxOut, BranchDets, Fuser, Preloaded};
use crate::inputs::{det2d_of, lidar_frame};
use crate::networks::Networks;
use crate::panics::with_quiet;
use crate::stats::{peak_mb, retained_mb, Timings};
use anyhow::{Context, Result};
use fusion::config::FusionConfig;
use kitti::{KittiRoot, Object};
use models::faster_rcnn::ImageU8;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which images the RGB branch sees.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Views {
    /// image_2 only: no matching in image_3 and no Detection Recovery (monocular data).
    Left,
    /// image_2 and image_3.
    Both,
}

impl Views {
    /// The image folders read.
    pub fn folders(self) -> &'static [&'static str] {
        match self {
            Views::Left => &["image_2"],
            Views::Both => &["image_2", "image_3"],
        }
    }

    /// `asked`, or where none was asked, both views when the root has an image_3 folder and the
    /// left view alone (with the notice returned) when it has none.
    pub fn resolve(asked: Option<Views>, root: &KittiRoot) -> (Views, Option<String>) {
        match asked {
            Some(v) => (v, None),
            None if root.split_dir.join("image_3").is_dir() => (Views::Both, None),
            None => {
                let n = format!(
                    "no image_3 in {}: the left view only, without Detection Recovery (--views left says so; --views both needs image_3)",
                    root.split_dir.display()
                );
                (Views::Left, Some(n))
            }
        }
    }
}

/// A branch's objects as its result file holds them ([`Object::as_written`]); a non-finite value
/// fails the frame, as a reader of that file would refuse it.
fn written(objects: &[Object], branch: &str) -> Result<Vec<Object>> {
    objects
        .iter()
        .map(|o| match o.non_finite_field() {
            Some(f) => Err(anyhow::anyhow!("{branch}: a {} detection with a non-finite {f}", o.kind)),
            None => Ok(o.as_written()),
        })
        .collect()
}

/// One frame's inputs, read (and the images decoded) ahead of the networks.
pub struct FrameRead {
    pub pre: Preloaded,
    /// One per view, in [`Views::folders`]' order.
    pub images: Vec<Result<ImageU8>>,
}

/// Read frame `id`: calibration, image sizes, point cloud, the views' images decoded.
pub fn read_frame(root: &KittiRoot, id: &str, views: Views) -> Result<FrameRead> {
    let calib = root.calib(id)?;
    let left_size = root.left_size(id)?;
    let right_size = if views == Views::Both { root.right_size(id)? } else { None };
    let points = root.points(id)?;
    let images = views.folders().iter().map(|f| read_rgb(&root.path(f, id, "png"))).collect();
    Ok(FrameRead { pre: Preloaded { calib, left_size, right_size, points }, images })
}

/// One frame's outputs: the fused objects and the branches' own (`None`: the view's image was
/// missing or unreadable, reported in `view_errors`).
pub struct FrameOut {
    pub fused: Vec<Object>,
    pub lidar: Vec<Object>,
    pub views: Vec<Option<Vec<Object>>>,
    pub view_errors: Vec<String>,
}

/// The networks and the fusion of one run.
pub struct Detector<'a> {
    pub root: &'a KittiRoot,
    pub nets: &'a Networks,
    pub views: Views,
    cfg: &'a FusionConfig,
}

impl<'a> Detector<'a> {
    pub fn new(root: &'a KittiRoot, cfg: &'a FusionConfig, nets: &'a Networks, views: Views) -> Self {
        Detector { root, nets, views, cfg }
    }

    /// The fusion with the networks' current localizer (the CPU's after a fallback).
    fn fuser(&self) -> Fuser<'_> {
        Fuser {
            root: self.root,
            cfg: self.cfg,
            model: None,
            ops: self.nets.ops.as_ref(),
            loc: self.nets.loc(),
            bbox: BboxOut::Input,
            right_input: self.views == Views::Both,
        }
    }

    /// Frame `id` read and run.
    pub fn frame(&self, id: &str, times: &mut Timings) -> Result<FrameOut> {
        let t = Instant::now();
        let read = read_frame(self.root, id, self.views)?;
        times.add("io", t);
        self.frame_read(id, read, times)
    }

    /// The RGB branch on the views' images, as one batch where the engine allows. A view whose
    /// image is missing or unreadable has no detections (as `hlcf rgb` writes no file for it
    /// and `hlcf fuse` then reads none); it is reported.
    fn rgb(&self, images: &[Result<ImageU8>]) -> Result<(Vec<Option<Vec<Object>>>, Vec<String>)> {
        let (mut views, mut errors) = (Vec::with_capacity(images.len()), Vec::new());
        let ok: Vec<&ImageU8> = images.iter().filter_map(|i| i.as_ref().ok()).collect();
        let mut results = self.nets.frcnn().detect_many(&ok);
        // a GPU that fails at run time (not a bad input): under --device auto, both views again
        // on the CPU
        if let Some(Err(e)) = results.iter().find(|r| matches!(r, Err(models::Error::Backend(_)))) {
            if self.nets.fall_back(&with_quiet(anyhow::anyhow!("Faster R-CNN: {e}")))? {
                results = self.nets.frcnn().detect_many(&ok);
            }
        }
        let mut dets = results.into_iter();
        for (img, folder) in images.iter().zip(self.views.folders()) {
            let d = match img {
                Ok(_) => dets.next().expect("one result per image").map_err(|e| with_quiet(e.into())),
                Err(e) => Err(anyhow::anyhow!("{e:#}")),
            };
            match d {
                Ok(d) => views.push(Some(written(&rgb_objects(&d, &self.nets.classes), &format!("Faster R-CNN on {folder}"))?)),
                Err(e) => {
                    errors.push(format!("{folder}: {e:#}"));
                    views.push(None);
                }
            }
        }
        Ok((views, errors))
    }

    /// PointPillars' objects of a frame; a GPU failing at run time under --device auto moves the
    /// networks to the CPU and runs it there.
    fn lidar(&self, pre: &Preloaded) -> Result<Vec<Object>> {
        let input = lidar_input(&pre.points, &pre.calib, pre.left_size, &self.nets.range);
        let dets = match self.nets.pp().detect(&input) {
            Ok(d) => d,
            Err(e @ models::Error::Backend(_)) if self.nets.fall_back(&with_quiet(anyhow::anyhow!("PointPillars: {e}")))? => {
                self.nets.pp().detect(&input).map_err(|e| with_quiet(e.into()))?
            }
            Err(e) => return Err(with_quiet(e.into())),
        };
        written(&lidar_kept(&dets, &self.nets.lidar_thresholds, &pre.calib, pre.left_size), "PointPillars")
    }

    /// The branches and the fusion on a frame already read.
    pub fn frame_read(&self, id: &str, read: FrameRead, times: &mut Timings) -> Result<FrameOut> {
        let FrameRead { pre, images } = read;
        let (t, r) = (Instant::now(), gpu::device_reads());
        let lidar = self.lidar(&pre)?;
        times.add("lidar", t);
        times.add_reads_since("lidar", r);
        let (t, r) = (Instant::now(), gpu::device_reads());
        let (views, view_errors) = self.rgb(&images)?;
        let rgb_stage = if self.views == Views::Both { "rgb_both_views" } else { "rgb_left_view" };
        times.add(rgb_stage, t);
        times.add_reads_since(rgb_stage, r);
        let (t, r) = (Instant::now(), gpu::device_reads());
        let (fused, report) = self.fuser().fuse_frame(id, Some(&pre), |calib| {
            let view = |k: usize| views.get(k).and_then(|v| v.as_deref()).map(det2d_of);
            Ok(BranchDets { lidar: lidar_frame(lidar.clone(), calib, false), left: view(0), right: view(1) })
        })?;
        let total = t.elapsed().as_secs_f64() * 1e3;
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        // the fusion's reads are Detection Recovery's (the point kernels, the localizer)
        times.add_reads_since("detection_recovery", r);
        let (m, s, r) = (ms(report.times.matching), ms(report.times.semantic), ms(report.times.recovery));
        times.add_ms("bbox_matching", m);
        times.add_ms("semantic_fusion", s);
        times.add_ms("detection_recovery", r);
        for (ms, reads) in self.nets.localizer_batches() {
            times.add_ms("localizer", ms);
            times.add_reads("localizer", reads);
        }
        times.add_ms("fusion_other", (total - m - s - r).max(0.0));
        Ok(FrameOut { fused, lidar, views, view_errors })
    }
}

/// What a `detect` run over a split writes besides the fused results.
pub struct DetectOutputs<'a> {
    pub out: &'a Path,
    /// Skip frames whose result file exists (written atomically and last, so complete).
    pub resume: bool,
    /// Also write the branches' files under `<out>/branches/{lidar,image_2,image_3}/`.
    pub keep_branches: bool,
    /// Called after a frame's result is written (a picture of it); its error is reported as the
    /// view `viz` of the frame, and the result stands.
    pub after_frame: Option<&'a dyn Fn(&str, &Path) -> Result<()>>,
}

/// What a `detect` run did.
pub struct DetectRun {
    pub done: usize,
    pub skipped: usize,
    pub failed: Vec<serde_json::Value>,
    pub failed_views: Vec<serde_json::Value>,
    pub times: Timings,
    pub rss_every_10: Vec<Option<f64>>,
    pub peak_every_10: Vec<Option<f64>>,
}

impl DetectOutputs<'_> {
    fn branch_dir(&self, b: &str) -> PathBuf {
        self.out.join("branches").join(b)
    }

    /// The output folders, once the networks are loaded (a bad checkpoint leaves nothing).
    pub fn create(&self) -> Result<()> {
        std::fs::create_dir_all(self.out).with_context(|| format!("creating {}", self.out.display()))?;
        remove_stale_temporaries(self.out);
        if self.keep_branches {
            for b in ["lidar", "image_2", "image_3"] {
                let d = self.branch_dir(b);
                std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
            }
        }
        Ok(())
    }

    /// A frame's files: the branches' (where kept), then the fused result, last.
    fn write(&self, id: &str, f: &FrameOut, views: Views, times: &mut Timings) -> Result<()> {
        if self.keep_branches {
            kitti::write_objects_atomic(&self.branch_dir("lidar").join(format!("{id}.txt")), &f.lidar)?;
            for (b, objs) in views.folders().iter().zip(&f.views) {
                let p = self.branch_dir(b).join(format!("{id}.txt"));
                match objs {
                    Some(objs) => kitti::write_objects_atomic(&p, objs)?,
                    None => {
                        let _ = std::fs::remove_file(&p);
                    }
                }
            }
            // a view this run does not see has no file (an earlier run's must not pass for one)
            for b in Views::Both.folders().iter().filter(|b| !views.folders().contains(b)) {
                let _ = std::fs::remove_file(self.branch_dir(b).join(format!("{id}.txt")));
            }
        }
        let t = Instant::now();
        kitti::write_objects_atomic(&self.out.join(format!("{id}.txt")), &f.fused)?;
        times.add("write", t);
        Ok(())
    }
}

/// Run `det` over `ids` into `outs`, the next frames read on a second thread meanwhile.
pub fn run_detect(det: &Detector<'_>, ids: &[String], outs: &DetectOutputs<'_>) -> DetectRun {
    let todo: Vec<&String> = ids.iter().filter(|id| !(outs.resume && outs.out.join(format!("{id}.txt")).is_file())).collect();
    let mut run = DetectRun {
        done: 0,
        skipped: ids.len() - todo.len(),
        failed: Vec::new(),
        failed_views: Vec::new(),
        times: Timings::default(),
        rss_every_10: Vec::new(),
        peak_every_10: Vec::new(),
    };
    let mut batch = Batch::new(ids.len(), "detect {bar:40} {pos}/{len} frames {per_sec} [{elapsed_precise} < {eta_precise}] {msg}");
    batch.skip(run.skipped);
    let (tx, rx) = std::sync::mpsc::sync_channel::<(Result<FrameRead>, f64)>(2);
    std::thread::scope(|scope| {
        let (root, todo_ref, views) = (det.root, &todo, det.views);
        scope.spawn(move || {
            for id in todo_ref.iter() {
                let t = Instant::now();
                let r = read_frame(root, id, views);
                if tx.send((r, t.elapsed().as_secs_f64() * 1e3)).is_err() {
                    break;
                }
            }
        });
        for (id, (read, io_ms)) in todo.iter().copied().zip(rx.iter()) {
            run.times.add_ms("io", io_ms);
            one_frame(det, id, read, outs, &mut batch, &mut run);
        }
    });
    run.failed = batch.finish().iter().map(|f| f.json()).collect();
    run
}

/// One frame of [`run_detect`]: run, write, draw, count.
fn one_frame(det: &Detector<'_>, id: &str, read: Result<FrameRead>, outs: &DetectOutputs<'_>, batch: &mut Batch, run: &mut DetectRun) {
    let result = outs.out.join(format!("{id}.txt"));
    let mut view_errors = Vec::new();
    let times = &mut run.times;
    let ok = batch.unit(id, Some(&result), |_| {
        let f = det.frame_read(id, read?, times)?;
        view_errors = f.view_errors.clone();
        outs.write(id, &f, det.views, times)
    });
    for e in &view_errors {
        batch.say(&format!("error: frame {id} {e}"));
        run.failed_views.push(json!({ "id": id, "error": e }));
    }
    let Some(()) = ok else { return };
    if let Some(after) = outs.after_frame {
        let t = Instant::now();
        match after(id, &result) {
            Ok(()) => run.times.add("viz", t),
            Err(e) => {
                batch.say(&format!("error: frame {id} --viz: {e:#}"));
                run.failed_views.push(json!({ "id": id, "error": format!("viz: {e:#}") }));
            }
        }
    }
    run.done += 1;
    if run.done % 10 == 0 {
        run.rss_every_10.push(retained_mb());
        run.peak_every_10.push(peak_mb());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A detection that its result file could not hold (a non-finite value: an exploding decode,
    /// garbage from a GPU) fails its frame, naming the branch and the field, as reading the file
    /// back would; finite ones pass at the file's precision.
    #[test]
    fn a_non_finite_detection_fails_the_frame() {
        let o = Object {
            kind: "Car".into(),
            truncated: 0.0,
            occluded: 0,
            alpha: 0.123456,
            bbox: geometry::Box2d::new(1.0, 2.0, 30.0, 40.0),
            hwl: [1.5, 1.6, 3.9],
            loc: [1.0, 1.5, 20.0],
            ry: 0.1,
            score: Some(0.9),
        };
        let ok = written(std::slice::from_ref(&o), "PointPillars").unwrap();
        assert_eq!(ok[0].alpha, 0.1235);
        let mut bad = o.clone();
        bad.hwl[2] = f64::INFINITY;
        let e = written(&[o, bad], "PointPillars").unwrap_err().to_string();
        assert!(e.contains("PointPillars") && e.contains("dimensions"), "{e}");
    }
}
