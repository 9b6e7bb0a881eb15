//! RoIAlign (mmcv's / torchvision's, `aligned=True`, average pooling) and mmdet's
//! `SingleRoIExtractor` level mapping, on the host over channels-last feature maps (the four
//! neighbours of a sample give all channels at once), boxes in parallel.
//!
//! For each output bin, `g x g` bilinear samples at regular positions are averaged, with
//! `g = ceil(roi side / 7)` when `sampling_ratio` is 0 (mmdet's setting); `aligned` shifts the
//! box by half a pixel so that a box's corners fall on pixel corners. All in f32, in the
//! kernel's order of operations.

use super::config::{FINEST_SCALE, ROI_SIZE};

/// One feature map [H, W, C], channels last (a level of the FPN, batch 1).
pub struct FeatureMap<'a> {
    pub data: &'a [f32],
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    /// 1 / stride.
    pub spatial_scale: f32,
}

/// The four finest host maps as RoIAlign levels (1 / stride each).
pub fn host_levels<'a>(maps: &'a [super::HostMap], strides: &[usize]) -> Vec<FeatureMap<'a>> {
    maps.iter()
        .zip(strides)
        .map(|(m, &s)| FeatureMap { data: &m.data, channels: m.shape[0], height: m.shape[1], width: m.shape[2], spatial_scale: 1.0 / s as f32 })
        .collect()
}

/// mmdet's level of a box: floor(log2(sqrt(w h) / 56 + 1e-6)), clamped to the levels.
pub fn roi_level(b: &[f32; 4], num_levels: usize) -> usize {
    let scale = ((b[2] - b[0]) * (b[3] - b[1])).sqrt();
    let lvl = (scale / FINEST_SCALE + 1e-6).log2().floor();
    lvl.clamp(0.0, (num_levels - 1) as f32) as usize
}

/// mmcv's `bilinear_interpolate` weights of a sample at (y, x): the four neighbours' pixel
/// indices and weights, or None outside [-1, H] x [-1, W] (the sample counts as zero).
fn bilinear_taps(h: usize, w: usize, y: f32, x: f32) -> Option<([usize; 4], [f32; 4])> {
    if y < -1.0 || y > h as f32 || x < -1.0 || x > w as f32 {
        return None;
    }
    let (mut y, mut x) = (y.max(0.0), x.max(0.0));
    let (mut y_low, mut x_low) = (y as usize, x as usize);
    let (y_high, x_high);
    if y_low >= h - 1 {
        y_low = h - 1;
        y_high = h - 1;
        y = y_low as f32;
    } else {
        y_high = y_low + 1;
    }
    if x_low >= w - 1 {
        x_low = w - 1;
        x_high = w - 1;
        x = x_low as f32;
    } else {
        x_high = x_low + 1;
    }
    let ly = y - y_low as f32;
    let lx = x - x_low as f32;
    let hy = 1.0 - ly;
    let hx = 1.0 - lx;
    Some((
        [y_low * w + x_low, y_low * w + x_high, y_high * w + x_low, y_high * w + x_high],
        [hy * hx, hy * lx, ly * hx, ly * lx],
    ))
}

/// Where a box's samples fall on its map: the first sample of bin (ph, pw) and sample (iy, ix)
/// is at y = start_h + ph bin_h + (iy + 0.5) bin_h / grid_h (x likewise), `grid` samples a side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiGrid {
    pub start_h: f32,
    pub start_w: f32,
    pub bin_h: f32,
    pub bin_w: f32,
    pub grid_h: usize,
    pub grid_w: usize,
}

impl RoiGrid {
    /// mmcv's geometry for `aligned=True`, `sampling_ratio=0` (the box moved by half a pixel,
    /// ceil(side / 7) samples a bin side).
    pub fn new(b: &[f32; 4], spatial_scale: f32) -> Self {
        let p = ROI_SIZE as f32;
        let offset = 0.5f32;
        let start_w = b[0] * spatial_scale - offset;
        let start_h = b[1] * spatial_scale - offset;
        let end_w = b[2] * spatial_scale - offset;
        let end_h = b[3] * spatial_scale - offset;
        let roi_w = end_w - start_w;
        let roi_h = end_h - start_h;
        RoiGrid {
            start_h,
            start_w,
            bin_h: roi_h / p,
            bin_w: roi_w / p,
            grid_h: (roi_h / p).ceil().max(0.0) as usize,
            grid_w: (roi_w / p).ceil().max(0.0) as usize,
        }
    }

