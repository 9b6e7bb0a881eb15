//! PointPillars (mmdet3d `pointpillars_hv_secfpn_kitti`, 3 classes) as Burn modules.
//!
//! ```no_run
//! use models::pointpillars::{PointPillars, PointPillarsConfig};
//! let device = burn::tensor::Device::flex();
//! let model = PointPillars::load(PointPillarsConfig::kitti_3class(), "pointpillars.safetensors".as_ref(), &device)?;
//! let points: Vec<[f32; 4]> = vec![]; // FOV- and range-filtered (x, y, z, r)
//! let dets = model.detect(&points)?;
//! # Ok::<(), models::Error>(())
//! ```
//!
//! Host: voxelization, the PFN's input decoration, anchors, decoding, NMS (all in f32 as
//! mmdet3d). The network (PFN, scatter, backbone, neck, head) runs on one of two engines
//! ([`crate::Engine`]): Burn tensors on the model's device, or, on the CPU, the host engine of
//! [`host`] (the same folded weights, a few times faster than flex's convolutions).

pub mod config;
pub mod host;
pub mod inference;
pub mod network;
pub mod postprocess;
pub mod voxel;

pub use config::PointPillarsConfig;
pub use host::HostNet;
pub use inference::{Folded, InferenceNet};
pub use network::{HeadOutput, Intermediates, PointPillarsNet};
pub use postprocess::{HeadMaps, RawBox};
pub use voxel::Voxels;

use crate::{to_vecs, Engine, Error};
use burn::tensor::{Device, Int, Tensor, TensorData};
use geometry::Det3d;
use std::path::Path;

/// A PointPillars detector on one device.
#[derive(Debug)]
pub struct PointPillars {
    pub config: PointPillarsConfig,
    /// The modules with mmdet3d's parameter names (what is loaded).
    net: PointPillarsNet,
    /// What runs: one engine, built from `net` (BatchNorm folded, see [`inference`]).
    runner: Runner,
    device: Device,
    anchors: Vec<[f32; 7]>,
    /// Why the CPU engine, the default on the CPU device, does not run this network (Burn on
    /// flex does): said at load, never a silent switch of engine and speed.
    engine_fallback: Option<String>,
}

/// The engine that runs the network, with its copy of the folded weights.
#[derive(Debug)]
enum Runner {
    Burn(InferenceNet),
    Host(HostNet),
}

impl PointPillars {
    /// A network with random weights (benchmarks, tests of shapes).
    pub fn new_random(config: PointPillarsConfig, device: &Device) -> Result<Self, Error> {
        config.validate()?;
        let net = PointPillarsNet::init(&config, device);
        Self::from_net(config, net, device)
    }

    /// A detector from modules already holding their weights (e.g. trained or edited in Rust).
    pub fn from_modules(config: PointPillarsConfig, net: PointPillarsNet, device: &Device) -> Result<Self, Error> {
        config.validate()?;
        Self::from_net(config, net, device)
    }

    /// Every constructor ends here: the host engine on the CPU device when it runs this layout,
    /// else Burn on the device.
    fn from_net(config: PointPillarsConfig, net: PointPillarsNet, device: &Device) -> Result<Self, Error> {
        if config.in_channels != 4 {
            return Err(Error::Config(format!("in_channels must be 4 (x, y, z, r), not {}", config.in_channels)));
        }
        let [h, w] = config.head_size();
        let anchors = postprocess::anchors(&config, h, w);
        let folded = Folded::new(&net)?;
        let (runner, engine_fallback) = match (*device == Device::flex()).then(|| HostNet::new(&folded)) {
            Some(Ok(h)) => (Runner::Host(h), None),
            Some(Err(why)) => {
                let note = format!("the CPU engine does not run this network ({why}); Burn on the CPU (flex) runs it, several times slower");
                (Runner::Burn(InferenceNet::new(&folded, device)), Some(note))
            }
            None => (Runner::Burn(InferenceNet::new(&folded, device)), None),
        };
        Ok(PointPillars { config, net, runner, device: device.clone(), anchors, engine_fallback })
    }

