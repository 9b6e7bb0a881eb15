//! Host-side box arithmetic of mmdet's two stages, in f32 and in mmdet's order of operations:
//! anchors, delta decoding, the batched (offset) NMS and mmcv's soft-NMS.
//!
//! Boxes are `[x1, y1, x2, y2]` in pixels of the resized image (no +1 on widths: mmdet 3's
//! `offset=0`).

use super::config::{NmsConfig, WH_RATIO_CLIP};

pub type Box4 = [f32; 4];

/// mmdet's `AnchorGenerator` base anchors of one level (centre offset 0): for each ratio (outer)
/// and scale (inner), w = stride * scale / sqrt(ratio), h = stride * scale * sqrt(ratio).
pub fn base_anchors(stride: usize, ratios: &[f32], scales: &[f32]) -> Vec<Box4> {
    let base = stride as f32;
    let mut out = Vec::with_capacity(ratios.len() * scales.len());
    for &r in ratios {
        let h_ratio = r.sqrt();
        let w_ratio = 1.0 / h_ratio;
        for &s in scales {
            let ws = base * w_ratio * s;
            let hs = base * h_ratio * s;
            out.push([-0.5 * ws, -0.5 * hs, 0.5 * ws, 0.5 * hs]);
        }
    }
    out
}

/// All anchors of a level of `h x w` locations, location-major (index (y * w + x) * A + a), the
/// order of the RPN's outputs after mmdet's permute(1, 2, 0).
pub fn grid_anchors(base: &[Box4], stride: usize, h: usize, w: usize) -> Vec<Box4> {
    let mut out = Vec::with_capacity(h * w * base.len());
    for y in 0..h {
        let sy = (y * stride) as f32;
        for x in 0..w {
            let sx = (x * stride) as f32;
            for b in base {
                out.push([b[0] + sx, b[1] + sy, b[2] + sx, b[3] + sy]);
            }
        }
    }
    out
}

/// DeltaXYWHBBoxCoder's decode (means 0), clipped to `max_hw` = (height, width) of the resized
/// image.
pub fn decode(roi: Box4, delta: [f32; 4], stds: [f32; 4], max_hw: (f32, f32)) -> Box4 {
    let max_ratio = WH_RATIO_CLIP.ln().abs() as f32;
    let d: [f32; 4] = std::array::from_fn(|k| delta[k] * stds[k] + 0.0);
    let px = (roi[0] + roi[2]) * 0.5;
    let py = (roi[1] + roi[3]) * 0.5;
    let pw = roi[2] - roi[0];
    let ph = roi[3] - roi[1];
    let dw = d[2].clamp(-max_ratio, max_ratio);
    let dh = d[3].clamp(-max_ratio, max_ratio);
    let gx = px + pw * d[0];
    let gy = py + ph * d[1];
    let gw = pw * dw.exp();
    let gh = ph * dh.exp();
    let (mh, mw) = max_hw;
    [
        (gx - gw * 0.5).clamp(0.0, mw),
        (gy - gh * 0.5).clamp(0.0, mh),
        (gx + gw * 0.5).clamp(0.0, mw),
        (gy + gh * 0.5).clamp(0.0, mh),
    ]
}

fn area(b: &Box4) -> f32 {
    (b[2] - b[0]) * (b[3] - b[1])
}

/// mmcv's IoU of two boxes (offset 0), given their areas.
fn iou(a: &Box4, area_a: f32, b: &Box4, area_b: f32) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    inter / (area_a + area_b - inter)
}

/// Indices sorted by descending score; equal scores keep their index order.
fn order_desc(scores: &[f32]) -> Vec<usize> {
    let mut o: Vec<usize> = (0..scores.len()).collect();
    o.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    o
}

