//! What a run measures: per-stage wall times (mean and p95), device reads, the process's memory.

use serde_json::json;
use std::collections::BTreeMap;
use std::time::Instant;

/// Per-stage wall times (ms), for the summary's and the benchmark's mean and p95, and per-stage
/// counts of device reads (each a synchronisation with the GPU; [`gpu::device_reads`]).
#[derive(Default)]
pub struct Timings {
    ms: BTreeMap<&'static str, Vec<f64>>,
    reads: BTreeMap<&'static str, Vec<u64>>,
}

impl Timings {
    pub fn add(&mut self, stage: &'static str, t: Instant) {
        self.add_ms(stage, t.elapsed().as_secs_f64() * 1e3);
    }
    pub fn add_ms(&mut self, stage: &'static str, ms: f64) {
        self.ms.entry(stage).or_default().push(ms);
    }
    /// The device reads of one run of `stage` since the count `before`.
    pub fn add_reads_since(&mut self, stage: &'static str, before: u64) {
        self.reads.entry(stage).or_default().push(gpu::device_reads() - before);
    }
    /// `n` device reads of one run of `stage`.
    pub fn add_reads(&mut self, stage: &'static str, n: u64) {
        self.reads.entry(stage).or_default().push(n);
    }
    /// A stage's times.
    pub fn get(&self, stage: &str) -> Option<&[f64]> {
        self.ms.get(stage).map(Vec::as_slice)
    }
    /// A stage's device reads per run (mean), where counted.
    pub fn reads_per_run(&self, stage: &str) -> Option<f64> {
        let v = self.reads.get(stage)?;
        Some(v.iter().sum::<u64>() as f64 / v.len().max(1) as f64)
    }
    /// (mean, p95) of a stage.
    pub fn stats(v: &[f64]) -> (f64, f64) {
        let mut s = v.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        let p95 = s[((s.len() as f64 * 0.95).ceil() as usize).clamp(1, s.len()) - 1];
        (s.iter().sum::<f64>() / s.len() as f64, p95)
    }
    pub fn json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (k, v) in &self.ms {
            let (mean, p95) = Self::stats(v);
            let mut row = json!({ "mean_ms": mean, "p95_ms": p95, "n": v.len() });
            if let Some(r) = self.reads_per_run(k) {
                row["device_reads_mean"] = json!(r);
            }
            m.insert(k.to_string(), row);
        }
        serde_json::Value::Object(m)
    }
}

/// A `/proc/self/status` field in MB (VmRSS: resident now; VmHWM: the peak so far).
fn status_mb(field: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    Some(line.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

pub fn rss_mb() -> Option<f64> {
    status_mb("VmRSS:")
}

/// Resident memory once the allocator has handed its free pages back (glibc's `malloc_trim`):
/// what the run still holds, without the transient buffers of the last frame that the
/// allocator keeps for reuse. Also what a long run wants between frames.
pub fn retained_mb() -> Option<f64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> i32;
        }
        // SAFETY: glibc's malloc_trim takes a byte count and only returns free memory to the OS.
        unsafe {
            malloc_trim(0);
        }
    }
    rss_mb()
}

pub fn peak_mb() -> Option<f64> {
    status_mb("VmHWM:")
}
