//! The localizer's training loss: eight terms, with the release's weights (segmentation CE 1,
//! T-Net centre 5, centre 1, size residual 5, size class 1, heading residual 10, heading class 1,
//! corner 0.1; smooth-L1 with beta 1/9).
//!
//! Two variants ([`LossKind`]):
//! - `Fixed` (the default): cross-entropy on the raw logits; the heading-residual target wrapped
//!   to [-pi, pi) before normalising; the corner loss on DE-normalised sizes and headings, against
//!   the ground truth and the ground truth turned by 180 degrees.
//! - `Release`: the released code bug for bug, for parity with it: softmax applied before the
//!   cross-entropy (which applies its own), the unwrapped heading target, the corner loss on the
//!   normalised residuals added to the anchors and bins, and a "flip" that swaps the box's two
//!   faces (a mirror image, not a turn).

use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};
use models::frustum_pointnet::{Forward, FrustumPointNetConfig};
use std::f32::consts::PI;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LossKind {
    Fixed,
    Release,
}

/// Loss weights and smooth-L1 beta (the release's config).
pub const BETA: f32 = 1.0 / 9.0;
pub const W_TNET: f32 = 5.0;
pub const W_CENTER: f32 = 1.0;
pub const W_SIZE_REG: f32 = 5.0;
pub const W_SIZE_CLS: f32 = 1.0;
pub const W_HEADING_REG: f32 = 10.0;
pub const W_HEADING_CLS: f32 = 1.0;
pub const W_CORNER: f32 = 0.1;

/// Ground truth of a batch.
#[derive(Debug, Clone)]
pub struct Targets {
    /// Per network input point (batch-major, after the first draw): 1 inside the object's box.
    pub seg: Vec<u8>,
    /// Per frustum: the box in the frustum frame (bottom centre, l, w, h, yaw) and its class.
    pub boxes: Vec<[f32; 7]>,
    pub labels: Vec<usize>,
}

/// The loss terms (each a one-element tensor) and their sum.
#[derive(Debug, Clone)]
pub struct LossTerms {
    pub seg: Tensor<1>,
    pub tnet: Tensor<1>,
    pub center: Tensor<1>,
    pub size_reg: Tensor<1>,
    pub size_cls: Tensor<1>,
    pub heading_reg: Tensor<1>,
    pub heading_cls: Tensor<1>,
    pub corner: Tensor<1>,
    pub total: Tensor<1>,
}