/// mmcv's `nms` (nms_cpu): in descending score order, a box is suppressed by a kept box when
/// their IoU is above `iou_threshold`. Returns the kept indices in score order.
pub fn nms(boxes: &[Box4], scores: &[f32], iou_threshold: f32) -> Vec<usize> {
    let order = order_desc(scores);
    let areas: Vec<f32> = boxes.iter().map(area).collect();
    let mut alive = vec![true; order.len()];
    let mut keep = Vec::new();
    for oi in 0..order.len() {
        if !alive[oi] {
            continue;
        }
        let i = order[oi];
        keep.push(i);
        for oj in oi + 1..order.len() {
            if alive[oj] && iou(&boxes[i], areas[i], &boxes[order[oj]], areas[order[oj]]) > iou_threshold {
                alive[oj] = false;
            }
        }
    }
    keep
}

/// mmcv's `soft_nms` (softnms_cpu), step for step: for slot i = 0, 1, ... the highest remaining
/// score (the first on ties) is swapped into slot i; every later box's score is multiplied by
/// its weight (linear: 1 - IoU when IoU >= threshold; gaussian: exp(-IoU^2 / sigma); naive: 0
/// when IoU >= threshold); a box whose score falls under `min_score` is replaced by the last box,
/// which is then examined in that slot. Returns (original index, decayed score) in selection order.
pub fn soft_nms(boxes: &[Box4], scores: &[f32], cfg: &NmsConfig) -> Vec<(usize, f32)> {
    let areas: Vec<f32> = boxes.iter().map(area).collect();
    let mut sc: Vec<f32> = scores.to_vec();
    let mut ind: Vec<usize> = (0..boxes.len()).collect();
    let mut n = ind.len();
    let mut out = Vec::new();
    let mut i = 0;
    while i < n {
        let mut mp = i;
        for p in i + 1..n {
            if sc[mp] < sc[p] {
                mp = p;
            }
        }
        sc.swap(i, mp);
        ind.swap(i, mp);
        out.push((ind[i], sc[i]));
        let mut pos = i + 1;
        while pos < n {
            let ovr = iou(&boxes[ind[i]], areas[ind[i]], &boxes[ind[pos]], areas[ind[pos]]);
            let weight = match cfg.method.as_str() {
                "naive" => {
                    if ovr >= cfg.iou_threshold {
                        0.0
                    } else {
                        1.0
                    }
                }
                "gaussian" => (-(ovr * ovr) / cfg.sigma).exp(),
                _ => {
                    if ovr >= cfg.iou_threshold {
                        1.0 - ovr
                    } else {
                        1.0
                    }
                }
            };
            sc[pos] *= weight;
            if sc[pos] < cfg.min_score {
                let last = n - 1;
                sc[pos] = sc[last];
                ind[pos] = ind[last];
                n -= 1;
            } else {
                pos += 1;
            }
        }
        i += 1;
    }
    out
}

/// The boxes of mmcv's `batched_nms` (fewer than 10,000): each shifted by `group * (max
/// coordinate + 1)` in f32, so that groups never overlap.
pub fn shifted_for_groups(boxes: &[Box4], groups: &[usize]) -> Vec<Box4> {
    let max_coord = boxes.iter().flat_map(|b| b.iter().copied()).fold(f32::NEG_INFINITY, f32::max);
    boxes
        .iter()
        .zip(groups)
        .map(|(b, &g)| {
            let off = g as f32 * (max_coord + 1.0);
            [b[0] + off, b[1] + off, b[2] + off, b[3] + off]
        })
        .collect()
}

/// mmcv's `batched_nms`: one NMS (or soft-NMS) on the group-shifted boxes. Returns (index,
/// score) in the NMS's output order; soft-NMS's scores are the decayed ones.
pub fn batched_nms(boxes: &[Box4], scores: &[f32], groups: &[usize], cfg: &NmsConfig) -> Vec<(usize, f32)> {
    if boxes.is_empty() {
        return Vec::new();
    }
    suppress(&shifted_for_groups(boxes, groups), scores, cfg)
}

