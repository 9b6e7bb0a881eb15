//! Faster R-CNN on the CPU engine ([`crate::cpu_engine`]): the folded description
//! ([`super::folded::Folded`]) in channels-last maps (each bottleneck's last conv adds the
//! identity and takes the ReLU in its epilogue).

use super::folded::{Folded, FoldedBottleneck};
use super::HostMap;
use crate::cpu_engine::{add_upsampled, linear, max_pool_3x3_s2, subsample2, ConvAlgorithm, Epilogue, HostConv, MapPool, Padded};
use crate::fold::{FoldedLayer, FoldedLinear};
use crate::Error;
use burn::nn::conv::Conv2d;

fn host_conv(f: &FoldedLayer<Conv2d>, algo: ConvAlgorithm) -> Result<HostConv, Error> {
    HostConv::from_weights(&f.weight, f.shape, &f.bias, f.module.stride[0]).and_then(|c| c.with_algorithm(algo)).map_err(Error::Config)
}

/// (weight [in, out], bias, in): the CPU engine's linear layer.
fn host_linear(l: &FoldedLinear) -> (Vec<f32>, Vec<f32>, usize) {
    (l.weight.clone(), l.bias.clone(), l.cin)
}

#[derive(Debug)]
struct HostBottleneck {
    conv1: HostConv,
    conv2: HostConv,
    conv3: HostConv,
    down: Option<HostConv>,
}

impl HostBottleneck {
    fn new(b: &FoldedBottleneck, algo: ConvAlgorithm) -> Result<Self, Error> {
        Ok(HostBottleneck {
            conv1: host_conv(&b.conv1, algo)?,
            conv2: host_conv(&b.conv2, algo)?,
            conv3: host_conv(&b.conv3, algo)?,
            down: b.down.as_ref().map(|d| host_conv(d, algo)).transpose()?,
        })
    }

    fn forward(&self, x: &Padded, pool: &MapPool) -> Padded {
        let a = conv_on(&self.conv1, x, Epilogue::Relu, pool);
        let b = conv_on(&self.conv2, &a, Epilogue::Relu, pool);
        pool.put(a);
        let out = match &self.down {
            Some(d) => {
                let id = conv_on(d, x, Epilogue::Linear, pool);
                let out = conv_on(&self.conv3, &b, Epilogue::AddRelu(&id), pool);
                pool.put(id);
                out
            }
            None => conv_on(&self.conv3, &b, Epilogue::AddRelu(x), pool),
        };
        pool.put(b);
        out
    }
}

/// Maps kept per image in flight (a bottleneck holds four at once; a frame's largest maps are
/// layer1's).
const POOL_MAPS: usize = 12;

/// The network on the host engine (weights folded once, at load).
#[derive(Debug)]
pub struct HostFasterRcnn {
    /// One map pool per image in flight (a stereo pair runs side by side): each run takes a
    /// pool for itself and gives it back, so each pool sees one run's pattern of maps and stays
    /// the same size frame after frame (shared, the two runs' interleaving made it grow).
    pools: std::sync::Mutex<Vec<MapPool>>,
    stem: HostConv,
    stages: Vec<Vec<HostBottleneck>>,
    lateral: Vec<HostConv>,
    fpn: Vec<HostConv>,
    rpn_conv: HostConv,
    rpn_cls: HostConv,
    rpn_reg: HostConv,
    /// (weight [in, out], bias, in) of the shared FCs, then fc_cls and fc_reg.
    fcs: Vec<(Vec<f32>, Vec<f32>, usize)>,
    fc_cls: (Vec<f32>, Vec<f32>, usize),
    fc_reg: (Vec<f32>, Vec<f32>, usize),
}

fn conv_on(c: &HostConv, x: &Padded, epi: Epilogue, pool: &MapPool) -> Padded {
    let (h, w) = c.out_size(x);
    c.forward(x, pool.take(h, w, c.cout), epi)
}

/// The interior of a map, channels-last without the border.
fn to_host_map(p: &Padded) -> HostMap {
    let mut data = Vec::with_capacity(p.h * p.w * p.c);
    for y in 0..p.h {
        let at = p.at(y, 0);
        data.extend_from_slice(&p.data[at..at + p.w * p.c]);
    }
    HostMap { data, shape: [p.c, p.h, p.w] }
}

