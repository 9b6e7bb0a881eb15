//! Host kernels compiled twice: as written, and with AVX2 (chosen at run time). The release
//! build targets baseline x86-64, where plain loops get 128-bit vectors only. No FMA: the
//! rounding is the same in both versions.

macro_rules! kernel {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2($($arg: $ty),*) {
                body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked above)
                return unsafe { avx2($($arg),*) };
            }
            body($($arg),*)
        }
    };
}

pub(crate) use kernel;

kernel! {
    /// Adds the rows of `g` (`[rows, a.len()]`) to `a`: a bias gradient's sums, in f32 over runs
    /// of [`crate::batch_norm_relu::F32_RUN`] rows, f64 beyond.
    pub(crate) fn k_column_sums(g: &[f32], a: &mut [f64]) {
        let c = a.len();
        if c == 0 {
            return;
        }
        let mut run_sum = vec![0f32; c];
        for run in g.chunks(crate::batch_norm_relu::F32_RUN * c) {
            run_sum.fill(0.0);
            for row in run.chunks_exact(c) {
                let row = &row[..c];
                for j in 0..c {
                    run_sum[j] += row[j];
                }
            }
            for j in 0..c {
                a[j] += run_sum[j] as f64;
            }
        }
    }
}
