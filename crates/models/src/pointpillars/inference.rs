//! The network as it runs at inference, built once from the loaded [`PointPillarsNet`]:
//!
//! - every BatchNorm is folded into the layer before it (scale into the weights, shift into a
//!   bias), computed in f64 on the host so both backends run the same f32 weights;
//! - the neck's deconvolutions whose kernel equals their stride (all of mmdet3d's SECONDFPN)
//!   touch each output pixel once, so each is one matrix product and a pixel shuffle;
//! - the head's three 1x1 convs are one matrix product, applied chunk by chunk to the neck's
//!   outputs, so the 384-channel concatenation is never materialised.
//!
//! Same function as the modules (parity tests compare both with mmdet3d); on flex it removes
//! about half the time of a forward, the deconvolution and the concatenation being the worst.

use super::network::PointPillarsNet;
use crate::engine::to_vec as host;
use crate::fold::{fold_conv, fold_deconv, FoldedLayer, FoldedLinear};
use crate::layers::Layer;
use crate::Error;
use burn::module::Param;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};

fn tensor<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// `middle_encoder` (PointPillarsScatter): pillar features [V, C] to the canvas [1, C, ny, nx]
/// at flat index y * nx + x.
pub fn scatter(pfn_out: Tensor<2>, flat_index: Tensor<1, Int>, nx: usize, ny: usize) -> Tensor<4> {
    let [_, c] = pfn_out.dims();
    let device = pfn_out.device();
    let canvas = Tensor::<2>::zeros([ny * nx, c], &device);
    let canvas = canvas.select_assign(0, flat_index, pfn_out, IndexingUpdateOp::Add);
    canvas.swap_dims(0, 1).reshape([1, c, ny, nx])
}

fn layout_error(what: &str) -> Error {
    Error::Config(format!("{what}: expected the mmdet3d layout (conv/deconv, BatchNorm, ReLU)"))
}

/// The head's three 1x1 convs stacked: rows cls, reg, dir; weight [rows, C], bias [rows].
#[derive(Debug, Clone)]
pub struct FoldedHead {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    /// Rows of cls_score, bbox_pred, dir_cls_pred.
    pub rows: [usize; 3],
    /// Input channels: the neck's chunks in order (sum = C).
    pub chunks: Vec<usize>,
}

/// Every layer of the network, BatchNorm folded, on the host (shared by both engines).
#[derive(Debug, Clone)]
pub struct Folded {
    pub pfn: Vec<FoldedLinear>,
    pub blocks: Vec<Vec<FoldedLayer<Conv2d>>>,
    pub ups: Vec<FoldedLayer<ConvTranspose2d>>,
    pub head: FoldedHead,
}

