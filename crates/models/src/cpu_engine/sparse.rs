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
//!
//! The copies cost what the unreached part of a map weighs, most of it on the first block. A
//! caller that keeps one output map per conv from frame to frame passes what it wrote last time
//! ([`HostConv::forward_sparse`]'s `written`): only those pixels are copied back, the rest of the
//! map already holds the empty canvas's values.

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
        tile_share(&self.tiles(t), self.w.div_ceil(t))
    }
}

/// The fraction of tiles listed in `tiles` (per tile row, its active columns) of rows `tw` wide.
fn tile_share(tiles: &[Vec<usize>], tw: usize) -> f64 {
    tiles.iter().map(Vec::len).sum::<usize>() as f64 / (tiles.len() * tw).max(1) as f64
}

/// The pixels of `out` that `written` marks (all of them without it) and `computed` does not,
/// copied from `from` (same dims): what makes `out` the empty canvas's map outside `computed`.
fn restore(out: &mut Padded, from: &Padded, written: Option<&Activity>, computed: &Activity) {
    let (w, c) = (out.w, out.c);
    let row = out.wp() * c;
    out.data[row..row * (out.h + 1)].par_chunks_mut(row).enumerate().for_each(|(y, dst)| {
        let stale = |x: usize| written.is_none_or(|wr| wr.px[y * w + x]) && !computed.px[y * w + x];
        let mut x = 0;
        while x < w {
            if !stale(x) {
                x += 1;
                continue;
            }
            let x0 = x;
            while x < w && stale(x) {
                x += 1;
            }
            let src = from.at(y, x0);
            dst[(x0 + 1) * c..(x + 1) * c].copy_from_slice(&from.data[src..src + (x - x0) * c]);
        }
    });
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
    /// [`empty_maps`]). `out` must have the output's dims and a zero border; `written`: the pixels
    /// of `out` that may differ from `empty` (what this returned last time for this buffer),
    /// `None` for a buffer of unknown contents. Returns the output, its activity and the pixels
    /// it wrote.
    pub fn forward_sparse(&self, x: &Padded, act: &Activity, empty: &Padded, mut out: Padded, written: Option<&Activity>) -> (Padded, Activity, Activity) {
        let (oh, ow) = self.out_size(x);
        assert_eq!((out.h, out.w, out.c), (oh, ow, self.cout), "host engine: conv output dims");
        assert_eq!((empty.h, empty.w, empty.c), (oh, ow, self.cout), "host engine: the empty canvas's map");
        assert_eq!((act.h, act.w), (x.h, x.w), "host engine: the input's activity");
        assert!(written.is_none_or(|w| (w.h, w.w) == (oh, ow)), "host engine: the output's written pixels");
        let act = act.through_conv(self.k, self.stride);
        // the tile lists once: what decides the path is also what the path computes
        let t = winograd::TILE;
        let tiles = (self.wino.is_some() && self.uses_winograd(x)).then(|| act.tiles(t));
        let computed = match (&self.wino, &tiles, self.stride) {
            (Some(u), Some(tiles), _) if tile_share(tiles, ow.div_ceil(t)) <= DENSE_ABOVE => {
                let computed = Activity { h: oh, w: ow, px: (0..oh * ow).map(|p| tiles[p / ow / t].binary_search(&(p % ow / t)).is_ok()).collect() };
                restore(&mut out, empty, written, &computed);
                winograd::forward_tiles(u, &self.b, x, &mut out, Epilogue::Relu, tiles);
                computed
            }
            (_, None, 2) => {
                restore(&mut out, empty, written, &act);
                self.im2col_active(x, &mut out, &act);
                act.clone()
            }
            _ => {
                out = self.forward(x, out, Epilogue::Relu);
                Activity { h: oh, w: ow, px: vec![true; oh * ow] }
            }
        };
        (out, act, computed)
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
    /// others left as they are.
    fn im2col_active(&self, x: &Padded, out: &mut Padded, act: &Activity) {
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
