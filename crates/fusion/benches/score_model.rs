//! The fitted score fusion per frame, single thread, on the 1500 DEV frames with real
//! detections, against the rule-based fusion in the same run.
//!
//! `cargo bench -p hlcf-fusion --bench score_model` (data: ../shared/data beside the checkout, or
//! `$HLCF_SHARED/data`).
//!
//! Timed, per pair (the README's configurations, `semantic.relabel = false`):
//! - fit: the fit rows (Bbox Matching, evidence, targets against the labels) and
//!   `ScoreModel::fit` on all 1500 frames (what `hlcf fuse-fit` does, less file I/O);
//! - fuse: `match_and_fuse_scored` (Bbox Matching + the model's score) against `match_and_fuse`
//!   (Bbox Matching + Semantic Fusion), the baseline; goal < 0.2 ms a frame.

#[path = "../tests/score_model_common/mod.rs"]
mod score_model_common;

use fusion::pipeline::{match_and_fuse, match_and_fuse_scored};
use fusion::score_model::{FitOptions, Sample, ScoreModel};
use score_model_common::*;
use std::hint::black_box;
use std::time::Instant;

/// Median of `runs` timings of `f`, in seconds.
fn median(runs: usize, f: &mut dyn FnMut()) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[runs / 2]
}

fn main() {
    let Some(root) = data_root() else {
        eprintln!("no DEV data (set HLCF_SHARED): nothing to benchmark");
        return;
    };
    for (lidar_set, rgb_set) in [PAIRS[0], PAIRS[3]] {
        let frames = load(&root, lidar_set, rgb_set);
        let n = frames.len() as f64;
        let cfg = config(lidar_set, true);
        let ids: Vec<String> = frames.iter().map(|f| f.id.clone()).collect();
        let mut rows: Vec<Sample> = Vec::new();
        let t_rows = median(5, &mut || rows = frames.iter().flat_map(|f| f.samples(&cfg)).collect());
        let mut model = None;
        let t_fit = median(5, &mut || model = Some(ScoreModel::fit(&rows, &ids, &cfg, &FitOptions::default()).unwrap()));
        let model = model.unwrap();
        let inputs: Vec<_> = frames.iter().map(|f| f.input()).collect();
        let t_rules = median(11, &mut || {
            for i in &inputs {
                black_box(match_and_fuse(black_box(i), &cfg));
            }
        });
        let t_model = median(11, &mut || {
            for i in &inputs {
                black_box(match_and_fuse_scored(black_box(i), &cfg, &model));
            }
        });
        println!(
            "{lidar_set} + {rgb_set}: {} frames, {} fit rows, model file {} bytes",
            frames.len(),
            rows.len(),
            model.to_toml_string().len()
        );
        for c in &model.classes {
            let w: Vec<String> = model.features.iter().zip(&c.weights).map(|(f, w)| format!("{f} {w:.3}")).collect();
            println!("  {} model ({} rows): bias {:.3}; {}", c.class, c.samples, c.bias, w.join(", "));
        }
        println!(
            "  fit:  rows {:.4} ms/frame + fit {:.4} ms/frame = {:.3} s for the set",
            t_rows / n * 1e3,
            t_fit / n * 1e3,
            t_rows + t_fit
        );
        println!(
            "  fuse: rules {:.4} ms/frame, with the model {:.4} ms/frame (goal < 0.2 ms), ratio {:.2}x",
            t_rules / n * 1e3,
            t_model / n * 1e3,
            t_model / t_rules
        );
    }
}