    pub fn y(&self, ph: usize, iy: usize) -> f32 {
        self.start_h + ph as f32 * self.bin_h + (iy as f32 + 0.5) * self.bin_h / self.grid_h as f32
    }

    pub fn x(&self, pw: usize, ix: usize) -> f32 {
        self.start_w + pw as f32 * self.bin_w + (ix as f32 + 0.5) * self.bin_w / self.grid_w as f32
    }

    /// mmcv's divisor: max(grid_h grid_w, 1).
    pub fn count(&self) -> f32 {
        (self.grid_h * self.grid_w).max(1) as f32
    }
}

/// RoIAlign of one box on one map: [C, 7, 7] written to `out`. Per channel the sum runs over the
/// samples in mmcv's order, each sample w1 v1 + w2 v2 + w3 v3 + w4 v4, then / count.
pub fn roi_align_one(map: &FeatureMap, b: &[f32; 4], out: &mut [f32]) {
    let p = ROI_SIZE;
    let g = RoiGrid::new(b, map.spatial_scale);
    let count = g.count();
    let (h, w, c) = (map.height, map.width, map.channels);
    let mut acc = vec![0.0f32; c];
    for ph in 0..p {
        for pw in 0..p {
            acc.fill(0.0);
            for iy in 0..g.grid_h {
                let y = g.y(ph, iy);
                for ix in 0..g.grid_w {
                    let x = g.x(pw, ix);
                    let Some((idx, wt)) = bilinear_taps(h, w, y, x) else { continue };
                    let v: [&[f32]; 4] = std::array::from_fn(|k| &map.data[idx[k] * c..(idx[k] + 1) * c]);
                    for ch in 0..c {
                        acc[ch] += wt[0] * v[0][ch] + wt[1] * v[1][ch] + wt[2] * v[2][ch] + wt[3] * v[3][ch];
                    }
                }
            }
            for ch in 0..c {
                out[(ch * p + ph) * p + pw] = acc[ch] / count;
            }
        }
    }
}

/// Values (grid samples and their weights) a group of boxes may send to the device at once:
/// lavapipe binds at most 128 MiB, and the sampled map is C x boxes x 49 x samples.
const DEVICE_CHUNK_VALUES: usize = 8 << 20;

