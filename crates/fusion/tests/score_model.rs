//! The score model on synthetic data: the fit (monotone in the LiDAR score, deterministic, learns
//! what the 2D evidence says), the model file (round trip, refusals naming the file), the pipeline
//! (the model replaces the score, labels and boxes unchanged), the fit/evaluation frame check.

use fusion::config::FusionConfig;
use fusion::pipeline::{match_and_fuse, match_and_fuse_scored, FrameInput, Origin};
use fusion::score_model::{cv_folds, feature_names, BoxEvidence, FitOptions, Sample, ScoreModel, ViewEvidence, FEATURES};
use geometry::{Box3d, Calib, Class, Det2d, Det3d, ImageSize, View};
use nalgebra::{Matrix3, Matrix3x4};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn evidence(score: f64, matched: Option<(Class, f64, f64)>, height: f64, distance: f64) -> BoxEvidence {
    BoxEvidence {
        class: Class::Car,
        score,
        left: ViewEvidence { in_view: true, matched },
        right: ViewEvidence::default(),
        height_px: height,
        distance,
        points: None,
    }
}

/// A population where a box is a true positive with a probability that rises with the LiDAR
/// score, and more so when a 2D box confirms it; unmatched small (far) boxes are as good as
/// their LiDAR score says.
fn population(n: usize, seed: u64) -> Vec<Sample> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let s: f64 = rng.random_range(0.01..0.99);
            let far = rng.random_bool(0.4);
            let height = if far { rng.random_range(15.0..35.0) } else { rng.random_range(40.0..200.0) };
            let distance = 2000.0 / height;
            let matched = !far && rng.random_bool(0.3 + 0.6 * s);
            let logit = 4.0 * (s - 0.5) + if matched { 2.0 } else if far { 0.0 } else { -2.0 };
            let tp = rng.random_bool(1.0 / (1.0 + (-logit).exp()));
            let m = matched.then(|| (Class::Car, rng.random_range(0.5..1.0), rng.random_range(0.5..0.95)));
            Sample { evidence: evidence(s, m, height, distance), target: if tp { 1.0 } else { 0.0 } }
        })
        .collect()
}

fn ids(n: usize) -> Vec<String> {
    (0..n).map(|i| format!("{i:06}")).collect()
}

#[test]
fn fit_is_monotone_in_the_lidar_score_and_learns_the_2d_evidence() {
    let samples = population(20000, 1);
    let m = ScoreModel::fit(&samples, &ids(100), &FusionConfig::default(), &FitOptions::default()).unwrap();
    assert_eq!(m.classes.len(), 1, "only Car has samples");
    let car = &m.classes[0];
    assert!(car.weights[..3].iter().all(|&w| w >= 0.0), "{:?}", car.weights);
    // Right-view columns are constant here: weight exactly 0.
    for (name, w) in FEATURES.iter().zip(&car.weights) {
        if name.starts_with("right_") {
            assert_eq!(*w, 0.0, "{name}");
        }
    }
    let near_m = |s| m.score(&evidence(s, Some((Class::Car, 0.9, 0.8)), 100.0, 20.0)).unwrap();
    let near_u = |s| m.score(&evidence(s, None, 100.0, 20.0)).unwrap();
    let far_u = |s| m.score(&evidence(s, None, 20.0, 100.0)).unwrap();
    // Confirmation lifts, an unconfirmed near box drops, an unconfirmed far one much less.
    assert!(near_m(0.5) > far_u(0.5) && far_u(0.5) > near_u(0.5), "{} {} {}", near_m(0.5), far_u(0.5), near_u(0.5));
    // Monotone: a fine sweep of the LiDAR score at fixed 2D evidence never goes down.
    for f in [&near_m as &dyn Fn(f64) -> f64, &near_u, &far_u] {
        let mut last = f(0.0);
        for k in 1..=1000 {
            let v = f(k as f64 / 1000.0);
            assert!(v >= last, "score falls at s = {}", k as f64 / 1000.0);
            last = v;
        }
    }
    // Deterministic: the same samples give the same file, byte for byte.
    let again = ScoreModel::fit(&samples, &ids(100), &FusionConfig::default(), &FitOptions::default()).unwrap();
    assert_eq!(m.to_toml_string(), again.to_toml_string());
}

