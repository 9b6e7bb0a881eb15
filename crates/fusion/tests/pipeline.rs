//! The frame pipeline (thresholds, module switches, unmatched policy, stats) and the
//! configuration (defaults, TOML, `key=value` overrides).

use fusion::config::{FusionConfig, ScoreMap, Unmatched};
use fusion::localizer::GeometricBaseline;
use fusion::pipeline::{fuse_frame, match_and_fuse, FrameInput, Origin, RecoveryRun};
use point_ops::crop::CpuPointOps;
use geometry::{Box2d, Box3d, Calib, Class, Det2d, Det3d, ImageSize, View};
use nalgebra::{Matrix3, Matrix3x4};

const SIZE: ImageSize = ImageSize { width: 1242, height: 375 };

fn calib() -> Calib {
    let k = |tx: f64| Matrix3x4::new(700.0, 0.0, 600.0, tx, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let tr = Matrix3x4::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    Calib::new([k(0.0), k(0.0), k(0.0), k(-0.54 * 700.0)], Matrix3::identity(), tr, None).unwrap()
}

fn car(x: f64, y: f64, score: f64) -> Det3d {
    Det3d { bbox: Box3d { x, y, z: -1.0, l: 4.0, w: 2.0, h: 2.0, yaw: 0.0 }, class: Class::Car, score }
}

/// The 2D box that matches `d` exactly in `view`.
fn det2d_of(c: &Calib, d: &Det3d, view: View, class: Class, score: f64) -> Det2d {
    Det2d { bbox: c.project_box(view, &d.bbox, SIZE).unwrap(), class, score }
}

struct Scene {
    calib: Calib,
    lidar: Vec<Det3d>,
    left: Vec<Det2d>,
}

/// 0: matched car (0.9, 2D 0.8); 1: in view, unmatched, 0.7; 2: in view, unmatched, 0.2 (below the
/// Car LiDAR threshold 0.3); 3: behind the camera; 4: matched, relabelled by a Pedestrian 2D box;
/// plus a 2D Car box below the RGB threshold and an unassigned valid one.
fn scene() -> Scene {
    let calib = calib();
    let lidar = vec![car(20.0, 0.0, 0.9), car(30.0, 6.0, 0.7), car(40.0, -6.0, 0.2), car(-20.0, 0.0, 0.95), car(15.0, -5.0, 0.6)];
    let left = vec![
        det2d_of(&calib, &lidar[0], View::Left, Class::Car, 0.8),
        Det2d { bbox: Box2d::new(50.0, 150.0, 90.0, 200.0), class: Class::Car, score: 0.4 },
        det2d_of(&calib, &lidar[4], View::Left, Class::Pedestrian, 0.7),
        Det2d { bbox: Box2d::new(1000.0, 150.0, 1100.0, 250.0), class: Class::Car, score: 0.95 },
    ];
    Scene { calib, lidar, left }
}

fn input(s: &Scene) -> FrameInput<'_> {
    FrameInput { calib: &s.calib, left_size: SIZE, right_size: None, lidar: &s.lidar, left: &s.left, right: None, points: None }
}

fn run(s: &Scene, cfg: &FusionConfig) -> fusion::pipeline::FrameOutput {
    fuse_frame(&input(s), cfg, &CpuPointOps, &GeometricBaseline::default())
}

fn lidar_index(o: &Origin) -> usize {
    match o {
        Origin::Lidar { index, .. } => *index,
        Origin::Recovered => panic!("no recovery expected"),
    }
}

