//! Convolutions that skip the empty canvas, exactly: PointPillars' pseudo-image is zero except at
//! its pillars (1-4% of the cells of a KITTI frame, FOV-cropped). An output pixel whose receptive
//! field holds no pillar has the value the network gives an EMPTY canvas there, whatever the
//! frame: so the network is run once on the empty canvas ([`empty_maps`], kept by the caller),
//! and per frame each conv computes only the output tiles that hold a pixel its pillars reach
//! ([`Activity`]) and copies the others from the empty canvas's map of that layer. (Far from
//! the map's edges the empty canvas's maps are one value per channel; near them the zero padding
//! makes them vary, which is why whole maps are kept rather than constants.)
//!
//! An output pixel is active when one of its input taps is. Pixels computed because they share a
//! tile with an active one get their true value, which is the empty canvas's up to rounding;
//! everything the next conv reads is thus what the dense conv would compute, but for rounding.
//! The tiles are Winograd's (4 x 4 output pixels) for the stride-1 3x3 convs; the other convs
//! (stride 2: im2col) compute the active pixels alone.

use super::{matmul, winograd, Epilogue, HostConv, Padded, View, TASK_BLOCKS};
use gemm::Parallelism;
use rayon::prelude::*;

/// Above this fraction of tiles to compute, a Winograd conv runs on the whole map (measured with
/// `cargo bench --workspace --bench pointpillars_sparse`: the tile lists cost about as much as
/// the dense passes from about 85% of the tiles on).
const DENSE_ABOVE: f64 = 0.85;

/// Which pixels of an h x w map may differ from the empty canvas's.
#[derive(Debug, Clone, PartialEq)]
pub struct Activity {
    pub h: usize,
    pub w: usize,
    /// Row-major, h * w.
    pub px: Vec<bool>,
}

impl Activity {
    /// Active exactly at `cells` (y, x).
    pub fn from_cells(h: usize, w: usize, cells: impl IntoIterator<Item = (usize, usize)>) -> Self {
        let mut px = vec![false; h * w];
        for (y, x) in cells {
            px[y * w + x] = true;
        }
        Activity { h, w, px }
    }

    /// The fraction of active pixels.
    pub fn fraction(&self) -> f64 {
        self.px.iter().filter(|&&a| a).count() as f64 / self.px.len().max(1) as f64
    }

    /// The activity of the output of a k x k conv (padding k / 2, `stride`) on this map.
    pub fn through_conv(&self, k: usize, stride: usize) -> Activity {
        let (ho, wo) = ((self.h - 1) / stride + 1, (self.w - 1) / stride + 1);
        let p = (k / 2) as isize;
        // rows first: rows[y][xo] = any tap column of xo active in row y
        let mut rows = vec![false; self.h * wo];
        for y in 0..self.h {
            for xo in 0..wo {
                let x0 = (stride * xo) as isize - p;
                rows[y * wo + xo] = (x0.max(0)..(x0 + k as isize).min(self.w as isize)).any(|x| self.px[y * self.w + x as usize]);
            }
        }
        let mut px = vec![false; ho * wo];
        for yo in 0..ho {
            let y0 = (stride * yo) as isize - p;
            for xo in 0..wo {
                px[yo * wo + xo] = (y0.max(0)..(y0 + k as isize).min(self.h as isize)).any(|y| rows[y as usize * wo + xo]);
            }
        }
        Activity { h: ho, w: wo, px }
    }

    /// Per row of `t` x `t` tiles, the tile columns that hold an active pixel.
    pub fn tiles(&self, t: usize) -> Vec<Vec<usize>> {
        let (th, tw) = (self.h.div_ceil(t), self.w.div_ceil(t));
        (0..th)
            .map(|ty| {
                let mut on = vec![false; tw];
                for y in ty * t..((ty + 1) * t).min(self.h) {
                    for (x, &a) in self.px[y * self.w..(y + 1) * self.w].iter().enumerate() {
                        on[x / t] |= a;
                    }
                }
                (0..tw).filter(|&tx| on[tx]).collect()
            })
            .collect()
    }

    /// The fraction of `t` x `t` tiles that hold an active pixel.
    pub fn tile_fraction(&self, t: usize) -> f64 {
        let tiles = self.tiles(t);
        tiles.iter().map(Vec::len).sum::<usize>() as f64 / (tiles.len() * self.w.div_ceil(t)).max(1) as f64
    }
}

/// Copy tile (ty, tx) (side `t`) of the map (h, w) from `from` (same dims); `dst` holds the
/// output's padded rows from tile row `ty0`'s on.
pub(super) fn fill_tile(dst: &mut [f32], (ty, tx): (usize, usize), ty0: usize, (h, w): (usize, usize), t: usize, from: &Padded) {
    let c = from.c;
    let row = (w + 2) * c;
    let (x0, x1) = (t * tx, (t * (tx + 1)).min(w));
    for yy in t * ty..(t * (ty + 1)).min(h) {
        let at = (yy - t * ty0) * row + (x0 + 1) * c;
        let src = from.at(yy, x0);
        dst[at..at + (x1 - x0) * c].copy_from_slice(&from.data[src..src + (x1 - x0) * c]);
    }
}

