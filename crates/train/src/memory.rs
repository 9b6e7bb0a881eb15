//! The process's heap policy while training: keep freed memory for reuse.
//!
//! Why: a training step at batch 32 allocates and frees maps of tens to hundreds of MB (the
//! grouped maps are 0.5M rows x 64-128 channels) dozens of times, forward and backward. glibc
//! serves every block above its mmap threshold (32 MB at most) with fresh pages from the kernel
//! and unmaps them on free, so each new map costs a page fault per 4 KiB and the kernel's zeroing
//! of every page, on the thread that touches it first. With mmap off and trimming off the heap
//! keeps freed blocks and serves the next map from them. Measured on the 2-core AMD VM
//! (`cargo bench --workspace --bench train_step`, 2026-12-23): 12.0 s a step before, 5.2 s
//! after (means of 4 steps); the peak resident memory is the same (about 3.7 GB), it is just not
//! given back between steps. Inference keeps `main`'s policy (a fixed mmap threshold).

/// Turn off glibc's mmap for large blocks and its heap trimming, for the rest of the process.
/// A no-op where the C library is not glibc. Call it before other threads allocate (mallopt is
/// not thread-safe): `hlcf train-localizer` calls it first thing.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters (both values valid for these options); the
    // callers run it before any other thread allocates.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}
