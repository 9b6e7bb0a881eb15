//! The fast path: per-frame preparation once (sparse candidate overlaps for every metric), then
//! the devkit's matching per evaluation unit, reusing a frame's statistics across the score
//! thresholds that leave its set of active detections unchanged.

use super::overlap::{
    aabb_touch, box3d_from_inter, footprint, footprint_intersection, ground_from_inter, image_overlap,
};
use super::*;

const NO_DETECTION: f64 = -10000000.0;

/// Compressed rows: for ground truth `i`, `pairs[start[i]..start[i + 1]]` are the detections
/// `(j, overlap)` with a positive overlap, in detection order.
#[derive(Default)]
struct Csr {
    start: Vec<u32>,
    pairs: Vec<(u32, f64)>,
}

impl Csr {
    #[inline]
    fn row(&self, i: usize) -> &[(u32, f64)] {
        &self.pairs[self.start[i] as usize..self.start[i + 1] as usize]
    }
}

pub(crate) struct PFrame {
    /// Ground truth of the types that matter to some class (Car, Pedestrian, Cyclist, Van,
    /// Person_sitting), in file order: valid_class per class, height, occlusion, truncation, alpha.
    gt_valid: Vec<[i8; 3]>,
    gt_h: Vec<f64>,
    gt_occ: Vec<i32>,
    gt_trunc: Vec<f64>,
    gt_alpha: Vec<f64>,
    /// Every detection: class index or -1, devkit height, score, alpha.
    det_class: Vec<i8>,
    det_h: Vec<i32>,
    det_score: Vec<f64>,
    det_alpha: Vec<f64>,
    cand: [Csr; 3],
    /// Per metric and detection: the largest overlap (relative to the detection) with a DontCare region.
    dc_max: [Vec<f64>; 3],
}

pub(crate) fn prepare(frames: &[EvalFrame]) -> Vec<PFrame> {
    frames.par_iter().map(prepare_frame).collect()
}

fn prepare_frame(f: &EvalFrame) -> PFrame {
    let gts: Vec<&Object> =
        f.gt.iter().filter(|g| EVAL_CLASSES.iter().any(|&c| gt_valid_class(&g.kind, c) != -1)).collect();
    let dcs: Vec<&Object> = f.gt.iter().filter(|g| g.kind.eq_ignore_ascii_case("DontCare")).collect();
    let dets = &f.det;
    let dfp: Vec<_> = dets.iter().map(footprint).collect();
    let gfp: Vec<_> = gts.iter().map(|g| footprint(g)).collect();
    let cfp: Vec<_> = dcs.iter().map(|g| footprint(g)).collect();

    let mut cand: [Csr; 3] = Default::default();
    for c in &mut cand {
        c.start.reserve(gts.len() + 1);
        c.start.push(0);
    }
    for (i, g) in gts.iter().enumerate() {
        for (j, d) in dets.iter().enumerate() {
            let o = image_overlap(d, g, false);
            if o > 0.0 {
                cand[0].pairs.push((j as u32, o));
            }
            if aabb_touch(&dfp[j], &gfp[i]) {
                let inter = footprint_intersection(&dfp[j], &gfp[i]);
                let o = ground_from_inter(inter, &dfp[j], &gfp[i], false);
                if o > 0.0 {
                    cand[1].pairs.push((j as u32, o));
                }
                let o = box3d_from_inter(inter, &dfp[j], &gfp[i], false);
                if o > 0.0 {
                    cand[2].pairs.push((j as u32, o));
                }
            }
        }
        for c in &mut cand {
            c.start.push(c.pairs.len() as u32);
        }
    }
    let mut dc_max =
        [vec![f64::NEG_INFINITY; dets.len()], vec![f64::NEG_INFINITY; dets.len()], vec![f64::NEG_INFINITY; dets.len()]];
    for (k, g) in dcs.iter().enumerate() {
        for (j, d) in dets.iter().enumerate() {
            dc_max[0][j] = dc_max[0][j].max(image_overlap(d, g, true));
            if aabb_touch(&dfp[j], &cfp[k]) {
                let inter = footprint_intersection(&dfp[j], &cfp[k]);
                dc_max[1][j] = dc_max[1][j].max(ground_from_inter(inter, &dfp[j], &cfp[k], true));
                dc_max[2][j] = dc_max[2][j].max(box3d_from_inter(inter, &dfp[j], &cfp[k], true));
            }
        }
    }
    PFrame {
        gt_valid: gts.iter().map(|g| EVAL_CLASSES.map(|c| gt_valid_class(&g.kind, c) as i8)).collect(),
        gt_h: gts.iter().map(|g| g.bbox.y2 - g.bbox.y1).collect(),
        gt_occ: gts.iter().map(|g| g.occluded).collect(),
        gt_trunc: gts.iter().map(|g| g.truncated).collect(),
        gt_alpha: gts.iter().map(|g| g.alpha).collect(),
        det_class: dets.iter().map(|d| det_class_index(&d.kind).map_or(-1, |k| k as i8)).collect(),
        det_h: dets.iter().map(det_height).collect(),
        det_score: dets.iter().map(|d| d.score.unwrap_or(1.0)).collect(),
        det_alpha: dets.iter().map(|d| d.alpha).collect(),
        cand,
        dc_max,
    }
}