impl Folded {
    pub fn new(net: &PointPillarsNet) -> Result<Self, Error> {
        let mut pfn = Vec::new();
        for (i, l) in net.voxel_encoder.pfn_layers.iter().enumerate() {
            if l.linear.bias.is_some() {
                return Err(Error::Config(format!("voxel_encoder.pfn_layers.{i}: mmdet3d's PFN linear has no bias")));
            }
            pfn.push(FoldedLinear::with_norm(&l.linear, &l.norm)?);
        }

        let mut blocks = Vec::new();
        for (bi, b) in net.backbone.blocks.iter().enumerate() {
            if b.len() % 3 != 0 {
                return Err(layout_error(&format!("backbone.blocks.{bi}")));
            }
            let mut convs = Vec::new();
            for (li, trio) in b.chunks(3).enumerate() {
                let (Layer::Conv(c), Layer::Norm(n), Layer::Relu(_)) = (&trio[0], &trio[1], &trio[2]) else {
                    return Err(layout_error(&format!("backbone.blocks.{bi}.{}", 3 * li)));
                };
                convs.push(fold_conv(c, n)?);
            }
            blocks.push(convs);
        }

        let mut ups = Vec::new();
        for (di, d) in net.neck.deblocks.iter().enumerate() {
            let [Layer::Deconv(dc), Layer::Norm(n), Layer::Relu(_)] = d.as_slice() else {
                return Err(layout_error(&format!("neck.deblocks.{di}")));
            };
            ups.push(fold_deconv(dc, n).map_err(|e| e.within(&format!("neck.deblocks.{di}")))?);
        }

        let chunks: Vec<usize> = ups.iter().map(|u| u.shape[1]).collect();
        let cin: usize = chunks.iter().sum();
        let h = &net.bbox_head;
        let mut rows = [0; 3];
        let (mut weight, mut bias) = (Vec::new(), Vec::new());
        for (k, c) in [&h.conv_cls, &h.conv_reg, &h.conv_dir_cls].iter().enumerate() {
            let [co, ci, kh, kw] = c.weight.dims();
            if ci != cin || kh != 1 || kw != 1 {
                return Err(Error::Config(format!("bbox_head: conv {k} is [{co}, {ci}, {kh}, {kw}], expected 1x1 over {cin}")));
            }
            rows[k] = co;
            weight.extend(host(c.weight.val())?);
            match &c.bias {
                Some(b) => bias.extend(host(b.val())?),
                None => bias.extend(std::iter::repeat_n(0.0, co)),
            }
        }
        Ok(Folded { pfn, blocks, ups, head: FoldedHead { weight, bias, rows, chunks } })
    }
}

/// One backbone conv (folded) as a Burn layer; ReLU follows.
#[derive(Debug)]
struct BurnConv(Conv2d);

impl BurnConv {
    fn new(f: &FoldedLayer<Conv2d>, device: &Device) -> Self {
        BurnConv(f.to_burn(device))
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.0.forward(x))
    }
}

/// One neck upsampling (deconv + BatchNorm + ReLU), folded.
#[derive(Debug)]
enum Upsample {
    /// kernel == stride, no padding: out[co, y*s+i, x*s+j] = sum_ci w[(co,i,j), ci] x[ci, y, x].
    Matmul { w: Tensor<2>, b: Tensor<2>, cout: usize, s: usize },
    /// Anything else: the deconvolution itself, with the BatchNorm folded in.
    Deconv(ConvTranspose2d),
}

impl Upsample {
    fn new(f: &FoldedLayer<ConvTranspose2d>, device: &Device) -> Self {
        let [cin, cout, _, _] = f.shape;
        if let Some(s) = f.pixel_shuffle_stride() {
            let k2 = s * s;
            let b: Vec<f32> = (0..cout * k2).map(|r| f.bias[r / k2]).collect();
            return Upsample::Matmul {
                w: tensor(f.as_matrix(s), [cout * k2, cin], device),
                b: tensor(b, [cout * k2, 1], device),
                cout,
                s,
            };
        }
        Upsample::Deconv(ConvTranspose2d {
            weight: Param::from_tensor(tensor(f.weight.clone(), f.shape, device)),
            bias: Some(Param::from_tensor(tensor(f.bias.clone(), [cout], device))),
            ..f.module.clone()
        })
    }
    /// [1, Cin, H, W] -> ([Cout, H' * W'], H', W') after ReLU, rows in raster order.
    fn forward(&self, x: Tensor<4>) -> (Tensor<2>, usize, usize) {
        match self {
            Upsample::Matmul { w, b, cout, s } => {
                let [_, cin, h, wd] = x.dims();
                let y = relu(w.clone().matmul(x.reshape([cin, h * wd])) + b.clone()); // [(co,i,j), (y,x)]
                let (cout, s) = (*cout, *s);
                if s == 1 {
                    return (y, h, wd);
                }
                let y = y.reshape([cout, s, s, h, wd]).permute([0, 3, 1, 4, 2]); // [co, y, i, x, j]
                (y.reshape([cout, h * s * wd * s]), h * s, wd * s)
            }
            Upsample::Deconv(d) => {
                let y = relu(d.forward(x));
                let [_, c, h, w] = y.dims();
                (y.reshape([c, h * w]), h, w)
            }
        }
    }
}

