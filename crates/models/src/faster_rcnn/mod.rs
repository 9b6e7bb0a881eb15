//! The RGB branch: mmdet's Faster R-CNN ResNet-FPN (the release's R101, 4 anchors per location,
//! 3 classes), run on the left and the right image.
//!
//! The network ([`network`]) runs on the model's device; the steps between and after its parts
//! run on the host, in mmdet's f32 order of operations: the RPN's per-level top-k, decoding and
//! NMS over levels ([`boxes`]), RoIAlign ([`roi_align`]), and the RoI head's class-specific
//! decoding, rescaling to the original image and soft-NMS. Pre-processing is [`preprocess`].
//!
//! The loaded modules ([`network`]) are described once with BatchNorm folded ([`folded`]), and
//! that description runs on one of two executors: the shared CPU engine ([`host`], the default
//! on the CPU device) or Burn ([`inference`]: what runs on wgpu; on flex with
//! `with_engine(Engine::Burn)`).

pub mod boxes;
pub mod config;
pub mod folded;
pub mod host;
pub mod inference;
pub mod network;
pub mod preprocess;
pub mod roi_align;

pub use config::FasterRcnnConfig;
pub use preprocess::ImageU8;

use crate::{to_vec, Engine};
use crate::cpu_engine::ConvAlgorithm;
use crate::Error;
use boxes::Box4;
use burn::tensor::{Device, Tensor, TensorData};
use config::{RCNN_STDS, ROI_SIZE, RPN_STDS};
use network::FasterRcnnNet;
use preprocess::NetInput;
use std::path::Path;

/// One detection in the original image's pixels, with mmdet's label (index into the model's
/// classes; the release's order is Car, Pedestrian, Cyclist).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub bbox: Box4,
    pub score: f32,
    pub label: usize,
}

/// A host copy of a feature map, channels-last: value (y, x, c) at `(y * w + x) * c_count + c`
/// (RoIAlign reads all channels of a pixel at once). `shape` is [C, H, W].
#[derive(Debug, Clone)]
pub struct HostMap {
    pub data: Vec<f32>,
    pub shape: [usize; 3],
}

impl HostMap {
    /// Channels-first values [C, H, W] (PyTorch's layout, for comparisons).
    pub fn to_chw(&self) -> Vec<f32> {
        let [c, h, w] = self.shape;
        let mut out = vec![0.0; c * h * w];
        for (p, px) in self.data.chunks_exact(c).enumerate() {
            for (ch, &v) in px.iter().enumerate() {
                out[ch * h * w + p] = v;
            }
        }
        out
    }
}

/// The FPN's P2..P6: on the host (channels-last) after the CPU engine, on the model's device
/// after Burn (RoIAlign then runs there too).
#[derive(Debug, Clone)]
pub enum Neck {
    Host(Vec<HostMap>),
    Device(Vec<Tensor<4>>),
}

impl Neck {
    /// The maps on the host (a read-back for `Device`).
    pub fn to_host(&self) -> Result<Vec<HostMap>, Error> {
        match self {
            Neck::Host(m) => Ok(m.clone()),
            Neck::Device(ts) => ts.iter().map(|t| host_map(t.clone())).collect(),
        }
    }
}

/// Everything between the input and the detections (the parity test compares each).
#[derive(Debug, Clone, Default)]
pub struct Intermediates {
    pub backbone: Vec<HostMap>,
    pub neck: Vec<HostMap>,
    /// Per level: objectness logits [A, H, W] and deltas [4A, H, W].
    pub rpn: Vec<(HostMap, HostMap)>,
    pub proposals: Vec<Box4>,
    pub proposal_scores: Vec<f32>,
    /// [N, C, 7, 7] flattened.
    pub roi_feats: Vec<f32>,
    /// [N, classes + 1] and [N, 4 classes].
    pub cls_score: Vec<f32>,
    pub bbox_pred: Vec<f32>,
}