#[test]
fn paper_rules_remove_unmatched_and_fuse_semantics() {
    let s = scene();
    let out = run(&s, &FusionConfig::paper());
    let ids: Vec<usize> = out.dets.iter().map(|d| lidar_index(&d.origin)).collect();
    assert_eq!(ids, vec![0, 4]);
    // 0: one view, same label: 0.9 * 0.8 * 3.
    assert_eq!(out.dets[0].det.class, Class::Car);
    assert!((out.dets[0].det.score - 2.16).abs() < 1e-9);
    assert_eq!(out.dets[0].origin, Origin::Lidar { index: 0, left: Some(0), right: None });
    // 4: one view, different label: the 2D label and score.
    assert_eq!(out.dets[1].det.class, Class::Pedestrian);
    assert!((out.dets[1].det.score - 0.7).abs() < 1e-12);
    // The geometry is the LiDAR box's.
    assert_eq!(out.dets[1].det.bbox, s.lidar[4].bbox);
    let st = &out.stats;
    assert_eq!(
        (st.lidar_in, st.lidar_below_threshold, st.lidar_matched, st.lidar_removed, st.lidar_out_of_view, st.lidar_kept_unmatched),
        (5, 1, 2, 1, 1, 0)
    );
    assert_eq!((st.left_in, st.rgb_below_threshold, st.left_matched, st.left_unassigned), (4, 1, 2, 1));
    assert_eq!((st.relabelled, st.out, st.lidar_out), (1, 2, 2));
    assert_eq!(st.recovery, RecoveryRun::NoRightDetections);
}

#[test]
fn keep_downweighted_keeps_confident_unmatched_boxes() {
    let s = scene();
    let mut cfg = FusionConfig::default();
    cfg.matching.unmatched = Unmatched::KeepDownweighted;
    cfg.matching.unmatched_min_score = 0.5;
    cfg.matching.unmatched_weight = 0.1;
    let out = run(&s, &cfg);
    let ids: Vec<usize> = out.dets.iter().map(|d| lidar_index(&d.origin)).collect();
    assert_eq!(ids, vec![0, 1, 4]);
    assert!((out.dets[1].det.score - 0.07).abs() < 1e-12);
    assert_eq!(out.dets[1].origin, Origin::Lidar { index: 1, left: None, right: None });
    assert_eq!((out.stats.lidar_kept_unmatched, out.stats.lidar_removed), (1, 0));
    // Below unmatched_min_score: removed.
    cfg.matching.unmatched_min_score = 0.75;
    let out = run(&s, &cfg);
    assert_eq!((out.stats.lidar_kept_unmatched, out.stats.lidar_removed), (0, 1));
}

#[test]
fn module_switches_are_the_ablation_rows() {
    let s = scene();
    // LiDAR only: everything that passes the threshold, scores as they are.
    let mut cfg = FusionConfig::paper();
    cfg.modules.matching = false;
    let out = run(&s, &cfg);
    let ids: Vec<usize> = out.dets.iter().map(|d| lidar_index(&d.origin)).collect();
    assert_eq!(ids, vec![0, 1, 3, 4]);
    assert!(out.dets.iter().zip([0.9, 0.7, 0.95, 0.6]).all(|(d, s)| d.det.score == s));
    // + Bbox Matching: LiDAR labels and scores of the matched boxes.
    let mut cfg = FusionConfig::paper();
    cfg.modules.semantic = false;
    let out = run(&s, &cfg);
    assert_eq!(out.dets.len(), 2);
    assert_eq!((out.dets[1].det.class, out.dets[1].det.score), (Class::Car, 0.6));
    assert_eq!(out.stats.relabelled, 0);
    // match_and_fuse = fuse_frame without recovery.
    assert_eq!(match_and_fuse(&input(&s), &FusionConfig::paper()).dets, run(&s, &FusionConfig::paper()).dets);
}

