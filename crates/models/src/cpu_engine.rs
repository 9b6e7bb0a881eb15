//! The CPU engine that both networks use (PointPillars' backbone and neck, Faster R-CNN's
//! ResNet, FPN and heads): activations channels-last with a one-pixel zero border ([`Padded`]),
//! BatchNorm folded into the weights, each layer a few calls of the `gemm` crate (the matrix
//! multiply flex itself uses) with the bias, ReLU or residual add done while the product is in
//! cache.
//!
//! Why not flex's convolution: it converts each input to channels-last and builds im2col tiles
//! on one thread, then writes back channels-first; at PointPillars' sizes (64-256 channels, maps
//! up to 496 x 432) that runs at 45-150 GFLOP/s on two AVX-512 cores, where the same
//! multiply-adds as plain products reach about 300.

use crate::fold::FoldedLayer;
use burn::nn::conv::ConvTranspose2d;
use gemm::Parallelism;
use rayon::prelude::*;

pub mod sparse;
mod winograd;

/// Maps of earlier layers and frames, reused by dims: fresh pages (and their zeroing) cost about
/// as much as a 1x1 conv on this kind of machine. Every conv of the engine writes only a map's
/// interior, so a returned map's border is still zero. At most `keep` maps are kept, the oldest
/// (maps of other sizes first) leaving first.
#[derive(Debug)]
pub struct MapPool {
    maps: std::sync::Mutex<Vec<Padded>>,
    keep: usize,
}

impl MapPool {
    pub fn new(keep: usize) -> Self {
        MapPool { maps: Default::default(), keep }
    }

    /// A map of these dims with a zero border (its interior: stale values, or zeros if new).
    pub fn take(&self, h: usize, w: usize, c: usize) -> Padded {
        let mut v = self.maps.lock().unwrap_or_else(|e| e.into_inner());
        match v.iter().position(|m| (m.h, m.w, m.c) == (h, w, c)) {
            Some(i) => v.remove(i),
            None => Padded::zeros(h, w, c),
        }
    }

