//! PointPillars on the CPU engine ([`crate::cpu_engine`]): the folded network ([`Folded`]) on
//! the host. The PFN's per-pillar products and max, the backbone's 3x3 convs (ReLU), the neck's
//! deconvolutions (kernel = stride) into one channels-last map, and the head's 1x1 convs.

use super::inference::Folded;
use crate::fold::FoldedLayer;
use super::postprocess::HeadMaps;
use super::voxel::Voxels;
use crate::cpu_engine::{matmul, Epilogue, HostConv, HostUp, MapPool, View};
pub use crate::cpu_engine::Padded;
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use gemm::Parallelism;
use rayon::prelude::*;
use std::sync::Mutex;

/// The backbone's conv: a 3x3, padding 1, stride 1 or 2 (what the engine runs for SECOND).
fn backbone_conv(f: &FoldedLayer<Conv2d>) -> Result<HostConv, String> {
    let [cout, cin, kh, kw] = f.shape;
    let m = &f.module;
    let supported = kh == 3
        && kw == 3
        && m.stride[0] == m.stride[1]
        && m.dilation == [1, 1]
        && m.groups == 1
        && matches!(m.padding, PaddingConfig2d::Explicit(1, 1, 1, 1));
    if !supported {
        return Err(format!("conv [{cout}, {cin}, {kh}, {kw}] stride {:?}: only 3x3, padding 1, stride 1 or 2", m.stride));
    }
    HostConv::from_weights(&f.weight, f.shape, &f.bias, m.stride[0])
}

/// Every intermediate of one host forward (parity checks): maps with their zero border
/// (`Padded::to_chw` gives channels-first), the neck channels-last.
#[derive(Debug, Clone)]
pub struct HostIntermediates {
    /// [V, C]
    pub pfn_out: Vec<f32>,
    pub canvas: Padded,
    pub backbone_out: Vec<Padded>,
    /// [hn * wn, C] channels-last
    pub neck_out: Vec<f32>,
    pub neck_hw: [usize; 2],
    pub head: HeadMaps,
}

/// The largest buffers, kept between frames: fresh pages (or calloc's memset) of these cost
/// about as much as a conv layer's arithmetic on this kind of machine.
#[derive(Debug)]
struct Scratch {
    /// Zero everywhere between frames (the pillars written are cleared after use).
    canvas: Vec<f32>,
    /// Fully overwritten by every frame.
    neck: Vec<f32>,
    /// The neck's products before the pixel shuffle (overwritten).
    up: Vec<f32>,
    /// Backbone maps of earlier frames (zero borders, stale interiors), reused by dims.
    maps: MapPool,
}

/// Backbone maps kept between frames (one frame leaves about six).
const MAPS_KEPT: usize = 8;

impl Default for Scratch {
    fn default() -> Self {
        Scratch { canvas: Vec::new(), neck: Vec::new(), up: Vec::new(), maps: MapPool::new(MAPS_KEPT) }
    }
}

/// The CPU engine's network.
#[derive(Debug)]
pub struct HostNet {
    scratch: Mutex<Scratch>,
    /// (weight [Cin, Cout], bias, Cin, Cout) per PFN layer.
    pfn: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    blocks: Vec<Vec<HostConv>>,
    ups: Vec<HostUp>,
    head_w: Vec<f32>,
    head_b: Vec<f32>,
    head_rows: [usize; 3],
}

impl HostNet {
    /// The engine for this network, or why its layout is not one the engine runs.
    pub fn new(f: &Folded) -> Result<Self, String> {
        for (i, pair) in f.pfn.windows(2).enumerate() {
            if pair[1].cin != 2 * pair[0].cout {
                return Err(format!("pfn layer {}: {} inputs, the layer before gives 2 x {}", i + 1, pair[1].cin, pair[0].cout));
            }
        }
        let pfn = f.pfn.iter().map(|l| (l.weight.clone(), l.bias.clone(), l.cin, l.cout)).collect();
        let blocks = f.blocks.iter().map(|b| b.iter().map(backbone_conv).collect::<Result<Vec<_>, _>>()).collect::<Result<_, _>>()?;
        let ups = f.ups.iter().map(HostUp::new).collect::<Result<_, _>>()?;
        Ok(HostNet { scratch: Mutex::default(), pfn, blocks, ups, head_w: f.head.weight.clone(), head_b: f.head.bias.clone(), head_rows: f.head.rows })
    }

