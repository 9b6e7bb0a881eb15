//! The CPU engine: the folded network ([`Folded`]) on the host, activations channels-last
//! with a one-pixel zero border, each layer a few calls of the `gemm` crate (the matrix
//! multiply flex itself uses).
//!
//! Why not flex's convolution: it converts each input to channels-last and builds im2col tiles
//! on one thread, then writes back channels-first; at PointPillars' sizes (64-256 channels, maps
//! up to 496 x 432) that runs at 45-150 GFLOP/s on two AVX-512 cores, where the same
//! multiply-adds as plain products reach about 300.
//!
//! With the zero border a stride-1 3x3 conv needs no im2col: output pixel o = y * wp + x
//! (wp = padded width) reads, for kernel row dy, the 3 * C consecutive values that start at
//! input pixel o + dy * wp. So the left operand of each of the three products is a view of the
//! input itself with row stride C (rows overlap), and the result lands directly in the next
//! map's interior. The two junk outputs of each row (x = w, w + 1) fall on the next map's
//! border and are zeroed with the bias + ReLU pass. (Stride 2 copies small im2col blocks.)

use super::inference::{Folded, FoldedLayer};
use super::postprocess::HeadMaps;
use super::voxel::Voxels;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use gemm::Parallelism;
use rayon::prelude::*;
use std::sync::Mutex;

/// A channels-last map with a zero border: pixel (y, x) of the h x w map starts at
/// ((y + 1) * (w + 2) + x + 1) * c. Two spare pixels at the end keep the last overlapping view
/// of a stride-1 3x3 conv inside the buffer.
#[derive(Debug, Clone)]
pub struct Padded {
    pub data: Vec<f32>,
    pub h: usize,
    pub w: usize,
    pub c: usize,
}

impl Padded {
    fn zeros(h: usize, w: usize, c: usize) -> Self {
        Padded { data: vec![0.0; ((h + 2) * (w + 2) + 2) * c], h, w, c }
    }

    fn wp(&self) -> usize {
        self.w + 2
    }

    fn at(&self, y: usize, x: usize) -> usize {
        ((y + 1) * self.wp() + x + 1) * self.c
    }

    /// The interior as channels-first [c, h, w] (parity checks).
    pub fn to_chw(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.c * self.h * self.w];
        for y in 0..self.h {
            for x in 0..self.w {
                let p = self.at(y, x);
                for ch in 0..self.c {
                    out[(ch * self.h + y) * self.w + x] = self.data[p + ch];
                }
            }
        }
        out
    }
}

/// A strided matrix view into a slice: element (r, c) at `off + r * rs + c * cs`.
#[derive(Clone, Copy)]
struct View {
    off: usize,
    rs: usize,
    cs: usize,
}

impl View {
    fn rows(off: usize, rs: usize) -> Self {
        View { off, rs, cs: 1 }
    }

    /// Index of the last element of an r x c view; panics if it is outside `len`.
    fn check(&self, r: usize, c: usize, len: usize, what: &str) {
        let last = self.off + (r - 1) * self.rs + (c - 1) * self.cs;
        assert!(last < len, "host engine: {what} view out of bounds ({last} >= {len})");
    }
}

/// dst (m x n) = [dst +] lhs (m x k) * rhs (k x n), every view checked against its slice.
#[allow(clippy::too_many_arguments)]
fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    d: View,
    accumulate: bool,
    lhs: &[f32],
    l: View,
    rhs: &[f32],
    r: View,
    par: Parallelism,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    // output rows must not overlap: the product writes them from several threads
    assert!(d.cs == 1 && d.rs >= n, "host engine: overlapping output view");
    d.check(m, n, dst.len(), "output");
    l.check(m, k, lhs.len(), "left");
    r.check(k, n, rhs.len(), "right");
    // SAFETY: every element the call reads or writes lies inside its slice (checked above);
    // dst is borrowed mutably, so it cannot alias lhs or rhs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(d.off),
            d.cs as isize,
            d.rs as isize,
            accumulate,
            lhs.as_ptr().add(l.off),
            l.cs as isize,
            l.rs as isize,
            rhs.as_ptr().add(r.off),
            r.cs as isize,
            r.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// Output pixels per parallel task of a stride-1 conv (stride 2: twice as many).
const TASK_ROWS: usize = 1024;

/// A folded 3x3 conv (padding 1, stride 1 or 2) with its weights as the right operand:
/// rows (dy, dx, ci), columns co.
#[derive(Debug)]
struct HostConv {
    w: Vec<f32>,
    b: Vec<f32>,
    cin: usize,
    cout: usize,
    stride: usize,
}