impl HostFasterRcnn {
    /// `algo`: how the stride-1 3x3 convs run ([`ConvAlgorithm::Auto`] unless comparing).
    pub fn new(f: &Folded, algo: ConvAlgorithm) -> Result<Self, Error> {
        let stages = f
            .stages
            .iter()
            .map(|s| s.iter().map(|b| HostBottleneck::new(b, algo)).collect::<Result<Vec<_>, _>>())
            .collect::<Result<Vec<_>, _>>()?;
        let convs = |v: &[FoldedLayer<Conv2d>]| v.iter().map(|c| host_conv(c, algo)).collect::<Result<Vec<_>, _>>();
        Ok(HostFasterRcnn {
            pools: Default::default(),
            stem: host_conv(&f.stem, algo)?,
            stages,
            lateral: convs(&f.lateral)?,
            fpn: convs(&f.fpn)?,
            rpn_conv: host_conv(&f.rpn_conv, algo)?,
            rpn_cls: host_conv(&f.rpn_cls, algo)?,
            rpn_reg: host_conv(&f.rpn_reg, algo)?,
            fcs: f.fcs.iter().map(host_linear).collect(),
            fc_cls: host_linear(&f.fc_cls),
            fc_reg: host_linear(&f.fc_reg),
        })
    }

    /// C2..C5 (kept only with `keep_backbone`), P2..P6 and the RPN's outputs, channels-first.
    #[allow(clippy::type_complexity)]
    pub fn stage_one(&self, input: &[f32], (ph, pw): (usize, usize), keep_backbone: bool) -> (Vec<HostMap>, Vec<HostMap>, Vec<(HostMap, HostMap)>) {
        let own_pool = self.pools.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_else(|| MapPool::new(POOL_MAPS));
        let pool = &own_pool;
        let x = Padded::from_chw(input, 3, ph, pw);
        let stem = conv_on(&self.stem, &x, Epilogue::Relu, pool);
        drop(x);
        let mut x = max_pool_3x3_s2(&stem);
        pool.put(stem);
        let mut cs: Vec<Padded> = Vec::with_capacity(4);
        for stage in &self.stages {
            for b in stage {
                let y = b.forward(&x, pool);
                pool.put(std::mem::replace(&mut x, y));
            }
            let mut c = pool.take(x.h, x.w, x.c);
            c.data.copy_from_slice(&x.data);
            cs.push(c);
        }
        pool.put(x);
        let mut lat: Vec<Padded> = self.lateral.iter().zip(&cs).map(|(l, c)| conv_on(l, c, Epilogue::Linear, pool)).collect();
        let backbone = if keep_backbone { cs.iter().map(to_host_map).collect() } else { Vec::new() };
        cs.into_iter().for_each(|c| pool.put(c));
        for i in (1..lat.len()).rev() {
            let (lo, hi) = lat.split_at_mut(i);
            add_upsampled(&mut lo[i - 1], &hi[0]);
        }
        let mut ps: Vec<Padded> = self.fpn.iter().zip(&lat).map(|(f, l)| conv_on(f, l, Epilogue::Linear, pool)).collect();
        lat.into_iter().for_each(|l| pool.put(l));
        let p6 = subsample2(ps.last().expect("four FPN levels"));
        ps.push(p6);
        let rpn = ps
            .iter()
            .map(|p| {
                let h = conv_on(&self.rpn_conv, p, Epilogue::Relu, pool);
                let out = (
                    to_host_map(&conv_on(&self.rpn_cls, &h, Epilogue::Linear, pool)),
                    to_host_map(&conv_on(&self.rpn_reg, &h, Epilogue::Linear, pool)),
                );
                pool.put(h);
                out
            })
            .collect();
        let neck = ps.iter().map(to_host_map).collect();
        ps.into_iter().for_each(|p| pool.put(p));
        self.pools.lock().unwrap_or_else(|e| e.into_inner()).push(own_pool);
        (backbone, neck, rpn)
    }

    /// The RoI head on pooled features [n, C * 7 * 7]: (logits, deltas).
    pub fn roi_head(&self, feats: &[f32], n: usize) -> (Vec<f32>, Vec<f32>) {
        let mut x = std::borrow::Cow::Borrowed(feats);
        for (w, b, k) in &self.fcs {
            x = std::borrow::Cow::Owned(linear(&x, n, *k, w, b, true));
        }
        let (w, b, k) = &self.fc_cls;
        let cls = linear(&x, n, *k, w, b, false);
        let (w, b, k) = &self.fc_reg;
        let reg = linear(&x, n, *k, w, b, false);
        (cls, reg)
    }
}