    /// PFN: decorated points [V, M, Cin] -> pillar features [V, C]. Tasks of a few pillars
    /// multiply their points and take ReLU and the max while the products are in cache.
    fn pfn(&self, feats: &[f32], v: usize, m: usize) -> Vec<f32> {
        const PILLARS_PER_TASK: usize = 32;
        assert_eq!(feats.len(), v * m * self.pfn[0].2, "host engine: PFN input size");
        let n = self.pfn.len();
        let mut x = std::borrow::Cow::Borrowed(feats);
        for (i, (w, b, cin, cout)) in self.pfn.iter().enumerate() {
            let (cin, cout, last) = (*cin, *cout, i + 1 == n);
            // per pillar: its max (last layer), else each point's features then the max (mmdet3d)
            let width = if last { cout } else { m * 2 * cout };
            let mut next = vec![0.0; v * width];
            next.par_chunks_mut(PILLARS_PER_TASK * width).zip(x.par_chunks(PILLARS_PER_TASK * m * cin)).for_each(|(dst, src)| {
                let np = src.len() / (m * cin);
                let mut p = vec![0.0; np * m * cout];
                matmul((np * m, cout, cin), &mut p, View::rows(0, cout), false, src, View::rows(0, cin), w, View::rows(0, cout), Parallelism::None);
                for (pi, pts) in p.chunks_exact_mut(m * cout).enumerate() {
                    let mut mx = vec![f32::NEG_INFINITY; cout];
                    for pt in pts.chunks_exact_mut(cout) {
                        for ((a, &bb), mx) in pt.iter_mut().zip(b).zip(mx.iter_mut()) {
                            *a = (*a + bb).max(0.0);
                            *mx = mx.max(*a);
                        }
                    }
                    let d = &mut dst[pi * width..(pi + 1) * width];
                    if last {
                        d.copy_from_slice(&mx);
                    } else {
                        for (j, pt) in pts.chunks_exact(cout).enumerate() {
                            d[j * 2 * cout..j * 2 * cout + cout].copy_from_slice(pt);
                            d[j * 2 * cout + cout..(j + 1) * 2 * cout].copy_from_slice(&mx);
                        }
                    }
                }
            });
            x = std::borrow::Cow::Owned(next);
        }
        x.into_owned()
    }

    /// The whole forward, keeping every stage. `feats` are the decorated points [V, M, Cin].
    pub fn forward_all(&self, vox: &Voxels, feats: &[f32], nx: usize, ny: usize) -> HostIntermediates {
        let mut all = None;
        self.forward_impl(vox, feats, nx, ny, Some(&mut all));
        all.expect("intermediates")
    }

    /// The head's maps only.
    pub fn forward(&self, vox: &Voxels, feats: &[f32], nx: usize, ny: usize) -> HeadMaps {
        self.forward_impl(vox, feats, nx, ny, None)
    }

