//! The CPU twin of PointNet++'s sampling ops on tiny hand-checked inputs that pin mmcv's
//! semantics. The rules come from mmcv (open-mmlab/mmcv, main as of 2026-01, commit a8073c7):
//! - FPS: `mmcv/ops/csrc/common/cuda/furthest_point_sample_cuda_kernel.cuh` (first index 0 at
//!   line 40-41; `temp` filled with 1e10 in `mmcv/ops/furthest_point_sample.py`; per-thread
//!   strict `>` at lines 63-64; the reduction's `v2 > v1 ? i2 : i1` in `__update`, line 16; the
//!   `mag <= 1e-3` skip is commented out, lines 55-57) and the block size `opt_n_threads` in
//!   `mmcv/ops/csrc/pytorch/cuda/furthest_point_sample_cuda.cu`, lines 10-14.
//! - Ball query: `ball_query_cuda_kernel.cuh`, line 44 (`d2 == 0 || (d2 >= min_radius2 && d2 <
//!   max_radius2)`), lines 45-52 (first hit fills all slots, break at nsample); zeros from
//!   `new_zeros` in `mmcv/ops/ball_query.py`.
//! - Three NN: `three_nn_cuda_kernel.cuh`, lines 34-57 (strict `<` cascade, 1e40 start, index 0);
//!   the kernel writes squared distances, `mmcv/ops/three_nn.py` returns their sqrt.

use point_ops::sampling::{dist2, fps_block_size, three_nn_sqrt, CpuSamplingOps, SamplingError, SamplingOps};

fn xs(v: &[f32]) -> Vec<[f32; 3]> {
    v.iter().map(|&x| [x, 0.0, 0.0]).collect()
}

#[test]
fn fps_block_size_is_mmcvs_opt_n_threads() {
    for (n, t) in [(1, 1), (2, 2), (3, 2), (4, 4), (7, 4), (8, 8), (1000, 512), (1023, 512), (1024, 1024), (5000, 1024)] {
        assert_eq!(fps_block_size(n), t, "n = {n}");
    }
}

#[test]
fn fps_starts_at_0_and_takes_the_farthest() {
    // 0, 1, 2, 10 on a line: from 0 the farthest is 10 (index 3), then 2 (min distance 4), then 1.
    let got = CpuSamplingOps.furthest_point_sample(&xs(&[0.0, 1.0, 2.0, 10.0]), 1, 4).unwrap();
    assert_eq!(got, vec![0, 3, 2, 1]);
    // Two batch elements, each indexed within itself; npoint = 1 is just index 0.
    let got = CpuSamplingOps.furthest_point_sample(&xs(&[0.0, 1.0, 2.0, 10.0, 5.0, 4.0, -7.0, 5.0]), 2, 2).unwrap();
    assert_eq!(got, vec![0, 3, 0, 2]);
    assert_eq!(CpuSamplingOps.furthest_point_sample(&xs(&[3.0, 1.0]), 1, 1).unwrap(), vec![0]);
    // The first index is 0 even when point 0 is a tiny-magnitude point: mmcv's `mag <= 1e-3`
    // skip is commented out, so such points are sampled like any other.
    let got = CpuSamplingOps.furthest_point_sample(&[[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [5.0, 0.0, 0.0]], 1, 3).unwrap();
    assert_eq!(got, vec![0, 2, 1]);
}

#[test]
fn fps_ties_go_as_mmcvs_block_reduction_not_to_the_lowest_index() {
    // N = 4: 4 threads, one point each. Points 1 and 2 tie at distance 1. The reduction merges
    // slot 0 with 2 (2 wins: strictly larger than 0), slot 1 with 3 (1 stays), then slot 0 with 1:
    // equal, so slot 0's candidate, index 2, stays. The lowest-index rule would give 1.
    let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.0, 0.0]];
    assert_eq!(CpuSamplingOps.furthest_point_sample(&pts, 1, 2).unwrap(), vec![0, 2]);
    // N = 5: 4 threads, thread 0 scans k = 0 and 4. Points 1 and 4 tie: thread 0's 4 wins in the
    // end over thread 1's 1. Then from (0, 1, 0): point 1 is at min distance 1, farthest.
    let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 1.0, 0.0]];
    assert_eq!(CpuSamplingOps.furthest_point_sample(&pts, 1, 3).unwrap(), vec![0, 4, 1]);
    // N = 6: thread 1 scans k = 1 and 5, which tie: its FIRST strict maximum, 1, is its candidate.
    let pts = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5], [0.0, 2.0, 0.0]];
    assert_eq!(CpuSamplingOps.furthest_point_sample(&pts, 1, 2).unwrap(), vec![0, 1]);
}