/// The maps of a chain of ReLU convs on an all-zero input of (h, w, c): what a sparse forward
/// copies where its input's activity does not reach.
pub fn empty_maps<'a>(convs: impl IntoIterator<Item = &'a HostConv>, (h, w, c): (usize, usize, usize)) -> Vec<Padded> {
    let mut maps: Vec<Padded> = Vec::new();
    let zero = Padded::zeros(h, w, c);
    for conv in convs {
        let x = maps.last().unwrap_or(&zero);
        let (oh, ow) = conv.out_size(x);
        let y = conv.forward(x, Padded::zeros(oh, ow, conv.cout), Epilogue::Relu);
        maps.push(y);
    }
    maps
}

impl HostConv {
    /// relu(conv(x) + b) where `x`'s activity `act` reaches ([`Activity::through_conv`]), the
    /// other pixels copied from `empty` (this conv's output on the empty canvas, see
    /// [`empty_maps`]). `out` must have the output's dims and a zero border. Returns the output
    /// and its activity.
    pub fn forward_sparse(&self, x: &Padded, act: &Activity, empty: &Padded, mut out: Padded) -> (Padded, Activity) {
        let (oh, ow) = self.out_size(x);
        assert_eq!((out.h, out.w, out.c), (oh, ow, self.cout), "host engine: conv output dims");
        assert_eq!((empty.h, empty.w, empty.c), (oh, ow, self.cout), "host engine: the empty canvas's map");
        assert_eq!((act.h, act.w), (x.h, x.w), "host engine: the input's activity");
        let act = act.through_conv(self.k, self.stride);
        match (&self.wino, self.uses_winograd(x), self.stride) {
            (Some(u), true, _) if self.sparse_work(x, &act) < 1.0 => {
                winograd::forward_tiles(u, &self.b, x, &mut out, Epilogue::Relu, &act.tiles(winograd::TILE), empty)
            }
            (_, false, 2) => self.im2col_active(x, &mut out, &act, empty),
            _ => out = self.forward(x, out, Epilogue::Relu),
        }
        (out, act)
    }

    /// The fraction of its output a sparse forward on `x` computes when the output's activity is
    /// `act`: the Winograd tiles holding an active pixel (all of them, on the whole map's passes,
    /// above [`DENSE_ABOVE`]); the active pixels on the im2col path (stride 2); 1 on the direct
    /// stride-1 path (small maps: computed whole).
    pub fn sparse_work(&self, x: &Padded, act: &Activity) -> f64 {
        if self.wino.is_some() && self.uses_winograd(x) {
            let f = act.tile_fraction(winograd::TILE);
            if f > DENSE_ABOVE { 1.0 } else { f }
        } else if self.stride == 2 {
            act.fraction()
        } else {
            1.0
        }
    }

    /// The im2col path on the active output pixels only (by tasks of whole output rows), the
    /// others copied from `empty`.
    fn im2col_active(&self, x: &Padded, out: &mut Padded, act: &Activity, empty: &Padded) {
        let (cout, kk) = (self.cout, self.k * self.k * self.cin);
        let (ho, wo) = (out.h, out.w);
        let row = out.wp() * cout;
        let active = act.px.iter().filter(|&&a| a).count();
        let per_row = active.div_ceil(ho).max(1);
        // about 2 * TASK_ROWS active pixels per task, and at least 4 tasks per thread
        let rows_per_task = (2 * super::TASK_ROWS / per_row).min(ho.div_ceil(4 * rayon::current_num_threads())).max(1);
        out.data[row..row * (ho + 1)].par_chunks_mut(row * rows_per_task).enumerate().for_each(|(t, dst)| {
            let y0 = t * rows_per_task;
            let n = dst.len() / row;
            let pixels: Vec<(usize, usize)> =
                (y0..y0 + n).flat_map(|yo| (0..wo).map(move |xo| (yo, xo))).filter(|&(yo, xo)| act.px[yo * wo + xo]).collect();
            for r in 0..n {
                for xo in (0..wo).filter(|&xo| !act.px[(y0 + r) * wo + xo]) {
                    let src = empty.at(y0 + r, xo);
                    dst[r * row + (xo + 1) * cout..][..cout].copy_from_slice(&empty.data[src..src + cout]);
                }
            }
            if pixels.is_empty() {
                return;
            }
            let m = pixels.len();
            let (mut col, mut res) = TASK_BLOCKS.take();
            col.resize(m * kk, 0.0);
            res.resize(m * cout, 0.0);
            for (i, &p) in pixels.iter().enumerate() {
                self.gather(x, p, &mut col[i * kk..(i + 1) * kk]);
            }
            matmul((m, cout, kk), &mut res, View::rows(0, cout), false, &col, View::rows(0, kk), &self.w, View::rows(0, cout), Parallelism::None);
            for (i, &(yo, xo)) in pixels.iter().enumerate() {
                let d = &mut dst[(yo - y0) * row + (xo + 1) * cout..][..cout];
                Epilogue::Relu.apply(d, Some(&res[i * cout..(i + 1) * cout]), &self.b, 0);
            }
            TASK_BLOCKS.set((col, res));
        });
    }
}