/// A Faster R-CNN detector on one device.
#[derive(Debug)]
pub struct FasterRcnn {
    pub config: FasterRcnnConfig,
    net: FasterRcnnNet,
    device: Device,
    /// The executor, with its copy of the folded weights: the CPU engine's (the default on
    /// `Device::flex()`) or Burn's. Exactly one is present.
    host: Option<host::HostFasterRcnn>,
    burn: Option<inference::InferenceFrcnn>,
}

/// The two tensors of a [`crate::to_vecs`] read.
fn two(mut v: Vec<Vec<f32>>) -> (Vec<f32>, Vec<f32>) {
    let b = v.pop().unwrap_or_default();
    (v.pop().unwrap_or_default(), b)
}

/// The RPN's raw outputs of a batch of `n` images on the host, per image per level (logits,
/// deltas): every image's and level's maps in ONE read of device memory.
fn rpn_on_host(heads: Vec<(Tensor<4>, Tensor<4>)>, n: usize) -> Result<Vec<Vec<(HostMap, HostMap)>>, Error> {
    let mut shapes = Vec::new();
    let mut ts = Vec::new();
    for b in 0..n {
        for t in heads.iter().flat_map(|(c, r)| [c, r]) {
            let [_, c, h, w] = t.dims();
            shapes.push([c, h, w]);
            ts.push(t.clone().narrow(0, b, 1).permute([0, 2, 3, 1]));
        }
    }
    let mut maps = crate::to_vecs(ts)?.into_iter().zip(shapes).map(|(data, shape)| HostMap { data, shape });
    Ok((0..n)
        .map(|_| (0..heads.len()).map_while(|_| Some((maps.next()?, maps.next()?))).collect())
        .collect())
}

fn host_map(t: Tensor<4>) -> Result<HostMap, Error> {
    let [_, c, h, w] = t.dims();
    Ok(HostMap { data: to_vec(t.permute([0, 2, 3, 1]))?, shape: [c, h, w] })
}

impl FasterRcnn {
    /// A network with random weights (benchmarks, shape tests).
    pub fn new_random(config: FasterRcnnConfig, device: &Device) -> Result<Self, Error> {
        let net = FasterRcnnNet::init(&config, device).map_err(Error::Config)?;
        Self::from_net(config, net, device)
    }

    /// Every constructor ends here: the CPU engine on the CPU device, else Burn on the device.
    fn from_net(config: FasterRcnnConfig, net: FasterRcnnNet, device: &Device) -> Result<Self, Error> {
        let f = folded::Folded::new(&net)?;
        let (host, burn) = if *device == Device::flex() {
            (Some(host::HostFasterRcnn::new(&f, ConvAlgorithm::Auto)?), None)
        } else {
            (None, Some(inference::InferenceFrcnn::new(&f, device)))
        };
        Ok(FasterRcnn { config, net, device: device.clone(), host, burn })
    }

    /// Run on `engine` instead (the CPU engine needs the CPU device).
    pub fn with_engine(mut self, engine: Engine) -> Result<Self, Error> {
        if engine == self.engine() {
            return Ok(self);
        }
        if engine == Engine::Host && self.device != Device::flex() {
            return Err(Error::Config("the CPU engine runs on the CPU device (Device::flex()) only".into()));
        }
        // one folded copy at a time
        (self.host, self.burn) = (None, None);
        let f = folded::Folded::new(&self.net)?;
        match engine {
            Engine::Burn => self.burn = Some(inference::InferenceFrcnn::new(&f, &self.device)),
            Engine::Host => self.host = Some(host::HostFasterRcnn::new(&f, ConvAlgorithm::Auto)?),
        }
        Ok(self)
    }

    /// The Burn executor (present whenever the CPU engine is not).
    fn burn(&self) -> Result<&inference::InferenceFrcnn, Error> {
        self.burn.as_ref().ok_or_else(|| Error::Config("Faster R-CNN: this model runs on the CPU engine, not Burn".into()))
    }