    /// Give a map back for reuse.
    pub fn put(&self, m: Padded) {
        let mut v = self.maps.lock().unwrap_or_else(|e| e.into_inner());
        v.push(m);
        while v.len() > self.keep {
            v.remove(0);
        }
    }
}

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
    pub fn zeros(h: usize, w: usize, c: usize) -> Self {
        Padded { data: vec![0.0; ((h + 2) * (w + 2) + 2) * c], h, w, c }
    }

    pub fn wp(&self) -> usize {
        self.w + 2
    }

    pub fn at(&self, y: usize, x: usize) -> usize {
        ((y + 1) * self.wp() + x + 1) * self.c
    }

    /// [`Padded::at`] for -1 <= y <= h, -1 <= x <= w (the border).
    fn at_signed(&self, y: isize, x: isize) -> usize {
        (((y + 1) as usize) * self.wp() + (x + 1) as usize) * self.c
    }

    /// A map from channels-first values [c, h, w].
    pub fn from_chw(v: &[f32], c: usize, h: usize, w: usize) -> Self {
        assert_eq!(v.len(), c * h * w, "host engine: map size");
        let mut m = Padded::zeros(h, w, c);
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let at = m.at(y, x) + ch;
                    m.data[at] = v[(ch * h + y) * w + x];
                }
            }
        }
        m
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
pub(crate) struct View {
    pub(crate) off: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

impl View {
    pub(crate) fn rows(off: usize, rs: usize) -> Self {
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
pub(crate) fn matmul(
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
    // SAFETY: the output view lies inside dst (checked above), which is borrowed mutably, so it
    // cannot alias lhs or rhs; `product` checks the input views.
    unsafe { product((m, n, k), dst.as_mut_ptr().add(d.off), d.rs, accumulate, (lhs, l), (rhs, r), par) }
}

/// dst (m x n, rows of `n` at a stride of `n`) = lhs (m x k) * rhs (k x n) into uninitialised
/// memory; returns `dst` initialised. Saves zero-filling a buffer the product overwrites.
pub(crate) fn matmul_uninit<'a>((m, n, k): (usize, usize, usize), dst: &'a mut [std::mem::MaybeUninit<f32>], lhs: &[f32], l: View, rhs: &[f32], r: View) -> &'a mut [f32] {
    assert_eq!(dst.len(), m * n, "host engine: output size");
    assert!(k > 0, "host engine: a product over nothing would leave its output unwritten");
    if m == 0 || n == 0 {
        return &mut [];
    }
    // SAFETY: dst holds m x n values and is borrowed mutably; `product` checks the input views.
    // With `read_dst` false gemm zeroes alpha, and its kernels then write each output element
    // without reading it (gemm-common 0.19: `gemm_basic_generic` sets alpha to zero, the
    // microkernels' `alpha_status == 0` stores `beta * acc`); a k split into several blocks
    // reads only what the first block wrote. So no uninitialised value is read, and every one
    // is written (`a_product_into_uninitialised_memory_never_reads_it` holds this).
    unsafe {
        product((m, n, k), dst.as_mut_ptr().cast::<f32>(), n, false, (lhs, l), (rhs, r), Parallelism::None);
        std::slice::from_raw_parts_mut(dst.as_mut_ptr().cast::<f32>(), dst.len())
    }
}

/// The one `gemm` call of [`matmul`] and [`matmul_uninit`]: dst (m x n, unit column stride,
/// row stride `rs`) = [dst +] lhs * rhs, after checking the input views against their slices.
///
/// # Safety
/// `dst` must be valid for writes of the m x n view, must not alias `lhs` or `rhs`, and where
/// `accumulate` it must hold initialised values.
unsafe fn product((m, n, k): (usize, usize, usize), dst: *mut f32, rs: usize, accumulate: bool, (lhs, l): (&[f32], View), (rhs, r): (&[f32], View), par: Parallelism) {
    l.check(m, k, lhs.len(), "left");
    r.check(k, n, rhs.len(), "right");
    // SAFETY: the input views lie inside their slices (checked above); the caller vouches for
    // dst.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            rs as isize,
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

/// Most blocks of [`transposed_product`], and the fewest rows a block takes.
const PRODUCT_BLOCKS: usize = 16;
const PRODUCT_MIN_ROWS: usize = 1024;

/// `a^T b` (`[p, q]`) of `a` `[rows, p]` and `b` `[rows, q]`, both row-major: a weight gradient
/// (`g^T x`). `gemm` spreads its threads over the output, which is small here (at most a few
/// hundred thousand values) while the sum runs over up to 0.5M rows: it measured 40-90 GFLOP/s
/// on two cores against 70-135 for one product per thread, and ran outputs of a few ten
/// thousand values (the localizer's T-Net and FP layers, 1-4 thousand rows) on one thread. So
/// the rows are cut into at most 16 blocks of at least 1024 rows, each block's product on one
/// thread (a map of one block: gemm's threads), and the blocks' products summed in block order
/// (the cut depends on `rows` only: the same result on any number of threads).
pub(crate) fn transposed_product(a: &[f32], b: &[f32], rows: usize, p: usize, q: usize) -> Vec<f32> {
    let product = |a: &[f32], b: &[f32], n: usize, par: Parallelism| {
        let mut out = vec![0f32; p * q];
        // a^T (p x rows): element (i, r) at r * p + i
        matmul((p, q, n), &mut out, View::rows(0, q), false, a, View { off: 0, rs: 1, cs: p }, b, View::rows(0, q), par);
        out
    };
    let block = rows.div_ceil(PRODUCT_BLOCKS).max(PRODUCT_MIN_ROWS);
    if rows <= block || p == 0 || q == 0 {
        // one block: gemm's own threads over the output (on many cores, the wide outputs of
        // short maps still spread)
        return product(a, b, rows, Parallelism::Rayon(0));
    }
    let blocks: Vec<Vec<f32>> = (0..rows.div_ceil(block))
        .into_par_iter()
        .map(|k| {
            let (r0, r1) = (k * block, ((k + 1) * block).min(rows));
            product(&a[r0 * p..r1 * p], &b[r0 * q..r1 * q], r1 - r0, Parallelism::None)
        })
        .collect();
    let mut blocks = blocks.into_iter();
    let mut sum = blocks.next().expect("at least two blocks");
    for blk in blocks {
        sum.iter_mut().zip(&blk).for_each(|(s, v)| *s += v);
    }
    sum
}

/// Output pixels per parallel task of a stride-1 conv (stride 2: twice as many).
const TASK_ROWS: usize = 1024;

/// How a conv's output is finished, pixel by pixel while it is in cache (bias always).
#[derive(Clone, Copy)]
pub enum Epilogue<'a> {
    /// relu(conv + b)
    Relu,
    /// conv + b
    Linear,
    /// relu(conv + b + identity): a residual block's end (identity has the output's dims).
    AddRelu(&'a Padded),
}

impl Epilogue<'_> {
    /// Finish one pixel: `dst` = epilogue(`src` + `b`), `id_at` its offset in the identity map.
    #[inline]
    fn apply(&self, dst: &mut [f32], src: Option<&[f32]>, b: &[f32], id_at: usize) {
        let n = dst.len();
        match (self, src) {
            (Epilogue::Relu, None) => bias_relu_in_place(dst, b),
            (Epilogue::Relu, Some(s)) => bias_relu(dst, s, b),
            (Epilogue::Linear, None) => dst.iter_mut().zip(b).for_each(|(v, &b)| *v += b),
            (Epilogue::Linear, Some(s)) => dst.iter_mut().zip(s).zip(b).for_each(|((d, &v), &b)| *d = v + b),
            (Epilogue::AddRelu(id), src) => {
                let idv = &id.data[id_at..id_at + n];
                match src {
                    None => dst.iter_mut().zip(b).zip(idv).for_each(|((v, &b), &i)| *v = (*v + b + i).max(0.0)),
                    Some(s) => dst.iter_mut().zip(s).zip(b).zip(idv).for_each(|(((d, &v), &b), &i)| *d = (v + b + i).max(0.0)),
                }
            }
        }
    }
}

/// How a stride-1 3x3 conv is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvAlgorithm {
    /// Winograd's where the map is large enough ([`winograd::worth_it`]), else direct.
    Auto,
    /// The direct products (for comparisons).
    Direct,
    /// Winograd's on every map (tests).
    Winograd,
}

