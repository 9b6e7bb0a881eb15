//! Winograd's minimal filtering F(4x4, 3x3) for the engine's stride-1 3x3 convs. Each 4x4 block
//! of output pixels (a tile) reads a 6x6 input patch; with the patches and the weights moved
//! into the transformed domain the conv becomes 36 independent matrix products (one per
//! transformed position) over a block of tiles: 36 multiply-adds per tile and channel pair
//! where the direct conv needs 144, 4x fewer.
//!
//! The transforms (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016):
//! V = Bt d B for a patch d, U = G g Gt for a kernel g, Y = At (U . V) A. They are built on the
//! interpolation points 0, 1, -1, 1/2, -2 (and infinity) rather than the usual 0, +-1, +-2: on a
//! 256-channel conv of random values the error is then 3.9e-6 of the largest output instead of
//! 1.5e-5 (the direct conv: 2.6e-7); the README has the figures through the whole networks. Bt
//! and At hold dyadic values (exact in f32); the weights are transformed in f64, once, at load.

use super::{matmul, Epilogue, Padded, View, TASK_BLOCKS};
use crate::simd::kernel;
use gemm::Parallelism;
use rayon::prelude::*;

/// Output pixels per tile side.
const M: usize = 4;
/// Input pixels per patch side (M + 3 - 1).
const A: usize = M + 2;
/// Transformed positions per tile.
const P: usize = A * A;

const BT: [[f32; A]; A] = [
    [1.0, -1.5, -2.0, 1.5, 1.0, 0.0],
    [0.0, -1.0, 0.5, 2.5, 1.0, 0.0],
    [0.0, 1.0, -2.5, 0.5, 1.0, 0.0],
    [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
    [0.0, 0.5, -1.0, -0.5, 1.0, 0.0],
    [0.0, 1.0, -1.5, -2.0, 1.5, 1.0],
];

const G: [[f64; 3]; A] = [
    [1.0, 0.0, 0.0],
    [1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0],
    [-1.0 / 3.0, 1.0 / 3.0, -1.0 / 3.0],
    [-16.0 / 15.0, -8.0 / 15.0, -4.0 / 15.0],
    [1.0 / 15.0, -2.0 / 15.0, 4.0 / 15.0],
    [0.0, 0.0, 1.0],
];

const AT: [[f32; A]; M] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 0.5, -2.0, 0.0],
    [0.0, 1.0, 1.0, 0.25, 4.0, 0.0],
    [0.0, 1.0, -1.0, 0.125, -8.0, 1.0],
];

/// Tiles per block of products (a multiple of the `gemm` kernel's 6 columns): a block's
/// transformed patches and products (36 x TILES x C values each, 1.7 MiB at 256 channels)
/// stay in a core's L2.
const TILES: usize = 96;

/// Channels per step of the transforms: one AVX2 vector.
const LANES: usize = 8;

/// One value per channel of a step.
type Lanes = [f32; LANES];

/// Whether a map of h x w pixels is worth it: at least 24 tiles. On smaller maps (FPN's P6 at
/// KITTI's sizes, 7 x 21) reading the transformed weights, 4x the direct conv's, costs more
/// than the products save.
pub(super) fn worth_it(h: usize, w: usize) -> bool {
    tiles(h, w) >= 24
}

/// U = G g Gt for every (ci, co), laid out [P][cin][cout] (position-major, so each position's
/// weights are one dense right operand); `w` is the direct conv's layout, rows (dy, dx, ci),
/// columns co.
pub(super) fn transform_weights(w: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let mut u = vec![0.0f32; P * cin * cout];
    for ci in 0..cin {
        for co in 0..cout {
            let g = |dy: usize, dx: usize| w[((dy * 3 + dx) * cin + ci) * cout + co] as f64;
            let mut t = [[0.0f64; 3]; A]; // G g
            for (i, ti) in t.iter_mut().enumerate() {
                for (j, v) in ti.iter_mut().enumerate() {
                    *v = (0..3).map(|r| G[i][r] * g(r, j)).sum();
                }
            }
            for i in 0..A {
                for j in 0..A {
                    let v: f64 = (0..3).map(|c| t[i][c] * G[j][c]).sum();
                    u[((i * A + j) * cin + ci) * cout + co] = v as f32;
                }
            }
        }
    }
    u
}

