//! Every number of a PointPillars model (mmdet3d's `pointpillars_hv_secfpn_kitti` layout), so the
//! tiny fixture model and the stock KITTI 3-class model are the same code.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Configuration of a PointPillars network and its test-time post-processing.
///
/// Names follow mmdet3d's config keys. Deserialising fills absent keys with the stock
/// KITTI 3-class values ([`PointPillarsConfig::kitti_3class`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointPillarsConfig {
    /// Pillar size (x, y, z) in metres.
    pub voxel_size: [f32; 3],
    /// (x_min, y_min, z_min, x_max, y_max, z_max) in the LiDAR frame.
    pub point_cloud_range: [f32; 6],
    /// Most points kept per pillar (mmcv hard voxelization).
    pub max_num_points: usize,
    /// Most pillars kept at test time (`max_voxels[1]` in mmdet3d).
    pub max_voxels: usize,
    /// Point features in the input (x, y, z, r).
    pub in_channels: usize,
    /// PFN layer widths (`voxel_encoder.feat_channels`).
    pub feat_channels: Vec<usize>,
    /// `PillarFeatureNet(legacy=True)`: channels 0-2 are overwritten with the offsets from the
    /// pillar centre (mmdet3d's default and what the released checkpoints were trained with).
    pub legacy: bool,
    /// BatchNorm epsilon of the PFN, backbone and neck.
    pub norm_eps: f64,
    /// SECOND backbone: extra 3x3 convs per block.
    pub layer_nums: Vec<usize>,
    /// SECOND backbone: stride of each block's first conv.
    pub layer_strides: Vec<usize>,
    /// SECOND backbone: channels of each block.
    pub out_channels: Vec<usize>,
    /// SECONDFPN: upsampling stride (= transposed-conv kernel) per block.
    pub upsample_strides: Vec<usize>,
    /// SECONDFPN: output channels per block.
    pub neck_out_channels: Vec<usize>,
    /// Number of classes (0 Pedestrian, 1 Cyclist, 2 Car).
    pub num_classes: usize,
    /// AlignedAnchor3DRangeGenerator: one range per class, (x0, y0, z0, x1, y1, z1).
    pub anchor_ranges: Vec<[f32; 6]>,
    /// Anchor sizes per class (x_size, y_size, z_size) = (l, w, h).
    pub anchor_sizes: Vec<[f32; 3]>,
    /// Anchor yaws in every cell (mmdet3d's config says 1.57, not pi/2).
    pub anchor_rotations: Vec<f32>,
    /// Direction classifier offset (Anchor3DHead's `dir_offset`).
    pub dir_offset: f32,
    /// Direction classifier limit offset (Anchor3DHead's `dir_limit_offset`).
    pub dir_limit_offset: f32,
    /// Test: rotated BEV NMS IoU threshold.
    pub nms_thr: f32,
    /// Test: per-class score threshold (strict `>`).
    pub score_thr: f32,
    /// Test: anchors kept by max class score before decoding.
    pub nms_pre: usize,
    /// Test: boxes kept after NMS over all classes.
    pub max_num: usize,
}

impl Default for PointPillarsConfig {
    fn default() -> Self {
        Self::kitti_3class()
    }
}

