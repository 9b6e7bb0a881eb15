//! linear_sum_assignment against brute force on small random matrices (ties, both shapes), and
//! non-finite inputs.

use fusion::assign::linear_sum_assignment;
use rand::{rngs::StdRng, Rng, SeedableRng};

/// Best total over all assignments of min(rows, cols) pairs.
fn brute_force(cost: &[f64], rows: usize, cols: usize, maximize: bool) -> f64 {
    fn rec(cost: &[f64], rows: usize, cols: usize, r: usize, used: &mut Vec<bool>, maximize: bool, transpose: bool) -> f64 {
        let (n, m) = if transpose { (cols, rows) } else { (rows, cols) };
        if r == n {
            return 0.0;
        }
        let mut best = if maximize { f64::NEG_INFINITY } else { f64::INFINITY };
        for c in 0..m {
            if used[c] {
                continue;
            }
            used[c] = true;
            let v = if transpose { cost[c * cols + r] } else { cost[r * cols + c] };
            let t = v + rec(cost, rows, cols, r + 1, used, maximize, transpose);
            used[c] = false;
            if (maximize && t > best) || (!maximize && t < best) {
                best = t;
            }
        }
        best
    }
    let transpose = rows > cols;
    let m = if transpose { rows } else { cols };
    rec(cost, rows, cols, 0, &mut vec![false; m], maximize, transpose)
}

fn check_valid(pairs: &[(usize, usize)], rows: usize, cols: usize) {
    assert_eq!(pairs.len(), rows.min(cols), "{pairs:?} for {rows}x{cols}");
    assert!(pairs.windows(2).all(|w| w[0].0 < w[1].0), "not sorted by row / repeated row: {pairs:?}");
    let mut cs: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    cs.sort_unstable();
    cs.dedup();
    assert_eq!(cs.len(), pairs.len(), "repeated column: {pairs:?}");
    assert!(pairs.iter().all(|&(r, c)| r < rows && c < cols));
}

fn total(cost: &[f64], cols: usize, pairs: &[(usize, usize)]) -> f64 {
    pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum()
}

#[test]
fn random_matrices_match_brute_force() {
    let mut rng = StdRng::seed_from_u64(20240611);
    let mut n = 0;
    for trial in 0..6000 {
        let rows = rng.random_range(0..=6);
        let cols = rng.random_range(0..=6);
        let maximize = rng.random_bool(0.5);
        // Three kinds: few distinct integers (many ties), f32-rounded IoU-like values with many
        // zeros (what matching sees), and full-range floats.
        let kind = trial % 3;
        let cost: Vec<f64> = (0..rows * cols)
            .map(|_| match kind {
                0 => rng.random_range(0..3) as f64,
                1 => {
                    if rng.random_bool(0.6) {
                        0.0
                    } else {
                        rng.random::<f32>() as f64
                    }
                }
                _ => rng.random_range(-100.0..100.0),
            })
            .collect();
        let pairs = linear_sum_assignment(&cost, rows, cols, maximize);
        check_valid(&pairs, rows, cols);
        if rows > 0 && cols > 0 {
            let got = total(&cost, cols, &pairs);
            let want = brute_force(&cost, rows, cols, maximize);
            assert!((got - want).abs() < 1e-9, "trial {trial}: {rows}x{cols} max={maximize} got {got} want {want}\n{cost:?}\n{pairs:?}");
            n += 1;
        }
    }
    assert!(n > 4000);
}

#[test]
fn known_small_cases() {
    // Classic 3x3 (SciPy's docstring example): minimum 5 with rows -> cols 1, 0, 2.
    let c = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
    assert_eq!(linear_sum_assignment(&c, 3, 3, false), vec![(0, 1), (1, 0), (2, 2)]);
    // Maximising IoU: the greedy choice (0,0)=0.9 would force (1,1)=0.0; optimal is 0.8+0.85.
    let iou = [0.9, 0.8, 0.85, 0.0];
    assert_eq!(linear_sum_assignment(&iou, 2, 2, true), vec![(0, 1), (1, 0)]);
    // Rectangular both ways.
    let wide = [0.1, 0.7, 0.3];
    assert_eq!(linear_sum_assignment(&wide, 1, 3, true), vec![(0, 1)]);
    assert_eq!(linear_sum_assignment(&wide, 3, 1, true), vec![(1, 0)]);
    let tall = [0.1, 0.2, 0.9, 0.3, 0.5, 0.6]; // 3x2
    assert_eq!(linear_sum_assignment(&tall, 3, 2, true), vec![(1, 0), (2, 1)]);
    // Empty.
    assert!(linear_sum_assignment(&[], 0, 4, true).is_empty());
    assert!(linear_sum_assignment(&[], 3, 0, false).is_empty());
}

#[test]
fn non_finite_costs_do_not_panic() {
    let nan = f64::NAN;
    // NaN is the worst entry in either direction.
    let c = [nan, 0.6, 0.7, 0.1];
    assert_eq!(linear_sum_assignment(&c, 2, 2, true), vec![(0, 1), (1, 0)]);
    assert_eq!(linear_sum_assignment(&c, 2, 2, false), vec![(0, 1), (1, 0)]);
    // +inf is the best when maximising, the worst when minimising.
    let c = [f64::INFINITY, 0.6, 0.7, 0.1];
    assert_eq!(linear_sum_assignment(&c, 2, 2, true), vec![(0, 0), (1, 1)]);
    assert_eq!(linear_sum_assignment(&c, 2, 2, false), vec![(0, 1), (1, 0)]);
    // All NaN, shortcuts, huge finite values.
    assert_eq!(linear_sum_assignment(&[nan; 6], 2, 3, true).len(), 2);
    assert_eq!(linear_sum_assignment(&[nan, 0.2, nan], 1, 3, true), vec![(0, 1)]);
    assert_eq!(linear_sum_assignment(&[nan, 0.2, nan], 3, 1, false), vec![(1, 0)]);
    let c = [f64::MAX, -f64::MAX, f64::NEG_INFINITY, nan, 1.0, 2.0];
    let p = linear_sum_assignment(&c, 2, 3, false);
    assert_eq!(p.len(), 2);
    assert_eq!(p[0], (0, 2), "{p:?}");
}
