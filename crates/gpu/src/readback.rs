//! The process's count of device-to-host reads. Each read waits for the device to finish what it
//! was given (a full synchronisation: tens of microseconds on a real GPU, more on a busy one), so
//! their number per frame bounds a GPU run's latency at batch 1. The WGSL kernels' read
//! ([`crate::GpuContext`]'s one read function) and the networks' (`models::engine::to_vec` on a
//! GPU tensor) both count here.

use std::sync::atomic::{AtomicU64, Ordering};

static DEVICE_READS: AtomicU64 = AtomicU64::new(0);

/// Count one read of device memory by the host.
pub fn count_device_read() {
    DEVICE_READS.fetch_add(1, Ordering::Relaxed);
}

/// The reads of device memory by the host so far in this process.
pub fn device_reads() -> u64 {
    DEVICE_READS.load(Ordering::Relaxed)
}