    /// The CPU engine with its stride-1 3x3 convs computed by `algo` (the default is
    /// [`ConvAlgorithm::Auto`]; [`ConvAlgorithm::Direct`] is the baseline of the benchmark).
    pub fn with_conv_algorithm(mut self, algo: ConvAlgorithm) -> Result<Self, Error> {
        if self.host.is_none() {
            return Err(Error::Config("the conv algorithm is the CPU engine's: run it on the CPU engine".into()));
        }
        self.host = None; // one folded copy at a time
        self.host = Some(host::HostFasterRcnn::new(&folded::Folded::new(&self.net)?, algo)?);
        Ok(self)
    }

    pub fn engine(&self) -> Engine {
        if self.host.is_some() { Engine::Host } else { Engine::Burn }
    }

    /// Load weights from a safetensors file with mmdet's state_dict names (as `weights_convert`
    /// writes them). Every parameter must be there with its shape, and every tensor of the file
    /// must be used (BatchNorm's `num_batches_tracked` aside), else an error names them.
    pub fn load(config: FasterRcnnConfig, weights: &Path, device: &Device) -> Result<Self, Error> {
        if !weights.is_file() {
            return Err(Error::Weights(format!("{}: no such file", weights.display())));
        }
        let bytes = std::fs::read(weights).map_err(|e| Error::io(weights, e))?;
        Self::load_bytes(config, bytes, &weights.display().to_string(), device)
    }

    /// [`FasterRcnn::load`] from bytes in memory; `what` names them in errors.
    pub fn load_bytes(config: FasterRcnnConfig, bytes: Vec<u8>, what: &str, device: &Device) -> Result<Self, Error> {
        crate::guarded("Faster R-CNN: loading weights", device, || {
            let mut net = FasterRcnnNet::init(&config, device).map_err(Error::Config)?;
            crate::weights::load(&mut net, crate::weights::Source::Bytes(bytes, what), crate::weights::TORCH)?;
            Self::from_net(config, net, device)
        })
    }

