//! Hand-built cases whose AP is worked out by hand (see each test's comment).
//!
//! Every frame holds at most one ground-truth object and one detection, so matching is trivial
//! and the numbers follow from the devkit's sampling of score thresholds: with `n` counted
//! ground truths and all of them found, the thresholds are the true positives' scores at ranks
//! 0, then wherever the recall is closest to 1/40, 2/40, ... (for n = 80: ranks 0, 1, 3, 5, ..., 79),
//! the last true positive always included; precision at a threshold counts the detections scoring
//! at least that much; each of the 41 values is then the maximum at that or higher recall.

use geometry::{Box2d, Class};
use kitti::eval::{self, ApRow, Difficulty, EvalFrame, EvalOptions, Metric, OverlapSet};
use kitti::Object;

fn car(kind: &str, i: usize, score: Option<f64>) -> Object {
    // 60 px tall, unoccluded, untruncated: counted in every difficulty.
    Object {
        kind: kind.to_string(),
        truncated: 0.0,
        occluded: 0,
        alpha: 0.3,
        bbox: Box2d::new(100.0, 100.0, 200.0, 160.0),
        hwl: [1.5, 1.6, 3.9],
        loc: [1.0 + i as f64 * 0.01, 1.6, 20.0],
        ry: 0.2,
        score,
    }
}

/// `n` frames, each with one ground truth of `kind` found exactly by a detection of `det_kind`
/// scoring `1 - i / 1000` (ranked in frame order).
fn perfect(kind: &str, det_kind: &str, n: usize) -> Vec<EvalFrame> {
    (0..n)
        .map(|i| EvalFrame {
            id: format!("{i:06}"),
            gt: vec![car(kind, i, None)],
            det: vec![car(det_kind, i, Some(1.0 - i as f64 / 1000.0))],
        })
        .collect()
}

/// Frames with only a detection (a false positive unless something excuses it), 3D box far away.
fn lone_dets(n: usize, score: f64, gt: Vec<Object>, mut f: impl FnMut(&mut Object)) -> Vec<EvalFrame> {
    (0..n)
        .map(|i| {
            let mut d = car("Car", i, Some(score));
            d.loc = [-10.0, 1.6, 40.0];
            f(&mut d);
            EvalFrame { id: format!("9{i:05}"), gt: gt.clone(), det: vec![d] }
        })
        .collect()
}

fn get(rows: &[ApRow], class: Class, metric: Metric, d: Difficulty, set: OverlapSet) -> &ApRow {
    rows.iter()
        .find(|r| r.class == class && r.metric == metric && r.difficulty == d && r.overlap == set)
        .unwrap_or_else(|| panic!("no row {class} {metric:?} {d:?} {set:?}"))
}

fn assert_ap(rows: &[ApRow], class: Class, metric: Metric, d: Difficulty, r11: f64, r40: f64) {
    for set in OverlapSet::ALL {
        let r = get(rows, class, metric, d, set);
        assert!((r.ap_r11 - r11).abs() < 1e-3, "{class} {metric:?} {d:?} {set:?} R11 {} != {r11}", r.ap_r11);
        assert!((r.ap_r40 - r40).abs() < 1e-3, "{class} {metric:?} {d:?} {set:?} R40 {} != {r40}", r.ap_r40);
    }
}

fn both(frames: &[EvalFrame]) -> Vec<ApRow> {
    let fast = eval::evaluate(frames, &EvalOptions::default());
    assert_eq!(fast, eval::evaluate_reference(frames, &EvalOptions::default()), "fast and reference differ");
    fast
}

fn all_metrics() -> [Metric; 4] {
    Metric::ALL
}

/// 50 objects (>= 41) all found: every sampled precision is 1, so AP = 100 everywhere; only the
/// class that has detections is evaluated.
#[test]
fn perfect_predictions_give_100() {
    let rows = both(&perfect("Car", "Car", 50));
    for m in all_metrics() {
        for d in Difficulty::ALL {
            assert_ap(&rows, Class::Car, m, d, 100.0, 100.0);
        }
    }
    assert!(rows.iter().all(|r| r.class == Class::Car));
    assert_eq!(rows.len(), 4 * 3 * 2);
    // Case does not matter to the devkit (strcasecmp).
    let rows = both(&perfect("Pedestrian", "PEDESTRIAN", 50));
    assert_ap(&rows, Class::Pedestrian, Metric::Box3d, Difficulty::Hard, 100.0, 100.0);
}