/// The conv of `x` with transformed weights `u` (see [`transform_weights`]) and bias `b`, its
/// epilogue applied, into the interior of `out` (same h and w as `x`; its border stays as it
/// is, zero).
///
/// - A map whose transformed values fit in [`WHOLE_MAP_VALUES`] (ResNet's layer3 and layer4,
///   FPN's P4..P6 at KITTI's sizes) goes in three passes, each split over the threads: all its
///   tiles' input transforms, then the P products (each position's weights read once: they
///   are 4x the direct conv's and come from memory, not cache), then the output transforms.
/// - A larger map goes in tasks of whole tile rows, each doing its tiles' three steps in
///   blocks of [`TILES`] while they are in cache.
pub(super) fn forward(u: &[f32], b: &[f32], x: &Padded, out: &mut Padded, epi: Epilogue) {
    let (cin, cout) = (x.c, out.c);
    assert_eq!(u.len(), P * cin * cout, "host engine: winograd weights");
    if tiles(x.h, x.w) * P * cin.max(cout) <= WHOLE_MAP_VALUES {
        forward_whole_map(u, b, x, out, epi)
    } else {
        forward_by_tasks(u, b, x, out, epi)
    }
}

fn tiles(h: usize, w: usize) -> usize {
    h.div_ceil(M) * w.div_ceil(M)
}

/// See [`forward`]: [`tiles_by_tasks`] over every tile.
fn forward_by_tasks(u: &[f32], b: &[f32], x: &Padded, out: &mut Padded, epi: Epilogue) {
    let tw = x.w.div_ceil(M);
    let all: Vec<Vec<usize>> = (0..x.h.div_ceil(M)).map(|_| (0..tw).collect()).collect();
    tiles_by_tasks(u, b, x, out, epi, &all)
}

/// [`forward`] on the tiles in `active` only (per tile row, its active tile columns); the other
/// tiles of `out` are left as they are (the caller keeps them equal to the conv's output on the
/// empty canvas: see [`super::sparse`]).
/// As [`forward`]: the active tiles in three passes when their transformed values fit in
/// [`WHOLE_MAP_VALUES`] (the weights read once), else by tasks of whole tile rows.
pub(super) fn forward_tiles(u: &[f32], b: &[f32], x: &Padded, out: &mut Padded, epi: Epilogue, active: &[Vec<usize>]) {
    let (cin, cout, h) = (x.c, out.c, x.h);
    assert_eq!(u.len(), P * cin * cout, "host engine: winograd weights");
    assert_eq!(active.len(), h.div_ceil(M), "host engine: one list of active tiles per tile row");
    let n: usize = active.iter().map(Vec::len).sum();
    if n * P * cin.max(cout) <= WHOLE_MAP_VALUES {
        tiles_whole(u, b, x, out, epi, active)
    } else {
        tiles_by_tasks(u, b, x, out, epi, active)
    }
}

