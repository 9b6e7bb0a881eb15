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
use kitti::KittiRoot;
use models::faster_rcnn::FasterRcnn;
use pipeline::batch::Batch;
use pipeline::branches::{read_rgb, rgb_objects};
use pipeline::weights::{classes_of, contract_of};
use std::path::PathBuf;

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
    #[arg(long, value_enum, default_value_t = pipeline::DeviceChoice::Auto)]
    device: pipeline::DeviceChoice,
}

pub fn run(args: Args) -> Result<()> {
    let root = KittiRoot::new(&args.data)?;
    let ids = pipeline::batch::split_ids(&root, args.split.as_deref())?;
    let mut inputs = vec![args.weights.as_path()];
    inputs.extend(args.model_config.as_deref());
    inputs.extend(args.keys.as_deref());
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(&args.out, Some(&args.data), &inputs).context("--out")?;
    let config = pipeline::weights::faster_rcnn_config(args.model_config.as_deref())?;
    let classes = classes_of(&config)?;
    let folders: &[&str] = match args.view {
        ViewChoice::Left => &["image_2"],
        ViewChoice::Right => &["image_3"],
        ViewChoice::Both => &["image_2", "image_3"],
    };
    let weights = pipeline::weights::weights_bytes(&args.weights, contract_of(&config), args.keys.as_deref())?;
    let device = pipeline::device::burn_device(args.device)?;
    let what = args.weights.display().to_string();
    let load = |device: &burn::tensor::Device| {
        FasterRcnn::load_bytes(config.clone(), weights.clone(), &what, device)
            .map_err(|e| pipeline::panics::with_quiet(e.into()))
            .with_context(|| format!("loading {what}"))
    };
    let mut model = pipeline::device::load_network(&device, args.device, "Faster R-CNN", &load)?;
    // the output folders once the model is loaded: a bad checkpoint leaves nothing behind
    for folder in folders {
        let d = args.out.join(folder);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    eprintln!("Faster R-CNN: {}", device_name(&model));

    let mut batch = Batch::new(ids.len() * folders.len(), "{bar:40} {pos}/{len} images {elapsed} {per_sec} {msg}");
    let mut boxes = 0usize;
    for id in &ids {
        for folder in folders {
            let out = args.out.join(folder).join(format!("{id}.txt"));
            boxes += batch
                .unit(&format!("{id} {folder}"), Some(&out), |b| {
                    let img = read_rgb(&root.path(folder, id, "png"))?;
                    let dets = match model.detect(&img) {
                        Ok(d) => d,
                        Err(e) if pipeline::device::falls_back(model.device(), args.device) => {
                            let e = pipeline::panics::with_quiet(e.into());
                            b.say(&format!("notice: {}; Faster R-CNN continues on the CPU", pipeline::panics::one_line(&e)));
                            model = load(&burn::tensor::Device::flex())?;
                            b.say(&format!("Faster R-CNN: {}", device_name(&model)));
                            model.detect(&img)?
                        }
                        Err(e) => return Err(pipeline::panics::with_quiet(e.into())),
                    };
                    let objects = rgb_objects(&dets, &classes);
                    kitti::write_objects_atomic(&out, &objects)?;
                    Ok(objects.len())
                })
                .unwrap_or(0);
        }
    }
    let failed = batch.finish().len();
    let total = ids.len() * folders.len();
    println!("{} of {total} images into {}: {boxes} boxes", total - failed, args.out.display());
    if failed > 0 {
        anyhow::bail!("{failed} images failed (see above)");
    }
    Ok(())
}

/// Where the model runs, for the terminal.
fn device_name(m: &FasterRcnn) -> &'static str {
    if pipeline::device::is_gpu(m.device()) {
        "Burn on the GPU (wgpu)"
    } else {
        "Burn on the CPU (flex)"
    }
}
