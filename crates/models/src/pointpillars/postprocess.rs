//! Anchors (AlignedAnchor3DRangeGenerator), box decoding (DeltaXYZWLHRBBoxCoder), the direction
//! classifier and mmdet3d's `box3d_multiclass_nms` with rotated BEV NMS, on the host in f32 as
//! mmdet3d computes them.

use super::config::PointPillarsConfig;
use geometry::{Box3d, Class, Det3d};

/// torch.linspace in f32 (the CPU kernel's two-sided formula).
fn linspace_f32(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps)
        .map(|i| if i < half { start + step * i as f32 } else { end - step * (steps - i - 1) as f32 })
        .collect()
}

/// Anchors [H * W * A, 7] (x, y, z_bottom, l, w, h, yaw) in mmdet3d's order: cell (h, w), then
/// class range, then rotation, so that row (h * W + w) * A + a lines up with the head's channel
/// groups a.
pub fn anchors(cfg: &PointPillarsConfig, h: usize, w: usize) -> Vec<[f32; 7]> {
    let nr = cfg.anchor_ranges.len();
    let nrot = cfg.anchor_rotations.len();
    let mut per_range = Vec::with_capacity(nr);
    for r in &cfg.anchor_ranges {
        let centres = |a: f32, b: f32, n: usize| {
            let mut c = linspace_f32(a, b, n + 1);
            let shift = (c[1] - c[0]) / 2.0;
            for v in c.iter_mut() {
                *v += shift;
            }
            c.truncate(n);
            c
        };
        per_range.push((centres(r[0], r[3], w), centres(r[1], r[4], h), centres(r[2], r[5], 1)[0]));
    }
    let mut out = Vec::with_capacity(h * w * nr * nrot);
    for yi in 0..h {
        for xi in 0..w {
            for (ri, (xs, ys, z)) in per_range.iter().enumerate() {
                let s = cfg.anchor_sizes[ri];
                for &rot in &cfg.anchor_rotations {
                    out.push([xs[xi], ys[yi], *z, s[0], s[1], s[2], rot]);
                }
            }
        }
    }
    out
}

/// DeltaXYZWLHRBBoxCoder.decode for one anchor.
pub fn decode(a: &[f32; 7], d: &[f32; 7]) -> [f32; 7] {
    let (xa, ya, za, wa, la, ha, ra) = (a[0], a[1], a[2], a[3], a[4], a[5], a[6]);
    let za = za + ha / 2.0;
    let diagonal = (la * la + wa * wa).sqrt();
    let xg = d[0] * diagonal + xa;
    let yg = d[1] * diagonal + ya;
    let zg = d[2] * ha + za;
    let wg = d[3].exp() * wa;
    let lg = d[4].exp() * la;
    let hg = d[5].exp() * ha;
    let rg = d[6] + ra;
    let zg = zg - hg / 2.0;
    [xg, yg, zg, wg, lg, hg, rg]
}

/// mmdet3d's `limit_period`.
pub fn limit_period(val: f32, offset: f32, period: f32) -> f32 {
    val - (val / period + offset).floor() * period
}

/// Head outputs read back to the host, in (C, H, W) layout of a batch of one.
#[derive(Debug, Clone)]
pub struct HeadMaps {
    pub cls_score: Vec<f32>,
    pub bbox_pred: Vec<f32>,
    pub dir_cls_pred: Vec<f32>,
    pub h: usize,
    pub w: usize,
}

/// A detection before conversion, as mmdet3d returns it (f32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawBox {
    pub bbox: [f32; 7],
    pub score: f32,
    pub label: usize,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `Base3DDenseHead._predict_by_feat_single` for one sample: sigmoid scores, top `nms_pre` anchors