    fn forward_impl(
        &self,
        vox: &Voxels,
        feats: &[f32],
        nx: usize,
        ny: usize,
        keep: Option<&mut Option<HostIntermediates>>,
    ) -> HeadMaps {
        let v = vox.len();
        let c = self.pfn.last().map_or(0, |l| l.3);
        let pfn_out = if v == 0 { Vec::new() } else { self.pfn(feats, v, vox.max_points) };
        // taken out under a short lock: rayon may start another frame on this thread while it
        // waits for its own tasks, and a call that finds the buffers out just allocates. A
        // panic loses them (the next call allocates fresh, zeroed ones).
        let mut scratch = std::mem::take(&mut *self.scratch.lock().unwrap_or_else(|e| e.into_inner()));
        let mut canvas = Padded { data: std::mem::take(&mut scratch.canvas), h: ny, w: nx, c };
        if canvas.data.len() != ((ny + 2) * (nx + 2) + 2) * c {
            canvas = Padded::zeros(ny, nx, c);
        }
        for (i, &[_, y, x]) in vox.coors.iter().enumerate() {
            let at = canvas.at(y as usize, x as usize);
            canvas.data[at..at + c].copy_from_slice(&pfn_out[i * c..(i + 1) * c]);
        }
        let mut backbone_out: Vec<Padded> = Vec::new();
        for b in &self.blocks {
            let input = backbone_out.last().unwrap_or(&canvas);
            let (h, w) = b[0].out_size(input);
            let mut x = b[0].forward(input, scratch.maps.take(h, w, b[0].cout), Epilogue::Relu);
            for conv in &b[1..] {
                let (h, w) = conv.out_size(&x);
                let y = conv.forward(&x, scratch.maps.take(h, w, conv.cout), Epilogue::Relu);
                scratch.maps.put(std::mem::replace(&mut x, y));
            }
            backbone_out.push(x);
        }
        let kept_canvas = keep.is_some().then(|| canvas.clone());
        for &[_, y, x] in &vox.coors {
            let at = canvas.at(y as usize, x as usize);
            canvas.data[at..at + c].fill(0.0);
        }
        scratch.canvas = canvas.data;

        let (hn, wn) = (backbone_out[0].h * self.ups[0].s, backbone_out[0].w * self.ups[0].s);
        let ctot: usize = self.ups.iter().map(|u| u.cout).sum();
        let mut neck = std::mem::take(&mut scratch.neck);
        neck.resize(hn * wn * ctot, 0.0);
        let mut off = 0;
        for (u, x) in self.ups.iter().zip(&backbone_out) {
            assert_eq!((x.h * u.s, x.w * u.s), (hn, wn), "host engine: neck chunks of different sizes");
            u.forward(x, &mut neck, wn, ctot, off, &mut scratch.up);
            off += u.cout;
        }
        let head = self.head(&neck, hn, wn, ctot);
        match keep {
            Some(k) => {
                *k = Some(HostIntermediates {
                    pfn_out,
                    canvas: kept_canvas.expect("canvas"),
                    backbone_out,
                    neck_out: neck.clone(),
                    neck_hw: [hn, wn],
                    head: head.clone(),
                })
            }
            None => backbone_out.into_iter().for_each(|m| scratch.maps.put(m)),
        }
        scratch.neck = neck;
        *self.scratch.lock().unwrap_or_else(|e| e.into_inner()) = scratch;
        head
    }

    /// The head's maps [rows, hn * wn] from the channels-last neck map.
    fn head(&self, neck: &[f32], hn: usize, wn: usize, ctot: usize) -> HeadMaps {
        let hw = hn * wn;
        let rows: usize = self.head_rows.iter().sum();
        let mut out = vec![0.0; rows * hw];
        // out [rows, hw] = W [rows, C] * neck^T [C, hw]
        let rhs = View { off: 0, rs: 1, cs: ctot };
        matmul((rows, hw, ctot), &mut out, View::rows(0, hw), false, &self.head_w, View::rows(0, ctot), neck, rhs, Parallelism::Rayon(0));
        out.par_chunks_mut(hw).zip(&self.head_b).for_each(|(r, &b)| r.iter_mut().for_each(|v| *v += b));
        let [a, b, _] = self.head_rows;
        let dir = out.split_off((a + b) * hw);
        let reg = out.split_off(a * hw);
        HeadMaps { cls_score: out, bbox_pred: reg, dir_cls_pred: dir, h: hn, w: wn }
    }
}

