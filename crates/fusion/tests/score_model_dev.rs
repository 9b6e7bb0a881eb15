//! The fitted score fusion on the 1500 DEV frames, by 5-fold cross-validation over frames: fit on
//! 4/5, fuse the held-out 1/5 with that model, AP over the union of the held-out folds. For all
//! four LiDAR x 2D pairs, every Car R40 3D / BEV / 2D AP (easy, moderate, hard) must be at least
//! the LiDAR input's (within 0.05 AP), and the hxb pairs must gain at least 1 AP at 3D moderate.
//! Each fold's fit is checked not to contain a frame it is scored on (`check_disjoint`).
//!
//! The bar holds with `semantic.relabel = false` (the one-class LiDAR sets keep their label).
//! With the paper's relabelling, Frustum PointNets' 2D set turns true Cars into Pedestrians and
//! Cyclists, which no score can undo (Point-GNN: 2D moderate 95.29 -> 94.03): those rows are
//! printed too, not held to the bar.
//!
//! Needs ../shared (the testdata locator; a failure in CI when absent).

mod score_model_common;

use fusion::pipeline::match_and_fuse;
use kitti::eval::EvalFrame;
use score_model_common::*;

const FOLDS: usize = 5;
const SEED: u64 = 15;

#[test]
fn fitted_score_fusion_never_loses_against_the_lidar_input_on_dev() {
    let Some(root) = data_root() else { return };
    let mut failures = Vec::new();
    let mut table = String::new();
    for (lidar_set, rgb_set) in PAIRS {
        let frames = load(&root, lidar_set, rgb_set);
        let input: Vec<EvalFrame> =
            frames.iter().map(|f| EvalFrame { id: f.id.clone(), gt: f.labels.clone(), det: f.objects.clone() }).collect();
        let a_in = car_ap(&input);
        let rules = |cfg| -> Vec<EvalFrame> {
            frames
                .iter()
                .map(|f| EvalFrame { id: f.id.clone(), gt: f.labels.clone(), det: f.result(&match_and_fuse(&f.input(), cfg)) })
                .collect()
        };
        table += &format!("{lidar_set} + {rgb_set}  (Car R40; 3D | BEV | 2D, easy / moderate / hard)\n  LiDAR input                 {}\n", row(&a_in));
        let (cfg_paper_labels, cfg_keep) = (config(lidar_set, false), config(lidar_set, true));
        let (fit_keep, fit_s) = cross_validate(&frames, &cfg_keep, FOLDS, SEED);
        let a_keep = car_ap(&fit_keep);
        let multi_class_2d = frames.iter().any(|f| f.left.iter().any(|d| d.class != geometry::Class::Car));
        if multi_class_2d {
            let (fit_paper, _) = cross_validate(&frames, &cfg_paper_labels, FOLDS, SEED);
            table += &format!("  hlcf rules                  {}\n", row(&car_ap(&rules(&cfg_paper_labels))));
            table += &format!("  fitted (CV)                 {}\n", row(&car_ap(&fit_paper)));
            table += &format!("  hlcf rules, relabel=false   {}\n", row(&car_ap(&rules(&cfg_keep))));
        } else {
            // A one-class 2D set relabels nothing: both label policies are the same fusion.
            assert_eq!(car_ap(&rules(&cfg_keep)), car_ap(&rules(&cfg_paper_labels)));
            table += &format!("  hlcf rules                  {}\n", row(&car_ap(&rules(&cfg_keep))));
        }
        table += &format!(
            "  fitted (CV), relabel=false  {}   (fits {:.0} ms in all)\n",
            row(&a_keep),
            fit_s * 1e3
        );
        for key in KEYS {
            if a_keep[key] < a_in[key] - 0.05 {
                failures.push(format!("{lidar_set} + {rgb_set} {key}: fitted {:.2} < LiDAR input {:.2}", a_keep[key], a_in[key]));
            }
        }
        if lidar_set == "hxb_car_3d" && a_keep["3d_moderate"] < a_in["3d_moderate"] + 1.0 {
            failures.push(format!(
                "{lidar_set} + {rgb_set} 3d_moderate: fitted {:.2} gains less than 1 AP over {:.2}",
                a_keep["3d_moderate"], a_in["3d_moderate"]
            ));
        }
    }
    eprintln!("{table}");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