    pub fn net(&self) -> &FasterRcnnNet {
        &self.net
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Detections on an image (RGB, 8 bits), in its own pixels.
    pub fn detect(&self, img: &ImageU8) -> Result<Vec<Detection>, Error> {
        let input = self.prepare(img)?;
        Ok(self.run(&input, false)?.0)
    }

    /// Detections on several images (a stereo pair). On Burn's engine, images whose inputs have
    /// the same padded size (KITTI's left and right) go through the network as one batch; the
    /// CPU engine runs them side by side on the thread pool (each image's convs are split over
    /// the threads too; the other image fills the gaps: the post-processing, the small maps).
    /// Each image's detections are what `detect` gives. An image that cannot be taken (see
    /// `detect`) fails alone.
    pub fn detect_many(&self, imgs: &[&ImageU8]) -> Vec<Result<Vec<Detection>, Error>> {
        if self.host.is_some() {
            use rayon::prelude::*;
            return imgs.par_iter().map(|i| self.detect(i)).collect();
        }
        let inputs: Vec<Result<NetInput, Error>> = imgs.iter().map(|i| self.prepare(i)).collect();
        let ok: Vec<&NetInput> = inputs.iter().filter_map(|i| i.as_ref().ok()).collect();
        let same = ok.windows(2).all(|w| w[0].padded_hw == w[1].padded_hw);
        if ok.len() < 2 || !same {
            return inputs.into_iter().map(|i| Ok(self.run(&i?, false)?.0)).collect();
        }
        let batch = crate::guarded("Faster R-CNN", &self.device, || self.run_batch(&ok));
        let mut batch = match batch {
            Ok(b) => b.into_iter(),
            Err(e) => {
                let msg = e.to_string();
                return inputs.into_iter().map(|i| i.and(Err(Error::Backend(msg.clone())))).collect();
            }
        };
        inputs.into_iter().map(|i| i.map(|_| batch.next().expect("one result per input"))).collect()
    }

    /// The network on a batch of same-size inputs, then each image's stages.
    fn run_batch(&self, inputs: &[&NetInput]) -> Result<Vec<Vec<Detection>>, Error> {
        let (ph, pw) = inputs[0].padded_hw;
        let n = inputs.len();
        let data: Vec<f32> = inputs.iter().flat_map(|i| i.data.iter().copied()).collect();
        let x = Tensor::<4>::from_data(TensorData::new(data, [n, 3, ph, pw]), &self.device);
        let burn = self.burn()?;
        let (_, ps) = burn.features(x);
        let rpns = rpn_on_host(burn.rpn(&ps), n)?;
        let mut out = Vec::with_capacity(n);
        for ((b, input), rpn) in inputs.iter().enumerate().zip(rpns) {
            let one = |t: &Tensor<4>| t.clone().narrow(0, b, 1);
            let neck = Neck::Device(ps.iter().map(one).collect());
            let (proposals, _) = self.proposals(&rpn, input.img_hw)?;
            let (_, cls, reg) = self.roi_stage(&neck, &proposals, false)?;
            out.push(self.detections(&proposals, &cls, &reg, input)?);
        }
        Ok(out)
    }

    /// The checks and pre-processing of one image.
    fn prepare(&self, img: &ImageU8) -> Result<NetInput, Error> {
        if img.channels != 3 || img.width == 0 || img.height == 0 {
            return Err(Error::Config(format!(
                "Faster R-CNN needs a non-empty 3-channel image, got {}x{}x{}",
                img.width, img.height, img.channels
            )));
        }
        if img.data.len() != img.width * img.height * 3 {
            return Err(Error::Config(format!("image of {}x{} with {} bytes", img.width, img.height, img.data.len())));
        }
        let ((nw, nh), _) = preprocess::rescale_size(img.width, img.height, self.config.resize_scale);
        if nw == 0 || nh == 0 {
            return Err(Error::Config(format!(
                "a {}x{} image resizes to {nw}x{nh} at scale {:?}: too elongated",
                img.width, img.height, self.config.resize_scale
            )));
        }
        Ok(preprocess::prepare(img, self.config.resize_scale).1)
    }

    /// The network and both stages on a prepared input; with `keep`, every intermediate too.
    pub fn run(&self, input: &NetInput, keep: bool) -> Result<(Vec<Detection>, Option<Intermediates>), Error> {
        crate::guarded("Faster R-CNN", &self.device, || self.run_inner(input, keep))
    }

    fn run_inner(&self, input: &NetInput, keep: bool) -> Result<(Vec<Detection>, Option<Intermediates>), Error> {
        let (backbone, neck, rpn) = self.stage_one(input, keep)?;
        let (proposals, proposal_scores) = self.proposals(&rpn, input.img_hw)?;
        let (roi_feats, cls_score, bbox_pred) = self.roi_stage(&neck, &proposals, keep)?;
        let dets = self.detections(&proposals, &cls_score, &bbox_pred, input)?;
        let inter = match keep {
            true => Some(Intermediates {
                backbone,
                neck: neck.to_host()?,
                rpn,
                proposals,
                proposal_scores,
                roi_feats,
                cls_score,
                bbox_pred,
            }),
            false => None,
        };
        Ok((dets, inter))
    }

    /// The backbone (its C2..C5 on the host only with `keep_backbone`), the FPN's P2..P6 (where
    /// the network ran: the host, or the device) and the RPN's raw outputs on the host.
    #[allow(clippy::type_complexity)]
    pub fn stage_one(&self, input: &NetInput, keep_backbone: bool) -> Result<(Vec<HostMap>, Neck, Vec<(HostMap, HostMap)>), Error> {
        let (ph, pw) = input.padded_hw;
        if input.data.len() != 3 * ph * pw {
            return Err(Error::Config(format!("input of {} values for 3x{ph}x{pw}", input.data.len())));
        }
        if let Some(h) = &self.host {
            let (backbone, neck, rpn) = h.stage_one(&input.data, (ph, pw), keep_backbone);
            return Ok((backbone, Neck::Host(neck), rpn));
        }
        let x = Tensor::<4>::from_data(TensorData::new(input.data.clone(), [1, 3, ph, pw]), &self.device);
        let burn = self.burn()?;
        let (cs, ps) = burn.features(x);
        let mut backbone = Vec::new();
        if keep_backbone {
            for c in cs {
                backbone.push(host_map(c)?);
            }
        }
        let rpn = rpn_on_host(burn.rpn(&ps), 1)?.pop().unwrap_or_default();
        Ok((backbone, Neck::Device(ps), rpn))
    }

    /// The RoI head on `proposals`: RoIAlign from the four finest FPN levels ([N, C, 7, 7]; on
    /// the host with `extract`, on the device with `extract_burn`), then the two FC layers and
    /// the class and box layers: (pooled features, only with `keep_feats`; logits
    /// [N, classes + 1]; deltas [N, 4 classes]).
    pub fn roi_stage(&self, neck: &Neck, proposals: &[Box4], keep_feats: bool) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>), Error> {
        let n = proposals.len();
        let strides = &self.config.anchor_strides;
        match neck {
            Neck::Host(maps) => {
                if maps.len() < 4 {
                    return Err(Error::Config(format!("RoIAlign needs 4 FPN levels, got {}", maps.len())));
                }
                let roi_feats = roi_align::extract(&roi_align::host_levels(&maps[..4], strides), proposals);
                if n == 0 {
                    return Ok((roi_feats, Vec::new(), Vec::new()));
                }
                let (cls, reg) = match &self.host {
                    Some(h) => h.roi_head(&roi_feats, n),
                    None => {
                        let c = self.config.fpn_channels;
                        let t = Tensor::<4>::from_data(TensorData::new(roi_feats.clone(), [n, c, ROI_SIZE, ROI_SIZE]), &self.device);
                        let (cls, reg) = self.burn()?.bbox_head(t);
                        two(crate::to_vecs(vec![cls, reg])?)
                    }
                };
                Ok((if keep_feats { roi_feats } else { Vec::new() }, cls, reg))
            }
            Neck::Device(maps) => {
                if maps.len() < 4 {
                    return Err(Error::Config(format!("RoIAlign needs 4 FPN levels, got {}", maps.len())));
                }
                if n == 0 {
                    return Ok((Vec::new(), Vec::new(), Vec::new()));
                }
                let levels: Vec<(Tensor<4>, f32)> = maps[..4].iter().zip(strides).map(|(m, &s)| (m.clone(), 1.0 / s as f32)).collect();
                let feats = roi_align::extract_burn(&levels, proposals);
                let roi_feats = if keep_feats { to_vec(feats.clone())? } else { Vec::new() };
                if let Some(h) = &self.host {
                    // the CPU engine's head on Burn's pooled features (the engines mixed: tests)
                    let (cls, reg) = h.roi_head(&to_vec(feats)?, n);
                    return Ok((roi_feats, cls, reg));
                }
                let (cls, reg) = self.burn()?.bbox_head(feats);
                let (cls, reg) = two(crate::to_vecs(vec![cls, reg])?);
                Ok((roi_feats, cls, reg))
            }
        }
    }

