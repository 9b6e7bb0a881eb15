//! The baseline: the devkit's `eval_class` / `cleanData` / `computeStatistics` transcribed loop
//! for loop, single-threaded, over dense overlap matrices (every detection against every
//! ground-truth object, DontCare included, no pruning), computed once per frame and metric.

#![allow(clippy::needless_range_loop)] // a loop-for-loop transcription of the devkit

use super::overlap::{box3d_from_inter, footprint, footprint_intersection, ground_from_inter, image_overlap};
use super::*;

const NO_DETECTION: f64 = -10000000.0;

/// Per frame and metric: `iou[i * n_det + j]` (union) and `rel[i * n_det + j]` (relative to the
/// detection), `i` over all ground-truth objects.
pub(crate) struct Dense {
    iou: [Vec<f64>; 3],
    rel: [Vec<f64>; 3],
}

pub(crate) fn prepare(frames: &[EvalFrame]) -> Vec<Dense> {
    frames
        .iter()
        .map(|f| {
            let mut d = Dense { iou: Default::default(), rel: Default::default() };
            for g in &f.gt {
                let gf = footprint(g);
                for det in &f.det {
                    let df = footprint(det);
                    let inter = footprint_intersection(&df, &gf);
                    d.iou[0].push(image_overlap(det, g, false));
                    d.rel[0].push(image_overlap(det, g, true));
                    d.iou[1].push(ground_from_inter(inter, &df, &gf, false));
                    d.rel[1].push(ground_from_inter(inter, &df, &gf, true));
                    d.iou[2].push(box3d_from_inter(inter, &df, &gf, false));
                    d.rel[2].push(box3d_from_inter(inter, &df, &gf, true));
                }
            }
            d
        })
        .collect()
}

struct Clean {
    ignored_gt: Vec<i32>,
    dc: Vec<usize>,
    ignored_det: Vec<i32>,
}

fn clean_data(u: &Unit, f: &EvalFrame, n_gt: &mut i64) -> Clean {
    let mut c = Clean { ignored_gt: Vec::new(), dc: Vec::new(), ignored_det: Vec::new() };
    for g in &f.gt {
        let height = g.bbox.y2 - g.bbox.y1;
        let v = ignored_gt(gt_valid_class(&g.kind, u.class), height, g.occluded, g.truncated, u.difficulty);
        if v == 0 {
            *n_gt += 1;
        }
        c.ignored_gt.push(v);
    }
    for (i, g) in f.gt.iter().enumerate() {
        if g.kind.eq_ignore_ascii_case("DontCare") {
            c.dc.push(i);
        }
    }
    for d in &f.det {
        let is_class = d.kind.eq_ignore_ascii_case(u.class.name());
        c.ignored_det.push(ignored_det(is_class, det_height(d), u.difficulty));
    }
    c
}

#[allow(clippy::too_many_arguments)]
fn compute_statistics(
    u: &Unit,
    f: &EvalFrame,
    m: &Dense,
    c: &Clean,
    compute_fp: bool,
    compute_aos: bool,
    thresh: f64,
    v: &mut Vec<f64>,
) -> Pr {
    let g = u.geo as usize;
    let nd = f.det.len();
    let score = |j: usize| f.det[j].score.unwrap_or(1.0);
    let mut stat = Pr::default();
    let mut delta = Vec::new();
    let mut assigned = vec![false; nd];
    let mut ignored_threshold = vec![false; nd];
    if compute_fp {
        for j in 0..nd {
            if score(j) < thresh {
                ignored_threshold[j] = true;
            }
        }
    }
    for i in 0..f.gt.len() {
        if c.ignored_gt[i] == -1 {
            continue;
        }
        let mut det_idx: i64 = -1;
        let mut valid_detection = NO_DETECTION;
        let mut max_overlap = 0.0;
        let mut assigned_ignored_det = false;
        for j in 0..nd {
            if c.ignored_det[j] == -1 || assigned[j] || ignored_threshold[j] {
                continue;
            }
            let overlap = m.iou[g][i * nd + j];
            if !compute_fp && overlap > u.thr && score(j) > valid_detection {
                det_idx = j as i64;
                valid_detection = score(j);
            } else if compute_fp
                && overlap > u.thr
                && (overlap > max_overlap || assigned_ignored_det)
                && c.ignored_det[j] == 0
            {
                max_overlap = overlap;
                det_idx = j as i64;
                valid_detection = 1.0;
                assigned_ignored_det = false;
            } else if compute_fp && overlap > u.thr && valid_detection == NO_DETECTION && c.ignored_det[j] == 1 {
                det_idx = j as i64;
                valid_detection = 1.0;
                assigned_ignored_det = true;
            }
        }
        if valid_detection == NO_DETECTION && c.ignored_gt[i] == 0 {
            stat.fn_ += 1;
        } else if valid_detection != NO_DETECTION && (c.ignored_gt[i] == 1 || c.ignored_det[det_idx as usize] == 1) {
            assigned[det_idx as usize] = true;
        } else if valid_detection != NO_DETECTION {
            let j = det_idx as usize;
            stat.tp += 1;
            v.push(score(j));
            if compute_aos {
                delta.push(f.gt[i].alpha - f.det[j].alpha);
            }
            assigned[j] = true;
        }
    }
    if compute_fp {
        for j in 0..nd {
            if !(assigned[j] || c.ignored_det[j] == -1 || c.ignored_det[j] == 1 || ignored_threshold[j]) {
                stat.fp += 1;
            }
        }
        let mut nstuff = 0;
        for &i in &c.dc {
            for j in 0..nd {
                if assigned[j] || c.ignored_det[j] == -1 || c.ignored_det[j] == 1 || ignored_threshold[j] {
                    continue;
                }
                if m.rel[g][i * nd + j] > u.thr {
                    assigned[j] = true;
                    nstuff += 1;
                }
            }
        }
        stat.fp -= nstuff;
        if compute_aos {
            let mut tmp = vec![0.0; stat.fp as usize];
            for d in &delta {
                tmp.push((1.0 + f64::cos(*d)) / 2.0);
            }
            stat.similarity = if stat.tp > 0 || stat.fp > 0 { tmp.iter().fold(0.0, |a, b| a + b) } else { -1.0 };
        }
    }
    stat
}

pub(crate) fn eval_unit(frames: &[EvalFrame], dense: &[Dense], u: &Unit) -> UnitCurves {
    let mut n_gt = 0i64;
    let mut v = Vec::new();
    let mut cleaned = Vec::with_capacity(frames.len());
    for (f, m) in frames.iter().zip(dense) {
        let c = clean_data(u, f, &mut n_gt);
        compute_statistics(u, f, m, &c, false, false, 0.0, &mut v);
        cleaned.push(c);
    }
    let thresholds = get_thresholds(&mut v, n_gt as f64);
    let mut pr = vec![Pr::default(); thresholds.len()];
    let mut sink = Vec::new();
    for ((f, m), c) in frames.iter().zip(dense).zip(&cleaned) {
        for (t, &th) in thresholds.iter().enumerate() {
            sink.clear();
            let tmp = compute_statistics(u, f, m, c, true, u.aos, th, &mut sink);
            pr[t].tp += tmp.tp;
            pr[t].fp += tmp.fp;
            pr[t].fn_ += tmp.fn_;
            if tmp.similarity != -1.0 {
                pr[t].similarity += tmp.similarity;
            }
        }
    }
    curves(&pr, u.aos)
}