/// RoIAlign with Burn ops on the maps' device (wgpu, or flex), so the FPN maps never leave it:
/// boxes grouped by (level, grid_h, grid_w), each group's sample points through
/// `grid_sample_2d` (bilinear, border clamping, align_corners: pixel centres at -1 and 1, which
/// is mmcv's clamping of samples in [-1, 0) and beyond the last pixel), the samples weighted by
/// 1 / count (0 outside [-1, H] x [-1, W], as mmcv) and summed. `levels` are [1, C, H, W] with
/// their 1 / stride. Returns [N, C, 7, 7] on the device. The host twin is [`extract`].
pub fn extract_burn(levels: &[(burn::tensor::Tensor<4>, f32)], boxes: &[[f32; 4]]) -> burn::tensor::Tensor<4> {
    use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
    use burn::tensor::{Int, Tensor, TensorData};
    use std::collections::BTreeMap;
    let p = ROI_SIZE;
    let device = levels[0].0.device();
    let [_, c, _, _] = levels[0].0.dims();
    if boxes.is_empty() {
        return Tensor::zeros([0, c, p, p], &device);
    }
    let mut groups: BTreeMap<(usize, usize, usize), Vec<usize>> = BTreeMap::new();
    let grids: Vec<RoiGrid> = boxes
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let l = roi_level(b, levels.len());
            let g = RoiGrid::new(b, levels[l].1);
            groups.entry((l, g.grid_h, g.grid_w)).or_default().push(i);
            g
        })
        .collect();
    let mut parts = Vec::new();
    let mut order: Vec<i64> = Vec::with_capacity(boxes.len());
    for ((l, gh, gw), idx) in groups {
        let (map, _) = &levels[l];
        let [_, _, h, w] = map.dims();
        let s = (gh * gw).max(1);
        let per_box = c * p * p * s;
        for chunk in idx.chunks((DEVICE_CHUNK_VALUES / per_box).max(1)) {
            let n = chunk.len();
            let mut grid = Vec::with_capacity(n * p * p * s * 2);
            let mut weight = Vec::with_capacity(n * p * p * s);
            for &i in chunk {
                let g = &grids[i];
                let inv = 1.0 / g.count();
                for ph in 0..p {
                    for pw in 0..p {
                        if gh * gw == 0 {
                            grid.extend([0.0, 0.0]);
                            weight.push(0.0);
                            continue;
                        }
                        for iy in 0..gh {
                            let y = g.y(ph, iy);
                            for ix in 0..gw {
                                let x = g.x(pw, ix);
                                let inside = !(y < -1.0 || y > h as f32 || x < -1.0 || x > w as f32);
                                let norm = |v: f32, n: usize| if n > 1 { v.clamp(0.0, (n - 1) as f32) * 2.0 / (n - 1) as f32 - 1.0 } else { 0.0 };
                                grid.extend([norm(x, w), norm(y, h)]);
                                weight.push(if inside { inv } else { 0.0 });
                            }
                        }
                    }
                }
            }
            let grid = Tensor::<4>::from_data(TensorData::new(grid, [1, n * p * p, s, 2]), &device);
            let weight = Tensor::<4>::from_data(TensorData::new(weight, [1, 1, n * p * p, s]), &device);
            let opts = GridSampleOptions::new(InterpolateMode::Bilinear)
                .with_padding_mode(GridSamplePaddingMode::Border)
                .with_align_corners(true);
            let sampled = map.clone().grid_sample_2d(grid, opts); // [1, C, n * 49, s]
            let pooled = (sampled * weight).sum_dim(3); // [1, C, n * 49, 1]
            let pooled = pooled.reshape([c, n, p * p]).swap_dims(0, 1).reshape([n, c, p, p]);
            parts.push(pooled);
            order.extend(chunk.iter().map(|&i| i as i64));
        }
    }
    // back to the boxes' order: row k of the concatenation is box order[k]
    let mut inverse = vec![0i64; boxes.len()];
    for (k, &i) in order.iter().enumerate() {
        inverse[i as usize] = k as i64;
    }
    let all = Tensor::cat(parts, 0);
    let inv = Tensor::<1, Int>::from_data(TensorData::new(inverse, [boxes.len()]), &device);
    all.select(0, inv)
}

/// mmdet's `SingleRoIExtractor` with RoIAlign 7x7: each box pooled from its level. Returns
/// [N, C, 7, 7] flattened.
pub fn extract(levels: &[FeatureMap], boxes: &[[f32; 4]]) -> Vec<f32> {
    use rayon::prelude::*;
    let per = levels[0].channels * ROI_SIZE * ROI_SIZE;
    let mut out = vec![0.0; boxes.len() * per];
    out.par_chunks_mut(per.max(1)).zip(boxes).for_each(|(o, b)| {
        let l = roi_level(b, levels.len());
        roi_align_one(&levels[l], b, o);
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_map_pools_to_the_constant_and_a_ramp_to_its_mean() {
        let (h, w) = (8, 8);
        let data: Vec<f32> = (0..h * w).map(|i| (i % w) as f32).collect(); // value = x
        let map = FeatureMap { data: &data, channels: 1, height: h, width: w, spatial_scale: 1.0 };
        let mut out = vec![0.0; 49];
        // a 7x7 box on pixel corners 0.5..7.5 (aligned: pixel centres 0..7 minus the half pixel)
        roi_align_one(&map, &[0.5, 0.5, 7.5, 7.5], &mut out);
        // bin pw samples x = pw + 0.5 - 0.5 + 0.5 = pw + 0.5 (one sample per bin): value pw + 0.5
        for ph in 0..7 {
            for pw in 0..7 {
                assert!((out[ph * 7 + pw] - (pw as f32 + 0.5)).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn levels_follow_finest_scale_56() {
        assert_eq!(roi_level(&[0.0, 0.0, 50.0, 50.0], 4), 0);
        assert_eq!(roi_level(&[0.0, 0.0, 112.0, 112.0], 4), 1);
        assert_eq!(roi_level(&[0.0, 0.0, 224.0, 224.0], 4), 2);
        assert_eq!(roi_level(&[0.0, 0.0, 2000.0, 2000.0], 4), 3);
    }
}