/// Head outputs as flat maps [C, H * W].
#[derive(Debug)]
pub struct FlatHead {
    pub cls_score: Tensor<2>,
    pub bbox_pred: Tensor<2>,
    pub dir_cls_pred: Tensor<2>,
    pub h: usize,
    pub w: usize,
}

/// The folded network as Burn tensors on one device (see the module docs).
#[derive(Debug)]
pub struct InferenceNet {
    pfn: Vec<Linear>,
    blocks: Vec<Vec<BurnConv>>,
    ups: Vec<Upsample>,
    /// The three head convs stacked, [cls + reg + dir, C_i] for each neck chunk i.
    head_w: Vec<Tensor<2>>,
    head_b: Tensor<2>,
    head_rows: [usize; 3],
}

impl InferenceNet {
    pub fn new(f: &Folded, device: &Device) -> Self {
        let pfn = f.pfn.iter().map(|l| l.to_burn(device)).collect();
        let blocks = f.blocks.iter().map(|b| b.iter().map(|c| BurnConv::new(c, device)).collect()).collect();
        let ups = f.ups.iter().map(|u| Upsample::new(u, device)).collect();
        let h = &f.head;
        let n: usize = h.rows.iter().sum();
        let cin: usize = h.chunks.iter().sum();
        let mut head_w = Vec::new();
        let mut start = 0;
        for &cc in &h.chunks {
            let part: Vec<f32> = h.weight.chunks(cin).flat_map(|r| r[start..start + cc].iter().copied()).collect();
            head_w.push(tensor(part, [n, cc], device));
            start += cc;
        }
        InferenceNet { pfn, blocks, ups, head_w, head_b: tensor(h.bias.clone(), [n, 1], device), head_rows: h.rows }
    }

    /// [V, M, 10] decorated, zero-padded points -> [V, C] pillar features.
    pub fn pfn(&self, mut x: Tensor<3>) -> Tensor<2> {
        let n = self.pfn.len();
        for (i, l) in self.pfn.iter().enumerate() {
            // as one [V * M, Cin] matrix: flex runs a 3-D input as V small products
            let [v, m, cin] = x.dims();
            let p = relu(l.forward(x.reshape([v * m, cin])));
            let c = p.dims()[1];
            let p = p.reshape([v, m, c]);
            let max = p.clone().max_dim(1);
            if i + 1 == n {
                return max.reshape([v, c]);
            }
            x = Tensor::cat(vec![p, max.repeat_dim(1, m)], 2);
        }
        unreachable!("PillarFeatureNet without layers")
    }

    /// SECOND: the output of every stage.
    pub fn backbone(&self, mut x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut outs = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            for c in b {
                x = c.forward(x);
            }
            outs.push(x.clone());
        }
        outs
    }

    /// SECONDFPN's upsampled chunks, [C_i, H * W] each, and H, W.
    pub fn neck_chunks(&self, xs: Vec<Tensor<4>>) -> (Vec<Tensor<2>>, usize, usize) {
        let mut hw = (0, 0);
        let ups = self
            .ups
            .iter()
            .zip(xs)
            .map(|(u, x)| {
                let (y, h, w) = u.forward(x);
                hw = (h, w);
                y
            })
            .collect();
        (ups, hw.0, hw.1)
    }

    /// The head on the neck's chunks (the concatenation is implied by summing per chunk).
    pub fn head(&self, chunks: Vec<Tensor<2>>, h: usize, w: usize) -> FlatHead {
        let mut acc = self.head_b.clone();
        for (wk, x) in self.head_w.iter().zip(chunks) {
            acc = acc + wk.clone().matmul(x);
        }
        let [a, b, c] = self.head_rows;
        FlatHead {
            cls_score: acc.clone().slice([0..a]),
            bbox_pred: acc.clone().slice([a..a + b]),
            dir_cls_pred: acc.slice([a + b..a + b + c]),
            h,
            w,
        }
    }
}