/// A conv with padding k / 2 (k = 1, 3, 5, 7, ...), stride 1 or 2, BatchNorm folded in, its
/// weights as the right operand: rows (dy, dx, ci), columns co.
///
/// - 3x3 and 1x1, stride 1: no im2col. Output pixel o = y * wp + x (wp the padded width) reads,
///   for kernel row dy, the k * C consecutive values from input pixel o + (dy + 1 - k / 2) * wp
///   - k / 2 on: each product's left operand is a view of the input itself (rows overlap), and
///   the result lands in the output map's interior; the junk outputs x = w, w + 1 fall on its
///   border and are zeroed.
/// - 3x3, stride 1, on maps large enough ([`ConvAlgorithm::Auto`]): Winograd's F(4x4, 3x3)
///   ([`winograd`]), 4x fewer multiply-adds than the products above (these convs are two
///   thirds of Faster R-CNN's work, and most of PointPillars').
/// - Everything else (stride 2, the 7x7 stem): each task copies its output pixels' input runs
///   into an im2col block (zeros outside the map) and runs one product.
#[derive(Debug)]
pub struct HostConv {
    w: Vec<f32>,
    /// The Winograd-transformed weights of a stride-1 3x3 conv ([`winograd::transform_weights`];
    /// 4x the direct weights), made at load so that memory does not step up at the first frame
    /// whose maps are large enough; `None` for other convs and [`ConvAlgorithm::Direct`].
    wino: Option<Vec<f32>>,
    algo: ConvAlgorithm,
    b: Vec<f32>,
    pub cin: usize,
    pub cout: usize,
    k: usize,
    stride: usize,
}

