//! Linear sum assignment (rectangular, f64 costs).
//!
//! Solved by the `lsap` crate: the Jonker-Volgenant-style shortest augmenting path algorithm of
//! Crouse (2016), translated from SciPy's `linear_sum_assignment`, so ties are broken exactly as
//! the authors' released Python code (which calls SciPy) breaks them. Checked against brute force
//! on thousands of small random matrices with ties, both orientations (tests/assign.rs).
//!
//! Non-finite costs never panic: NaN is treated as the worst possible cost, `+inf` / `-inf` as
//! worse / better than every finite cost (all mapped to finite values outside the finite range,
//! so an assignment of `min(rows, cols)` pairs always exists). Callers that must not pair on such
//! an entry (e.g. IoU NaN) filter the returned pairs by their own threshold.

/// Rows x cols cost matrix (row-major, rows*cols values). Returns (row, col) pairs of an optimal
/// assignment, min(rows, cols) pairs, sorted by row.
///
/// `maximize = true` maximises the total instead of minimising it.
///
/// # Panics
/// If `cost.len() != rows * cols` (a programming error, not a data error).
pub fn linear_sum_assignment(cost: &[f64], rows: usize, cols: usize, maximize: bool) -> Vec<(usize, usize)> {
    assert_eq!(cost.len(), rows * cols, "cost matrix has {} values, expected {rows} x {cols}", cost.len());
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    // Trivial shapes, frequent in matching (one box on one side): skip the solver.
    if rows == 1 || cols == 1 {
        let key = |v: f64| sanitize_key(v, maximize);
        let n = cost.len();
        let mut best = 0;
        for k in 1..n {
            if key(cost[k]) < key(cost[best]) {
                best = k;
            }
        }
        return if rows == 1 { vec![(0, best)] } else { vec![(best, 0)] };
    }
    let sanitized = sanitize(cost, maximize);
    let (r, c) = match lsap::solve(rows, cols, &sanitized, maximize) {
        Ok(rc) => rc,
        // Unreachable after sanitising (all entries finite: the problem is always feasible);
        // fall back to a greedy assignment rather than panic.
        Err(_) => return greedy(&sanitized, rows, cols, maximize),
    };
    let mut pairs: Vec<(usize, usize)> = r.into_iter().zip(c).collect();
    pairs.sort_unstable();
    pairs
}

/// Ordering key for the 1 x n / n x 1 shortcut: smaller is better. NaN is worst.
fn sanitize_key(v: f64, maximize: bool) -> f64 {
    if v.is_nan() {
        f64::INFINITY
    } else if maximize {
        -v
    } else {
        v
    }
}

/// Copy of `cost` with every non-finite entry mapped to a finite value outside the finite range:
/// NaN to the worst value for the direction, `+inf` above and `-inf` below every finite entry, by
/// a margin larger than any difference of sums of finite entries (so one such entry outweighs
/// everything finite). Finite entries are clamped to +-1e150 so that the margin cannot overflow.
fn sanitize(cost: &[f64], maximize: bool) -> Vec<f64> {
    if cost.iter().all(|v| v.is_finite() && v.abs() <= 1e150) {
        return cost.to_vec();
    }
    const BIG: f64 = 1e150;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &v in cost.iter().filter(|v| v.is_finite()) {
        lo = lo.min(v.clamp(-BIG, BIG));
        hi = hi.max(v.clamp(-BIG, BIG));
    }
    if !lo.is_finite() {
        // No finite entry: all that matters is the order NaN < -inf < +inf (or reversed).
        lo = 0.0;
        hi = 0.0;
    }
    let margin = (hi - lo + 1.0) * (cost.len() as f64 + 1.0);
    let (worst, best_inf, worst_inf) = if maximize {
        (lo - 2.0 * margin, hi + margin, lo - margin)
    } else {
        (hi + 2.0 * margin, lo - margin, hi + margin)
    };
    // best_inf: the infinity that is good for this direction (+inf maximising, -inf minimising).
    let good_inf = if maximize { f64::INFINITY } else { f64::NEG_INFINITY };
    cost.iter()
        .map(|&v| {
            if v.is_nan() {
                worst
            } else if v.is_infinite() {
                if v == good_inf {
                    best_inf
                } else {
                    worst_inf
                }
            } else {
                v.clamp(-BIG, BIG)
            }
        })
        .collect()
}

/// Greedy fallback (never expected to run): best remaining entry first.
fn greedy(cost: &[f64], rows: usize, cols: usize, maximize: bool) -> Vec<(usize, usize)> {
    let mut idx: Vec<usize> = (0..cost.len()).collect();
    idx.sort_by(|&a, &b| {
        let (x, y) = (sanitize_key(cost[a], maximize), sanitize_key(cost[b], maximize));
        x.total_cmp(&y)
    });
    let (mut ru, mut cu) = (vec![false; rows], vec![false; cols]);
    let mut out = Vec::new();
    for k in idx {
        let (r, c) = (k / cols, k % cols);
        if !ru[r] && !cu[c] {
            ru[r] = true;
            cu[c] = true;
            out.push((r, c));
        }
    }
    out.sort_unstable();
    out
}