impl HostConv {
    fn new(f: &FoldedLayer<Conv2d>) -> Result<Self, String> {
        let [cout, cin, kh, kw] = f.shape;
        let m = &f.module;
        let stride = m.stride[0];
        let supported = kh == 3
            && kw == 3
            && m.stride[0] == m.stride[1]
            && (stride == 1 || stride == 2)
            && m.dilation == [1, 1]
            && m.groups == 1
            && matches!(m.padding, PaddingConfig2d::Explicit(1, 1, 1, 1));
        if !supported {
            return Err(format!("conv [{cout}, {cin}, {kh}, {kw}] stride {:?}: only 3x3, padding 1, stride 1 or 2", m.stride));
        }
        let mut w = vec![0.0; 9 * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for tap in 0..9 {
                    w[(tap * cin + ci) * cout + co] = f.weight[(co * cin + ci) * 9 + tap];
                }
            }
        }
        Ok(HostConv { w, b: f.bias.clone(), cin, cout, stride })
    }

    /// The output dims (h, w) for an input map.
    fn out_size(&self, x: &Padded) -> (usize, usize) {
        if self.stride == 1 { (x.h, x.w) } else { ((x.h - 1) / 2 + 1, (x.w - 1) / 2 + 1) }
    }

    /// `out` must have this conv's output dims and a zero border (its interior is overwritten).
    fn forward(&self, x: &Padded, mut out: Padded) -> Padded {
        assert_eq!((out.h, out.w, out.c), { let (h, w) = self.out_size(x); (h, w, self.cout) }, "host engine: conv output dims");
        assert_eq!(x.c, self.cin, "host engine: conv input channels");
        let (cin, cout, wp) = (self.cin, self.cout, x.wp());
        let k = 3 * cin;
        let rhs = |dy: usize| View::rows(dy * k * cout, cout);
        if self.stride == 1 {
            // output pixel o = y * wp + x starts at the out map's pixel (0, 0); tasks of
            // TASK_ROWS pixels run their three products and then bias + ReLU while in cache
            let (m, w, start) = (x.h * wp, x.w, out.at(0, 0));
            out.data[start..start + m * cout].par_chunks_mut(TASK_ROWS * cout).enumerate().for_each(|(t, dst)| {
                let (o0, rows) = (t * TASK_ROWS, dst.len() / cout);
                for dy in 0..3 {
                    let l = View::rows((dy * wp + o0) * cin, cin);
                    matmul((rows, cout, k), dst, View::rows(0, cout), dy > 0, &x.data, l, &self.w, rhs(dy), Parallelism::None);
                }
                for (i, px) in dst.chunks_exact_mut(cout).enumerate() {
                    if (o0 + i) % wp < w {
                        bias_relu_in_place(px, &self.b);
                    } else {
                        px.fill(0.0); // x = w, w + 1: the border
                    }
                }
            });
        } else {
            // stride 2: the rows of one output row are 2 * C apart but output rows are 2 * wp
            // pixels apart, so no single view spans the map; each task copies the 3 x 3C runs
            // of its output pixels into an im2col block (2 * TASK_ROWS pixels x 9C) and runs
            // one product.
            let (ho, wo) = (out.h, out.w);
            let row = out.wp() * cout;
            let rows_per_task = (2 * TASK_ROWS / wo).max(1);
            let kk = 3 * k;
            out.data[row..row * (ho + 1)].par_chunks_mut(row * rows_per_task).enumerate().for_each(|(t, dst)| {
                let n = dst.len() / row;
                let m = n * wo;
                // per-thread blocks, reused: every value is written before it is read
                let (mut col, mut res) = TASK_BLOCKS.take();
                col.resize(m * kk, 0.0);
                res.resize(m * cout, 0.0);
                for r in 0..n {
                    let yo = t * rows_per_task + r;
                    for xo in 0..wo {
                        let c = &mut col[(r * wo + xo) * kk..][..kk];
                        for dy in 0..3 {
                            let src = ((2 * yo + dy) * wp + 2 * xo) * cin;
                            c[dy * k..(dy + 1) * k].copy_from_slice(&x.data[src..src + k]);
                        }
                    }
                }
                matmul((m, cout, kk), &mut res, View::rows(0, cout), false, &col, View::rows(0, kk), &self.w, View::rows(0, cout), Parallelism::None);
                for r in 0..n {
                    for xo in 0..wo {
                        let d = &mut dst[r * row + (xo + 1) * cout..][..cout];
                        bias_relu(d, &res[(r * wo + xo) * cout..][..cout], &self.b);
                    }
                }
                TASK_BLOCKS.set((col, res));
            });
        }
        out
    }
}