/// See [`forward_tiles`]: the three passes of [`forward_whole_map`] over the active tiles.
fn tiles_whole(u: &[f32], b: &[f32], x: &Padded, out: &mut Padded, epi: Epilogue, active: &[Vec<usize>]) {
    let (cin, cout, h, w) = (x.c, out.c, x.h, x.w);
    let list: Vec<(usize, usize)> = active.iter().enumerate().flat_map(|(ty, txs)| txs.iter().map(move |&tx| (ty, tx))).collect();
    let first: Vec<usize> = active.iter().scan(0, |acc, txs| { let f = *acc; *acc += txs.len(); Some(f) }).collect();
    let n = list.len();
    let row = out.wp() * cout;
    let zero = vec![0.0f32; cin];
    let (mut v, mut m) = WHOLE_MAP.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_default();
    v.resize(n * P * cin, 0.0);
    m.resize(P * n * cout, 0.0);
    if n > 0 {
        v.par_chunks_mut(P * cin).zip(list.par_iter()).for_each(|(vt, &tile)| transform_patch(x, tile, &zero, vt, cin));
        tile_products(&v, u, &mut m, (n, cin, cout));
    }
    let products = &m;
    out.data[row..row * (h + 1)].par_chunks_mut(M * row).enumerate().for_each(|(ty, dst)| {
        let mut y = vec![0.0f32; M * M * cout];
        for (i, &tx) in active[ty].iter().enumerate() {
            output_tile(&products[(first[ty] + i) * cout..], n * cout, &mut y);
            finish_tile(&y, (ty, tx), ty, dst, (h, w), b, epi);
        }
    });
    WHOLE_MAP.lock().unwrap_or_else(|e| e.into_inner()).push((v, m));
}

/// See [`forward_tiles`]: tasks of whole tile rows, each doing its active tiles' three steps in
/// blocks of [`TILES`] while they are in cache.
fn tiles_by_tasks(u: &[f32], b: &[f32], x: &Padded, out: &mut Padded, epi: Epilogue, active: &[Vec<usize>]) {
    let (cin, cout, h, w) = (x.c, out.c, x.h, x.w);
    let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
    let row = out.wp() * cout;
    // tasks of whole tile rows (M output rows each), about a block of tiles each (every task
    // reads all of U, 4x the direct conv's weights), and at least 2 per thread
    let rows_per_task = (TILES / tw).clamp(1, th.div_ceil(2 * rayon::current_num_threads()).max(1));
    let zero = vec![0.0f32; cin];
    out.data[row..row * (h + 1)].par_chunks_mut(M * rows_per_task * row).enumerate().for_each(|(t, dst)| {
        let ty0 = t * rows_per_task;
        let rows = (dst.len() / row).div_ceil(M);
        let list: Vec<(usize, usize)> = (ty0..ty0 + rows).flat_map(|ty| active[ty].iter().map(move |&tx| (ty, tx))).collect();
        if list.is_empty() {
            return;
        }
        let (mut v, mut m) = TASK_BLOCKS.take();
        v.resize(P * TILES.min(list.len()) * cin, 0.0);
        m.resize(P * TILES.min(list.len()) * cout, 0.0);
        let mut y = vec![0.0f32; M * M * cout];
        for block in list.chunks(TILES) {
            let n = block.len();
            for (i, &tile) in block.iter().enumerate() {
                transform_patch(x, tile, &zero, &mut v[i * cin..], n * cin);
            }
            for k in 0..P {
                let (l, r, d) = (View::rows(k * n * cin, cin), View::rows(k * cin * cout, cout), View::rows(k * n * cout, cout));
                matmul((n, cout, cin), &mut m, d, false, &v, l, u, r, Parallelism::None);
            }
            for (i, &tile) in block.iter().enumerate() {
                output_tile(&m[i * cout..], n * cout, &mut y);
                finish_tile(&y, tile, ty0, dst, (h, w), b, epi);
            }
        }
        TASK_BLOCKS.set((v, m));
    });
}

/// The side of a tile (output pixels), for callers that list tiles.
pub(super) const TILE: usize = M;

/// Transformed values (of the input, and of the products) of a map done whole: 8 MiB each,
/// so that they stay in the last-level cache.
const WHOLE_MAP_VALUES: usize = 2 << 20;