#[test]
fn fps_distances_start_at_1e10() {
    // Points 3e5 and 2e5 from point 0 are both at min(d, 1e10) = 1e10: a tie, which the block
    // reduction resolves to index 2 (slot 0 merges 2 first), though index 1 is truly farther.
    let got = CpuSamplingOps.furthest_point_sample(&xs(&[0.0, 3e5, 2e5, 1.0]), 1, 2).unwrap();
    assert_eq!(got, vec![0, 2]);
}

#[test]
fn fps_with_duplicates_and_npoint_equal_to_n() {
    // All points equal: every distance is 0, the reduction keeps slot 0's candidate, thread 0's
    // first point: index 0 again and again.
    assert_eq!(CpuSamplingOps.furthest_point_sample(&[[1.0, 2.0, 3.0]; 5], 1, 5).unwrap(), vec![0; 5]);
    // Two distinct positions, npoint = N: after both are taken all distances are 0.
    let pts = xs(&[0.0, 0.0, 4.0, 4.0]);
    assert_eq!(CpuSamplingOps.furthest_point_sample(&pts, 1, 4).unwrap(), vec![0, 2, 0, 0]);
    // Distinct points, npoint = N: a permutation.
    let pts = xs(&[0.0, 3.0, 1.0, 7.0, 2.0, 9.0, 5.0]);
    let mut got = CpuSamplingOps.furthest_point_sample(&pts, 1, 7).unwrap();
    assert_eq!(got[..3], [0, 5, 6]);
    got.sort();
    assert_eq!(got, (0..7).collect::<Vec<u32>>());
}

#[test]
fn ball_query_order_padding_and_bounds() {
    let pts = xs(&[0.0, 1.0, 2.0, 3.0, 4.0]);
    let q = |c: f32, min_r: f32, max_r: f32, ns: usize| CpuSamplingOps.ball_query(&pts, &[[c, 0.0, 0.0]], 1, min_r, max_r, ns).unwrap();
    // Hits 0, 1, 2 (d2 = 0, 1, 4 < 6.25) in index order; the rest padded with the first hit.
    assert_eq!(q(0.0, 0.0, 2.5, 5), vec![0, 1, 2, 0, 0]);
    // d2 < max_r2 is strict: the point at exactly 2 (d2 = 4) is out.
    assert_eq!(q(0.0, 0.0, 2.0, 5), vec![0, 1, 0, 0, 0]);
    // min_r2 <= d2 is inclusive, and d2 == 0 is always in, even with min_radius > 0.
    assert_eq!(q(0.0, 1.0, 3.5, 5), vec![0, 1, 2, 3, 0]);
    assert_eq!(q(0.0, 1.5, 3.5, 5), vec![0, 2, 3, 0, 0]);
    // From 0.5: d2 = 0.25 < 0.36 for points 0 and 1 (out), 2.25 and 6.25 for 2 and 3 (in), 12.25 (out).
    assert_eq!(q(0.5, 0.6, 3.0, 4), vec![2, 3, 2, 2]);
    // The first hit need not be index 0; nsample smaller than the hits: the first ones.
    assert_eq!(q(4.0, 0.0, 1.5, 3), vec![3, 4, 3]);
    assert_eq!(q(0.0, 0.0, 10.0, 2), vec![0, 1]);
    // No hit: zeros.
    assert_eq!(q(10.0, 0.0, 1.0, 3), vec![0, 0, 0]);
    // Per batch element: indices into its own points.
    let got = CpuSamplingOps.ball_query(&xs(&[0.0, 9.0, 9.0, 0.0]), &xs(&[9.0, 9.0]), 2, 0.0, 1.0, 2).unwrap();
    assert_eq!(got, vec![1, 1, 0, 0]);
}