impl PointPillarsConfig {
    /// mmdet3d `pointpillars_hv_secfpn_8xb6-160e_kitti-3d-3class` with the released code's
    /// test-time settings (NMS IoU 0.3, score 0.1, nms_pre 100, max 100).
    pub fn kitti_3class() -> Self {
        PointPillarsConfig {
            voxel_size: [0.16, 0.16, 4.0],
            point_cloud_range: [0.0, -39.68, -3.0, 69.12, 39.68, 1.0],
            max_num_points: 32,
            max_voxels: 40000,
            in_channels: 4,
            feat_channels: vec![64],
            legacy: true,
            norm_eps: 1e-3,
            layer_nums: vec![3, 5, 5],
            layer_strides: vec![2, 2, 2],
            out_channels: vec![64, 128, 256],
            upsample_strides: vec![1, 2, 4],
            neck_out_channels: vec![128, 128, 128],
            num_classes: 3,
            anchor_ranges: vec![
                [0.0, -39.68, -0.6, 69.12, 39.68, -0.6],
                [0.0, -39.68, -0.6, 69.12, 39.68, -0.6],
                [0.0, -39.68, -1.78, 69.12, 39.68, -1.78],
            ],
            anchor_sizes: vec![[0.8, 0.6, 1.73], [1.76, 0.6, 1.73], [3.9, 1.6, 1.56]],
            anchor_rotations: vec![0.0, 1.57],
            dir_offset: -std::f32::consts::FRAC_PI_2,
            dir_limit_offset: 0.0,
            nms_thr: 0.3,
            score_thr: 0.1,
            nms_pre: 100,
            max_num: 100,
        }
    }