impl HostConv {
    /// From a folded weight [cout, cin, k, k] (PyTorch's layout) and bias [cout].
    pub fn from_weights(weight: &[f32], shape: [usize; 4], bias: &[f32], stride: usize) -> Result<Self, String> {
        let [cout, cin, kh, kw] = shape;
        if kh != kw || kh % 2 == 0 || !(stride == 1 || stride == 2) {
            return Err(format!("conv [{cout}, {cin}, {kh}, {kw}] stride {stride}: only odd square kernels (padding k / 2), stride 1 or 2"));
        }
        if weight.len() != cout * cin * kh * kw || bias.len() != cout {
            return Err(format!("conv [{cout}, {cin}, {kh}, {kw}]: {} weights and {} biases", weight.len(), bias.len()));
        }
        let k = kh;
        let taps = k * k;
        let mut w = vec![0.0; taps * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for tap in 0..taps {
                    w[(tap * cin + ci) * cout + co] = weight[(co * cin + ci) * taps + tap];
                }
            }
        }
        let wino = (k == 3 && stride == 1).then(|| winograd::transform_weights(&w, cin, cout));
        Ok(HostConv { w, wino, algo: ConvAlgorithm::Auto, b: bias.to_vec(), cin, cout, k, stride })
    }

    /// The same conv with the algorithm `algo` (Winograd's: stride-1 3x3 convs only).
    pub fn with_algorithm(mut self, algo: ConvAlgorithm) -> Result<Self, String> {
        if algo == ConvAlgorithm::Winograd && (self.k, self.stride) != (3, 1) {
            return Err(format!("Winograd's algorithm is for stride-1 3x3 convs, not {0}x{0} stride {1}", self.k, self.stride));
        }
        self.algo = algo;
        if algo == ConvAlgorithm::Direct {
            self.wino = None;
        }
        Ok(self)
    }

    /// Whether a forward on `x` takes Winograd's algorithm.
    pub fn uses_winograd(&self, x: &Padded) -> bool {
        self.wino.is_some()
            && match self.algo {
                ConvAlgorithm::Auto => winograd::worth_it(x.h, x.w),
                ConvAlgorithm::Direct => false,
                ConvAlgorithm::Winograd => true,
            }
    }

    /// The output dims (h, w) for an input map (padding k / 2).
    pub fn out_size(&self, x: &Padded) -> (usize, usize) {
        if self.stride == 1 { (x.h, x.w) } else { ((x.h - 1) / 2 + 1, (x.w - 1) / 2 + 1) }
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Multiply-adds of one forward on `x` (for GFLOP/s figures).
    pub fn macs(&self, x: &Padded) -> u64 {
        let (h, w) = self.out_size(x);
        (h * w * self.k * self.k * self.cin * self.cout) as u64
    }

    /// `out` must have this conv's output dims and a zero border (its interior is overwritten).
    pub fn forward(&self, x: &Padded, mut out: Padded, epi: Epilogue) -> Padded {
        assert_eq!((out.h, out.w, out.c), { let (h, w) = self.out_size(x); (h, w, self.cout) }, "host engine: conv output dims");
        assert_eq!(x.c, self.cin, "host engine: conv input channels");
        if let Epilogue::AddRelu(id) = epi {
            assert_eq!((id.h, id.w, id.c), (out.h, out.w, out.c), "host engine: residual dims");
        }
        let (cin, cout, wp, k) = (self.cin, self.cout, x.wp(), self.k);
        if let Some(u) = self.wino.as_ref().filter(|_| self.uses_winograd(x)) {
            winograd::forward(u, &self.b, x, &mut out, epi);
        } else if self.stride == 1 && k <= 3 {
            // output pixel o = y * wp + x starts at the out map's pixel (0, 0); tasks of
            // TASK_ROWS pixels run their k products and then the epilogue while in cache
            let kc = k * cin;
            let (m, w, start) = (x.h * wp, x.w, out.at(0, 0));
            let first = x.at(0, 0) - (k / 2) * (wp + 1) * cin; // tap (0, 0) of output pixel 0
            // at least 4 tasks per thread where the map allows (layer4's maps are 13 x 42)
            let task = m.div_ceil(4 * rayon::current_num_threads()).clamp(128, TASK_ROWS);
            out.data[start..start + m * cout].par_chunks_mut(task * cout).enumerate().for_each(|(t, dst)| {
                let (o0, rows) = (t * task, dst.len() / cout);
                for dy in 0..k {
                    let l = View::rows(first + (dy * wp + o0) * cin, cin);
                    let r = View::rows(dy * kc * cout, cout);
                    matmul((rows, cout, kc), dst, View::rows(0, cout), dy > 0, &x.data, l, &self.w, r, Parallelism::None);
                }
                for (i, px) in dst.chunks_exact_mut(cout).enumerate() {
                    if (o0 + i) % wp < w {
                        epi.apply(px, None, &self.b, start + (o0 + i) * cout);
                    } else {
                        px.fill(0.0); // x = w, w + 1: the border
                    }
                }
            });
        } else {
            // im2col blocks of whole output rows (about 2 * TASK_ROWS pixels per task)
            let (ho, wo) = (out.h, out.w);
            let row = out.wp() * cout;
            let rows_per_task = (2 * TASK_ROWS / wo).min(ho.div_ceil(4 * rayon::current_num_threads())).max(1);
            let kk = k * k * cin;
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
                        self.gather(x, (yo, xo), &mut col[(r * wo + xo) * kk..][..kk]);
                    }
                }
                matmul((m, cout, kk), &mut res, View::rows(0, cout), false, &col, View::rows(0, kk), &self.w, View::rows(0, cout), Parallelism::None);
                for r in 0..n {
                    let yo = t * rows_per_task + r;
                    for xo in 0..wo {
                        let d = &mut dst[r * row + (xo + 1) * cout..][..cout];
                        epi.apply(d, Some(&res[(r * wo + xo) * cout..][..cout]), &self.b, ((yo + 1) * (wo + 2) + xo + 1) * cout);
                    }
                }
                TASK_BLOCKS.set((col, res));
            });
        }
        out
    }
}

