//! `hlcf rgb`: the RGB branch alone (Faster R-CNN) on image_2 and/or image_3 of a KITTI root,
//! 2D detections out as KITTI-format files (`<out>/image_2/<id>.txt`, `<out>/image_3/<id>.txt`:
//! class, the 2D box, placeholders for the 3D fields, the score last), which `hlcf fuse
//! --rgb-left / --rgb-right` read as they are.
//!
//! Every detection the model keeps is written (mmdet's test config: score > 0.05, at most 100);
//! the fusion applies its own score thresholds (`rgb.score_thresholds`). A view whose image is
//! missing or unreadable fails for that frame alone (reported, no file written), the other view
//! and the other frames go on; the exit status is non-zero at the end if anything failed.

use anyhow::{Context, Result};
use geometry::{Box2d, Class};
use indicatif::{ProgressBar, ProgressStyle};
use kitti::KittiRoot;
use models::faster_rcnn::{FasterRcnn, FasterRcnnConfig, ImageU8};
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ViewChoice {
    Left,
    Right,
    Both,
}

#[derive(clap::Args)]
pub struct Args {
    /// KITTI object root (the folder holding training/, or training/ itself).
    #[arg(long)]
    data: PathBuf,
    /// Faster R-CNN weights: a .safetensors written by weights_convert, or mmdet's .pth checkpoint
    /// itself (converted in memory, with the same checks).
    #[arg(long)]
    weights: PathBuf,
    /// The model's config as JSON (the reference generator's `*_config.json`, mmdet's key
    /// names; absent keys keep the release's values); default: the release's Faster R-CNN
    /// R101-FPN (4 anchors, 3 classes). `{"anchor_ratios": [0.5, 1.0, 2.0], "anchor_scales":
    /// [8]}` is mmdet's stock 3-anchor model, whose key list a .pth is then checked against.
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// The key list (`key<TAB>[shape]` lines) a .pth must match; default: the release model's.
    #[arg(long)]
    keys: Option<PathBuf>,
    /// Output folder: image_2/<id>.txt and image_3/<id>.txt.
    #[arg(long)]
    out: PathBuf,
    /// Which images: left (image_2), right (image_3) or both.
    #[arg(long, value_enum, default_value_t = ViewChoice::Both)]
    view: ViewChoice,
    /// ImageSets file of the frames to run; default: every frame of calib/.
    #[arg(long)]
    split: Option<PathBuf>,
    /// `auto` (a hardware GPU through wgpu when a working one is found, else the CPU with a
    /// notice; a software Vulkan such as lavapipe is skipped), `gpu` (any adapter, software
    /// ones included) or `cpu`.
    #[arg(long, value_enum, default_value_t = crate::device::DeviceChoice::Auto)]
    device: crate::device::DeviceChoice,
}

/// A detection as a KITTI result line with the 3D fields set to the devkit's "none" values.
pub(crate) fn object(d: &models::faster_rcnn::Detection, class: Class) -> kitti::Object {
    let b = d.bbox;
    kitti::Object {
        kind: class.name().to_string(),
        truncated: -1.0,
        occluded: -1,
        alpha: -10.0,
        bbox: Box2d::new(b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64),
        hwl: [-1.0, -1.0, -1.0],
        loc: [-1000.0, -1000.0, -1000.0],
        ry: -10.0,
        score: Some(d.score as f64),
    }
}

pub(crate) fn read_rgb(path: &Path) -> Result<ImageU8> {
    if !path.is_file() {
        anyhow::bail!("{}: no such image", path.display());
    }
    let img = kitti::read_image(path)?;
    Ok(ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() })
}

/// Our class of each of the model's labels.
pub(crate) fn classes_of(config: &FasterRcnnConfig) -> Result<Vec<Class>> {
    config
        .classes
        .iter()
        .map(|n| Class::from_name(n).ok_or_else(|| anyhow::anyhow!("model config: class {n:?} is not Car, Pedestrian or Cyclist")))
        .collect()
}

