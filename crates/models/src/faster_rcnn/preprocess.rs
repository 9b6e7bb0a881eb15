//! mmdet's test-time image pipeline on the host: `Resize(scale, keep_ratio=True)` with mmcv's
//! cv2 bilinear resize, then `DetDataPreprocessor` (RGB, mean/std normalisation, zero padding of
//! the normalised image to a multiple of 32).
//!
//! The resize reproduces OpenCV's `resize(INTER_LINEAR)` on 8-bit images: 11-bit fixed-point
//! weights, an exact integer horizontal pass, and the vertical pass in the rounding of OpenCV's
//! 8-bit specialisation (its SIMD loop and its scalar tail compute the same).
//! Hand-written because no Rust crate reproduces OpenCV's rounding, and the parity test needs it
//! (the `image` crate's bilinear filter differs by several grey levels).

use super::config::{PAD_DIVISOR, PIXEL_MEAN, PIXEL_STD};

/// An 8-bit image, rows of interleaved channels (RGB for a KITTI PNG).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageU8 {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<u8>,
}

/// mmcv's `rescale_size` + mmdet's `Resize`: the output size and the per-axis scale factors
/// (w_scale, h_scale) that boxes are divided by afterwards.
pub fn rescale_size(width: usize, height: usize, scale: [usize; 2]) -> ((usize, usize), (f64, f64)) {
    let max_long = scale[0].max(scale[1]) as f64;
    let max_short = scale[0].min(scale[1]) as f64;
    let long = width.max(height) as f64;
    let short = width.min(height) as f64;
    let f = (max_long / long).min(max_short / short);
    // mmcv: int(w * scale_factor + 0.5)
    let nw = (width as f64 * f + 0.5) as usize;
    let nh = (height as f64 * f + 0.5) as usize;
    ((nw, nh), (nw as f64 / width as f64, nh as f64 / height as f64))
}

const COEF_BITS: i32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// OpenCV's `saturate_cast<short>(float)`: round half to even.
fn round_short(v: f32) -> i32 {
    v.round_ties_even() as i32
}

/// Source index and 11-bit weights (w0, w1) of each output position along one axis
/// (`(d + 0.5) * scale - 0.5` in double, cast to float).
fn axis_taps(n_out: usize, n_in: usize, clamp_edges: bool) -> Vec<(i64, i32, i32)> {
    let scale = 1.0 / (n_out as f64 / n_in as f64);
    (0..n_out)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            let mut fr = f - s as f32;
            if clamp_edges {
                // horizontal: OpenCV zeroes the fraction outside the image
                if s < 0 {
                    fr = 0.0;
                    s = 0;
                }
                if s >= n_in as i64 - 1 {
                    fr = 0.0;
                    s = n_in as i64 - 1;
                }
            }
            (s, round_short((1.0 - fr) * COEF_SCALE), round_short(fr * COEF_SCALE))
        })
        .collect()
}

/// `cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)` for 8-bit images.
pub fn resize_bilinear(img: &ImageU8, nw: usize, nh: usize) -> ImageU8 {
    let (w, h, cn) = (img.width, img.height, img.channels);
    let xt = axis_taps(nw, w, true);
    let yt = axis_taps(nh, h, false);
    let row_len = nw * cn;
    // horizontal pass of every source row, exact integers (pixel * 2048)
    let hrow = |y: usize| -> Vec<i32> {
        let src = &img.data[y * w * cn..(y + 1) * w * cn];
        let mut out = vec![0i32; row_len];
        for (dx, &(sx, a0, a1)) in xt.iter().enumerate() {
            let sx = sx as usize;
            for k in 0..cn {
                let v0 = src[sx * cn + k] as i32;
                let v1 = if sx + 1 < w { src[(sx + 1) * cn + k] as i32 } else { 0 };
                out[dx * cn + k] = if sx + 1 < w { v0 * a0 + v1 * a1 } else { v0 * (1 << COEF_BITS) };
            }
        }
        out
    };
    let rows: Vec<Vec<i32>> = (0..h).map(hrow).collect();
    let mut data = vec![0u8; nh * row_len];
    for (dy, &(sy, b0, b1)) in yt.iter().enumerate() {
        let clamp = |v: i64| v.clamp(0, h as i64 - 1) as usize;
        let (s0, s1) = (&rows[clamp(sy)], &rows[clamp(sy + 1)]);
        let dst = &mut data[dy * row_len..(dy + 1) * row_len];
        for x in 0..row_len {
            // OpenCV's 8-bit specialisation, the same in its SIMD loop and its scalar tail:
            // (v_mul_hi(S0 >> 4, b0) + v_mul_hi(S1 >> 4, b1) + 2) >> 2
            let v = ((((s0[x] >> 4) * b0) >> 16) + (((s1[x] >> 4) * b1) >> 16) + 2) >> 2;
            dst[x] = v.clamp(0, 255) as u8;
        }
    }
    ImageU8 { width: nw, height: nh, channels: cn, data }
}

/// The network's input: normalised RGB, channels first, zero-padded to multiples of 32.
pub struct NetInput {
    /// [3, padded_h, padded_w].
    pub data: Vec<f32>,
    pub padded_hw: (usize, usize),
    /// The resized image's (height, width): boxes are clipped to it.
    pub img_hw: (usize, usize),
    /// (w_scale, h_scale) of the resize.
    pub scale_factor: (f64, f64),
}

/// Normalise and pad an already resized RGB image.
pub fn normalise_and_pad(resized: &ImageU8, scale_factor: (f64, f64)) -> NetInput {
    let (w, h) = (resized.width, resized.height);
    let ph = h.div_ceil(PAD_DIVISOR) * PAD_DIVISOR;
    let pw = w.div_ceil(PAD_DIVISOR) * PAD_DIVISOR;
    let mut data = vec![0.0f32; 3 * ph * pw];
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let v = resized.data[(y * w + x) * resized.channels + c] as f32;
                data[(c * ph + y) * pw + x] = (v - PIXEL_MEAN[c]) / PIXEL_STD[c];
            }
        }
    }
    NetInput { data, padded_hw: (ph, pw), img_hw: (h, w), scale_factor }
}

/// The whole pipeline on an RGB image.
pub fn prepare(img: &ImageU8, scale: [usize; 2]) -> (ImageU8, NetInput) {
    let ((nw, nh), sf) = rescale_size(img.width, img.height, scale);
    let resized = resize_bilinear(img, nw, nh);
    let input = normalise_and_pad(&resized, sf);
    (resized, input)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_sizes_follow_mmcv() {
        // 1242 x 375 at the release's (1333, 800): 1333 x 402
        let ((w, h), (sx, sy)) = rescale_size(1242, 375, [1333, 800]);
        assert_eq!((w, h), (1333, 402));
        assert!((sx - 1333.0 / 1242.0).abs() < 1e-12 && (sy - 402.0 / 375.0).abs() < 1e-12);
        assert_eq!(rescale_size(400, 200, [480, 288]).0, (480, 240));
    }

    #[test]
    fn same_size_resize_is_the_identity() {
        let data: Vec<u8> = (0..5 * 7 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let img = ImageU8 { width: 7, height: 5, channels: 3, data };
        assert_eq!(resize_bilinear(&img, 7, 5), img);
    }
}