/// Scratch buffers of one unit.
#[derive(Default)]
struct Scratch {
    ig: Vec<i32>,
    idet: Vec<i32>,
    assigned: Vec<bool>,
    /// Pass 2, per frame: the ground truth that takes part (`ig != -1`), with its candidates
    /// reduced to those that can match (`idet != -1`, overlap above the threshold).
    local_gt: Vec<u32>,
    local_start: Vec<u32>,
    local: Vec<(u32, f64)>,
    /// Scores of the detections that take part, descending.
    scores: Vec<f64>,
    /// Scores of the detections of the class tall enough (`idet == 0`, the possible false
    /// positives), descending, and how many of the first k lie in a DontCare region.
    valid: Vec<(f64, bool)>,
    valid_dc: Vec<u32>,
    /// Detections assigned by the last `stats` call (to reset `assigned` cheaply).
    touched: Vec<u32>,
}

impl Scratch {
    /// Fill the ignore flags; returns (n_gt counted, whether the frame can contribute anything).
    fn flags(&mut self, f: &PFrame, ci: usize, d: Difficulty) -> (i64, bool) {
        self.ig.clear();
        let mut n_gt = 0;
        let mut any_gt = false;
        for i in 0..f.gt_h.len() {
            let v = ignored_gt(f.gt_valid[i][ci] as i32, f.gt_h[i], f.gt_occ[i], f.gt_trunc[i], d);
            n_gt += (v == 0) as i64;
            any_gt |= v != -1;
            self.ig.push(v);
        }
        self.idet.clear();
        let mut any_valid_det = false;
        for j in 0..f.det_h.len() {
            let v = ignored_det(f.det_class[j] as i32 == ci as i32, f.det_h[j], d);
            any_valid_det |= v == 0;
            self.idet.push(v);
        }
        (n_gt, any_gt || any_valid_det)
    }
}

