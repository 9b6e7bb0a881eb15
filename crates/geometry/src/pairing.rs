//! One-to-one pairing of two box lists that should be the same (a GPU run against the CPU's,
//! say): each box of one list may claim at most one box of the other.

/// The indices of `want` left without a partner in `got` when each box of `want` is paired with
/// its own box of `got` among the candidates `close` admits (returning the pair's quality, higher
/// is better), best quality first. No box of `got` is claimed twice. Meant for near-identical
/// lists, where the tolerances leave each box few candidates and this greedy pass over all
/// admissible pairs is the assignment.
pub fn unmatched_one_to_one<T>(want: &[T], got: &[T], close: impl Fn(&T, &T) -> Option<f64>) -> Vec<usize> {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (i, a) in want.iter().enumerate() {
        for (j, b) in got.iter().enumerate() {
            if let Some(q) = close(a, b) {
                pairs.push((q, i, j));
            }
        }
    }
    pairs.sort_by(|x, y| y.0.total_cmp(&x.0));
    let (mut used_want, mut used_got) = (vec![false; want.len()], vec![false; got.len()]);
    for (_, i, j) in pairs {
        if !used_want[i] && !used_got[j] {
            used_want[i] = true;
            used_got[j] = true;
        }
    }
    (0..want.len()).filter(|&i| !used_want[i]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_claims_one_twin_only() {
        let close = |a: &f64, b: &f64| ((a - b).abs() < 0.1).then(|| -(a - b).abs());
        // two wanted boxes near one got box: one of them is left over
        assert_eq!(unmatched_one_to_one(&[1.0, 1.05], &[1.02], close), vec![1]);
        assert!(unmatched_one_to_one(&[1.0, 2.0], &[2.01, 0.99], close).is_empty());
        assert_eq!(unmatched_one_to_one(&[1.0], &[], close), vec![0]);
    }
}