impl HostConv {
    /// The im2col row of output pixel (yo, xo): its k x k input pixels' channels, (dy, dx, ci),
    /// zeros outside the map.
    fn gather(&self, x: &Padded, (yo, xo): (usize, usize), c: &mut [f32]) {
        let (k, cin) = (self.k, self.cin);
        let (s, p) = (self.stride as isize, (k / 2) as isize);
        let (h, w) = (x.h as isize, x.w as isize);
        let x0 = s * xo as isize - p;
        for dy in 0..k as isize {
            let y = s * yo as isize + dy - p;
            let run = &mut c[dy as usize * k * cin..(dy as usize + 1) * k * cin];
            // rows -1 and h, columns -1 and w are the zero border
            if (-1..=h).contains(&y) && x0 >= -1 && x0 + k as isize - 1 <= w {
                let src = x.at_signed(y, x0);
                run.copy_from_slice(&x.data[src..src + k * cin]);
            } else {
                for dx in 0..k as isize {
                    let xx = x0 + dx;
                    let d = &mut run[dx as usize * cin..(dx as usize + 1) * cin];
                    if (0..h).contains(&y) && (0..w).contains(&xx) {
                        let src = x.at(y as usize, xx as usize);
                        d.copy_from_slice(&x.data[src..src + cin]);
                    } else {
                        d.fill(0.0);
                    }
                }
            }
        }
    }
}

/// 3x3 max-pool, stride 2, padding 1 (ResNet's stem) of a map of non-negative values (after a
/// ReLU: the zero border then never wins over PyTorch's -inf padding).
pub fn max_pool_3x3_s2(x: &Padded) -> Padded {
    let (ho, wo) = ((x.h - 1) / 2 + 1, (x.w - 1) / 2 + 1);
    let mut out = Padded::zeros(ho, wo, x.c);
    let (c, row) = (x.c, out.wp() * x.c);
    out.data[row..row * (ho + 1)].par_chunks_mut(row).enumerate().for_each(|(yo, dst)| {
        for xo in 0..wo {
            let d = &mut dst[(xo + 1) * c..(xo + 2) * c];
            d.fill(0.0);
            for dy in 0..3isize {
                for dx in 0..3isize {
                    let src = x.at_signed(2 * yo as isize + dy - 1, 2 * xo as isize + dx - 1);
                    for (v, &s) in d.iter_mut().zip(&x.data[src..src + c]) {
                        *v = v.max(s);
                    }
                }
            }
        }
    });
    out
}

/// dst += nearest-upsampled src (PyTorch's `interpolate(mode='nearest', size=dst's)`: source
/// index floor(dst index * in / out)): the FPN's top-down path.
pub fn add_upsampled(dst: &mut Padded, src: &Padded) {
    assert_eq!(dst.c, src.c, "host engine: upsample channels");
    let (c, wp, h, w) = (dst.c, dst.wp(), dst.h, dst.w);
    let (sh, sw) = (src.h, src.w);
    dst.data[wp * c..wp * c * (h + 1)].par_chunks_mut(wp * c).enumerate().for_each(|(y, row)| {
        let ys = y * sh / h;
        for xx in 0..w {
            let s = src.at(ys, xx * sw / w);
            for (d, &v) in row[(xx + 1) * c..(xx + 2) * c].iter_mut().zip(&src.data[s..s + c]) {
                *d += v;
            }
        }
    });
}

/// Every second row and column from the first (`max_pool2d(kernel 1, stride 2)`: FPN's P6).
pub fn subsample2(x: &Padded) -> Padded {
    let (ho, wo) = (x.h.div_ceil(2), x.w.div_ceil(2));
    let mut out = Padded::zeros(ho, wo, x.c);
    for y in 0..ho {
        for xx in 0..wo {
            let (d, s) = (out.at(y, xx), x.at(2 * y, 2 * xx));
            out.data[d..d + x.c].copy_from_slice(&x.data[s..s + x.c]);
        }
    }
    out
}

