//! Where tests and benchmarks find their data: the repository (and its shipped sample frame) and
//! `../shared` beside the checkout (or `$HLCF_SHARED`), which holds the real KITTI development
//! data. CI always has `../shared`: there (`CI` set) its absence fails the test; elsewhere the
//! test says so on stderr and checks what it can without it.

use std::path::PathBuf;

pub mod fuzz;
pub mod safetensors;

/// The manifest folder of the package under test: read when the test runs (cargo sets it), so a
/// build cache shared between checkouts in different places never points at another checkout.
pub fn package_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

/// The workspace root: the nearest folder at or above the package with `Cargo.lock`.
pub fn repo() -> PathBuf {
    let dir = package_dir();
    dir.ancestors().find(|d| d.join("Cargo.lock").is_file()).map(PathBuf::from).unwrap_or(dir)
}

/// The shipped sample: a KITTI root holding frame 000107 (stereo).
pub fn sample_root() -> PathBuf {
    repo().join("data/sample")
}

pub fn in_ci() -> bool {
    std::env::var_os("CI").is_some()
}

/// `rel` inside the shared folder, or `None` (with a note) where it is absent outside CI.
pub fn shared(rel: &str) -> Option<PathBuf> {
    let root = std::env::var_os("HLCF_SHARED").map(PathBuf::from).unwrap_or_else(|| repo().join("../shared"));
    let p = root.join(rel);
    if p.exists() {
        return Some(p);
    }
    assert!(!in_ci(), "CI runs with ../shared beside the checkout, but {} is absent", p.display());
    eprintln!("NOTE: {} is absent (set HLCF_SHARED): the checks that need it are skipped", p.display());
    None
}

/// max |a - b| / max |b| over the tensor (the relative error of the whole map).
pub fn rel_err(a: &[f32], b: &[f32]) -> (f64, f64) {
    assert_eq!(a.len(), b.len(), "lengths differ");
    let mut d = 0.0f64;
    let mut m = 0.0f64;
    for (x, y) in a.iter().zip(b) {
        d = d.max((*x as f64 - *y as f64).abs());
        m = m.max((*y as f64).abs());
    }
    (if m > 0.0 { d / m } else { d }, d)
}

/// `n` deterministic values in [-1, 1) from `seed` (a 64-bit LCG's top 24 bits): the same inputs
/// and weights in every run, without a random-number crate.
pub fn uniform(n: usize, seed: u64) -> Vec<f32> {
    let step = |s: u64| s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut s = step(seed);
    (0..n)
        .map(|_| {
            s = step(s);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}
