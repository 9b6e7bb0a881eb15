//! PointPillars on the CPU engine ([`crate::cpu_engine`]): the folded network ([`Folded`]) on
//! the host. The PFN's per-pillar products and max, the backbone's 3x3 convs (ReLU), the neck's
//! deconvolutions (kernel = stride) into one channels-last map, and the head's 1x1 convs.

use super::inference::Folded;
use crate::fold::FoldedLayer;
use super::postprocess::HeadMaps;
use super::voxel::Voxels;
use crate::cpu_engine::sparse::{empty_maps, Activity};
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
    /// The sparse path's output map of each backbone conv from the last frame, with the pixels
    /// it wrote: the rest still holds the empty canvas's values, which the next frame then need
    /// not copy again.
    resident: Vec<Option<(Padded, Activity)>>,
    /// The grid (ny, nx) the resident maps belong to (their empty canvas's).
    resident_grid: (usize, usize),
}

/// Backbone maps kept between frames (one frame leaves about six).
const MAPS_KEPT: usize = 8;

impl Default for Scratch {
    fn default() -> Self {
        Scratch { canvas: Vec::new(), neck: Vec::new(), up: Vec::new(), maps: MapPool::new(MAPS_KEPT), resident: Vec::new(), resident_grid: (0, 0) }
    }
}

impl Scratch {
    /// Conv `k`'s output map after use: kept for conv `k`'s next sparse forward when that path
    /// wrote it (with what it wrote), else back to the pool.
    fn keep_map(&mut self, k: usize, m: Padded, written: &mut [Option<Activity>]) {
        match written[k].take() {
            Some(w) => self.resident[k] = Some((m, w)),
            None => self.maps.put(m),
        }
    }
}

thread_local! {
    /// One neck row's channels and a chunk's products, per thread (sparse neck and head).
    static ROW_BLOCKS: std::cell::Cell<(Vec<f32>, Vec<f32>)> = const { std::cell::Cell::new((Vec::new(), Vec::new())) };
}

/// One backbone conv of a profiled forward ([`HostNet::forward_profiled`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConvProfile {
    pub ms: f64,
    /// Its multiply-adds on the whole map (what the dense path does).
    pub dense_macs: u64,
    /// The fraction of its output pixels its pillars reach (the sparse path's activity; 1 on the
    /// dense path).
    pub active: f64,
    /// The fraction of its output the sparse path computed (whole Winograd tiles where one
    /// pixel is active; 1 on the dense path).
    pub computed: f64,
}

/// Where one forward's time went.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profile {
    pub pfn_ms: f64,
    pub convs: Vec<ConvProfile>,
    /// The neck's time; on the sparse path the neck and the head run fused, by rows, and this
    /// is both (`head_ms` 0).
    pub neck_ms: f64,
    pub head_ms: f64,
    pub neck_macs: u64,
    pub head_macs: u64,
    /// The fraction of head pixels computed (1 on the dense path).
    pub head_active: f64,
}

/// The network's maps on an empty canvas: what the sparse path copies where no pillar reaches.
#[derive(Debug)]
struct EmptyCanvas {
    /// Every backbone conv's output, in order.
    backbone: Vec<Padded>,
    /// The head's output, [rows, hn * wn] (cls, reg, dir stacked).
    head: Vec<f32>,
}