/// A `Linear` layer on a batch of rows: a (m x k) times the weight (k x n, Burn's [in, out]
/// layout), plus bias, optional ReLU.
pub fn linear(a: &[f32], m: usize, k: usize, weight: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
    let n = bias.len();
    assert_eq!(a.len(), m * k, "host engine: linear input");
    assert_eq!(weight.len(), n * k, "host engine: linear weight");
    let mut out = vec![0.0; m * n];
    if m == 0 {
        return out;
    }
    matmul((m, n, k), &mut out, View::rows(0, n), false, a, View::rows(0, k), weight, View::rows(0, n), Parallelism::Rayon(0));
    out.par_chunks_mut(n).for_each(|r| {
        if relu {
            bias_relu_in_place(r, bias)
        } else {
            r.iter_mut().zip(bias).for_each(|(v, &b)| *v += b)
        }
    });
    out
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
pub struct HostUp {
    w: Vec<f32>,
    b: Vec<f32>,
    cin: usize,
    pub cout: usize,
    pub s: usize,
}

impl HostUp {
    pub fn new(f: &FoldedLayer<ConvTranspose2d>) -> Result<Self, String> {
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

    /// Multiply-adds of one forward on `x`.
    pub fn macs(&self, x: &Padded) -> u64 {
        (x.h * x.w * self.s * self.s * self.cin * self.cout) as u64
    }

    /// Write relu(deconv(x)) into channels [off, off + cout) of the neck map [hn, wn, ctot];
    /// `tmp` is scratch space (any contents: the product overwrites it).
    pub fn forward(&self, x: &Padded, neck: &mut [f32], wn: usize, ctot: usize, off: usize, tmp: &mut Vec<f32>) {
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

impl HostUp {
    /// Output row `y`, columns `a..=b`, of relu(deconv(x)): written channels-last into
    /// `dst` ([(b - a + 1), ctot], channels `off..off + cout`). Only the weights of the output
    /// sub-row `y % s` take part (one product of the input row's pixels that reach `a..=b`);
    /// `tmp` is scratch space.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_row(&self, x: &Padded, y: usize, (a, b): (usize, usize), dst: &mut [f32], (ctot, off): (usize, usize), tmp: &mut Vec<f32>) {
        assert_eq!(x.c, self.cin, "host engine: deconv input channels");
        let (s, cout) = (self.s, self.cout);
        let (yi, i) = (y / s, y % s);
        let (xa, xb) = (a / s, b / s);
        let (m, n) = (xb + 1 - xa, s * cout);
        tmp.resize(m * n, 0.0);
        let w = View::rows(i * s * cout, s * s * cout);
        matmul((m, n, self.cin), tmp, View::rows(0, n), false, &x.data, View::rows(x.at(yi, xa), self.cin), &self.w, w, Parallelism::None);
        for xo in a..=b {
            let (k, j) = (xo / s - xa, xo % s);
            let at = (xo - a) * ctot + off;
            bias_relu(&mut dst[at..at + cout], &tmp[k * n + j * cout..][..cout], &self.b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use testdata::uniform as values;

    #[test]
    fn unsupported_conv_is_reported() {
        let err = HostConv::from_weights(&[0.0; 32], [2, 2, 4, 4], &[0.0; 2], 1).unwrap_err();
        assert!(err.contains("odd square"), "{err}");
        let err = HostConv::from_weights(&[0.0; 72], [2, 2, 3, 3], &[0.0; 2], 3).unwrap_err();
        assert!(err.contains("stride 1 or 2"), "{err}");
    }

    /// epilogue(conv_kxk(x, pad k / 2, stride) + b [+ id]) in f64, channels-first.
    #[allow(clippy::too_many_arguments)]
    fn naive_k(x: &[f32], h: usize, w: usize, cin: usize, wt: &[f32], b: &[f32], cout: usize, k: usize, stride: usize) -> (Vec<f64>, usize, usize) {
        let (ho, wo) = ((h - 1) / stride + 1, (w - 1) / stride + 1);
        let p = (k / 2) as isize;
        let mut out = vec![0.0; cout * ho * wo];
        for co in 0..cout {
            for yo in 0..ho {
                for xo in 0..wo {
                    let mut acc = b[co] as f64;
                    for ci in 0..cin {
                        for dy in 0..k {
                            for dx in 0..k {
                                let (y, xx) = ((yo * stride + dy) as isize - p, (xo * stride + dx) as isize - p);
                                if y >= 0 && xx >= 0 && (y as usize) < h && (xx as usize) < w {
                                    acc += wt[((co * cin + ci) * k + dy) * k + dx] as f64 * x[(ci * h + y as usize) * w + xx as usize] as f64;
                                }
                            }
                        }
                    }
                    out[(co * ho + yo) * wo + xo] = acc;
                }
            }
        }
        (out, ho, wo)
    }

    /// 1x1, 3x3 and 7x7 convs, stride 1 and 2, with each epilogue, against the naive conv, on
    /// maps wide enough to split into several tasks and with odd sizes; stride-1 3x3 convs both
    /// by Winograd's algorithm and directly, also at wider channels and on a map large enough
    /// for Winograd's tasks, whose tile rows span several blocks. The output border stays zero, and a reused output map gives the same
    /// values.
    #[test]
    fn general_convs_match_naive() {
        let mut cases: Vec<(usize, usize, usize, usize, usize, usize)> = Vec::new();
        for (k, stride) in [(1, 1), (1, 2), (3, 1), (3, 2), (7, 2), (7, 1)] {
            for (h, w) in [(4, 601), (9, 600), (5, 7), (7, 5), (1, 1), (2, 3)] {
                cases.push((k, stride, h, w, 3, 4));
            }
        }
        // Winograd on whole maps, and (the last: over 2M transformed values) by tasks
        for (h, w) in [(9, 150), (6, 131), (3, 2), (17, 6), (61, 402)] {
            cases.push((3, 1, h, w, 40, 24));
        }
        for (k, stride, h, w, cin, cout) in cases {
            let x = values(cin * h * w, (h * w * k + stride) as u64);
            let wt = values(cout * cin * k * k, 7);
            let b = values(cout, 9);
            let conv = || HostConv::from_weights(&wt, [cout, cin, k, k], &b, stride).unwrap();
            let convs = if (k, stride) == (3, 1) {
                vec![conv().with_algorithm(ConvAlgorithm::Direct).unwrap(), conv().with_algorithm(ConvAlgorithm::Winograd).unwrap()]
            } else {
                assert!(conv().with_algorithm(ConvAlgorithm::Winograd).is_err(), "k {k} stride {stride}: Winograd refused");
                vec![conv()]
            };
            let (want, ho, wo) = naive_k(&x, h, w, cin, &wt, &b, cout, k, stride);
            let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            for hc in convs {
                let path = if hc.uses_winograd(&Padded::zeros(h, w, cin)) { "winograd" } else { "direct" };
                let what = format!("k {k} stride {stride} {h}x{w} {cin}->{cout} {path}");
                let input = Padded::from_chw(&x, cin, h, w);
                let (oh, ow) = hc.out_size(&input);
                assert_eq!((oh, ow), (ho, wo));
                let id_vals = values(cout * oh * ow, 11);
                let id = Padded::from_chw(&id_vals, cout, oh, ow);
                for (name, epi) in [("linear", Epilogue::Linear), ("relu", Epilogue::Relu), ("add_relu", Epilogue::AddRelu(&id))] {
                    let out = hc.forward(&input, Padded::zeros(oh, ow, cout), epi);
                    // a reused map (stale interior, zero border) gives the same result
                    let mut stale = Padded::zeros(oh, ow, cout);
                    for y in 0..oh {
                        let at = stale.at(y, 0);
                        stale.data[at..at + ow * cout].fill(f32::NAN);
                    }
                    let again = hc.forward(&input, stale, epi);
                    assert!(again.data.iter().zip(&out.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{what} {name}: reused map differs");
                    let got = out.to_chw();
                    let worst = got
                        .iter()
                        .zip(&want)
                        .zip(&id_vals)
                        .map(|((&g, &r), &i)| {
                            let r = match name {
                                "linear" => r,
                                "relu" => r.max(0.0),
                                _ => (r + i as f64).max(0.0),
                            };
                            (g as f64 - r).abs()
                        })
                        .fold(0.0, f64::max);
                    // relative to the largest value: direct 1e-6; Winograd's F(4x4, 3x3) rounds
                    // more (its transforms' coefficients reach 8), measured 1.6e-6 here
                    let tol = if path == "winograd" { 4e-6 } else { 1e-6 };
                    assert!(worst < tol * scale.max(10.0), "{what} {name}: max |diff| {worst} (largest value {scale:.1})");
                    let mut border = out.data.clone();
                    for y in 0..oh {
                        let at = out.at(y, 0);
                        border[at..at + ow * cout].fill(0.0);
                    }
                    assert!(border.iter().all(|&v| v == 0.0), "{what} {name}: non-zero border");
                }
            }
        }
    }

    /// By default a stride-1 3x3 conv takes Winograd's algorithm on large maps only.
    #[test]
    fn winograd_where_it_pays() {
        let conv = HostConv::from_weights(&[0.0; 9 * 4], [2, 2, 3, 3], &[0.0; 2], 1).unwrap();
        assert!(conv.uses_winograd(&Padded::zeros(104, 336, 2)), "layer1-sized map");
        assert!(conv.uses_winograd(&Padded::zeros(26, 84, 2)), "layer3-sized map");
        assert!(conv.uses_winograd(&Padded::zeros(13, 42, 2)), "layer4-sized map");
        assert!(!conv.uses_winograd(&Padded::zeros(7, 21, 2)), "P6-sized map");
        let conv = conv.with_algorithm(ConvAlgorithm::Direct).unwrap();
        assert!(!conv.uses_winograd(&Padded::zeros(104, 336, 2)), "direct on request");
        let conv = HostConv::from_weights(&[0.0; 9 * 4], [2, 2, 3, 3], &[0.0; 2], 2).unwrap();
        assert!(!conv.uses_winograd(&Padded::zeros(104, 336, 2)), "stride 2");
    }

    #[test]
    fn pooling_upsampling_and_subsampling_follow_pytorch() {
        let (c, h, w) = (2, 5, 7);
        let v: Vec<f32> = values(c * h * w, 3).into_iter().map(|x| x.max(0.0)).collect();
        let x = Padded::from_chw(&v, c, h, w);
        let p = max_pool_3x3_s2(&x).to_chw();
        let (ho, wo) = (3usize, 4usize);
        for ch in 0..c {
            for yo in 0..ho {
                for xo in 0..wo {
                    let mut m = f32::NEG_INFINITY;
                    for y in (2 * yo).saturating_sub(1)..(2 * yo + 2).min(h) {
                        for xx in (2 * xo).saturating_sub(1)..(2 * xo + 2).min(w) {
                            m = m.max(v[(ch * h + y) * w + xx]);
                        }
                    }
                    assert_eq!(p[(ch * ho + yo) * wo + xo], m);
                }
            }
        }
        let s = subsample2(&x).to_chw();
        assert_eq!(s[(ho + 1) * wo + 2], v[(h + 2) * w + 4]); // channel 1, (1, 2) <- (2, 4)
        let mut big = Padded::zeros(10, 14, c);
        add_upsampled(&mut big, &x);
        let b = big.to_chw();
        assert_eq!(b[(10 + 7) * 14 + 13], v[(h + 3) * w + 6]); // channel 1, (7, 13) <- (3, 6)
    }

    /// `matmul_uninit` relies on gemm never reading its output when told not to: over a buffer
    /// of NaNs (standing in for uninitialised memory), a read would turn the product into NaNs
    /// (0 x NaN). Shapes as the fused convs' blocks, with k past one of gemm's depth blocks.
    #[test]
    fn a_product_into_uninitialised_memory_never_reads_it() {
        for (m, n, k) in [(682, 96, 64), (512, 128, 96), (37, 5, 700), (1, 1, 1)] {
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 * 0.1 - 0.5).collect();
            let mut dst = vec![std::mem::MaybeUninit::new(f32::NAN); m * n];
            let out = matmul_uninit((m, n, k), &mut dst, &a, View::rows(0, k), &b, View::rows(0, n)).to_vec();
            let mut reference = vec![0f32; m * n];
            matmul((m, n, k), &mut reference, View::rows(0, n), false, &a, View::rows(0, k), &b, View::rows(0, n), Parallelism::None);
            assert!(out.iter().all(|v| v.is_finite()), "{m}x{n}x{k}: the product read its output");
            assert_eq!(out, reference, "{m}x{n}x{k}");
        }
    }

    #[test]
    fn linear_is_pytorchs() {
        let (m, k, n) = (3, 5, 4);
        let a = values(m * k, 1);
        let wt = values(n * k, 2);
        let b = values(n, 3);
        let out = linear(&a, m, k, &wt, &b, false);
        for i in 0..m {
            for j in 0..n {
                let r: f64 = (0..k).map(|q| a[i * k + q] as f64 * wt[q * n + j] as f64).sum::<f64>() + b[j] as f64;
                assert!((out[i * n + j] as f64 - r).abs() < 1e-6);
            }
        }
    }
}