/// The key list a .pth is checked against: the release's 4-anchor model, or mmdet's stock
/// 3-anchor one when the model config has three anchors per location.
pub(crate) fn contract_of(config: &FasterRcnnConfig) -> weights_convert::Model {
    if config.num_anchors() == 3 {
        weights_convert::Model::FasterRcnnR101FpnKitti3ClassStock
    } else {
        weights_convert::Model::FasterRcnnR101FpnKitti3Class
    }
}

pub fn run(args: Args) -> Result<()> {
    let root = KittiRoot::new(&args.data)?;
    let ids = match &args.split {
        Some(s) => kitti::read_split(s)?,
        None => root.frame_ids()?,
    };
    let mut inputs = vec![args.weights.as_path()];
    inputs.extend(args.model_config.as_deref());
    inputs.extend(args.keys.as_deref());
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    let config = crate::device::faster_rcnn_config(args.model_config.as_deref())?;
    let classes = classes_of(&config)?;
    let views: Vec<(&str, geometry::View)> = match args.view {
        ViewChoice::Left => vec![("image_2", geometry::View::Left)],
        ViewChoice::Right => vec![("image_3", geometry::View::Right)],
        ViewChoice::Both => vec![("image_2", geometry::View::Left), ("image_3", geometry::View::Right)],
    };
    let weights = crate::device::weights_bytes(&args.weights, contract_of(&config), args.keys.as_deref())?;
    let device = crate::device::burn_device(args.device)?;
    let what = args.weights.display().to_string();
    let load = |device: &burn::tensor::Device| {
        FasterRcnn::load_bytes(config.clone(), weights.clone(), &what, device)
            .map_err(|e| crate::panics::with_quiet(e.into()))
            .with_context(|| format!("loading {what}"))
    };
    let mut model = crate::device::load_network(&device, args.device, "Faster R-CNN", &load)?;
    // the output folders once the model is loaded: a bad checkpoint leaves nothing behind
    for (folder, _) in &views {
        let d = args.out.join(folder);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    let say_device = |m: &FasterRcnn| {
        eprintln!("Faster R-CNN: {}", if crate::device::is_gpu(m.device()) { "Burn on the GPU (wgpu)" } else { "Burn on the CPU (flex)" })
    };
    say_device(&model);

    let pb = ProgressBar::new((ids.len() * views.len()) as u64);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} images {elapsed} {per_sec} {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    let (mut failed, mut boxes) = (0usize, 0usize);
    for id in &ids {
        for (folder, _) in &views {
            let out = args.out.join(folder).join(format!("{id}.txt"));
            let res = (|| -> Result<usize> {
                let img = read_rgb(&root.path(folder, id, "png"))?;
                let dets = match model.detect(&img) {
                    Ok(d) => d,
                    Err(e) if crate::device::falls_back(model.device(), args.device) => {
                        let e = crate::panics::with_quiet(e.into());
                        pb.suspend(|| eprintln!("notice: {}; Faster R-CNN continues on the CPU", crate::panics::one_line(&e)));
                        model = load(&burn::tensor::Device::flex())?;
                        pb.suspend(|| say_device(&model));
                        model.detect(&img)?
                    }
                    Err(e) => return Err(crate::panics::with_quiet(e.into())),
                };
                let objects: Vec<kitti::Object> = dets
                    .iter()
                    .filter_map(|d| classes.get(d.label).map(|&c| object(d, c)))
                    .collect();
                kitti::write_objects_atomic(&out, &objects)?;
                Ok(objects.len())
            })();
            match res {
                Ok(n) => boxes += n,
                Err(e) => {
                    failed += 1;
                    pb.suspend(|| eprintln!("error: frame {id} {folder}: {e:#}"));
                    let _ = std::fs::remove_file(&out);
                }
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let total = ids.len() * views.len();
    println!("{} of {total} images into {}: {boxes} boxes", total - failed, args.out.display());
    if failed > 0 {
        anyhow::bail!("{failed} images failed (see above)");
    }
    Ok(())
}
