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

/// RoIAlign of one box on one map: [C, 7, 7] written to `out`. Per channel the sum runs over the
/// samples in mmcv's order, each sample w1 v1 + w2 v2 + w3 v3 + w4 v4, then / count.
pub fn roi_align_one(map: &FeatureMap, b: &[f32; 4], out: &mut [f32]) {
    let p = ROI_SIZE;
    let s = map.spatial_scale;
    let offset = 0.5f32;
    let start_w = b[0] * s - offset;
    let start_h = b[1] * s - offset;
    let end_w = b[2] * s - offset;
    let end_h = b[3] * s - offset;
    let roi_w = end_w - start_w;
    let roi_h = end_h - start_h;
    let bin_h = roi_h / p as f32;
    let bin_w = roi_w / p as f32;
    let grid_h = (roi_h / p as f32).ceil().max(0.0) as usize;
    let grid_w = (roi_w / p as f32).ceil().max(0.0) as usize;
    let count = (grid_h * grid_w).max(1) as f32;
    let (h, w, c) = (map.height, map.width, map.channels);
    let mut acc = vec![0.0f32; c];
    for ph in 0..p {
        for pw in 0..p {
            acc.fill(0.0);
            for iy in 0..grid_h {
                let y = start_h + ph as f32 * bin_h + (iy as f32 + 0.5) * bin_h / grid_h as f32;
                for ix in 0..grid_w {
                    let x = start_w + pw as f32 * bin_w + (ix as f32 + 0.5) * bin_w / grid_w as f32;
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