#[test]
fn score_maps_and_thresholds() {
    let mut cfg = FusionConfig::paper();
    cfg.lidar.score_map = ScoreMap::Exp;
    cfg.lidar.exp_k = 10.0;
    assert!((cfg.lidar.calibrate(10.0) - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
    cfg.lidar.score_map = ScoreMap::MinMax;
    cfg.lidar.score_min = Some(0.25);
    cfg.lidar.score_max = Some(187.0);
    assert!((cfg.lidar.calibrate(0.25)).abs() < 1e-12);
    assert!((cfg.lidar.calibrate(187.0) - 1.0).abs() < 1e-12);
    assert!((cfg.lidar.calibrate(500.0) - 1.0).abs() < 1e-12);
    assert!(cfg.rgb.passes(Class::Car, 0.5) && !cfg.rgb.passes(Class::Car, 0.4999));
    assert!(cfg.rgb.passes(Class::Pedestrian, 0.4) && cfg.lidar.passes(Class::Pedestrian, 0.2));

    // Point-GNN-like raw scores: with `exp`, matched boxes fuse on calibrated scores.
    let s = scene();
    let mut raw = s.lidar.clone();
    raw[0].score = 20.0;
    let sc = Scene { calib: s.calib.clone(), lidar: raw, left: s.left.clone() };
    let mut cfg = FusionConfig::paper();
    cfg.lidar.score_map = ScoreMap::Exp;
    let out = run(&sc, &cfg);
    let want = (1.0 - (-2.0f64).exp()) * 0.8 * 3.0;
    assert!((out.dets[0].det.score - want).abs() < 1e-9);
}

#[test]
fn right_view_matches_and_stats() {
    let s = scene();
    let right = vec![det2d_of(&s.calib, &s.lidar[1], View::Right, Class::Car, 0.9)];
    let mut inp = input(&s);
    inp.right = Some(&right);
    let out = match_and_fuse(&inp, &FusionConfig::paper());
    let ids: Vec<usize> = out.dets.iter().map(|d| lidar_index(&d.origin)).collect();
    assert_eq!(ids, vec![0, 1, 4]);
    assert!((out.dets[1].det.score - 0.7 * 0.9 * 3.0).abs() < 1e-9);
    assert_eq!(out.dets[1].origin, Origin::Lidar { index: 1, left: None, right: Some(0) });
    assert_eq!((out.stats.right_in, out.stats.right_matched, out.stats.right_unassigned), (1, 1, 0));
    // use_right = false ignores the right detections.
    let mut cfg = FusionConfig::paper();
    cfg.matching.use_right = false;
    assert_eq!(match_and_fuse(&inp, &cfg).dets.len(), 2);
    // With right detections and no points, recovery does not run.
    let out = fuse_frame(&inp, &FusionConfig::paper(), &CpuPointOps, &GeometricBaseline::default());
    assert_eq!(out.stats.recovery, RecoveryRun::NoPoints);
}

#[test]
fn robust_to_bad_inputs() {
    let calib = calib();
    let mut nan_box = car(20.0, 0.0, 0.9);
    nan_box.bbox.yaw = f64::NAN;
    let lidar = vec![nan_box, car(20.0, 0.0, f64::NAN), car(20.0, 0.0, 0.9)];
    let left = vec![
        Det2d { bbox: Box2d::new(f64::NAN, 1.0, 2.0, 3.0), class: Class::Car, score: 0.9 },
        Det2d { bbox: Box2d::new(10.0, 10.0, 10.0, 50.0), class: Class::Car, score: 0.9 },
        Det2d { bbox: Box2d::new(5000.0, 10.0, 6000.0, 50.0), class: Class::Car, score: 0.9 },
        Det2d { bbox: Box2d::new(1.0, 1.0, 5.0, 5.0), class: Class::Car, score: f64::NAN },
    ];
    let inp = FrameInput { calib: &calib, left_size: SIZE, right_size: None, lidar: &lidar, left: &left, right: None, points: None };
    let out = match_and_fuse(&inp, &FusionConfig::paper());
    assert!(out.dets.is_empty());
    assert_eq!(out.stats.lidar_below_threshold, 2);
    assert_eq!(out.stats.lidar_removed, 1);
    assert_eq!(out.stats.rgb_invalid + out.stats.rgb_below_threshold, 4);
    // Empty frame.
    let inp = FrameInput { calib: &calib, left_size: SIZE, right_size: None, lidar: &[], left: &[], right: None, points: None };
    assert!(match_and_fuse(&inp, &FusionConfig::default()).dets.is_empty());
}

#[test]
fn config_defaults_are_the_release() {
    let c = FusionConfig::default();
    assert_eq!(c.matching.tau_b, 0.5);
    assert_eq!(c.lidar.score_thresholds, [0.2, 0.3, 0.3]);
    assert_eq!(c.rgb.score_thresholds, [0.4, 0.4, 0.5]);
    assert!((c.semantic.prior - 1.0 / 3.0).abs() < 1e-15);
    assert!(c.modules.matching && c.modules.semantic && c.modules.recovery);
    assert_eq!(FusionConfig::paper().matching.unmatched, Unmatched::Remove);
    assert_eq!(c.recovery, fusion::recovery::RecoveryConfig::default());
}

#[test]
fn config_toml_round_trip_partial_tables_and_errors() {
    let c = FusionConfig::default();
    assert_eq!(FusionConfig::from_toml_str(&c.to_toml_string()).unwrap(), c);
    // A partial [rgb] keeps the RGB defaults for the rest, [lidar] its own.
    let c = FusionConfig::from_toml_str("[rgb]\nscore_map = \"min_max\"\n[lidar]\nexp_k = 5.0\n").unwrap();
    assert_eq!(c.rgb.score_thresholds, [0.4, 0.4, 0.5]);
    assert_eq!(c.rgb.score_map, ScoreMap::MinMax);
    assert_eq!(c.lidar.score_thresholds, [0.2, 0.3, 0.3]);
    assert_eq!(c.lidar.exp_k, 5.0);
    let c = FusionConfig::from_toml_str("[matching]\nunmatched = \"remove\"\n[modules]\nrecovery = false\n").unwrap();
    assert_eq!(c.matching.unmatched, Unmatched::Remove);
    assert!(!c.modules.recovery && c.modules.matching);
    // Unknown keys and bad values name the key.
    let e = FusionConfig::from_toml_str("[matching]\ntau = 0.5\n").unwrap_err().to_string();
    assert!(e.contains("tau"), "{e}");
    let e = FusionConfig::from_toml_str("[matching]\nunmatched = \"drop\"\n").unwrap_err().to_string();
    assert!(e.contains("unmatched") || e.contains("drop"), "{e}");
    let e = FusionConfig::from_toml_str("[matching]\ntau_b = 1.5\n").unwrap_err().to_string();
    assert!(e.contains("matching.tau_b"), "{e}");
    // Files: errors name the file.
    let dir = std::env::temp_dir().join(format!("hlcf_cfg_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("bad.toml");
    std::fs::write(&p, "[semantic]\nprior = \"a third\"\n").unwrap();
    let e = FusionConfig::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("prior"), "{e}");
    let e = FusionConfig::from_file(&dir.join("missing.toml")).unwrap_err().to_string();
    assert!(e.contains("missing.toml"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn config_set_overrides() {
    let mut c = FusionConfig::default();
    c.set("matching.tau_b=0.6").unwrap();
    c.set("matching.unmatched=remove").unwrap();
    c.set("rgb.score_thresholds=[0, 0.4, 0.7]").unwrap();
    c.set("lidar.score_map = exp").unwrap();
    c.set("lidar.exp_k=20").unwrap();
    c.set("lidar.score_min=0.25").unwrap();
    c.set("modules.semantic=false").unwrap();
    c.set("recovery.p_min=20").unwrap();
    assert_eq!(c.matching.tau_b, 0.6);
    assert_eq!(c.matching.unmatched, Unmatched::Remove);
    assert_eq!(c.rgb.score_thresholds, [0.0, 0.4, 0.7]);
    assert_eq!((c.lidar.score_map, c.lidar.exp_k, c.lidar.score_min), (ScoreMap::Exp, 20.0, Some(0.25)));
    assert!(!c.modules.semantic);
    assert_eq!(c.recovery.p_min, 20);
    for bad in ["matching.tau=0.5", "nosuch.key=1", "matching.tau_b", "matching.tau_b=abc", "modules.matching=3", "matching.tau_b.x=1"] {
        let before = c.clone();
        let e = c.set(bad).unwrap_err().to_string();
        assert!(!e.is_empty());
        assert_eq!(c, before, "a failed --set must not change the config ({bad})");
    }
}