impl LossTerms {
    /// (name, term) in the release's order.
    pub fn named(&self) -> [(&'static str, &Tensor<1>); 8] {
        [
            ("loss_seg", &self.seg),
            ("loss_tnet", &self.tnet),
            ("loss_center", &self.center),
            ("loss_size_reg", &self.size_reg),
            ("loss_size_cls", &self.size_cls),
            ("loss_heading_reg", &self.heading_reg),
            ("loss_heading_cls", &self.heading_cls),
            ("loss_corner", &self.corner),
        ]
    }
}

fn smooth_l1(diff: Tensor<2>) -> Tensor<2> {
    let d = diff.abs();
    let quad = d.clone().powi_scalar(2).mul_scalar(0.5 / BETA);
    let small = d.clone().lower_elem(BETA);
    d.sub_scalar(0.5 * BETA).mask_where(small, quad)
}

/// Mean cross-entropy of `[rows, classes]` logits against class indices.
fn cross_entropy(logits: Tensor<2>, target: &[usize], device: &Device) -> Tensor<1> {
    let rows = target.len();
    let t = Tensor::<2, Int>::from_data(TensorData::new(target.iter().map(|&v| v as i64).collect::<Vec<_>>(), [rows, 1]), device);
    log_softmax(logits, 1).gather(1, t).mean().neg()
}

fn mmdet_limit_period(v: f32) -> f32 {
    v - (v / (2.0 * PI) + 0.5).floor() * (2.0 * PI)
}

fn remainder(v: f32, m: f32) -> f32 {
    v - (v / m).floor() * m
}

/// The heading bin of a yaw (the release's rule) and the per-bin normalised residual targets.
pub fn heading_targets(cfg: &FrustumPointNetConfig, yaw: f32, kind: LossKind) -> (usize, Vec<f32>) {
    let h = cfg.headings.len();
    let apc = 2.0 * PI / h as f32;
    let g = mmdet_limit_period(yaw);
    let cls = ((remainder(g + PI + apc / 2.0, 2.0 * PI) / apc) as usize).min(h - 1);
    let norm = PI / h as f32;
    let res = cfg
        .headings
        .iter()
        .map(|&b| match kind {
            LossKind::Release => (g - b) / norm,
            LossKind::Fixed => mmdet_limit_period(g - b) / norm,
        })
        .collect();
    (cls, res)
}

/// mmdet3d's LiDAR box corners (origin at the bottom centre): `[B, 8, 3]`.
fn corners(center: Tensor<2>, dims: Tensor<2>, yaw: Tensor<2>) -> Tensor<3> {
    let device = center.device();
    let b = center.dims()[0];
    // mmdet3d's unit corners, in its order, minus the origin (0.5, 0.5, 0)
    #[rustfmt::skip]
    let unit: [f32; 24] = [
        -0.5, -0.5, 0.0,  -0.5, -0.5, 1.0,  -0.5, 0.5, 1.0,  -0.5, 0.5, 0.0,
         0.5, -0.5, 0.0,   0.5, -0.5, 1.0,   0.5, 0.5, 1.0,   0.5, 0.5, 0.0,
    ];
    let unit = Tensor::<3>::from_data(TensorData::new(unit.to_vec(), [1, 8, 3]), &device);
    let local = unit * dims.reshape([b, 1, 3]); // [B, 8, 3]
    let (c, s) = (yaw.clone().cos().reshape([b, 1]), yaw.sin().reshape([b, 1]));
    let x = local.clone().narrow(2, 0, 1).reshape([b, 8]);
    let y = local.clone().narrow(2, 1, 1).reshape([b, 8]);
    let z = local.narrow(2, 2, 1).reshape([b, 8]);
    let xr = x.clone() * c.clone() - y.clone() * s.clone();
    let yr = x * s + y * c;
    let rotated = Tensor::stack::<3>(vec![xr, yr, z], 2);
    rotated + center.reshape([b, 1, 3])
}

fn corner_distance(a: Tensor<3>, b: Tensor<3>) -> Tensor<1> {
    let n = a.dims()[0];
    (a - b).powi_scalar(2).sum_dim(2).sqrt().sum_dim(1).reshape([n])
}

/// The loss of one forward against its targets.
pub fn loss(cfg: &FrustumPointNetConfig, f: &Forward, t: &Targets, kind: LossKind) -> LossTerms {
    let device = f.seg_center.device();
    let b = t.labels.len();
    let a = cfg.anchors.len();
    let h = cfg.headings.len();
    let tensor2 = |v: Vec<f32>, d: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, d), &device);

    let seg_target: Vec<usize> = t.seg.iter().map(|&v| v as usize).collect();
    let seg = cross_entropy(f.seg_logits.clone(), &seg_target, &device);

    let center_gt = tensor2(t.boxes.iter().flat_map(|x| x[..3].to_vec()).collect(), [b, 3]);
    let mean_l1 = |pred: Tensor<2>, w: f32| smooth_l1(pred - center_gt.clone()).mean().mul_scalar(w);
    let centre_tnet = f.tnet_center.clone() + f.seg_center.clone();
    let out = f.outputs.clone();
    let residual = out.clone().narrow(1, 0, 3);
    let centre_pred = centre_tnet.clone() + residual;
    let tnet = mean_l1(centre_tnet, W_TNET);
    let center = mean_l1(centre_pred.clone(), W_CENTER);

    // size: residual targets for every cluster, weighted by the labelled one
    let mut size_t = Vec::with_capacity(b * a * 3);
    let mut size_w = vec![0f32; b * a * 3];
    for (i, bx) in t.boxes.iter().enumerate() {
        for anc in &cfg.anchors {
            for d in 0..3 {
                size_t.push((bx[3 + d] - anc[d]) / anc[d]);
            }
        }
        for d in 0..3 {
            size_w[(i * a + t.labels[i]) * 3 + d] = 1.0;
        }
    }
    let size_reg_pred = out.clone().narrow(1, 3, 3 * a);
    let size_reg = (smooth_l1(size_reg_pred.clone() - tensor2(size_t, [b, 3 * a])) * tensor2(size_w, [b, 3 * a]))
        .sum()
        .div_scalar(3.0 * b as f32)
        .mul_scalar(W_SIZE_REG);
    let size_logits = out.clone().narrow(1, 3 + 3 * a, a);
    let heading_reg_pred = out.clone().narrow(1, 3 + 4 * a, h);
    let heading_logits = out.narrow(1, 3 + 4 * a + h, h);
    let (size_cls, heading_cls_logits) = match kind {
        LossKind::Fixed => (size_logits, heading_logits),
        LossKind::Release => (softmax(size_logits, 1), softmax(heading_logits, 1)),
    };
    let size_cls = cross_entropy(size_cls, &t.labels, &device).mul_scalar(W_SIZE_CLS);

    let mut head_t = Vec::with_capacity(b * h);
    let mut head_w = vec![0f32; b * h];
    let mut head_cls = Vec::with_capacity(b);
    for (i, bx) in t.boxes.iter().enumerate() {
        let (cls, res) = heading_targets(cfg, bx[6], kind);
        head_t.extend(res);
        head_w[i * h + cls] = 1.0;
        head_cls.push(cls);
    }
    let heading_reg = (smooth_l1(heading_reg_pred.clone() - tensor2(head_t, [b, h])) * tensor2(head_w, [b, h]))
        .sum()
        .div_scalar(b as f32)
        .mul_scalar(W_HEADING_REG);
    let heading_cls = cross_entropy(heading_cls_logits, &head_cls, &device).mul_scalar(W_HEADING_CLS);

    // corner loss on the box of the labelled cluster and the ground-truth heading bin
    let idx = |v: Vec<i64>, d: [usize; 3]| Tensor::<3, Int>::from_data(TensorData::new(v, d), &device);
    let label_idx = idx(t.labels.iter().flat_map(|&l| [l as i64; 3]).collect(), [b, 1, 3]);
    let size_res = size_reg_pred.reshape([b, a, 3]).gather(1, label_idx).reshape([b, 3]);
    let anchors = tensor2(t.labels.iter().flat_map(|&l| cfg.anchors[l].to_vec()).collect(), [b, 3]);
    let head_idx = Tensor::<2, Int>::from_data(TensorData::new(head_cls.iter().map(|&c| c as i64).collect::<Vec<_>>(), [b, 1]), &device);
    let head_res = heading_reg_pred.gather(1, head_idx);
    let bins = tensor2(head_cls.iter().map(|&c| cfg.headings[c]).collect(), [b, 1]);
    let (dims, yaw) = match kind {
        LossKind::Release => (anchors + size_res, bins + head_res),
        LossKind::Fixed => (anchors.clone() + size_res * anchors, bins + head_res.mul_scalar(PI / h as f32)),
    };
    let pred = corners(centre_pred, dims, yaw);
    let gt_dims = tensor2(t.boxes.iter().flat_map(|x| x[3..6].to_vec()).collect(), [b, 3]);
    let gt_yaw = |turn: f32| tensor2(t.boxes.iter().map(|x| x[6] + turn).collect(), [b, 1]);
    let gt = corners(center_gt.clone(), gt_dims.clone(), gt_yaw(0.0));
    let other = match kind {
        LossKind::Release => Tensor::cat(vec![gt.clone().narrow(1, 4, 4), gt.clone().narrow(1, 0, 4)], 1),
        LossKind::Fixed => corners(center_gt, gt_dims, gt_yaw(PI)),
    };
    let corner = corner_distance(pred.clone(), gt).min_pair(corner_distance(pred, other)).mean().mul_scalar(W_CORNER);

    let total = seg.clone()
        + tnet.clone()
        + center.clone()
        + size_reg.clone()
        + size_cls.clone()
        + heading_reg.clone()
        + heading_cls.clone()
        + corner.clone();
    LossTerms { seg, tnet, center, size_reg, size_cls, heading_reg, heading_cls, corner, total }
}