thread_local! {
    /// The stride-2 conv's im2col block and product of one task, kept per thread.
    static TASK_BLOCKS: std::cell::Cell<(Vec<f32>, Vec<f32>)> = const { std::cell::Cell::new((Vec::new(), Vec::new())) };
}

/// dst = relu(src + b), one pixel's channels.
fn bias_relu(dst: &mut [f32], src: &[f32], b: &[f32]) {
    for ((d, &v), &b) in dst.iter_mut().zip(src).zip(b) {
        *d = (v + b).max(0.0);
    }
}

/// v = relu(v + b), one pixel's channels.
fn bias_relu_in_place(v: &mut [f32], b: &[f32]) {
    for (v, &b) in v.iter_mut().zip(b) {
        *v = (*v + b).max(0.0);
    }
}

/// A folded deconvolution with kernel == stride (see `FoldedLayer::pixel_shuffle_stride`):
/// right operand [Cin, (i, j, co)].
#[derive(Debug)]
struct HostUp {
    w: Vec<f32>,
    b: Vec<f32>,
    cin: usize,
    cout: usize,
    s: usize,
}

impl HostUp {
    fn new(f: &FoldedLayer<ConvTranspose2d>) -> Result<Self, String> {
        let [cin, cout, _, _] = f.shape;
        let s = f.pixel_shuffle_stride().ok_or("a deconvolution whose kernel is not its stride")?;
        let k2 = s * s;
        let mut w = vec![0.0; cin * k2 * cout];
        for ci in 0..cin {
            for co in 0..cout {
                for ij in 0..k2 {
                    w[ci * k2 * cout + ij * cout + co] = f.weight[(ci * cout + co) * k2 + ij];
                }
            }
        }
        Ok(HostUp { w, b: f.bias.clone(), cin, cout, s })
    }

    /// Write relu(deconv(x)) into channels [off, off + cout) of the neck map [hn, wn, ctot];
    /// `tmp` is scratch space (any contents: the product overwrites it).
    fn forward(&self, x: &Padded, neck: &mut [f32], wn: usize, ctot: usize, off: usize, tmp: &mut Vec<f32>) {
        assert_eq!(x.c, self.cin, "host engine: deconv input channels");
        let (s, cout, n, wp) = (self.s, self.cout, self.s * self.s * self.cout, x.wp());
        // every input pixel (and the border columns, ignored) times the weights, at once
        let m = x.h * wp;
        tmp.resize(m * n, 0.0);
        let l = View::rows(x.at(0, 0), self.cin);
        matmul((m, n, self.cin), tmp, View::rows(0, n), false, &x.data, l, &self.w, View::rows(0, n), Parallelism::Rayon(0));
        // one input row -> s output rows
        neck.par_chunks_mut(s * wn * ctot).enumerate().for_each(|(y, dst)| {
            for xx in 0..x.w {
                for i in 0..s {
                    for j in 0..s {
                        let src = &tmp[(y * wp + xx) * n + (i * s + j) * cout..][..cout];
                        let at = (i * wn + xx * s + j) * ctot + off;
                        bias_relu(&mut dst[at..at + cout], src, &self.b);
                    }
                }
            }
        });
    }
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
#[derive(Debug, Default)]
struct Scratch {
    /// Zero everywhere between frames (the pillars written are cleared after use).
    canvas: Vec<f32>,
    /// Fully overwritten by every frame.
    neck: Vec<f32>,
    /// The neck's products before the pixel shuffle (overwritten).
    up: Vec<f32>,
    /// Backbone maps of earlier frames (zero borders, stale interiors), reused by dims.
    maps: Vec<Padded>,
}

/// Backbone maps kept between frames (one frame leaves about six).
const MAPS_KEPT: usize = 8;

impl Scratch {
    /// A map with a zero border (the engine's convs keep their borders zero, so a returned map
    /// needs no clearing; its interior is overwritten by the conv that takes it).
    fn map(&mut self, h: usize, w: usize, c: usize) -> Padded {
        match self.maps.iter().position(|m| (m.h, m.w, m.c) == (h, w, c)) {
            Some(i) => self.maps.remove(i),
            None => Padded::zeros(h, w, c),
        }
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
        let blocks = f.blocks.iter().map(|b| b.iter().map(HostConv::new).collect::<Result<Vec<_>, _>>()).collect::<Result<_, _>>()?;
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
            let mut x = b[0].forward(input, scratch.map(h, w, b[0].cout));
            for conv in &b[1..] {
                let (h, w) = conv.out_size(&x);
                let y = conv.forward(&x, scratch.map(h, w, conv.cout));
                scratch.maps.push(std::mem::replace(&mut x, y));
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
            None => scratch.maps.extend(backbone_out),
        }
        scratch.neck = neck;
        let extra = scratch.maps.len().saturating_sub(MAPS_KEPT);
        scratch.maps.drain(..extra); // the oldest: maps of other sizes go first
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-1, 1).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// relu(conv3x3(x, pad 1, stride) + b) in f64, x and out channels-first.
    fn naive(x: &[f32], h: usize, w: usize, cin: usize, wt: &[f32], b: &[f32], cout: usize, stride: usize) -> (Vec<f64>, usize, usize) {
        let (ho, wo) = ((h - 1) / stride + 1, (w - 1) / stride + 1);
        let mut out = vec![0.0; cout * ho * wo];
        for co in 0..cout {
            for yo in 0..ho {
                for xo in 0..wo {
                    let mut acc = b[co] as f64;
                    for ci in 0..cin {
                        for dy in 0..3 {
                            for dx in 0..3 {
                                let (y, xx) = ((yo * stride + dy) as isize - 1, (xo * stride + dx) as isize - 1);
                                if y >= 0 && xx >= 0 && (y as usize) < h && (xx as usize) < w {
                                    acc += wt[((co * cin + ci) * 3 + dy) * 3 + dx] as f64
                                        * x[(ci * h + y as usize) * w + xx as usize] as f64;
                                }
                            }
                        }
                    }
                    out[(co * ho + yo) * wo + xo] = acc.max(0.0);
                }
            }
        }
        (out, ho, wo)
    }