    /// Read a JSON config: either the numbers mmdet3d's config resolves to, as
    /// tools/mmdet3d_reference writes them (`<name>_config.json`, nested by module), or this
    /// struct's own flat form (absent keys take the stock values).
    pub fn from_json_file(path: &Path) -> Result<Self, crate::Error> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::Error::io(path, e))?;
        Self::from_json_str(&text).map_err(|e| match e {
            crate::Error::Config(m) => crate::Error::Config(format!("{}: {m}", path.display())),
            e => e,
        })
    }

    /// [`PointPillarsConfig::from_json_file`] on a string.
    pub fn from_json_str(text: &str) -> Result<Self, crate::Error> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| crate::Error::Config(e.to_string()))?;
        let cfg = if value.get("voxel_encoder").is_some() {
            let m: mmdet3d_json::Numbers =
                serde_json::from_value(value).map_err(|e| crate::Error::Config(format!("mmdet3d numbers: {e}")))?;
            m.into_config()?
        } else {
            serde_json::from_value(value).map_err(|e| crate::Error::Config(e.to_string()))?
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Pillar grid (nx, ny, nz) as mmcv computes it: round((max - min) / size) in f32.
    pub fn grid_size(&self) -> [usize; 3] {
        let mut g = [0usize; 3];
        for (i, gi) in g.iter_mut().enumerate() {
            let n = ((self.point_cloud_range[3 + i] - self.point_cloud_range[i]) / self.voxel_size[i]).round();
            *gi = n.max(0.0) as usize;
        }
        g
    }

    /// Channels into the PFN: points, cluster offsets (3), centre offsets (3).
    pub fn pfn_in_channels(&self) -> usize {
        self.in_channels + 6
    }

    /// Channels of the pillar features (the canvas).
    pub fn pillar_channels(&self) -> usize {
        *self.feat_channels.last().unwrap_or(&0)
    }

    /// Anchors per BEV cell: classes (one size per range) x rotations.
    pub fn anchors_per_cell(&self) -> usize {
        self.anchor_sizes.len() * self.anchor_rotations.len()
    }

    /// Feature map (H, W) of the head.
    pub fn head_size(&self) -> [usize; 2] {
        let [nx, ny, _] = self.grid_size();
        let s = self.layer_strides[0];
        // a 3x3 conv with padding 1 and stride s: floor((n + 2 - 3) / s) + 1
        let h = (ny - 1) / s + 1;
        let w = (nx - 1) / s + 1;
        let u = self.upsample_strides[0];
        [h * u, w * u]
    }

    /// Check the numbers fit together; names what does not.
    pub fn validate(&self) -> Result<(), crate::Error> {
        let bad = |m: String| Err(crate::Error::Config(m));
        if self.feat_channels.is_empty() {
            return bad("feat_channels is empty".into());
        }
        let n = self.layer_nums.len();
        if self.layer_strides.len() != n || self.out_channels.len() != n || self.upsample_strides.len() != n
            || self.neck_out_channels.len() != n
        {
            return bad(format!(
                "layer_nums, layer_strides, out_channels, upsample_strides, neck_out_channels must have the same length ({n}, {}, {}, {}, {})",
                self.layer_strides.len(),
                self.out_channels.len(),
                self.upsample_strides.len(),
                self.neck_out_channels.len()
            ));
        }
        if n == 0 {
            return bad("the backbone has no blocks".into());
        }
        if self.anchor_ranges.len() != self.anchor_sizes.len() || self.anchor_sizes.len() != self.num_classes {
            return bad(format!(
                "need one anchor range and one size per class: {} ranges, {} sizes, {} classes",
                self.anchor_ranges.len(),
                self.anchor_sizes.len(),
                self.num_classes
            ));
        }
        if self.anchor_rotations.is_empty() {
            return bad("anchor_rotations is empty".into());
        }
        if self.voxel_size.iter().any(|v| !(*v > 0.0) || !v.is_finite()) {
            return bad(format!("voxel_size must be positive: {:?}", self.voxel_size));
        }
        if self.point_cloud_range.iter().any(|v| !v.is_finite()) || (0..3).any(|i| self.point_cloud_range[3 + i] <= self.point_cloud_range[i]) {
            return bad(format!("point_cloud_range must be finite with min < max: {:?}", self.point_cloud_range));
        }
        // Every map is allocated from these sizes: a config (an untrusted file) may not ask for
        // more than this. The stock KITTI model has a 432 x 496 grid, 64 to 384 channels.
        let [gx, gy, _] = self.grid_size();
        let widest = self.feat_channels.iter().chain(&self.out_channels).chain(&self.neck_out_channels).copied().max().unwrap_or(0);
        if gx == 0 || gy == 0 || gx * gy > MAX_GRID_CELLS || widest > MAX_CHANNELS || widest * gx * gy > MAX_MAP_VALUES {
            return bad(format!(
                "the grid is {gx} x {gy} cells with up to {widest} channels: at most {MAX_GRID_CELLS} cells, {MAX_CHANNELS} channels and {MAX_MAP_VALUES} values per map are accepted (voxel_size {:?} over point_cloud_range {:?})",
                self.voxel_size, self.point_cloud_range
            ));
        }
        if self.max_num_points > MAX_POINTS_PER_PILLAR || self.max_voxels > MAX_PILLARS || self.layer_nums.iter().any(|&l| l > MAX_LAYERS_PER_BLOCK) {
            return bad(format!(
                "max_num_points {} (at most {MAX_POINTS_PER_PILLAR}), max_voxels {} (at most {MAX_PILLARS}), layer_nums {:?} (at most {MAX_LAYERS_PER_BLOCK} each)",
                self.max_num_points, self.max_voxels, self.layer_nums
            ));
        }
        if self.grid_size()[2] != 1 {
            return bad(format!("pillars need one voxel in z, the grid is {:?}", self.grid_size()));
        }
        if self.in_channels != 4 {
            return bad(format!("in_channels must be 4 (x, y, z, r), not {}", self.in_channels));
        }
        if self.max_num_points == 0 || self.max_voxels == 0 {
            return bad("max_num_points and max_voxels must be positive".into());
        }
        // every upsampled block must land on the same feature map size
        let [nx, ny, _] = self.grid_size();
        let (mut h, mut w) = (ny, nx);
        let mut sizes = Vec::new();
        for (s, u) in self.layer_strides.iter().zip(&self.upsample_strides) {
            if *s == 0 || *u == 0 {
                return bad("strides must be positive".into());
            }
            h = (h - 1) / s + 1;
            w = (w - 1) / s + 1;
            sizes.push((h * u, w * u));
        }
        if sizes.windows(2).any(|p| p[0] != p[1]) {
            return bad(format!("the neck's upsampled maps differ in size: {sizes:?}"));
        }
        Ok(())
    }
}