    /// Run the network on `engine` instead (the host engine needs the CPU device and a layout
    /// it supports: 3x3 convs of stride 1 or 2, deconvolutions with kernel = stride).
    pub fn with_engine(mut self, engine: Engine) -> Result<Self, Error> {
        if engine == self.engine() {
            // the engine is the caller's choice now, not a fallback
            self.engine_fallback = None;
            return Ok(self);
        }
        let folded = Folded::new(&self.net)?;
        self.runner = match engine {
            Engine::Burn => Runner::Burn(InferenceNet::new(&folded, &self.device)),
            Engine::Host => {
                if self.device != Device::flex() {
                    return Err(Error::Config("the host engine runs on the CPU device (Device::flex()) only".into()));
                }
                let host = HostNet::new(&folded)
                    .map_err(|why| Error::Config(format!("the host engine does not run this network: {why}")))?;
                Runner::Host(host)
            }
        };
        // the engine is the caller's choice now, not a fallback
        self.engine_fallback = None;
        Ok(self)
    }

    /// The CPU engine's backbone with the sparse path ([`crate::cpu_engine::sparse`], the default)
    /// or dense (every conv on the whole map: for comparisons). No effect on Burn.
    pub fn with_sparse_backbone(mut self, sparse: bool) -> Self {
        self.set_sparse_backbone(sparse);
        self
    }

    /// [`PointPillars::with_sparse_backbone`] in place.
    pub fn set_sparse_backbone(&mut self, sparse: bool) {
        if let Runner::Host(h) = &mut self.runner {
            h.set_sparse(sparse);
        }
    }

    /// The head's maps by the CPU engine and where its time went (benchmarks); `None` on Burn.
    pub fn run_profiled(&self, vox: &Voxels) -> Result<Option<(HeadMaps, host::Profile)>, Error> {
        self.check_voxels(vox)?;
        let [nx, ny, _] = self.config.grid_size();
        Ok(match &self.runner {
            Runner::Host(host) => Some(host.forward_profiled(vox, &self.features(vox), nx, ny)),
            Runner::Burn(_) => None,
        })
    }

    /// Why the CPU device runs this network on Burn instead of the CPU engine, if it does.
    pub fn engine_fallback(&self) -> Option<&str> {
        self.engine_fallback.as_deref()
    }

    pub fn engine(&self) -> Engine {
        match self.runner {
            Runner::Burn(_) => Engine::Burn,
            Runner::Host(_) => Engine::Host,
        }
    }

    /// Load weights from a safetensors file with mmdet3d's state_dict names (as written by
    /// `weights_convert`). Every parameter must be present with its shape and every tensor in
    /// the file must be used (BatchNorm's `num_batches_tracked` aside), else an error names them.
    pub fn load(config: PointPillarsConfig, weights: &Path, device: &Device) -> Result<Self, Error> {
        config.validate()?;
        crate::guarded("PointPillars: loading weights", device, || {
            let mut net = PointPillarsNet::init(&config, device);
            crate::weights::load(&mut net, crate::weights::Source::File(weights), crate::weights::TORCH)?;
            Self::from_net(config, net, device)
        })
    }

    /// Load weights from safetensors bytes in memory (same checks as [`PointPillars::load`]).
    pub fn load_bytes(config: PointPillarsConfig, bytes: Vec<u8>, device: &Device) -> Result<Self, Error> {
        config.validate()?;
        crate::guarded("PointPillars: loading weights", device, || {
            let mut net = PointPillarsNet::init(&config, device);
            crate::weights::load(&mut net, crate::weights::Source::Bytes(bytes, "<memory>"), crate::weights::TORCH)?;
            Self::from_net(config, net, device)
        })
    }