/// With 20 objects, each true positive is its own threshold: 20 values of the 41 are 1 and the
/// rest 0 (the devkit's sampling), so R40 = 19/40 = 47.5 and R11 = 5/11 (positions 0,4,..,16).
#[test]
fn fewer_than_41_objects_cannot_reach_100() {
    let rows = both(&perfect("Car", "Car", 20));
    assert_ap(&rows, Class::Car, Metric::Box3d, Difficulty::Moderate, 500.0 / 11.0, 47.5);
}

/// 80 true positives and 20 false positives (in frames without ground truth).
#[test]
fn false_positives_ranked_above_true_positives() {
    let tp = perfect("Car", "Car", 80);
    // Above every TP: at threshold k (rank 2k - 1) precision is 2k / (2k + 20), increasing, so
    // the interpolated curve is flat at 80 / 100: AP 80.
    let frames = [tp.clone(), lone_dets(20, 2.0, vec![], |_| {})].concat();
    let rows = both(&frames);
    for m in all_metrics() {
        assert_ap(&rows, Class::Car, m, Difficulty::Moderate, 80.0, 80.0);
    }
    // Between the 40th and the 41st TP: thresholds k <= 20 (ranks <= 39) see no FP, precision 1;
    // k >= 21 see all 20, precision 2k / (2k + 20) rising to 0.8. Curve: 1 at positions 0..20,
    // 0.8 at 21..40. R40 = (20 + 16) / 40 = 90; R11 = (6 + 5 * 0.8) / 11 = 10 / 11.
    let frames = [tp.clone(), lone_dets(20, 1.0 - 39.5 / 1000.0, vec![], |_| {})].concat();
    let rows = both(&frames);
    for m in all_metrics() {
        for d in Difficulty::ALL {
            assert_ap(&rows, Class::Car, m, d, 1000.0 / 11.0, 90.0);
        }
    }
    // Below every TP: never above a sampled threshold, so no effect.
    let frames = [tp, lone_dets(20, 0.01, vec![], |_| {})].concat();
    assert_ap(&both(&frames), Class::Car, Metric::Bbox, Difficulty::Easy, 100.0, 100.0);
}

/// Missed objects: 80 easy cars found, 40 more (occlusion 1: moderate and hard only) missed.
/// Easy: 100. Moderate: n = 120, thresholds at ranks 0, 2, 5, ..., 77 (recall k/40 = (i+1)/120)
/// and the last TP (always kept), 28 thresholds of precision 1: R40 = 27/40, R11 = 7/11.
#[test]
fn missed_objects_lower_recall() {
    let mut frames = perfect("Car", "Car", 80);
    for i in 0..40 {
        let mut g = car("Car", i, None);
        g.occluded = 1;
        frames.push(EvalFrame { id: format!("8{i:05}"), gt: vec![g], det: vec![] });
    }
    let rows = both(&frames);
    assert_ap(&rows, Class::Car, Metric::Bev, Difficulty::Easy, 100.0, 100.0);
    assert_ap(&rows, Class::Car, Metric::Bev, Difficulty::Moderate, 700.0 / 11.0, 67.5);
    assert_ap(&rows, Class::Car, Metric::Box3d, Difficulty::Hard, 700.0 / 11.0, 67.5);
}

