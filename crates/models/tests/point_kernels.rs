//! The point kernels on Burn's wgpu device (`models::point_kernels`, what the localizer runs on a
//! GPU) against their CPU twin, on the inputs where the contract is delicate: clouds with
//! repeated points (FPS ties, zero distances), more samples than points, centres without
//! neighbours in the radius, fewer than three known points. Indices equal, squared distances
//! bit-equal.

mod common;

use burn::tensor::{Device, Int, Tensor, TensorData};
use models::point_kernels;
use point_ops::sampling::{CpuSamplingOps, SamplingOps};

/// `batch` clouds of `n` points in a cube of side `side` around the origin, every third point a
/// repeat of an earlier one of its cloud (seeded).
fn clouds(batch: usize, n: usize, side: f32, seed: u64) -> Vec<[f32; 3]> {
    let v = testdata::uniform(4 * batch * n, seed);
    let mut out: Vec<[f32; 3]> = Vec::with_capacity(batch * n);
    for (k, c) in v.chunks_exact(4).enumerate() {
        let (start, i) = (k - k % n, k % n);
        // c[3] in [-1, 1) picks which earlier point of the cloud repeats
        let p = if i % 3 == 2 { out[start + ((c[3] + 1.0) / 2.0 * i as f32) as usize] } else { [c[0], c[1], c[2]].map(|x| x * side / 2.0) };
        out.push(p);
    }
    out
}

fn tensor(p: &[[f32; 3]], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(p.iter().flatten().copied().collect::<Vec<f32>>(), [p.len(), 3]), device)
}

fn ints<const D: usize>(t: Tensor<D, Int>) -> Vec<u32> {
    models::to_ints(t).unwrap().into_iter().map(|v| v as u32).collect()
}

#[test]
fn the_kernels_on_burns_device_equal_the_cpu_twin() {
    let Some(device) = common::wgpu_device() else { return };
    let cpu = CpuSamplingOps;
    for (batch, n, seed) in [(3, 37, 1), (2, 1300, 2), (1, 5, 3)] {
        let pts = clouds(batch, n, 4.0, seed);
        let t = tensor(&pts, &device);
        // FPS, including more samples than points (the tail repeats index 0)
        for np in [1, n / 2 + 1, n + 3] {
            let ours = ints(point_kernels::fps(t.clone(), batch, n, np));
            assert_eq!(ours, cpu.furthest_point_sample(&pts, batch, np).unwrap(), "fps: batch {batch}, n {n}, npoint {np}");
        }
        // ball query around a subset of the points and around far-away centres (no hits: zeros)
        let m = (n / 4).max(1);
        let mut centres: Vec<[f32; 3]> = (0..batch).flat_map(|b| pts[b * n..b * n + m].to_vec()).collect();
        centres[0] = [100.0, 100.0, 100.0];
        for (radius, ns) in [(0.5, 8), (2.0, 32), (1e-3, 4)] {
            let ours = ints(point_kernels::ball_query(t.clone(), tensor(&centres, &device), batch, n, m, 0.0, radius, ns));
            assert_eq!(ours, cpu.ball_query(&pts, &centres, batch, 0.0, radius, ns).unwrap(), "ball query: n {n}, radius {radius}, nsample {ns}");
        }
        // three-NN from every point to the centres, and to clouds of 1 and 2 known points
        for known in [centres.clone(), clouds(batch, 1, 4.0, seed + 10), clouds(batch, 2, 4.0, seed + 20)] {
            let k = known.len() / batch;
            let (d, i) = point_kernels::three_nn(t.clone(), tensor(&known, &device), batch, n, k);
            let (cd, ci) = cpu.three_nn(&pts, &known, batch).unwrap();
            assert_eq!(ints(i), ci.iter().flatten().copied().collect::<Vec<u32>>(), "three-NN indices: n {n}, m {k}");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            let cd: Vec<f32> = cd.iter().flatten().copied().collect();
            assert_eq!(bits(&models::to_vec(d).unwrap()), bits(&cd), "three-NN squared distances: n {n}, m {k}");
        }
    }
}
