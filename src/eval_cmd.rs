//! `hlcf eval`: KITTI object evaluation identical to the official devkit (AP_R11 and AP_R40 for
//! bbox, bev, 3d and aos), and its benchmark (`--bench`).

use anyhow::{bail, Context, Result};
use kitti::eval::{self, EvalFrame, EvalOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Ground-truth folder of KITTI label files, e.g. ROOT/training/label_2.
    #[arg(long)]
    gt: PathBuf,
    /// Folder of result files (16 columns, score last), one per frame; a missing file is a frame
    /// without detections.
    #[arg(long)]
    pred: PathBuf,
    /// ImageSets file of the frames to evaluate (each must have a ground-truth file). Without it,
    /// every *.txt of --gt is evaluated.
    #[arg(long)]
    split: Option<PathBuf>,
    /// Classes to evaluate (of Car, Pedestrian, Cyclist), comma-separated. A class without any
    /// usable detection is not evaluated (as the devkit).
    #[arg(long, value_delimiter = ',', default_value = "Car,Pedestrian,Cyclist")]
    classes: Vec<String>,
    /// Write the rows as JSON records to this file (atomically). Refused inside --gt or --pred,
    /// or over the --split / --expect file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Fail instead of warning when more than half of the frames have no result file in --pred
    /// (an empty or mismatched folder would score AP 0).
    #[arg(long)]
    strict: bool,
    /// Result files may lack the score column; scores are then ignored (all detections rank equally).
    #[arg(long)]
    no_score: bool,
    /// Compare the strict rows with a devkit table (TSV: class metric difficulty ap_r11 ap_r40):
    /// fail unless the same rows are evaluated and every AP agrees within 0.01.
    #[arg(long)]
    expect: Option<PathBuf>,
    /// Benchmark: time the evaluation (rayon, candidate pruning) against the single-threaded dense
    /// baseline in this command, check they agree, and print frames/s and the ratio.
    #[arg(long)]
    bench: bool,
    /// With --bench: repeat the loaded frames cyclically to this many frames (e.g. 3769, the size
    /// of the val split).
    #[arg(long, requires = "bench")]
    bench_frames: Option<usize>,
    /// Draw the precision-recall curves into DIR: one PNG per class and metric (2D, BEV, 3D;
    /// the official overlaps), easy / moderate / hard on one figure with their AP in the legend.
    #[arg(long, value_name = "DIR")]
    plot: Option<PathBuf>,
    /// Further prediction folders to draw beside --pred on the same axes (one PNG per class,
    /// metric and difficulty, one curve per set) and to tabulate; needs --plot.
    #[arg(long, num_args = 1.., value_name = "PRED", requires = "plot")]
    compare: Vec<PathBuf>,
}

fn parse_classes(names: &[String]) -> Result<Vec<geometry::Class>> {
    let mut out = Vec::new();
    for n in names {
        let c = eval::EVAL_CLASSES
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(n.trim()))
            .with_context(|| format!("--classes: '{n}' is not one of Car, Pedestrian, Cyclist"))?;
        if !out.contains(&c) {
            out.push(c);
        }
    }
    Ok(out)
}

pub fn run(args: Args) -> Result<()> {
    let opts = EvalOptions { classes: parse_classes(&args.classes)?, ..EvalOptions::default() };
    if let Some(json) = &args.json {
        let inputs: Vec<&Path> = [Some(args.gt.as_path()), Some(args.pred.as_path()), args.split.as_deref(), args.expect.as_deref()]
            .into_iter()
            .flatten()
            .collect();
        kitti::guard_output_file(json, None, &inputs)?;
    }
    let t0 = Instant::now();
    let (frames, missing) = eval::load_frames_and_missing(&args.gt, &args.pred, args.split.as_deref(), args.no_score)?;
    let load_s = t0.elapsed().as_secs_f64();
    if frames.is_empty() {
        bail!("no frames to evaluate in {}", args.gt.display());
    }
    // Most frames without a result file: most likely the wrong folder, not a detector that saw
    // nothing.
    check_missing(&args.pred, frames.len(), &missing, args.strict)?;
    let n_det: usize = frames.iter().map(|f| f.det.len()).sum();
    let n_gt: usize = frames.iter().map(|f| f.gt.len()).sum();
    eprintln!("{} frames, {n_gt} ground-truth objects, {n_det} detections (read in {load_s:.3} s)", frames.len());

    if args.bench {
        return bench(&frames, &opts, args.bench_frames, load_s);
    }

    let rows = eval::evaluate(&frames, &opts);
    if rows.is_empty() {
        println!("nothing evaluated: no detection of the requested classes is usable for any metric");
    } else {
        print!("{}", eval::format_table(&rows));
        let cov = eval::Coverage::of(&frames);
        if !cov.aos && cov.bbox.iter().any(|&b| b) {
            println!("aos not evaluated: some detection has alpha = -10 (as the devkit)");
        }
    }
    if let Some(path) = &args.json {
        let records: Vec<eval::ApRecord> = rows.iter().map(|r| r.record()).collect();
        let mut text = serde_json::to_string_pretty(&records)?;
        text.push('\n');
        kitti::write_atomic(path, text.as_bytes())?;
        eprintln!("wrote {} rows to {}", records.len(), path.display());
    }
    if let Some(dir) = &args.plot {
        plot(&args, dir, &rows, &opts)?;
    }
    if let Some(path) = &args.expect {
        let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
        let expected = eval::parse_expected_tsv(&text, path)?;
        match eval::compare_expected(&rows, &expected, 0.01) {
            Ok(worst) => {
                println!("matches {} ({} rows, largest difference {worst:.6} AP)", path.display(), expected.len())
            }
            Err(msg) => bail!("does not match {}:\n{msg}", path.display()),
        }
    }
    Ok(())
}