/// See [`forward`].
fn forward_whole_map(u: &[f32], b: &[f32], x: &Padded, out: &mut Padded, epi: Epilogue) {
    let (cin, cout, h, w) = (x.c, out.c, x.h, x.w);
    let (tw, n) = (w.div_ceil(M), tiles(h, w));
    let row = out.wp() * cout;
    let zero = vec![0.0f32; cin];
    let (mut v, mut m) = WHOLE_MAP.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_default();
    v.resize(n * P * cin, 0.0);
    m.resize(P * n * cout, 0.0);
    // input transforms, V[tile][k][ci]
    v.par_chunks_mut(P * cin).enumerate().for_each(|(i, vt)| {
        let (ty, tx) = (i / tw, i % tw);
        transform_patch(x, (ty, tx), &zero, vt, cin);
    });
    // the P products M[k] = V[k] U[k]
    tile_products(&v, u, &mut m, (n, cin, cout));
    // output transforms and the epilogue, by tile rows (M output rows each)
    let products = &m;
    out.data[row..row * (h + 1)].par_chunks_mut(M * row).enumerate().for_each(|(ty, dst)| {
        let mut y = vec![0.0f32; M * M * cout];
        for tx in 0..tw {
            output_tile(&products[(ty * tw + tx) * cout..], n * cout, &mut y);
            finish_tile(&y, (ty, tx), ty, dst, (h, w), b, epi);
        }
    });
    WHOLE_MAP.lock().unwrap_or_else(|e| e.into_inner()).push((v, m));
}

/// The input transform of tile (ty, tx) of `x` into `v[k * stride + c]`: its patch pixel (r, c)
/// is padded pixel (M ty + r, M tx + c), and `zero` (one pixel's zeros) past the border.
fn transform_patch(x: &Padded, (ty, tx): (usize, usize), zero: &[f32], v: &mut [f32], stride: usize) {
    let (cin, wp) = (x.c, x.wp());
    let d: [&[f32]; P] = std::array::from_fn(|rc| {
        let (pr, pc) = (M * ty + rc / A, M * tx + rc % A);
        if pr < x.h + 2 && pc < x.w + 2 { &x.data[(pr * wp + pc) * cin..][..cin] } else { zero }
    });
    input_tile(&d, v, stride);
}

/// Writes a tile's pixels `y` ([M * M][cout]) inside the map (h, w) through the epilogue into
/// `dst`, the output's padded rows from tile row `ty0`'s on.
fn finish_tile(y: &[f32], (ty, tx): (usize, usize), ty0: usize, dst: &mut [f32], (h, w): (usize, usize), b: &[f32], epi: Epilogue) {
    let cout = b.len();
    let row = (w + 2) * cout;
    for (q, src) in y.chunks_exact(cout).enumerate() {
        let (yy, xx) = (M * ty + q / M, M * tx + q % M);
        if yy < h && xx < w {
            let at = (yy - M * ty0) * row + (xx + 1) * cout;
            epi.apply(&mut dst[at..at + cout], Some(src), b, ((yy + 1) * (w + 2) + xx + 1) * cout);
        }
    }
}

/// Whole maps' transformed inputs and products, kept for the next conv: one pair per conv in
/// flight at once (not per thread: the networks' calls come from whichever thread runs them,
/// and buffers kept per thread would make memory step up whenever a new thread first calls).
static WHOLE_MAP: std::sync::Mutex<Vec<(Vec<f32>, Vec<f32>)>> = std::sync::Mutex::new(Vec::new());