/// 20 top-scoring detections inside DontCare regions: not false for bbox (overlap relative to the
/// detection's own area: 1.0 here, though the IoU with the large region is 0.03), so bbox and aos
/// stay 100; DontCare has no 3D box, so for bev and 3d they are false: 80 (see above).
#[test]
fn detections_on_dontcare_are_not_false_for_bbox() {
    let mut dc = car("DontCare", 0, None);
    dc.bbox = Box2d::new(0.0, 50.0, 600.0, 350.0);
    dc.hwl = [-1.0, -1.0, -1.0];
    dc.loc = [-1000.0, -1000.0, -1000.0];
    dc.ry = -10.0;
    dc.alpha = -10.0;
    dc.truncated = -1.0;
    dc.occluded = -1;
    let frames = [perfect("Car", "Car", 80), lone_dets(20, 2.0, vec![dc.clone()], |_| {})].concat();
    let rows = both(&frames);
    for d in Difficulty::ALL {
        assert_ap(&rows, Class::Car, Metric::Bbox, d, 100.0, 100.0);
        assert_ap(&rows, Class::Car, Metric::Aos, d, 100.0, 100.0);
        assert_ap(&rows, Class::Car, Metric::Bev, d, 80.0, 80.0);
        assert_ap(&rows, Class::Car, Metric::Box3d, d, 80.0, 80.0);
    }
    // Half inside (relative overlap 0.5 <= 0.7): false positives again.
    let frames =
        [perfect("Car", "Car", 80), lone_dets(20, 2.0, vec![dc], |d| d.bbox = Box2d::new(550.0, 100.0, 650.0, 160.0))]
            .concat();
    assert_ap(&both(&frames), Class::Car, Metric::Bbox, Difficulty::Easy, 80.0, 80.0);
}

/// Detections matched to a neighbouring class (Van for Car, Person_sitting for Pedestrian) are
/// neither TP nor FP: AP stays 100. Matched to a class without that status (Truck) they are FP: 80.
#[test]
fn neighbour_classes_are_ignored_not_false() {
    for (class, kind, neighbour) in [(Class::Car, "Car", "Van"), (Class::Pedestrian, "Pedestrian", "Person_sitting")] {
        let frames = [
            perfect(kind, kind, 80),
            perfect(neighbour, kind, 20)
                .into_iter()
                .map(|mut f| {
                    f.id = format!("7{}", &f.id[1..]);
                    f.det[0].score = Some(2.0);
                    f
                })
                .collect(),
        ]
        .concat();
        let rows = both(&frames);
        for m in all_metrics() {
            for d in Difficulty::ALL {
                assert_ap(&rows, class, m, d, 100.0, 100.0);
            }
        }
    }
    let frames = [
        perfect("Car", "Car", 80),
        perfect("Truck", "Car", 20)
            .into_iter()
            .map(|mut f| {
                f.id = format!("7{}", &f.id[1..]);
                f.det[0].score = Some(2.0);
                f
            })
            .collect(),
    ]
    .concat();
    assert_ap(&both(&frames), Class::Car, Metric::Box3d, Difficulty::Moderate, 80.0, 80.0);
}

/// Detections shorter than the difficulty's minimum height (truncated to whole pixels) are never
/// false: 30 px ones do not count for easy (min 40) but do for moderate and hard (min 25);
/// 39.9 px is 39 to the devkit (ignored for easy), 40.5 px is 40 (counted).
#[test]
fn short_detections_are_ignored() {
    let short = |h: f64| lone_dets(20, 2.0, vec![], move |d| d.bbox.y2 = d.bbox.y1 + h);
    let rows = both(&[perfect("Car", "Car", 80), short(30.0)].concat());
    assert_ap(&rows, Class::Car, Metric::Box3d, Difficulty::Easy, 100.0, 100.0);
    assert_ap(&rows, Class::Car, Metric::Box3d, Difficulty::Moderate, 80.0, 80.0);
    assert_ap(&rows, Class::Car, Metric::Box3d, Difficulty::Hard, 80.0, 80.0);
    let rows = both(&[perfect("Car", "Car", 80), short(39.9)].concat());
    assert_ap(&rows, Class::Car, Metric::Bev, Difficulty::Easy, 100.0, 100.0);
    let rows = both(&[perfect("Car", "Car", 80), short(40.5)].concat());
    assert_ap(&rows, Class::Car, Metric::Bev, Difficulty::Easy, 80.0, 80.0);
}

/// AOS: every TP off by 90 degrees has similarity (1 + cos 90°) / 2 = 0.5: aos 50, bbox 100.
/// One detection with alpha = -10 anywhere turns aos off (rows absent, not zero).
#[test]
fn orientation_similarity() {
    let mut frames = perfect("Car", "Car", 50);
    for f in &mut frames {
        f.det[0].alpha = f.gt[0].alpha + std::f64::consts::FRAC_PI_2;
    }
    let rows = both(&frames);
    assert_ap(&rows, Class::Car, Metric::Bbox, Difficulty::Easy, 100.0, 100.0);
    assert_ap(&rows, Class::Car, Metric::Aos, Difficulty::Easy, 50.0, 50.0);
    frames[7].det[0].alpha = -10.0;
    let rows = both(&frames);
    assert!(rows.iter().all(|r| r.metric != Metric::Aos));
    assert_eq!(rows.len(), 3 * 3 * 2);
}

