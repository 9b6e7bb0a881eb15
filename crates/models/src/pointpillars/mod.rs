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
//! mmdet3d). Device: PFN, scatter, backbone, neck, head.

pub mod config;
pub mod network;
pub mod postprocess;
pub mod voxel;
pub mod weights;

pub use config::PointPillarsConfig;
pub use network::{HeadOutput, Intermediates, PointPillarsNet};
pub use postprocess::{HeadMaps, RawBox};
pub use voxel::Voxels;

use crate::Error;
use burn::tensor::{Device, Int, Tensor, TensorData};
use geometry::Det3d;
use std::path::Path;

/// A PointPillars detector on one device.
#[derive(Debug)]
pub struct PointPillars {
    pub config: PointPillarsConfig,
    pub net: PointPillarsNet,
    device: Device,
    anchors: Vec<[f32; 7]>,
}

impl PointPillars {
    /// A network with random weights (benchmarks, tests of shapes).
    pub fn new_random(config: PointPillarsConfig, device: &Device) -> Result<Self, Error> {
        config.validate()?;
        if config.in_channels != 4 {
            return Err(Error::Config(format!("in_channels must be 4 (x, y, z, r), not {}", config.in_channels)));
        }
        let net = PointPillarsNet::init(&config, device);
        let [h, w] = config.head_size();
        let anchors = postprocess::anchors(&config, h, w);
        Ok(PointPillars { config, net, device: device.clone(), anchors })
    }

    /// Load weights from a safetensors file with mmdet3d's state_dict names (as written by
    /// `weights_convert`). Every parameter must be present with its shape and every tensor in
    /// the file must be used (BatchNorm's `num_batches_tracked` aside), else an error names them.
    pub fn load(config: PointPillarsConfig, weights: &Path, device: &Device) -> Result<Self, Error> {
        let mut m = Self::new_random(config, device)?;
        weights::load_safetensors(&mut m.net, weights)?;
        Ok(m)
    }

    /// Load weights from safetensors bytes in memory (same checks as [`PointPillars::load`]).
    pub fn load_bytes(config: PointPillarsConfig, bytes: Vec<u8>, device: &Device) -> Result<Self, Error> {
        let mut m = Self::new_random(config, device)?;
        weights::load_safetensors_bytes(&mut m.net, bytes, "<memory>")?;
        Ok(m)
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

    fn inputs(&self, vox: &Voxels) -> (Tensor<3>, Tensor<1, Int>) {
        let c = &self.config;
        let feats = voxel::pillar_features(vox, c.voxel_size, c.point_cloud_range, c.legacy);
        let v = vox.len();
        let pillars = Tensor::<3>::from_data(TensorData::new(feats, [v, vox.max_points, 10]), &self.device);
        let nx = c.grid_size()[0] as i32;
        let flat: Vec<i32> = vox.coors.iter().map(|&[_, y, x]| y * nx + x).collect();
        let flat = Tensor::<1, Int>::from_data(TensorData::new(flat, [v]), &self.device);
        (pillars, flat)
    }

    /// Every intermediate of the forward pass on these pillars (parity checks). Needs at least
    /// one pillar.
    pub fn forward_all(&self, vox: &Voxels) -> Intermediates {
        let [nx, ny, _] = self.config.grid_size();
        let (pillars, flat) = self.inputs(vox);
        self.net.forward_all(pillars, flat, nx, ny)
    }

    /// Head outputs for these pillars; an empty sweep gives the head's output on an empty canvas.
    pub fn forward(&self, vox: &Voxels) -> HeadOutput {
        let [nx, ny, _] = self.config.grid_size();
        if vox.is_empty() {
            let canvas = Tensor::<4>::zeros([1, self.config.pillar_channels(), ny, nx], &self.device);
            let neck = self.net.neck.forward(self.net.backbone.forward(canvas));
            return self.net.bbox_head.forward(neck);
        }
        let (pillars, flat) = self.inputs(vox);
        self.net.forward(pillars, flat, nx, ny)
    }

    /// Read the head's outputs back to the host.
    pub fn head_maps(&self, head: HeadOutput) -> Result<HeadMaps, Error> {
        let [_, _, h, w] = head.cls_score.dims();
        Ok(HeadMaps {
            cls_score: to_vec(head.cls_score)?,
            bbox_pred: to_vec(head.bbox_pred)?,
            dir_cls_pred: to_vec(head.dir_cls_pred)?,
            h,
            w,
        })
    }

    /// Post-processing of read-back head outputs (sigmoid, top-k, decode, NMS, direction).
    pub fn postprocess(&self, maps: &HeadMaps) -> Vec<RawBox> {
        postprocess::predict(&self.config, maps, &self.anchors)
    }

    /// mmdet3d's result for these points: boxes (f32), scores, labels, in its order.
    pub fn detect_raw(&self, points: &[[f32; 4]]) -> Result<Vec<RawBox>, Error> {
        let vox = self.voxelize(points);
        let maps = self.head_maps(self.forward(&vox))?;
        Ok(self.postprocess(&maps))
    }

    /// Detections for one sweep. `points` are (x, y, z, r) in the LiDAR frame, already cropped
    /// to the camera's field of view and to `point_cloud_range` (kitti::fov_filter,
    /// kitti::range_filter). Scores are mmdet3d's (sigmoid); no per-class thresholds beyond
    /// `score_thr` are applied here.
    pub fn detect(&self, points: &[[f32; 4]]) -> Result<Vec<Det3d>, Error> {
        Ok(self.detect_raw(points)?.iter().filter_map(RawBox::to_det3d).collect())
    }
}

/// A float tensor's values on the host.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, Error> {
    t.into_data().try_into_vec::<f32>().map_err(|e| Error::Backend(format!("{e:?}")))
}