#[test]
fn a_population_that_wants_a_negative_lidar_weight_gets_zero() {
    // True positives become LESS likely with the LiDAR score: the monotone fit must not follow.
    let mut rng = StdRng::seed_from_u64(7);
    let samples: Vec<Sample> = (0..5000)
        .map(|_| {
            let s: f64 = rng.random_range(0.01..0.99);
            let tp = rng.random_bool(1.0 - 0.8 * s);
            Sample { evidence: evidence(s, None, 50.0, 30.0), target: tp as u8 as f64 }
        })
        .collect();
    let m = ScoreModel::fit(&samples, &ids(10), &FusionConfig::default(), &FitOptions::default()).unwrap();
    let w = &m.classes[0].weights;
    assert!(w[..3].iter().all(|&x| x == 0.0), "{w:?}");
    let lo = m.score(&evidence(0.1, None, 50.0, 30.0)).unwrap();
    let hi = m.score(&evidence(0.9, None, 50.0, 30.0)).unwrap();
    assert_eq!(lo, hi);
}

#[test]
fn too_few_samples_is_an_error_and_other_classes_keep_their_score() {
    let samples = population(30, 2);
    let e = ScoreModel::fit(&samples, &ids(1), &FusionConfig::default(), &FitOptions::default()).unwrap_err();
    assert!(e.0.contains("no class"), "{e}");
    let m = ScoreModel::fit(&population(5000, 3), &ids(10), &FusionConfig::default(), &FitOptions::default()).unwrap();
    let ped = BoxEvidence { class: Class::Pedestrian, ..evidence(0.5, None, 50.0, 20.0) };
    assert_eq!(m.score(&ped), None);
}

fn model() -> ScoreModel {
    ScoreModel::fit(&population(5000, 4), &ids(50), &FusionConfig::default(), &FitOptions::default()).unwrap()
}

#[test]
fn model_file_round_trips_and_refuses_what_it_cannot_use() {
    let m = model();
    let text = m.to_toml_string();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.toml");
    std::fs::write(&path, &text).unwrap();
    let back = ScoreModel::from_file(&path).unwrap();
    assert_eq!(back, m);
    let e = evidence(0.6, Some((Class::Car, 0.8, 0.7)), 80.0, 25.0);
    assert_eq!(back.score(&e), m.score(&e));
    assert!(text.len() < 4000, "a small file: {} bytes", text.len());

    let refuse = |bad: String, what: &str| {
        std::fs::write(&path, bad).unwrap();
        let err = ScoreModel::from_file(&path).unwrap_err().0;
        assert!(err.contains(&path.display().to_string()), "names the file: {err}");
        assert!(err.contains(what), "{what}: {err}");
    };
    refuse(text.replace("version = 2", "version = 7"), "version");
    refuse(text.replace("format = \"hlcf-score-model\"", "format = \"other\""), "not an hlcf-score-model file");
    refuse(text.replace("\"left_iou\"", "\"left_giou\""), "feature set");
    refuse(text.replacen("\"distance\",", "", 1), "feature set");
    refuse("this is = not [toml".to_string(), "not TOML");
    refuse(text.replace("class = \"Car\"", "class = \"Truck\""), "unknown class");
    refuse(text.replace("bias =", "bias_x ="), "bias");
    // A negative LiDAR-score weight would break monotonicity.
    let mut neg = m.clone();
    neg.classes[0].weights[1] = -0.5;
    refuse(neg.to_toml_string(), "monotone");
    std::fs::remove_file(&path).unwrap();
    let err = ScoreModel::from_file(&path).unwrap_err().0;
    assert!(err.contains("cannot read") && err.contains("model.toml"), "{err}");
}