pub(crate) fn eval_unit(frames: &[PFrame], u: &Unit) -> UnitCurves {
    let ci = class_index(u.class);
    let g = u.geo as usize;
    let thr = u.thr;
    let mut s = Scratch::default();

    // Pass 1: scores of the true positives when the highest-scoring candidate wins.
    let mut n_gt = 0i64;
    let mut v = Vec::new();
    for f in frames {
        let (n, any) = s.flags(f, ci, u.difficulty);
        n_gt += n;
        if !any || n == 0 {
            continue; // no counted ground truth: no true positive
        }
        s.assigned.clear();
        s.assigned.resize(f.det_h.len(), false);
        for i in 0..s.ig.len() {
            if s.ig[i] == -1 {
                continue;
            }
            let mut det_idx = usize::MAX;
            let mut valid = NO_DETECTION;
            for &(j, o) in f.cand[g].row(i) {
                let j = j as usize;
                if s.idet[j] == -1 || s.assigned[j] {
                    continue;
                }
                if o > thr && f.det_score[j] > valid {
                    det_idx = j;
                    valid = f.det_score[j];
                }
            }
            if valid == NO_DETECTION {
                continue;
            }
            if s.ig[i] == 1 || s.idet[det_idx] == 1 {
                s.assigned[det_idx] = true;
            } else {
                v.push(f.det_score[det_idx]);
                s.assigned[det_idx] = true;
            }
        }
    }
    let thresholds = get_thresholds(&mut v, n_gt as f64);

    // Pass 2: TP / FP / FN per threshold. A frame's statistics depend only on its set of active
    // detections (score >= threshold), which grows as the thresholds fall: they are computed once
    // per distinct set.
    let mut pr = vec![Pr::default(); thresholds.len()];
    for f in frames {
        let (_, any) = s.flags(f, ci, u.difficulty);
        if !any {
            continue;
        }
        s.local_gt.clear();
        s.local_start.clear();
        s.local.clear();
        s.local_start.push(0);
        for i in 0..s.ig.len() {
            if s.ig[i] == -1 {
                continue;
            }
            for &(j, o) in f.cand[g].row(i) {
                if s.idet[j as usize] != -1 && o > thr {
                    s.local.push((j, o));
                }
            }
            s.local_gt.push(i as u32);
            s.local_start.push(s.local.len() as u32);
        }
        s.scores.clear();
        s.scores.extend((0..f.det_h.len()).filter(|&j| s.idet[j] != -1).map(|j| f.det_score[j]));
        s.scores.sort_unstable_by(|a, b| b.total_cmp(a));
        s.valid.clear();
        s.valid.extend((0..f.det_h.len()).filter(|&j| s.idet[j] == 0).map(|j| (f.det_score[j], f.dc_max[g][j] > thr)));
        s.valid.sort_unstable_by(|a, b| b.0.total_cmp(&a.0));
        s.valid_dc.clear();
        s.valid_dc.push(0);
        let mut n = 0;
        for &(_, dc) in &s.valid {
            n += dc as u32;
            s.valid_dc.push(n);
        }
        s.assigned.clear();
        s.assigned.resize(f.det_h.len(), false);
        s.touched.clear();
        let mut prev_k = usize::MAX;
        let mut prev = Pr::default();
        for (t, &th) in thresholds.iter().enumerate() {
            let k = s.scores.partition_point(|&x| x >= th);
            if k != prev_k {
                prev = stats(f, &mut s, g, thr, th, u.aos);
                prev_k = k;
            }
            pr[t].tp += prev.tp;
            pr[t].fp += prev.fp;
            pr[t].fn_ += prev.fn_;
            if prev.similarity != -1.0 {
                pr[t].similarity += prev.similarity;
            }
        }
    }
    curves(&pr, u.aos)
}

/// The devkit's `computeStatistics` with `compute_fp = true` on one frame.
fn stats(f: &PFrame, s: &mut Scratch, g: usize, thr: f64, th: f64, aos: bool) -> Pr {
    let mut st = Pr::default();
    for &j in &s.touched {
        s.assigned[j as usize] = false;
    }
    s.touched.clear();
    let mut similarity = 0.0f64;
    for (l, &i) in s.local_gt.iter().enumerate() {
        let i = i as usize;
        let mut det_idx = usize::MAX;
        let mut valid = NO_DETECTION;
        let mut max_overlap = 0.0;
        let mut assigned_ignored_det = false;
        for &(j, o) in &s.local[s.local_start[l] as usize..s.local_start[l + 1] as usize] {
            let j = j as usize;
            if s.assigned[j] || f.det_score[j] < th {
                continue;
            }
            if (o > max_overlap || assigned_ignored_det) && s.idet[j] == 0 {
                max_overlap = o;
                det_idx = j;
                valid = 1.0;
                assigned_ignored_det = false;
            } else if valid == NO_DETECTION && s.idet[j] == 1 {
                det_idx = j;
                valid = 1.0;
                assigned_ignored_det = true;
            }
        }
        if valid == NO_DETECTION {
            if s.ig[i] == 0 {
                st.fn_ += 1;
            }
            continue;
        }
        if !(s.ig[i] == 1 || s.idet[det_idx] == 1) {
            st.tp += 1;
            if aos {
                similarity += (1.0 + (f.gt_alpha[i] - f.det_alpha[det_idx]).cos()) / 2.0;
            }
        }
        s.assigned[det_idx] = true;
        s.touched.push(det_idx as u32);
    }
    // False positives: the active detections of the class that are tall enough, not assigned,
    // and not in a DontCare region. Assigned ones are active (candidates were).
    let active = s.valid.partition_point(|v| v.0 >= th);
    let (mut assigned_valid, mut assigned_valid_dc) = (0i64, 0i64);
    for &j in &s.touched {
        let j = j as usize;
        if s.idet[j] == 0 {
            assigned_valid += 1;
            assigned_valid_dc += (f.dc_max[g][j] > thr) as i64;
        }
    }
    st.fp = (active as i64 - assigned_valid) - (s.valid_dc[active] as i64 - assigned_valid_dc);
    if aos {
        st.similarity = if st.tp > 0 || st.fp > 0 { similarity } else { -1.0 };
    }
    st
}