/// The configured suppression on (already shifted) boxes.
pub fn suppress(shifted: &[Box4], scores: &[f32], cfg: &NmsConfig) -> Vec<(usize, f32)> {
    if cfg.kind == "soft_nms" {
        soft_nms(shifted, scores, cfg)
    } else {
        nms(shifted, scores, cfg.iou_threshold).into_iter().map(|i| (i, scores[i])).collect()
    }
}


#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(kind: &str, thr: f32) -> NmsConfig {
        serde_json::from_str(&format!(r#"{{"type": "{kind}", "iou_threshold": {thr}}}"#)).unwrap()
    }

    #[test]
    fn base_anchors_follow_mmdet() {
        // stride 4, ratio 1, scale 8: a 32x32 square centred on the origin
        assert_eq!(base_anchors(4, &[1.0], &[8.0]), vec![[-16.0, -16.0, 16.0, 16.0]]);
        // ratio 2 (h/w): h = 32 sqrt 2, w = 32 / sqrt 2
        let a = base_anchors(4, &[2.0], &[8.0])[0];
        assert!(((a[3] - a[1]) / (a[2] - a[0]) - 2.0).abs() < 1e-5);
        let g = grid_anchors(&base_anchors(8, &[0.5, 1.0], &[1.0]), 8, 2, 3);
        assert_eq!(g.len(), 12);
        // location (y 1, x 2), second anchor
        assert_eq!(g[(3 + 2) * 2 + 1], [16.0 - 4.0, 8.0 - 4.0, 16.0 + 4.0, 8.0 + 4.0]);
    }

    #[test]
    fn decode_is_mmdets_delta2bbox() {
        // the example of mmdet's delta2bbox docstring, max_shape (32, 32)
        let rois = [[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0], [5.0, 5.0, 5.0, 5.0]];
        let deltas = [[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 2.0, -1.0], [0.7, -1.9, -0.5, 0.3]];
        let want = [
            [0.0, 0.0, 1.0, 1.0],
            [0.1409, 0.1409, 2.8591, 2.8591],
            [0.0, 0.3161, 4.1945, 0.6839],
            [5.0, 5.0, 5.0, 5.0],
        ];
        for ((r, d), w) in rois.iter().zip(&deltas).zip(&want) {
            let got = decode(*r, *d, [1.0; 4], (32.0, 32.0));
            for k in 0..4 {
                assert!((got[k] - w[k]).abs() < 1e-4, "{got:?} vs {w:?}");
            }
        }
    }

    #[test]
    fn nms_suppresses_strictly_above_the_threshold() {
        // IoU of the first two: 50 / 150 = 1/3
        let boxes = [[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0]];
        let scores = [0.9, 0.8, 0.7];
        assert_eq!(nms(&boxes, &scores, 1.0 / 3.0), vec![0, 1, 2]);
        assert_eq!(nms(&boxes, &scores, 0.3), vec![0, 2]);
    }

    #[test]
    fn soft_nms_decays_at_or_above_the_threshold_and_drops_under_min_score() {
        let boxes = [[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]];
        let scores = [0.9, 0.8, 0.5, 0.6];
        let out = soft_nms(&boxes, &scores, &cfg("soft_nms", 1.0 / 3.0));
        // box 1 at IoU exactly 1/3 is decayed (>=): 0.8 * (1 - 1/3); box 2 (IoU 1) goes to 0 and
        // is dropped, box 3 takes its slot
        let idx: Vec<usize> = out.iter().map(|o| o.0).collect();
        assert_eq!(idx, vec![0, 3, 1]);
        assert!((out[2].1 - 0.8 * (1.0 - 1.0 / 3.0)).abs() < 1e-6);
        assert_eq!(out[1].1, 0.6);
    }

    #[test]
    fn batched_nms_keeps_groups_apart() {
        let boxes = [[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]];
        let out = batched_nms(&boxes, &[0.9, 0.8], &[0, 1], &cfg("nms", 0.5));
        assert_eq!(out.len(), 2);
        let out = batched_nms(&boxes, &[0.9, 0.8], &[1, 1], &cfg("nms", 0.5));
        assert_eq!(out, vec![(0, 0.9)]);
    }
}