#[test]
fn model_is_refused_under_other_fusion_settings() {
    let m = model();
    assert!(m.config_mismatch(&FusionConfig::default()).is_empty());
    let mut cfg = FusionConfig::default();
    cfg.set("lidar.score_map=exp").unwrap();
    cfg.set("matching.tau_b=0.6").unwrap();
    let d = m.config_mismatch(&cfg);
    assert!(d.iter().any(|k| k.starts_with("lidar.score_map")) && d.iter().any(|k| k.starts_with("matching.tau_b")), "{d:?}");
    // Score thresholds of the LiDAR set only choose boxes: not a mismatch.
    let mut cfg = FusionConfig::default();
    cfg.set("lidar.score_thresholds=[0,0,0]").unwrap();
    assert!(m.config_mismatch(&cfg).is_empty());
}

#[test]
fn a_frame_in_both_the_fit_and_the_scored_set_is_refused() {
    let m = model(); // fitted on 000000..000049
    let held: Vec<String> = (50..60).map(|i| format!("{i:06}")).collect();
    m.check_disjoint(&held).unwrap();
    let mut leaky = held.clone();
    leaky.push("000007".to_string());
    let e = m.check_disjoint(&leaky).unwrap_err();
    assert!(e.0.contains("1 of the 11 frames") && e.0.contains("000007"), "{e}");
    assert_eq!(m.fit_frames_in(&leaky), vec!["000007"]);
}

#[test]
fn folds_are_seeded_balanced_and_cover_every_frame() {
    let a = cv_folds(1500, 5, 15);
    assert_eq!(a, cv_folds(1500, 5, 15));
    assert_ne!(a, cv_folds(1500, 5, 16));
    for k in 0..5 {
        assert_eq!(a.iter().filter(|&&f| f == k).count(), 300);
    }
    assert!(a.windows(2).any(|w| w[0] != (w[1] + 4) % 5), "shuffled, not round-robin in order");
}

#[test]
fn feature_names_with_points() {
    assert_eq!(feature_names(false).len(), FEATURES.len());
    assert_eq!(feature_names(true).last().unwrap(), "log1p_points");
}

const SIZE: ImageSize = ImageSize { width: 1242, height: 375 };