/// by their best class score, decode, per-class rotated BEV NMS, top `max_num`, direction fix.
pub fn predict(cfg: &PointPillarsConfig, maps: &HeadMaps, anchors: &[[f32; 7]]) -> Vec<RawBox> {
    let k = cfg.num_classes;
    let a = cfg.anchors_per_cell();
    let hw = maps.h * maps.w;
    let n = hw * a;
    assert_eq!(anchors.len(), n, "anchors do not match the head's map");
    assert_eq!(maps.cls_score.len(), n * k);
    assert_eq!(maps.bbox_pred.len(), n * 7);
    assert_eq!(maps.dir_cls_pred.len(), n * 2);
    let score = |i: usize, c: usize| sigmoid(maps.cls_score[((i % a) * k + c) * hw + i / a]);
    let max_score = |i: usize| (0..k).map(|c| score(i, c)).fold(f32::NEG_INFINITY, f32::max);

    let mut chosen: Vec<usize> = (0..n).collect();
    if cfg.nms_pre > 0 && n > cfg.nms_pre {
        let ms: Vec<f32> = (0..n).map(max_score).collect();
        // topk: descending score, ties by index (torch leaves them unspecified). A total
        // order, so selecting the first nms_pre and sorting them is the full sort's prefix.
        let order = |i: &usize, j: &usize| ms[*j].total_cmp(&ms[*i]).then(i.cmp(j));
        chosen.select_nth_unstable_by(cfg.nms_pre - 1, order);
        chosen.truncate(cfg.nms_pre);
        chosen.sort_by(order);
    }

    struct Cand {
        bbox: [f32; 7],
        scores: Vec<f32>,
        dir: usize,
    }
    let cands: Vec<Cand> = chosen
        .iter()
        .map(|&i| {
            let (cell, ai) = (i / a, i % a);
            let mut d = [0.0f32; 7];
            for (j, dj) in d.iter_mut().enumerate() {
                *dj = maps.bbox_pred[(ai * 7 + j) * hw + cell];
            }
            let d0 = maps.dir_cls_pred[(ai * 2) * hw + cell];
            let d1 = maps.dir_cls_pred[(ai * 2 + 1) * hw + cell];
            Cand { bbox: decode(&anchors[i], &d), scores: (0..k).map(|c| score(i, c)).collect(), dir: usize::from(d1 > d0) }
        })
        .collect();

    let mut out: Vec<(RawBox, usize)> = Vec::new();
    for c in 0..k {
        let mut idx: Vec<usize> = (0..cands.len()).filter(|&i| cands[i].scores[c] > cfg.score_thr).collect();
        idx.sort_by(|&i, &j| cands[j].scores[c].total_cmp(&cands[i].scores[c]).then(i.cmp(&j)));
        let boxes: Vec<Box3d> = idx.iter().map(|&i| bev_box(&cands[i].bbox)).collect();
        let mut suppressed = vec![false; idx.len()];
        for p in 0..idx.len() {
            if suppressed[p] {
                continue;
            }
            let i = idx[p];
            out.push((RawBox { bbox: cands[i].bbox, score: cands[i].scores[c], label: c }, cands[i].dir));
            for q in p + 1..idx.len() {
                if !suppressed[q] && geometry::bev_iou(&boxes[p], &boxes[q]) >= cfg.nms_thr as f64 {
                    suppressed[q] = true;
                }
            }
        }
    }
    if out.len() > cfg.max_num {
        out.sort_by(|x, y| y.0.score.total_cmp(&x.0.score));
        out.truncate(cfg.max_num);
    }
    let pi = std::f32::consts::PI;
    out.into_iter()
        .map(|(mut b, dir)| {
            let rot = limit_period(b.bbox[6] - cfg.dir_offset, cfg.dir_limit_offset, pi);
            b.bbox[6] = rot + cfg.dir_offset + pi * dir as f32;
            b
        })
        .collect()
}

fn bev_box(b: &[f32; 7]) -> Box3d {
    Box3d { z: 0.0, h: 1.0, ..Box3d::from_f32(*b) }
}

impl RawBox {
    /// As the project's detection type: LiDAR frame, bottom centre, l = x_size, w = y_size.
    pub fn to_det3d(&self) -> Option<Det3d> {
        let b = &self.bbox;
        Some(Det3d {
            bbox: Box3d::from_f32(*b),
            class: Class::from_index(self.label)?,
            score: self.score as f64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stock_anchor_grid() {
        let cfg = PointPillarsConfig::kitti_3class();
        let [h, w] = cfg.head_size();
        assert_eq!((h, w), (248, 216));
        let an = anchors(&cfg, h, w);
        assert_eq!(an.len(), 248 * 216 * 6);
        // first cell: centre (0.16, -39.52); classes Ped, Ped, Cyc, Cyc, Car, Car
        assert!((an[0][0] - 0.16).abs() < 1e-5 && (an[0][1] + 39.52).abs() < 1e-4);
        assert_eq!(an[0][2], -0.6);
        assert_eq!(an[1][6], 1.57);
        assert_eq!(an[4][3..6], [3.9, 1.6, 1.56]);
        assert_eq!(an[4][2], -1.78);
        // next cell along x
        assert!((an[6][0] - 0.48).abs() < 1e-5 && an[6][1] == an[0][1]);
        // next row along y
        assert!((an[216 * 6][1] + 39.2).abs() < 1e-4);
    }

    #[test]
    fn decode_identity() {
        let a = [1.0, 2.0, -1.78, 1.6, 3.9, 1.56, 0.3];
        let b = decode(&a, &[0.0; 7]);
        for i in 0..7 {
            assert!((a[i] - b[i]).abs() < 1e-6, "{i}");
        }
    }

    #[test]
    fn limit_period_range() {
        for v in [-7.0f32, -3.2, -0.1, 0.0, 1.0, 3.2, 6.5] {
            let r = limit_period(v, 0.0, std::f32::consts::PI);
            assert!((0.0..std::f32::consts::PI + 1e-6).contains(&r), "{v} -> {r}");
        }
    }
}