    /// Host conv == the naive conv, on maps wide enough to split into several tasks, with odd
    /// sizes, and with the border of the output exactly zero.
    #[test]
    fn conv_matches_naive() {
        for (h, w, stride) in [(4, 601, 1), (9, 600, 2), (7, 5, 1), (5, 7, 2), (1, 1, 1), (1, 1, 2)] {
            let (cin, cout) = (3, 5);
            let x = values(cin * h * w, (h * w * stride) as u64);
            let wt = values(cout * cin * 9, 7);
            let b = values(cout, 9);
            let conv = Conv2d {
                padding: PaddingConfig2d::Explicit(1, 1, 1, 1),
                ..burn::nn::conv::Conv2dConfig::new([cin, cout], [3, 3])
                    .with_stride([stride, stride])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(&burn::tensor::Device::flex())
            };
            let f = FoldedLayer { weight: wt.clone(), shape: [cout, cin, 3, 3], bias: b.clone(), module: conv };
            let hc = HostConv::new(&f).unwrap();
            let mut input = Padded::zeros(h, w, cin);
            for ci in 0..cin {
                for y in 0..h {
                    for xx in 0..w {
                        let at = input.at(y, xx) + ci;
                        input.data[at] = x[(ci * h + y) * w + xx];
                    }
                }
            }
            let (oh, ow) = hc.out_size(&input);
            let out = hc.forward(&input, Padded::zeros(oh, ow, cout));
            // a reused map (stale interior, zero border) gives the same result
            let mut stale = Padded::zeros(oh, ow, cout);
            for y in 0..oh {
                let at = stale.at(y, 0);
                stale.data[at..at + ow * cout].fill(f32::NAN);
            }
            let again = hc.forward(&input, stale);
            assert!(again.data.iter().zip(&out.data).all(|(a, b)| a.to_bits() == b.to_bits()), "reused map differs");
            let (want, ho, wo) = naive(&x, h, w, cin, &wt, &b, cout, stride);
            assert_eq!((out.h, out.w, out.c), (ho, wo, cout));
            let got = out.to_chw();
            let worst = got.iter().zip(&want).map(|(&g, &r)| (g as f64 - r).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-5, "h {h} w {w} stride {stride}: max |diff| {worst}");
            // everything outside the interior is zero (the next conv's padding)
            let mut border = out.data.clone();
            for y in 0..ho {
                let at = out.at(y, 0);
                border[at..at + wo * cout].fill(0.0);
            }
            assert!(border.iter().all(|&v| v == 0.0), "h {h} w {w} stride {stride}: non-zero border");
        }
    }

    #[test]
    fn unsupported_conv_is_reported() {
        let conv = burn::nn::conv::Conv2dConfig::new([2, 2], [5, 5]).init(&burn::tensor::Device::flex());
        let f = FoldedLayer { weight: vec![0.0; 100], shape: [2, 2, 5, 5], bias: vec![0.0; 2], module: conv };
        let err = HostConv::new(&f).unwrap_err();
        assert!(err.contains("only 3x3"), "{err}");
    }
}