#[test]
fn three_nn_squared_distances_and_tie_order() {
    let known = xs(&[0.0, 1.0, 2.0, 3.0]);
    let (d, i) = CpuSamplingOps.three_nn(&xs(&[1.4, 0.0]), &known, 1).unwrap();
    assert_eq!(i, vec![[1, 2, 0], [0, 1, 2]]);
    let u = [1.4f32, 0.0, 0.0];
    assert_eq!(d[0], [dist2(u, known[1]), dist2(u, known[2]), dist2(u, known[0])]);
    // Squared, not sqrt: 0, 1, 4 from the origin; mmcv's Python value is the sqrt.
    assert_eq!(d[1], [0.0, 1.0, 4.0]);
    assert_eq!(three_nn_sqrt(&d[1..]), vec![[0.0, 1.0, 2.0]]);
    // Ties: strict `<`, so of equal distances the lower index comes first: 1, 2 and 4 are all at
    // distance 1, in index order; 4 still pushes out 0 (distance 4).
    let (d, i) = CpuSamplingOps.three_nn(&xs(&[0.0]), &xs(&[2.0, -1.0, 1.0, 3.0, 1.0]), 1).unwrap();
    assert_eq!((d[0], i[0]), ([1.0, 1.0, 1.0], [1, 2, 4]));
    let (d, i) = CpuSamplingOps.three_nn(&xs(&[0.0]), &xs(&[2.0, -1.0, 1.0, 3.0]), 1).unwrap();
    assert_eq!((d[0], i[0]), ([1.0, 1.0, 4.0], [1, 2, 0]));
    // Fewer than 3 known points: +inf and index 0 for the missing ones.
    let (d, i) = CpuSamplingOps.three_nn(&xs(&[0.0, 1.0]), &xs(&[5.0]), 1).unwrap();
    assert_eq!((d[1], i[1]), ([16.0, f32::INFINITY, f32::INFINITY], [0, 0, 0]));
    let (d, i) = CpuSamplingOps.three_nn(&xs(&[0.0]), &[], 1).unwrap();
    assert_eq!((d[0], i[0]), ([f32::INFINITY; 3], [0; 3]));
    // Per batch element.
    let (_, i) = CpuSamplingOps.three_nn(&xs(&[0.0, 0.0]), &xs(&[5.0, 1.0, 2.0, 0.5, 9.0, 7.0]), 2).unwrap();
    assert_eq!(i, vec![[1, 2, 0], [0, 2, 1]]);
}

#[test]
fn bad_inputs_are_errors_and_empty_inputs_are_empty() {
    let ops = CpuSamplingOps;
    let pts = xs(&[0.0, 1.0, 2.0, 3.0]);
    // More samples than points (mmcv allows it): the tie of 1 and 2 goes to 2 (the block's
    // reduction), then every distance is 0 and index 0 repeats.
    assert_eq!(ops.furthest_point_sample(&pts, 1, 7).unwrap(), vec![0, 3, 2, 1, 0, 0, 0]);
    assert!(matches!(ops.furthest_point_sample(&[], 1, 1), Err(SamplingError::TooManySamples { .. })));
    assert!(matches!(ops.furthest_point_sample(&pts, 3, 1), Err(SamplingError::Shape { .. })));
    assert!(matches!(ops.furthest_point_sample(&pts, 0, 1), Err(SamplingError::Shape { .. })));
    let nan = [[0.0, f32::NAN, 0.0], [1.0, 0.0, 0.0]];
    assert!(matches!(ops.furthest_point_sample(&nan, 1, 1), Err(SamplingError::BadCoordinate { index: 0, .. })));
    assert!(matches!(ops.ball_query(&pts, &nan, 1, 0.0, 1.0, 2), Err(SamplingError::BadCoordinate { .. })));
    assert!(matches!(ops.three_nn(&pts, &[[f32::INFINITY, 0.0, 0.0]], 1), Err(SamplingError::BadCoordinate { .. })));
    assert!(matches!(ops.three_nn(&[[2e18, 0.0, 0.0]], &pts, 1), Err(SamplingError::BadCoordinate { .. })));
    assert_eq!(ops.ball_query(&pts, &pts, 1, 0.0, 1.0, 0), Err(SamplingError::ZeroSamples));
    for (a, b) in [(1.0, 1.0), (2.0, 1.0), (-1.0, 1.0), (0.0, f32::NAN), (0.0, 1e20)] {
        assert!(matches!(ops.ball_query(&pts, &pts, 1, a, b, 2), Err(SamplingError::BadRadius { .. })), "{a} {b}");
    }
    // Empty batches, npoint = 0, no centres: empty answers.
    assert_eq!(ops.furthest_point_sample(&[], 0, 16), Ok(vec![]));
    assert_eq!(ops.furthest_point_sample(&pts, 1, 0), Ok(vec![]));
    assert_eq!(ops.ball_query(&[], &[], 0, 0.0, 1.0, 4), Ok(vec![]));
    assert_eq!(ops.ball_query(&pts, &[], 1, 0.0, 1.0, 4), Ok(vec![]));
    assert_eq!(ops.ball_query(&[], &pts, 1, 0.0, 1.0, 2), Ok(vec![0; 8]));
    assert_eq!(ops.three_nn(&[], &pts, 1), Ok((vec![], vec![])));
    // Errors name the problem.
    // More samples than points are allowed, but bounded.
    let too_many = point_ops::sampling::MAX_FPS_SAMPLES + 1;
    assert_eq!(ops.furthest_point_sample(&pts, 1, too_many), Err(SamplingError::TooLarge { what: "farthest point sampling" }));
    let e = ops.furthest_point_sample(&[], 1, 5).unwrap_err().to_string();
    assert!(e.contains("5 points from 0"), "{e}");
}