    /// The loaded modules (mmdet3d's parameter names).
    pub fn net(&self) -> &PointPillarsNet {
        &self.net
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Anchors [H * W * A, 7] in the head's order.
    pub fn anchors(&self) -> &[[f32; 7]] {
        &self.anchors
    }

    /// mmcv hard voxelization with this model's settings.
    pub fn voxelize(&self, points: &[[f32; 4]]) -> Voxels {
        let c = &self.config;
        voxel::hard_voxelize(points, c.voxel_size, c.point_cloud_range, c.max_num_points, c.max_voxels)
    }

    /// Voxels built elsewhere than [`PointPillars::voxelize`] must fit this model's grid.
    fn check_voxels(&self, vox: &Voxels) -> Result<(), Error> {
        let [nx, ny, _] = self.config.grid_size();
        let v = vox.len();
        if vox.num_points.len() != v || vox.max_points != self.config.max_num_points || vox.features.len() != v * vox.max_points * 4 {
            return Err(Error::Config(format!(
                "voxels: {v} coordinates, {} counts, {} feature values, {} points per pillar (the model takes {})",
                vox.num_points.len(),
                vox.features.len(),
                vox.max_points,
                self.config.max_num_points
            )));
        }
        if let Some((i, c)) = vox.coors.iter().enumerate().find(|(_, c)| c[1] < 0 || c[2] < 0 || c[1] as usize >= ny || c[2] as usize >= nx) {
            return Err(Error::Config(format!("voxels: pillar {i} at (y, x) = ({}, {}) is outside the {ny} x {nx} grid", c[1], c[2])));
        }
        Ok(())
    }

    /// The PFN's decorated inputs [V, M, 10].
    fn features(&self, vox: &Voxels) -> Vec<f32> {
        let c = &self.config;
        voxel::pillar_features(vox, c.voxel_size, c.point_cloud_range, c.legacy)
    }

    /// The PFN's inputs as tensors on the device: decorated points [V, M, 10] and each pillar's
    /// flat canvas index y * nx + x.
    pub fn pillar_inputs(&self, vox: &Voxels) -> (Tensor<3>, Tensor<1, Int>) {
        let c = &self.config;
        let feats = self.features(vox);
        let v = vox.len();
        let pillars = Tensor::<3>::from_data(TensorData::new(feats, [v, vox.max_points, 10]), &self.device);
        let nx = c.grid_size()[0] as i32;
        let flat: Vec<i32> = vox.coors.iter().map(|&[_, y, x]| y * nx + x).collect();
        let flat = Tensor::<1, Int>::from_data(TensorData::new(flat, [v]), &self.device);
        (pillars, flat)
    }

    /// Every intermediate of the forward pass on these pillars (parity checks), as tensors on
    /// the model's device (host engine: on flex). Needs at least one pillar.
    pub fn forward_all(&self, vox: &Voxels) -> Result<Intermediates, Error> {
        self.check_voxels(vox)?;
        if vox.is_empty() {
            return Err(Error::Config("voxels: forward_all needs at least one pillar".into()));
        }
        let [nx, ny, _] = self.config.grid_size();
        let plan = match &self.runner {
            Runner::Host(host) => return Ok(host_intermediates(host.forward_all(vox, &self.features(vox), nx, ny), vox.len())),
            Runner::Burn(plan) => plan,
        };
        crate::guarded("PointPillars forward", &self.device, || Ok(self.burn_intermediates(plan, vox, nx, ny)))
    }

    fn burn_intermediates(&self, plan: &InferenceNet, vox: &Voxels, nx: usize, ny: usize) -> Intermediates {
        let (pillars, flat) = self.pillar_inputs(vox);
        let pfn_out = plan.pfn(pillars);
        let canvas = inference::scatter(pfn_out.clone(), flat, nx, ny);
        let backbone_out = plan.backbone(canvas.clone());
        let (chunks, h, w) = plan.neck_chunks(backbone_out.clone());
        let neck_out = Tensor::cat(chunks.clone(), 0);
        let c = neck_out.dims()[0];
        let neck_out = neck_out.reshape([1, c, h, w]);
        let head = head_output(plan.head(chunks, h, w));
        Intermediates { pfn_out, canvas, backbone_out, neck_out, head }
    }

    /// The head's output maps on the host for these pillars, by the model's engine; an empty
    /// sweep gives the head's output on an empty canvas.
    pub fn run(&self, vox: &Voxels) -> Result<HeadMaps, Error> {
        self.check_voxels(vox)?;
        let [nx, ny, _] = self.config.grid_size();
        let plan = match &self.runner {
            Runner::Host(host) => return Ok(host.forward(vox, &self.features(vox), nx, ny)),
            Runner::Burn(plan) => plan,
        };
        // Burn and cubecl report device failures by panicking: make them this call's error.
        crate::guarded("PointPillars forward", &self.device, || {
            let canvas = if vox.is_empty() {
                Tensor::<4>::zeros([1, self.config.pillar_channels(), ny, nx], &self.device)
            } else {
                let (pillars, flat) = self.pillar_inputs(vox);
                inference::scatter(plan.pfn(pillars), flat, nx, ny)
            };
            let (chunks, h, w) = plan.neck_chunks(plan.backbone(canvas));
            self.head_maps(head_output(plan.head(chunks, h, w)))
        })
    }

    /// Read head outputs (tensors) back to the host, the three maps in one read.
    pub fn head_maps(&self, head: HeadOutput) -> Result<HeadMaps, Error> {
        let [_, _, h, w] = head.cls_score.dims();
        let [cls_score, bbox_pred, dir_cls_pred]: [Vec<f32>; 3] = to_vecs(vec![head.cls_score, head.bbox_pred, head.dir_cls_pred])?
            .try_into()
            .map_err(|_| Error::Backend("reading the head's maps back: not three maps".into()))?;
        Ok(HeadMaps { cls_score, bbox_pred, dir_cls_pred, h, w })
    }

    /// Post-processing of read-back head outputs (sigmoid, top-k, decode, NMS, direction).
    pub fn postprocess(&self, maps: &HeadMaps) -> Vec<RawBox> {
        postprocess::predict(&self.config, maps, &self.anchors)
    }

    /// mmdet3d's result for these points: boxes (f32), scores, labels, in its order.
    pub fn detect_raw(&self, points: &[[f32; 4]]) -> Result<Vec<RawBox>, Error> {
        let vox = self.voxelize(points);
        Ok(self.postprocess(&self.run(&vox)?))
    }

    /// Detections for one sweep. `points` are (x, y, z, r) in the LiDAR frame, already cropped
    /// to the camera's field of view and to `point_cloud_range` (kitti::fov_filter,
    /// kitti::range_filter). Scores are mmdet3d's (sigmoid); no per-class thresholds beyond
    /// `score_thr` are applied here.
    pub fn detect(&self, points: &[[f32; 4]]) -> Result<Vec<Det3d>, Error> {
        Ok(self.detect_raw(points)?.iter().filter_map(RawBox::to_det3d).collect())
    }
}

/// The host engine's intermediates as flex tensors in the Burn engine's layouts.
fn host_intermediates(h: host::HostIntermediates, v: usize) -> Intermediates {
    let d = Device::flex();
    let t4 = |data: Vec<f32>, shape: [usize; 4]| Tensor::<4>::from_data(TensorData::new(data, shape), &d);
    let map = |p: &host::Padded| t4(p.to_chw(), [1, p.c, p.h, p.w]);
    let c = if v == 0 { 0 } else { h.pfn_out.len() / v };
    let [hn, wn] = h.neck_hw;
    let cn = h.neck_out.len() / (hn * wn);
    let mut neck = vec![0.0; h.neck_out.len()];
    for (p, px) in h.neck_out.chunks_exact(cn).enumerate() {
        for (ch, &x) in px.iter().enumerate() {
            neck[ch * hn * wn + p] = x;
        }
    }
    let m = &h.head;
    let rows = |x: &Vec<f32>| x.len() / (m.h * m.w);
    Intermediates {
        pfn_out: Tensor::<2>::from_data(TensorData::new(h.pfn_out.clone(), [v, c]), &d),
        canvas: map(&h.canvas),
        backbone_out: h.backbone_out.iter().map(map).collect(),
        neck_out: t4(neck, [1, cn, hn, wn]),
        head: HeadOutput {
            cls_score: t4(m.cls_score.clone(), [1, rows(&m.cls_score), m.h, m.w]),
            bbox_pred: t4(m.bbox_pred.clone(), [1, rows(&m.bbox_pred), m.h, m.w]),
            dir_cls_pred: t4(m.dir_cls_pred.clone(), [1, rows(&m.dir_cls_pred), m.h, m.w]),
        },
    }
}

fn head_output(f: inference::FlatHead) -> HeadOutput {
    let shape = |t: Tensor<2>| {
        let c = t.dims()[0];
        t.reshape([1, c, f.h, f.w])
    };
    HeadOutput { cls_score: shape(f.cls_score), bbox_pred: shape(f.bbox_pred), dir_cls_pred: shape(f.dir_cls_pred) }
}
