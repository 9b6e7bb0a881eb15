//! The `gemm` roofline the CPU engine's convs are held to, measured in the benchmark's own run.

use std::time::Instant;

/// GFLOP/s of `gemm` on the product of a stride-1 3x3 conv of ResNet layer3's shape (256
/// channels, 26 x 84 pixels, k = 9 x 256), all threads, best of 8.
pub fn gemm_roofline() -> f64 {
    let (m, n, k) = (26 * 84, 256, 9 * 256);
    let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 * 0.01).collect();
    let mut c = vec![0.0f32; m * n];
    let mut best = f64::INFINITY;
    for _ in 0..8 {
        let t = Instant::now();
        // SAFETY: dense row-major buffers of exactly m*k, k*n and m*n values.
        unsafe {
            gemm::gemm(m, n, k, c.as_mut_ptr(), 1, n as isize, false, a.as_ptr(), 1, k as isize, b.as_ptr(), 1, n as isize,
                1.0, 1.0, false, false, false, gemm::Parallelism::Rayon(0));
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (m * n * k) as f64 / best / 1e9
}