kernel! {
    /// One tile's input transform: `v[k * stride + c]` = (Bt d B)[k] for channel c, from the
    /// patch's P pixels `d` (row-major, each one pixel's channels).
    fn input_tile(d: &[&[f32]; P], v: &mut [f32], stride: usize) {
        let cin = d[0].len();
        for c0 in (0..cin).step_by(LANES) {
            let len = LANES.min(cin - c0);
            // rows: t[r] = (d B)[r], the transform of patch row r
            let mut t = [[[0.0f32; LANES]; A]; A];
            for (r, tr) in t.iter_mut().enumerate() {
                let mut row = [[0.0f32; LANES]; A];
                for (c, x) in row.iter_mut().enumerate() {
                    *x = load(&d[r * A + c][c0..c0 + len]);
                }
                *tr = combine(&BT, &row);
            }
            // columns: V[., j] = Bt t[., j]
            for j in 0..A {
                let mut col = [[0.0f32; LANES]; A];
                for (r, x) in col.iter_mut().enumerate() {
                    *x = t[r][j];
                }
                for (i, vi) in combine(&BT, &col).iter().enumerate() {
                    store(&mut v[(i * A + j) * stride + c0..][..len], vi);
                }
            }
        }
    }
}

kernel! {
    /// One tile's output transform: its M x M pixels `y` ([M * M][cout], row-major) = At M A,
    /// from the products `m[k * stride + c]`.
    fn output_tile(m: &[f32], stride: usize, y: &mut [f32]) {
        let cout = y.len() / (M * M);
        for c0 in (0..cout).step_by(LANES) {
            let len = LANES.min(cout - c0);
            // rows: t[i] = (M A)[i]
            let mut t = [[[0.0f32; LANES]; M]; A];
            for (i, ti) in t.iter_mut().enumerate() {
                let mut row = [[0.0f32; LANES]; A];
                for (j, x) in row.iter_mut().enumerate() {
                    *x = load(&m[(i * A + j) * stride + c0..][..len]);
                }
                *ti = combine(&AT, &row);
            }
            // columns: Y[., b] = At t[., b]
            for bb in 0..M {
                let mut col = [[0.0f32; LANES]; A];
                for (i, x) in col.iter_mut().enumerate() {
                    *x = t[i][bb];
                }
                for (a, ya) in combine(&AT, &col).iter().enumerate() {
                    store(&mut y[(a * M + bb) * cout + c0..][..len], ya);
                }
            }
        }
    }
}

/// `mat x`, per lane: out[i] = sum_c mat[i][c] x[c] (zero coefficients skipped; the loops are
/// unrolled, so the test is resolved at compile time).
#[inline(always)]
fn combine<const N: usize, const K: usize>(mat: &[[f32; K]; N], x: &[Lanes; K]) -> [Lanes; N] {
    let mut out = [[0.0f32; LANES]; N];
    for (acc, wi) in out.iter_mut().zip(mat) {
        for (xc, &w) in x.iter().zip(wi) {
            if w != 0.0 {
                for (a, &v) in acc.iter_mut().zip(xc) {
                    *a += w * v;
                }
            }
        }
    }
    out
}

/// Up to LANES values, zero past the end.
#[inline(always)]
fn load(src: &[f32]) -> Lanes {
    match <&Lanes>::try_from(src) {
        Ok(full) => *full,
        Err(_) => {
            let mut v = [0.0f32; LANES];
            v[..src.len()].copy_from_slice(src);
            v
        }
    }
}

/// `dst = src[..dst.len()]` (dst at most LANES long).
#[inline(always)]
fn store(dst: &mut [f32], src: &Lanes) {
    let n = dst.len();
    if let Ok(full) = <&mut Lanes>::try_from(&mut *dst) {
        *full = *src;
    } else {
        dst.copy_from_slice(&src[..n]);
    }
}

/// The P products M[k] = V[k] U[k] of `n` tiles' input transforms `v` ([tile][k][ci]) and the
/// transformed weights `u`, into `m` ([k][tile][co]).
fn tile_products(v: &[f32], u: &[f32], m: &mut [f32], (n, cin, cout): (usize, usize, usize)) {
    m.par_chunks_mut(n * cout).enumerate().for_each(|(k, mk)| {
        let l = View { off: k * cin, rs: P * cin, cs: 1 };
        matmul((n, cout, cin), mk, View::rows(0, cout), false, v, l, u, View::rows(k * cin * cout, cout), Parallelism::None);
    });
}