/// Which rows exist: a class is evaluated for a metric only if one of its detections is usable
/// for it (bev needs x, z != -1000 and w, l > 0; 3d also y != -1000 and h > 0; bbox x1 >= 0).
#[test]
fn rows_only_where_the_devkit_evaluates() {
    let mut frames = perfect("Car", "Car", 50);
    for f in &mut frames {
        f.det[0].loc[1] = -1000.0; // no 3d
    }
    let rows = both(&frames);
    assert!(rows.iter().all(|r| r.metric != Metric::Box3d));
    assert!(rows.iter().any(|r| r.metric == Metric::Bev));
    for f in &mut frames {
        f.det[0].hwl = [0.0, 0.0, 0.0]; // no bev either
    }
    let rows = both(&frames);
    assert!(rows.iter().all(|r| r.metric == Metric::Bbox || r.metric == Metric::Aos));
    // --classes: only the requested classes.
    let opts = EvalOptions { classes: vec![Class::Pedestrian], ..EvalOptions::default() };
    assert!(eval::evaluate(&perfect("Car", "Car", 50), &opts).is_empty());
}

/// The devkit's BEV overlap is in the camera x-z plane with its own rotation convention; two
/// boxes offset along x and turned by ry overlap as the true KITTI footprints do.
#[test]
fn devkit_overlaps() {
    let a = car("Car", 0, Some(1.0));
    assert!((eval::ground_iou(&a, &a) - 1.0).abs() < 1e-12);
    assert!((eval::box3d_iou(&a, &a) - 1.0).abs() < 1e-12);
    assert!((eval::image_iou(&a, &a) - 1.0).abs() < 1e-12);
    // Half the height overlapping: 3d IoU = 0.5 / 1.5 of the bev IoU (= 1 here).
    let mut b = a.clone();
    b.loc[1] -= 0.75;
    assert!((eval::box3d_iou(&b, &a) - 1.0 / 3.0).abs() < 1e-12);
    // KITTI's footprint: heading (cos ry, -sin ry) in camera x-z. A 4 x 2 box at ry = pi/2 has
    // its length along z: shifted 1 m in z it overlaps 3 x 2 of 4 x 2, IoU = 6 / (8 + 8 - 6);
    // shifted 1 m in x (its 2 m width is along x) it overlaps 1 x 4, IoU = 4 / 12.
    let mut g = a.clone();
    g.hwl = [1.5, 2.0, 4.0];
    g.ry = std::f64::consts::FRAC_PI_2;
    let mut dz = g.clone();
    dz.loc[2] += 1.0;
    assert!((eval::ground_iou(&dz, &g) - 0.6).abs() < 1e-9);
    let mut dx = g.clone();
    dx.loc[0] += 1.0;
    assert!((eval::ground_iou(&dx, &g) - 4.0 / 12.0).abs() < 1e-9);
    // Heading at ry = 0.5 is (cos 0.5, -sin 0.5): a box moved 2 m along it overlaps its original
    // 1.9 x 1.6 of 3.9 x 1.6; moved 2 m along the mirrored direction (cos 0.5, +sin 0.5), much less.
    let mut p = a.clone();
    p.ry = 0.5;
    let (s_, c_) = 0.5f64.sin_cos();
    let mut q = p.clone();
    q.loc = [p.loc[0] + 2.0 * c_, p.loc[1], p.loc[2] - 2.0 * s_];
    let inter = 1.9 * 1.6;
    assert!((eval::ground_iou(&q, &p) - inter / (2.0 * 3.9 * 1.6 - inter)).abs() < 1e-9);
    let mut r = p.clone();
    r.loc = [p.loc[0] + 2.0 * c_, p.loc[1], p.loc[2] + 2.0 * s_];
    assert!(eval::ground_iou(&r, &p) < eval::ground_iou(&q, &p) - 0.05);
}