    /// mmdet's `RPNHead.predict_by_feat` for one image: per level the `nms_pre` best sigmoid
    /// scores, decoded from their anchors, empty boxes dropped, NMS over all levels (kept apart
    /// by level), the best `max_per_img`.
    pub fn proposals(&self, rpn: &[(HostMap, HostMap)], img_hw: (usize, usize)) -> Result<(Vec<Box4>, Vec<f32>), Error> {
        let cfg = &self.config;
        let a = cfg.num_anchors();
        let max_hw = (img_hw.0 as f32, img_hw.1 as f32);
        let (mut bxs, mut scs, mut lvl) = (Vec::new(), Vec::new(), Vec::new());
        for (l, ((cls, reg), &stride)) in rpn.iter().zip(&cfg.anchor_strides).enumerate() {
            let [_, h, w] = cls.shape;
            let hw = h * w;
            let base = boxes::base_anchors(stride, &cfg.anchor_ratios, &cfg.anchor_scales);
            let anchors = boxes::grid_anchors(&base, stride, h, w);
            // (y, x, a) order, index (y * w + x) * A + a: the maps' own channels-last order
            let scores: Vec<f32> =
                (0..hw * a).map(|i| 1.0 / (1.0 + (-cls.data[i]).exp())).collect();
            let mut order: Vec<usize> = (0..scores.len()).collect();
            order.sort_by(|&p, &q| scores[q].total_cmp(&scores[p]).then(p.cmp(&q)));
            order.truncate(cfg.rpn.nms_pre);
            for i in order {
                let (loc, k) = (i / a, i % a);
                let d: [f32; 4] = std::array::from_fn(|j| reg.data[loc * 4 * a + k * 4 + j]);
                bxs.push(boxes::decode(anchors[i], d, RPN_STDS, max_hw));
                scs.push(scores[i]);
                lvl.push(l);
            }
        }
        if cfg.rpn.min_bbox_size >= 0.0 {
            let m = cfg.rpn.min_bbox_size;
            let keep: Vec<usize> = (0..bxs.len()).filter(|&i| bxs[i][2] - bxs[i][0] > m && bxs[i][3] - bxs[i][1] > m).collect();
            bxs = keep.iter().map(|&i| bxs[i]).collect();
            scs = keep.iter().map(|&i| scs[i]).collect();
            lvl = keep.iter().map(|&i| lvl[i]).collect();
        }
        // the NMS runs on the host on every device: the greedy selection is sequential, and the
        // overlaps it reaches cost less than an [N, N] matrix read back from a GPU
        let kept = boxes::batched_nms(&bxs, &scs, &lvl, &cfg.rpn.nms);
        Ok(kept.into_iter().take(cfg.rpn.max_per_img).map(|(i, s)| (bxs[i], s)).unzip())
    }