fn calib() -> Calib {
    let k = |tx: f64| Matrix3x4::new(700.0, 0.0, 600.0, tx, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let tr = Matrix3x4::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    Calib::new([k(0.0), k(0.0), k(0.0), k(-0.54 * 700.0)], Matrix3::identity(), tr, None).unwrap()
}

fn car(x: f64, y: f64, score: f64) -> Det3d {
    Det3d { bbox: Box3d { x, y, z: -1.0, l: 4.0, w: 2.0, h: 2.0, yaw: 0.0 }, class: Class::Car, score }
}

#[test]
fn pipeline_replaces_the_score_and_keeps_boxes_and_labels() {
    let c = calib();
    let lidar = vec![car(20.0, 0.0, 0.9), car(30.0, 6.0, 0.7), car(15.0, -5.0, 0.6), car(-20.0, 0.0, 0.95)];
    let p = |d: &Det3d| c.project_box(View::Left, &d.bbox, SIZE).unwrap();
    let left = vec![
        Det2d { bbox: p(&lidar[0]), class: Class::Car, score: 0.8 },
        Det2d { bbox: p(&lidar[2]), class: Class::Pedestrian, score: 0.9 },
    ];
    let input = FrameInput { calib: &c, left_size: SIZE, right_size: None, lidar: &lidar, left: &left, right: None, points: None };
    let cfg = FusionConfig::default();
    let m = model();
    let rules = match_and_fuse(&input, &cfg);
    let fitted = match_and_fuse_scored(&input, &cfg, &m);
    assert_eq!(rules.stats, fitted.stats);
    assert_eq!(rules.dets.len(), 3, "the box behind the camera is out of view");
    for (r, f) in rules.dets.iter().zip(&fitted.dets) {
        assert_eq!((r.origin, r.det.class, r.det.bbox), (f.origin, f.det.class, f.det.bbox));
        let Origin::Lidar { index, left: l, .. } = f.origin else { panic!("no recovery here") };
        let matched = l.map(|k| (left[k].class, left[k].score, 1.0));
        let mut e = evidence(lidar[index].score, matched, p(&lidar[index]).height(), lidar[index].bbox.x.hypot(lidar[index].bbox.y));
        e.left.matched = e.left.matched.map(|(cl, s, _)| (cl, s, geometry::iou_2d(&p(&lidar[index]), &left[l.unwrap()].bbox)));
        assert!((f.det.score - m.score(&e).unwrap()).abs() < 1e-12, "box {index}");
    }
    // The relabelled box (Pedestrian 2D on a Car) keeps the rules' label.
    assert_eq!(fitted.dets[2].det.class, Class::Pedestrian);
}

#[test]
fn relabel_false_keeps_the_lidar_label_and_takes_no_confirmation_from_another_class() {
    let c = calib();
    let lidar = vec![car(20.0, 0.0, 0.9), car(15.0, -5.0, 0.6)];
    let p = |d: &Det3d| c.project_box(View::Left, &d.bbox, SIZE).unwrap();
    let left = vec![
        Det2d { bbox: p(&lidar[0]), class: Class::Car, score: 0.8 },
        Det2d { bbox: p(&lidar[1]), class: Class::Pedestrian, score: 0.9 },
    ];
    let input = FrameInput { calib: &c, left_size: SIZE, right_size: None, lidar: &lidar, left: &left, right: None, points: None };
    let mut cfg = FusionConfig::default();
    let paper = match_and_fuse(&input, &cfg);
    assert_eq!((paper.dets[1].det.class, paper.dets[1].det.score, paper.stats.relabelled), (Class::Pedestrian, 0.9, 1));
    cfg.set("semantic.relabel=false").unwrap();
    let kept = match_and_fuse(&input, &cfg);
    assert_eq!((kept.dets[1].det.class, kept.dets[1].det.score, kept.stats.relabelled), (Class::Car, 0.6, 0));
    // The agreeing pair is fused as before.
    assert_eq!(kept.dets[0].det, paper.dets[0].det);
    assert!((kept.dets[0].det.score - 0.9 * 0.8 * 3.0).abs() < 1e-12);
}

#[test]
fn points_inside_the_boxes_reach_the_evidence_and_a_points_model() {
    use fusion::localizer::GeometricBaseline;
    use fusion::pipeline::{fuse_frame_scored, lidar_evidence};
    use point_ops::crop::CpuPointOps;
    let c = calib();
    let lidar = vec![car(20.0, 0.0, 0.9), car(30.0, 6.0, 0.7)];
    // 25 points inside the first box, 3 outside both.
    let mut points: Vec<[f32; 4]> = (0..25).map(|k| [19.0 + 0.08 * k as f32, 0.1, -0.5, 0.3]).collect();
    points.extend([[50.0, 0.0, 0.0, 0.1], [10.0, 10.0, 0.0, 0.1], [30.0, 6.0, 5.0, 0.1]]);
    let left = vec![Det2d { bbox: c.project_box(View::Left, &lidar[0].bbox, SIZE).unwrap(), class: Class::Car, score: 0.8 }];
    let input = FrameInput { calib: &c, left_size: SIZE, right_size: None, lidar: &lidar, left: &left, right: None, points: Some(&points) };
    let cfg = FusionConfig::default();
    let ev = lidar_evidence(&input, &cfg, Some(&CpuPointOps));
    assert_eq!(ev.iter().map(|(i, e)| (*i, e.points)).collect::<Vec<_>>(), vec![(0, Some(25)), (1, Some(0))]);
    assert_eq!(lidar_evidence(&input, &cfg, None)[0].1.points, None);

    // A population where the point count decides: the points model learns a positive weight.
    let mut rng = StdRng::seed_from_u64(9);
    let samples: Vec<Sample> = (0..4000)
        .map(|_| {
            let n: u32 = rng.random_range(0..200);
            let tp = rng.random_bool(if n > 50 { 0.8 } else { 0.2 });
            Sample { evidence: BoxEvidence { points: Some(n), ..evidence(0.5, None, 60.0, 20.0) }, target: tp as u8 as f64 }
        })
        .collect();
    let opts = FitOptions { points: true, ..FitOptions::default() };
    let m = ScoreModel::fit(&samples, &ids(5), &cfg, &opts).unwrap();
    assert!(m.uses_points() && m.features.last().unwrap() == "log1p_points");
    assert!(*m.classes[0].weights.last().unwrap() > 0.0);
    let back = ScoreModel::from_toml_str(&m.to_toml_string(), "points.toml").unwrap();
    assert!(back.uses_points());
    let out = fuse_frame_scored(&input, &cfg, &m, &CpuPointOps, &GeometricBaseline::default());
    let want = m.score(&ev[0].1).unwrap();
    assert!((out.dets[0].det.score - want).abs() < 1e-12);
    // Without the count the model would score the box lower (log1p(25) x a positive weight).
    let without = m.score(&BoxEvidence { points: Some(0), ..ev[0].1 }).unwrap();
    assert!(want > without);
}

/// A selection of one class (Car) whose chosen candidate is `exp (k 13)`, floor 0, keep labels.
fn selection() -> fusion::selection::Selection {
    use fusion::selection::{CandidateRecord, Selection, CRITERION};
    let input = vec![80.0; 9];
    let cand = |name: &str, map, k, floor: [f64; 3], relabel, ap: f64| {
        let mut c = CandidateRecord {
            name: name.to_string(),
            score_map: map,
            exp_k: k,
            score_min: None,
            score_max: None,
            score_thresholds: floor,
            relabel,
            ap: vec![ap; 9],
            mean: 0.0,
            worst_vs_input: 0.0,
            holds: false,
        };
        c.score_against(&input);
        c
    };
    let candidates = vec![
        cand("as_is, release floor, relabel", fusion::config::ScoreMap::AsIs, 10.0, [0.2, 0.3, 0.3], true, 79.0),
        cand("exp (k 13), floor 0, keep labels", fusion::config::ScoreMap::Exp, 13.0, [0.0; 3], false, 81.0),
    ];
    let (chosen, reason) = Selection::choose(&candidates).unwrap();
    Selection {
        folds: 5,
        seed: 15,
        frames: 50,
        criterion: CRITERION.to_string(),
        classes: vec!["Car".to_string()],
        lidar_input: input,
        score_thresholds: candidates[chosen].score_thresholds,
        relabel: candidates[chosen].relabel,
        candidates,
        chosen,
        reason,
        pinned: Vec::new(),
        skipped: Vec::new(),
    }
}

#[test]
fn the_best_candidate_that_holds_is_chosen_else_the_one_that_loses_least() {
    use fusion::selection::Selection;
    let mut s = selection();
    assert_eq!(s.chosen, 1, "the only candidate at or above the LiDAR input");
    assert!(s.candidates[1].holds && !s.candidates[0].holds);
    // A better mean that loses one entry by more than the tolerance does not win.
    s.candidates[0].ap = vec![90.0; 9];
    s.candidates[0].ap[4] = 79.9;
    s.candidates[0].score_against(&s.lidar_input);
    assert!(s.candidates[0].mean > s.candidates[1].mean && !s.candidates[0].holds);
    assert_eq!(Selection::choose(&s.candidates).unwrap().0, 1);
    // Within the tolerance it holds, and its mean wins.
    s.candidates[0].ap[4] = 79.96;
    s.candidates[0].score_against(&s.lidar_input);
    assert_eq!(Selection::choose(&s.candidates).unwrap().0, 0);
    // None holds: the one whose worst entry loses least.
    s.candidates[0].ap[4] = 70.0;
    s.candidates[0].score_against(&s.lidar_input);
    s.candidates[1].ap[0] = 75.0;
    s.candidates[1].score_against(&s.lidar_input);
    let (k, why) = Selection::choose(&s.candidates).unwrap();
    assert_eq!(k, 1, "-5 beats -10");
    assert!(why.contains("no candidate holds"), "{why}");
    assert!(Selection::choose(&[]).is_none());
}

#[test]
fn fuse_takes_the_models_settings_and_refuses_a_given_key_that_contradicts_them() {
    let mut fit_cfg = FusionConfig::default();
    fit_cfg.set("lidar.score_map=exp").unwrap();
    fit_cfg.set("lidar.exp_k=13").unwrap();
    fit_cfg.set("lidar.score_thresholds=[0,0,0]").unwrap();
    fit_cfg.semantic.relabel = false;
    let mut m = ScoreModel::fit(&population(5000, 4), &ids(50), &fit_cfg, &FitOptions::default()).unwrap();
    m.selection = Some(selection());
    // The record survives the file, and the table names the choice.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.toml");
    std::fs::write(&path, m.to_toml_string()).unwrap();
    let back = ScoreModel::from_file(&path).unwrap();
    assert_eq!(back, m);
    let table = back.selection.as_ref().unwrap().table();
    assert!(table.contains("* exp (k 13), floor 0, keep labels") && table.contains("LiDAR input"), "{table}");

    // Nothing given: the defaults give way to the model's settings.
    let mut cfg = FusionConfig::default();
    m.apply_settings(&mut cfg, &[]).unwrap();
    assert_eq!(cfg, fit_cfg);
    assert!(m.config_mismatch(&cfg).is_empty());
    // A given key with the model's value is fine; one with another value is refused, both named.
    let mut cfg = FusionConfig::default();
    cfg.semantic.relabel = false;
    m.apply_settings(&mut cfg, &["semantic.relabel".to_string()]).unwrap();
    for (set, key, given, fitted) in [
        ("lidar.score_map=as_is", "lidar.score_map", "\"as_is\"", "\"exp\""),
        ("lidar.exp_k=10", "lidar.exp_k", "10", "13"),
        ("lidar.score_thresholds=[0.2,0.3,0.3]", "lidar.score_thresholds", "[0.2, 0.3, 0.3]", "[0, 0, 0]"),
        ("semantic.relabel=true", "semantic.relabel", "true", "false"),
    ] {
        let mut cfg = FusionConfig::default();
        cfg.set(set).unwrap();
        if key == "lidar.exp_k" {
            cfg.set("lidar.score_map=exp").unwrap();
        }
        let err = m.apply_settings(&mut cfg, &[key.to_string()]).unwrap_err().0;
        assert!(err.contains(&format!("{key} = {given} was given")) && err.contains(&format!("fitted with {fitted}")), "{set}: {err}");
    }
    // Under settings the fit did not choose, the mismatch check still refuses.
    let mut cfg = FusionConfig::default();
    cfg.set("matching.tau_b=0.6").unwrap();
    m.apply_settings(&mut cfg, &["matching.tau_b".to_string()]).unwrap();
    assert!(m.config_mismatch(&cfg).iter().any(|d| d.starts_with("matching.tau_b")));
}

#[test]
fn the_keys_a_user_gave_are_told_from_the_defaults() {
    let text = "[matching]\ntau_b = 0.6\n[lidar]\nscore_map = \"exp\"\n";
    let keys = fusion::config::given_keys(Some(text), &["semantic.relabel=false".to_string(), " lidar.exp_k = 5".to_string()]);
    assert_eq!(keys, ["lidar.exp_k", "lidar.score_map", "matching.tau_b", "semantic.relabel"]);
    assert!(fusion::config::given_keys(None, &[]).is_empty());
}