/// A prediction folder's name on the pictures: its last path component, or its whole path where
/// another set's last component is the same.
fn set_names(paths: &[&Path]) -> Vec<String> {
    let last = |p: &Path| p.file_name().map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into_owned());
    paths
        .iter()
        .map(|p| if paths.iter().filter(|q| last(q) == last(p)).count() > 1 { p.display().to_string() } else { last(p) })
        .collect()
}

/// The warning (or, with --strict, the error) for a prediction folder without most frames.
fn check_missing(pred: &Path, frames: usize, missing: &[String], strict: bool) -> Result<()> {
    if 2 * missing.len() > frames {
        let msg = format!(
            "{} of {frames} frames have no result file in {} (e.g. {}); they count as frames without detections",
            missing.len(),
            pred.display(),
            pred.join(format!("{}.txt", missing[0])).display()
        );
        if strict {
            bail!("{msg} (--strict)");
        }
        eprintln!("warning: {msg}");
    }
    Ok(())
}

/// `--plot DIR` (and `--compare`): the pictures, written atomically; the compared sets' tables.
fn plot(args: &Args, dir: &Path, rows: &[eval::ApRow], opts: &EvalOptions) -> Result<()> {
    let mut inputs: Vec<&Path> = vec![args.gt.as_path(), args.pred.as_path()];
    inputs.extend(args.compare.iter().map(PathBuf::as_path));
    inputs.extend(args.split.as_deref());
    kitti::guard_output_dir(dir, None, &inputs).context("--plot")?;
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut paths = vec![args.pred.as_path()];
    paths.extend(args.compare.iter().map(PathBuf::as_path));
    let names = set_names(&paths);
    let mut pictures = eval::plot::difficulty_plots(rows, &names[0]).map_err(anyhow::Error::msg)?;
    if !args.compare.is_empty() {
        let mut sets = vec![(names[0].clone(), rows.to_vec())];
        for (p, name) in args.compare.iter().zip(&names[1..]) {
            let (frames, missing) = eval::load_frames_and_missing(&args.gt, p, args.split.as_deref(), args.no_score)?;
            check_missing(p, frames.len(), &missing, args.strict)?;
            let r = eval::evaluate(&frames, opts);
            println!("== {} ==", p.display());
            print!("{}", eval::format_table(&r));
            sets.push((name.clone(), r));
        }
        pictures.extend(eval::plot::compare_plots(&sets).map_err(anyhow::Error::msg)?.into_iter().map(|(s, png)| (format!("compare_{s}"), png)));
    }
    for (stem, png) in &pictures {
        kitti::write_atomic(&dir.join(format!("{stem}.png")), png)?;
    }
    eprintln!("wrote {} pictures to {}", pictures.len(), dir.display());
    Ok(())
}

fn bench(frames: &[EvalFrame], opts: &EvalOptions, bench_frames: Option<usize>, load_s: f64) -> Result<()> {
    let frames: Vec<EvalFrame> = match bench_frames {
        Some(n) if n != frames.len() => frames.iter().cycle().take(n).cloned().collect(),
        _ => frames.to_vec(),
    };
    let n = frames.len() as f64;
    // Warm up, then the best of five.
    let fast_rows = eval::evaluate(&frames, opts);
    let mut fast_s = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        let rows = eval::evaluate(&frames, opts);
        fast_s = fast_s.min(t.elapsed().as_secs_f64());
        if format!("{rows:?}") != format!("{fast_rows:?}") {
            anyhow::bail!("benchmark: two runs of the evaluation differ");
        }
    }
    let t = Instant::now();
    let base_rows = eval::evaluate_reference(&frames, opts);
    let base_s = t.elapsed().as_secs_f64();
    // Compared as printed, so that NaN precisions (no detections at a threshold) compare equal.
    let same = format!("{base_rows:?}") == format!("{fast_rows:?}");
    println!("benchmark: {} frames, {} rows", frames.len(), fast_rows.len());
    println!(
        "  evaluate ({} threads, pruned candidates): {:>9.4} s  {:>10.0} frames/s",
        eval::thread_count(),
        fast_s,
        n / fast_s
    );
    println!("  baseline (1 thread, dense overlaps):  {:>9.4} s  {:>10.0} frames/s", base_s, n / base_s);
    println!("  ratio: {:.1}x faster; identical curves and APs: {}", base_s / fast_s, if same { "yes" } else { "NO" });
    if bench_frames.is_none() {
        println!("  (reading the files took {load_s:.3} s more)");
    }
    if !same {
        bail!("the evaluation and the baseline disagree");
    }
    Ok(())
}