    /// mmdet's `BBoxHead.predict_by_feat` + `multiclass_nms`: softmax scores, class-specific
    /// decoding clipped to the resized image, rescaled to the original, scores above
    /// `score_thr`, the suppression over all classes (kept apart by class), `max_per_img`.
    pub fn detections(&self, proposals: &[Box4], cls_score: &[f32], bbox_pred: &[f32], input: &NetInput) -> Result<Vec<Detection>, Error> {
        let cfg = &self.config;
        let k = cfg.num_classes;
        let max_hw = (input.img_hw.0 as f32, input.img_hw.1 as f32);
        let inv = [(1.0 / input.scale_factor.0) as f32, (1.0 / input.scale_factor.1) as f32];
        let (mut bxs, mut scs, mut labels) = (Vec::new(), Vec::new(), Vec::new());
        for (i, roi) in proposals.iter().enumerate() {
            let logits = &cls_score[i * (k + 1)..(i + 1) * (k + 1)];
            let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = logits.iter().map(|&v| (v - max).exp()).collect();
            let sum: f32 = e.iter().sum();
            for j in 0..k {
                let score = e[j] / sum;
                if score <= cfg.rcnn.score_thr {
                    continue;
                }
                let d: [f32; 4] = std::array::from_fn(|q| bbox_pred[i * 4 * k + j * 4 + q]);
                let b = boxes::decode(*roi, d, RCNN_STDS, max_hw);
                bxs.push([b[0] * inv[0], b[1] * inv[1], b[2] * inv[0], b[3] * inv[1]]);
                scs.push(score);
                labels.push(j);
            }
        }
        let kept = boxes::batched_nms(&bxs, &scs, &labels, &cfg.rcnn.nms);
        Ok(kept
            .into_iter()
            .take(cfg.rcnn.max_per_img)
            .map(|(i, s)| Detection { bbox: bxs[i], score: s, label: labels[i] })
            .collect())
    }
}