/// The CPU engine's network.
#[derive(Debug)]
pub struct HostNet {
    /// Skip the empty canvas ([`crate::cpu_engine::sparse`]); `false`: every conv on the whole map.
    sparse: bool,
    /// The network on an empty canvas of the last grid seen, (ny, nx) (made at the first sparse
    /// forward on that grid: one dense forward; about 135 MB for KITTI's grid).
    empty: Mutex<Option<((usize, usize), std::sync::Arc<EmptyCanvas>)>>,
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
        Ok(HostNet { sparse: true, empty: Mutex::default(), scratch: Mutex::default(), pfn, blocks, ups, head_w: f.head.weight.clone(), head_b: f.head.bias.clone(), head_rows: f.head.rows })
    }

    /// The sparse path on or off (off: every conv on the whole map, for comparisons).
    pub fn set_sparse(&mut self, sparse: bool) {
        self.sparse = sparse;
    }

    /// The network on an empty canvas of ny x nx cells (see [`HostNet::empty`]).
    fn empty_canvas(&self, ny: usize, nx: usize, c: usize) -> std::sync::Arc<EmptyCanvas> {
        let mut e = self.empty.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((dims, maps)) = &*e {
            if *dims == (ny, nx) {
                return maps.clone();
            }
        }
        let backbone = empty_maps(self.blocks.iter().flatten(), (ny, nx, c));
        let mut outs = Vec::new();
        let mut k = 0;
        for b in &self.blocks {
            k += b.len();
            outs.push(&backbone[k - 1]);
        }
        let (neck, [hn, wn], ctot) = self.neck_dense(&outs, Vec::new(), &mut Vec::new());
        let h = self.head(&neck, hn, wn, ctot);
        let head = [h.cls_score, h.bbox_pred, h.dir_cls_pred].concat();
        let maps = std::sync::Arc::new(EmptyCanvas { backbone, head });
        *e = Some(((ny, nx), maps.clone()));
        maps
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
        self.forward_impl(vox, feats, nx, ny, Some(&mut all), None);
        all.expect("intermediates")
    }

    /// The head's maps only.
    pub fn forward(&self, vox: &Voxels, feats: &[f32], nx: usize, ny: usize) -> HeadMaps {
        self.forward_impl(vox, feats, nx, ny, None, None)
    }

    /// The head's maps and where the time went (benchmarks).
    pub fn forward_profiled(&self, vox: &Voxels, feats: &[f32], nx: usize, ny: usize) -> (HeadMaps, Profile) {
        let mut p = Profile::default();
        let maps = self.forward_impl(vox, feats, nx, ny, None, Some(&mut p));
        (maps, p)
    }

    fn forward_impl(
        &self,
        vox: &Voxels,
        feats: &[f32],
        nx: usize,
        ny: usize,
        keep: Option<&mut Option<HostIntermediates>>,
        mut profile: Option<&mut Profile>,
    ) -> HeadMaps {
        let v = vox.len();
        let c = self.pfn.last().map_or(0, |l| l.3);
        let t = std::time::Instant::now();
        let pfn_out = if v == 0 { Vec::new() } else { self.pfn(feats, v, vox.max_points) };
        let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;
        if let Some(p) = profile.as_deref_mut() {
            p.pfn_ms = ms(t);
        }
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
        // the canvas is the empty one but at the pillars: the sparse path starts from that
        let empty = self.sparse.then(|| self.empty_canvas(ny, nx, c));
        let mut act = empty.is_some().then(|| Activity::from_cells(ny, nx, vox.coors.iter().map(|&[_, y, x]| (y as usize, x as usize))));
        let mut block_act: Option<Vec<Activity>> = empty.is_some().then(Vec::new);
        let n_convs = self.blocks.iter().map(Vec::len).sum();
        if scratch.resident_grid != (ny, nx) {
            scratch.resident.clear();
            scratch.resident_grid = (ny, nx);
        }
        scratch.resident.resize_with(n_convs, || None);
        // per conv, the pixels the sparse path wrote into its output map
        let mut written: Vec<Option<Activity>> = vec![None; n_convs];
        for (b, first) in self.blocks.iter().zip(self.blocks.iter().scan(0, |n, b| { *n += b.len(); Some(*n - b.len()) })) {
            let mut x: Option<Padded> = None;
            for (i, conv) in b.iter().enumerate() {
                let input = x.as_ref().or(backbone_out.last()).unwrap_or(&canvas);
                let (h, w) = conv.out_size(input);
                let t = std::time::Instant::now();
                let y = match (act.take(), &empty) {
                    (Some(a), Some(e)) => {
                        let (out, wrote) = match scratch.resident[first + i].take() {
                            Some((m, wrote)) if (m.h, m.w, m.c) == (h, w, conv.cout) => (m, Some(wrote)),
                            _ => (scratch.maps.take(h, w, conv.cout), None),
                        };
                        let (y, next, wrote) = conv.forward_sparse(input, &a, &e.backbone[first + i], out, wrote.as_ref());
                        written[first + i] = Some(wrote);
                        act = Some(next);
                        y
                    }
                    _ => conv.forward(input, scratch.maps.take(h, w, conv.cout), Epilogue::Relu),
                };
                if let Some(p) = profile.as_deref_mut() {
                    let (active, computed) = act.as_ref().map_or((1.0, 1.0), |a| (a.fraction(), conv.sparse_work(input, a)));
                    p.convs.push(ConvProfile { ms: ms(t), dense_macs: conv.macs(input), active, computed });
                }
                if let Some(old) = x.replace(y) {
                    scratch.keep_map(first + i - 1, old, &mut written);
                }
            }
            backbone_out.push(x.expect("a block has at least one conv"));
            if let (Some(v), Some(a)) = (block_act.as_mut(), act.as_ref()) {
                v.push(a.clone());
            }
        }
        let kept_canvas = keep.is_some().then(|| canvas.clone());
        for &[_, y, x] in &vox.coors {
            let at = canvas.at(y as usize, x as usize);
            canvas.data[at..at + c].fill(0.0);
        }
        scratch.canvas = canvas.data;

        let t = std::time::Instant::now();
        let neck_buf = std::mem::take(&mut scratch.neck);
        // the sparse path never builds the neck map: the intermediates (parity checks) are the
        // dense ones
        let (neck, head, head_active, neck_ms) = match (&empty, &block_act, keep.is_none()) {
            (Some(e), Some(acts), true) => {
                let (head, frac) = self.neck_head_sparse(&backbone_out, acts, e);
                (neck_buf, head, frac, ms(t))
            }
            _ => {
                let outs: Vec<&Padded> = backbone_out.iter().collect();
                let (neck, [hn, wn], ctot) = self.neck_dense(&outs, neck_buf, &mut scratch.up);
                let neck_ms = ms(t);
                let head = self.head(&neck, hn, wn, ctot);
                (neck, head, 1.0, neck_ms)
            }
        };
        let (hn, wn, ctot) = (head.h, head.w, self.ups.iter().map(|u| u.cout).sum::<usize>());
        if let Some(p) = profile {
            p.neck_ms = neck_ms;
            p.head_ms = ms(t) - neck_ms;
            p.neck_macs = self.ups.iter().zip(&backbone_out).map(|(u, x)| u.macs(x)).sum();
            p.head_macs = (hn * wn * ctot * self.head_rows.iter().sum::<usize>()) as u64;
            p.head_active = head_active;
        }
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
            None => {
                let last = self.blocks.iter().scan(0, |n, b| { *n += b.len(); Some(*n - 1) });
                backbone_out.into_iter().zip(last).for_each(|(m, k)| scratch.keep_map(k, m, &mut written));
            }
        }
        scratch.neck = neck;
        *self.scratch.lock().unwrap_or_else(|e| e.into_inner()) = scratch;
        head
    }

    /// The neck's chunks side by side, channels-last [hn, wn, ctot], on the whole maps (`neck`
    /// and `up`: buffers to reuse). Returns the map, (hn, wn) and ctot.
    fn neck_dense(&self, outs: &[&Padded], mut neck: Vec<f32>, up: &mut Vec<f32>) -> (Vec<f32>, [usize; 2], usize) {
        let (hn, wn) = (outs[0].h * self.ups[0].s, outs[0].w * self.ups[0].s);
        let ctot: usize = self.ups.iter().map(|u| u.cout).sum();
        neck.resize(hn * wn * ctot, 0.0);
        let mut off = 0;
        for (u, x) in self.ups.iter().zip(outs) {
            assert_eq!((x.h * u.s, x.w * u.s), (hn, wn), "host engine: neck chunks of different sizes");
            u.forward(x, &mut neck, wn, ctot, off, up);
            off += u.cout;
        }
        (neck, [hn, wn], ctot)
    }

    /// The neck and the head where the pillars reach, fused by rows: a head pixel where one of
    /// the chunks' input pixels is active (`acts`: each block output's activity). Per neck row,
    /// its span from the first to the last such pixel: the neck's chunks on it (the backbone's
    /// maps are whole, computed or copied, so any neck pixel is right), then the head on it,
    /// while the row is in cache (the 384-channel neck map is never written); the head copied
    /// from the empty canvas elsewhere (also inside the spans). Returns the head and the
    /// fraction of its pixels the pillars reach.
    fn neck_head_sparse(&self, outs: &[Padded], acts: &[Activity], e: &EmptyCanvas) -> (HeadMaps, f64) {
        let (hn, wn) = (outs[0].h * self.ups[0].s, outs[0].w * self.ups[0].s);
        let ctot: usize = self.ups.iter().map(|u| u.cout).sum();
        let nrows: usize = self.head_rows.iter().sum();
        let hw = hn * wn;
        assert_eq!(e.head.len(), nrows * hw, "host engine: the empty canvas's head");
        let mut on = vec![false; hw];
        for (u, a) in self.ups.iter().zip(acts) {
            assert_eq!((a.h * u.s, a.w * u.s), (hn, wn), "host engine: neck chunks of different sizes");
            on.par_chunks_mut(wn).enumerate().for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate() {
                    *v |= a.px[(y / u.s) * a.w + x / u.s];
                }
            });
        }
        let spans: Vec<(usize, usize, usize)> =
            on.chunks(wn).enumerate().filter_map(|(y, r)| Some((y, r.iter().position(|&v| v)?, r.iter().rposition(|&v| v)?))).collect();
        // per span: the head's values [rows, len] (bias added)
        let parts: Vec<Vec<f32>> = spans
            .par_iter()
            .map(|&(y, a, b)| {
                let len = b + 1 - a;
                let (mut seg, mut tmp) = ROW_BLOCKS.take();
                seg.resize(len * ctot, 0.0);
                let mut off = 0;
                for (u, x) in self.ups.iter().zip(outs) {
                    u.forward_row(x, y, (a, b), &mut seg, (ctot, off), &mut tmp);
                    off += u.cout;
                }
                // part [rows, len] = W [rows, C] * seg^T [C, len]
                let mut part = vec![0.0f32; nrows * len];
                let rhs = View { off: 0, rs: 1, cs: ctot };
                matmul((nrows, len, ctot), &mut part, View::rows(0, len), false, &self.head_w, View::rows(0, ctot), &seg, rhs, Parallelism::None);
                part.chunks_mut(len).zip(&self.head_b).for_each(|(r, &bias)| r.iter_mut().for_each(|v| *v += bias));
                ROW_BLOCKS.set((seg, tmp));
                part
            })
            .collect();
        // the span's pixels the pillars do not reach keep the empty canvas's values exactly
        // (computed, they would differ by rounding and reorder its runs of equal scores)
        let mut out = e.head.clone();
        out.par_chunks_mut(hw).enumerate().for_each(|(r, dst)| {
            for (&(y, a, b), part) in spans.iter().zip(&parts) {
                let len = b + 1 - a;
                let p0 = y * wn + a;
                for (k, &v) in part[r * len..(r + 1) * len].iter().enumerate() {
                    if on[p0 + k] {
                        dst[p0 + k] = v;
                    }
                }
            }
        });
        let [a, b, _] = self.head_rows;
        let dir = out.split_off((a + b) * hw);
        let reg = out.split_off(a * hw);
        let frac = on.iter().filter(|&&v| v).count() as f64 / hw.max(1) as f64;
        (HeadMaps { cls_score: out, bbox_pred: reg, dir_cls_pred: dir, h: hn, w: wn }, frac)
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