/// Bounds on what a config may ask for (see `validate`).
pub const MAX_GRID_CELLS: usize = 1 << 24;
pub const MAX_CHANNELS: usize = 4096;
pub const MAX_MAP_VALUES: usize = 1 << 28;
pub const MAX_POINTS_PER_PILLAR: usize = 1024;
pub const MAX_PILLARS: usize = 1 << 20;
pub const MAX_LAYERS_PER_BLOCK: usize = 64;

/// The JSON of tools/mmdet3d_reference (`config_numbers`): what mmdet3d's resolved config says.
/// Switches this implementation does not have are refused by name.
mod mmdet3d_json {
    use super::PointPillarsConfig;
    use crate::Error;
    use serde::Deserialize;

    #[derive(Deserialize)]
    pub struct Numbers {
        point_cloud_range: [f32; 6],
        voxel_size: [f32; 3],
        max_num_points: usize,
        max_voxels_train_test: [usize; 2],
        voxel_encoder: VoxelEncoder,
        middle_encoder: MiddleEncoder,
        backbone: Backbone,
        neck: Neck,
        bbox_head: Head,
        test_cfg: TestCfg,
    }
    #[derive(Deserialize)]
    struct Norm {
        eps: f64,
    }
    #[derive(Deserialize)]
    struct VoxelEncoder {
        #[serde(rename = "type")]
        kind: String,
        in_channels: usize,
        feat_channels: Vec<usize>,
        with_distance: bool,
        with_cluster_center: bool,
        with_voxel_center: bool,
        legacy: bool,
        mode: String,
        norm: Norm,
        linear_bias: bool,
    }
    #[derive(Deserialize)]
    struct MiddleEncoder {
        in_channels: usize,
        output_shape_ny_nx: [usize; 2],
    }
    #[derive(Deserialize)]
    struct Backbone {
        #[serde(rename = "type")]
        kind: String,
        in_channels: usize,
        layer_nums: Vec<usize>,
        layer_strides: Vec<usize>,
        out_channels: Vec<usize>,
        norm: Norm,
        conv_bias: bool,
    }
    #[derive(Deserialize)]
    struct Neck {
        #[serde(rename = "type")]
        kind: String,
        in_channels: Vec<usize>,
        upsample_strides: Vec<usize>,
        out_channels: Vec<usize>,
        norm: Norm,
    }
    #[derive(Deserialize)]
    struct Head {
        #[serde(rename = "type")]
        kind: String,
        num_classes: usize,
        in_channels: usize,
        use_direction_classifier: bool,
        use_sigmoid_cls: bool,
        box_code_size: usize,
        dir_offset: f64,
        dir_limit_offset: f64,
        bbox_coder: String,
        anchor_generator: AnchorGenerator,
    }
    #[derive(Deserialize)]
    struct AnchorGenerator {
        #[serde(rename = "type")]
        kind: String,
        ranges: Vec<[f32; 6]>,
        sizes: Vec<[f32; 3]>,
        rotations: Vec<f32>,
        scales: Vec<f32>,
        align_corner: bool,
    }
    #[derive(Deserialize)]
    struct TestCfg {
        use_rotate_nms: bool,
        nms_thr: f32,
        score_thr: f32,
        min_bbox_size: f32,
        nms_pre: usize,
        max_num: usize,
    }

    impl Numbers {
        pub fn into_config(self) -> Result<PointPillarsConfig, Error> {
            let mut unsupported = Vec::new();
            let mut need = |ok: bool, what: &str| {
                if !ok {
                    unsupported.push(what.to_string());
                }
            };
            let ve = &self.voxel_encoder;
            need(ve.kind == "PillarFeatureNet", "voxel_encoder.type != PillarFeatureNet");
            need(!ve.with_distance, "voxel_encoder.with_distance");
            need(ve.with_cluster_center && ve.with_voxel_center, "voxel_encoder without cluster/voxel centre");
            need(ve.mode == "max", "voxel_encoder.mode != max");
            need(!ve.linear_bias, "voxel_encoder linear bias");
            need(self.backbone.kind == "SECOND" && !self.backbone.conv_bias, "backbone other than SECOND without conv bias");
            need(self.neck.kind == "SECONDFPN", "neck other than SECONDFPN");
            let h = &self.bbox_head;
            need(h.kind == "Anchor3DHead", "bbox_head other than Anchor3DHead");
            need(h.use_direction_classifier && h.use_sigmoid_cls, "head without direction classifier or sigmoid");
            need(h.box_code_size == 7 && h.bbox_coder == "DeltaXYZWLHRBBoxCoder", "box coder other than 7-dof DeltaXYZWLHR");
            let ag = &h.anchor_generator;
            need(ag.kind == "AlignedAnchor3DRangeGenerator" && !ag.align_corner, "anchor generator other than aligned, centred");
            need(ag.scales.iter().all(|s| *s == 1.0), "anchor scales != 1");
            need(self.test_cfg.use_rotate_nms, "test_cfg.use_rotate_nms false");
            need(self.test_cfg.min_bbox_size == 0.0, "test_cfg.min_bbox_size != 0");
            // channel chain
            let feat = *ve.feat_channels.last().unwrap_or(&0);
            need(self.middle_encoder.in_channels == feat && self.backbone.in_channels == feat, "PFN width != scatter/backbone input");
            need(self.neck.in_channels == self.backbone.out_channels, "neck.in_channels != backbone.out_channels");
            need(h.in_channels == self.neck.out_channels.iter().sum::<usize>(), "head in_channels != sum of neck outputs");
            need(
                ve.norm.eps == self.backbone.norm.eps && ve.norm.eps == self.neck.norm.eps,
                "different BatchNorm eps per module",
            );
            if !unsupported.is_empty() {
                return Err(Error::Config(format!("not supported: {}", unsupported.join(", "))));
            }
            let cfg = PointPillarsConfig {
                voxel_size: self.voxel_size,
                point_cloud_range: self.point_cloud_range,
                max_num_points: self.max_num_points,
                max_voxels: self.max_voxels_train_test[1],
                in_channels: ve.in_channels,
                feat_channels: ve.feat_channels.clone(),
                legacy: ve.legacy,
                norm_eps: ve.norm.eps,
                layer_nums: self.backbone.layer_nums,
                layer_strides: self.backbone.layer_strides,
                out_channels: self.backbone.out_channels,
                upsample_strides: self.neck.upsample_strides,
                neck_out_channels: self.neck.out_channels,
                num_classes: h.num_classes,
                anchor_ranges: ag.ranges.clone(),
                anchor_sizes: ag.sizes.clone(),
                anchor_rotations: ag.rotations.clone(),
                dir_offset: h.dir_offset as f32,
                dir_limit_offset: h.dir_limit_offset as f32,
                nms_thr: self.test_cfg.nms_thr,
                score_thr: self.test_cfg.score_thr,
                nms_pre: self.test_cfg.nms_pre,
                max_num: self.test_cfg.max_num,
            };
            let [ny, nx] = self.middle_encoder.output_shape_ny_nx;
            let g = cfg.grid_size();
            if [nx, ny] != [g[0], g[1]] {
                return Err(Error::Config(format!("scatter output (ny, nx) = ({ny}, {nx}) but the pillar grid is {g:?}")));
            }
            Ok(cfg)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stock_is_valid() {
        let c = PointPillarsConfig::kitti_3class();
        c.validate().unwrap();
        assert_eq!(c.grid_size(), [432, 496, 1]);
        assert_eq!(c.head_size(), [248, 216]);
        assert_eq!(c.anchors_per_cell(), 6);
    }

    #[test]
    fn flat_json_defaults_to_stock() {
        let c = PointPillarsConfig::from_json_str(r#"{"nms_thr": 0.01, "max_num": 50}"#).unwrap();
        assert_eq!(c.nms_thr, 0.01);
        assert_eq!(c.max_num, 50);
        assert_eq!(c.feat_channels, vec![64]);
        assert!(PointPillarsConfig::from_json_str(r#"{"nms_threshold": 0.01}"#).is_err());
    }
}
