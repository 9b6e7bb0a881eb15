//! PointNet++'s three point ops (farthest point sampling, ball query, three nearest neighbours)
//! behind one trait, with the semantics of mmcv's CUDA ops, so that the Frustum PointNet
//! localizer can run them on the CPU (here) or on the GPU (`gpu::GpuSamplingOps`, WGSL) with
//! IDENTICAL results.
//!
//! # Semantics (mmcv 2.x, `mmcv/ops/csrc/common/cuda/*_cuda_kernel.cuh`)
//! **Farthest point sampling** (`furthest_point_sample_cuda_kernel.cuh`, launched by
//! `pytorch/cuda/furthest_point_sample_cuda.cu`): per batch element the first index is 0; every
//! point keeps its smallest squared distance to the chosen set, starting from 1e10 (so distances
//! above 1e10 count as 1e10); each step picks the point with the largest such distance. Ties are
//! resolved as mmcv's block does it, which is NOT "the lowest index": the block has
//! `T = 2^floor(log2 N)` threads (at most 1024, `opt_n_threads`); thread `t` scans
//! `k = t, t + T, t + 2T, ...` and keeps its first strict maximum; then a tree reduction
//! (`h = T/2, T/4, ..., 1`: slot `s < h` merges slot `s + h`) keeps the slot `s` candidate unless
//! slot `s + h` is strictly larger. [`fps_block_size`] and [`CpuSamplingOps`] reproduce that
//! order. `npoint` may exceed the cloud's size: once every distinct point is chosen all
//! distances are 0, and the reduction returns index 0 for every further step. mmcv's "skip points with `mag <= 1e-3`" test is commented out in that kernel, so every
//! point takes part here too.
//!
//! **Ball query** (`ball_query_cuda_kernel.cuh`; output zero-filled in `mmcv/ops/ball_query.py`):
//! for each centre, the first `nsample` point indices in index order with
//! `d2 == 0 || (min_r2 <= d2 && d2 < max_r2)` (`min_r2 = min_radius * min_radius` in f32, same for
//! max: a point ON the centre is always taken, even when `min_radius > 0`); the first hit fills
//! every slot, later hits overwrite slots 1, 2, ... (so the rest stays padded with the first
//! hit); a centre without hits gets zeros.
//!
//! **Three NN** (`three_nn_cuda_kernel.cuh`): for each unknown point the 3 known points with the
//! smallest squared distance, in order, found by a scan in index order with strict `<`
//! comparisons (so of equal distances the lower index comes first). The kernel's output is the
//! SQUARED distance, and that is what [`SamplingOps::three_nn`] returns (bit-exact on both
//! twins); mmcv's Python wrapper (`mmcv/ops/three_nn.py`) returns `torch.sqrt` of it, which the
//! caller takes on the host (`f32::sqrt`, correctly rounded, [`three_nn_sqrt`]). With fewer than
//! 3 known points, the missing neighbours are distance `+inf` (mmcv's 1e40 in f32) and index 0.
//!
//! # Arithmetic contract (what a twin must reproduce bit for bit)
//! The squared distance of a = (ax, ay, az) and b is, in f32, every operation rounded separately
//! (no FMA; mmcv's nvcc build may contract, so mmcv itself can differ from this in the last bit):
//! ```text
//! dx = ax - bx;  dy = ay - by;  dz = az - bz;   d2 = (dx*dx + dy*dy) + dz*dz
//! ```
//! (`a - b` and `b - a` only differ in sign, so the order of a and b does not matter.)
//!
//! # Inputs
//! Points are `[x, y, z]` in batch-major order: `points.len() == batch * n`. Coordinates must be
//! finite with `|c| <= MAX_COORD` (1e18), so that no squared distance overflows: infinities
//! and NaNs (which CUDA's `fminf`/`fmaxf` and WGSL's `min`/`max` treat differently) never arise.
//! Invalid inputs are a [`SamplingError`] (the same one from every twin), never a panic.

use rayon::prelude::*;

/// The largest coordinate magnitude accepted: squared distances of such points stay finite.
pub const MAX_COORD: f32 = 1e18;
/// The most samples one farthest point sampling call may ask for (per batch element): with
/// `npoint` allowed above the cloud's size, this bounds the output.
pub const MAX_FPS_SAMPLES: usize = 1 << 20;
/// The initial "distance to the chosen set" of farthest point sampling (mmcv's `temp` fill).
pub const FPS_INIT_DIST: f32 = 1e10;

/// An input the ops refuse.
#[derive(Debug, Clone, PartialEq)]
pub enum SamplingError {
    /// `len` points (or centres) cannot be `batch` equal batch elements.
    Shape { what: &'static str, len: usize, batch: usize },
    /// A coordinate that is not finite or larger than [`MAX_COORD`].
    BadCoordinate { what: &'static str, index: usize, value: [f32; 3] },
    /// Farthest point sampling of more points than a batch element has.
    TooManySamples { npoint: usize, n: usize },
    /// Ball query radii must satisfy `0 <= min_radius < max_radius`, finite.
    BadRadius { min_radius: f32, max_radius: f32 },
    /// Ball query with `nsample == 0`.
    ZeroSamples,
    /// An output larger than u32 indices or memory can hold.
    TooLarge { what: &'static str },
}

impl std::fmt::Display for SamplingError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SamplingError::Shape { what, len, batch } => {
                write!(f, "{len} {what} cannot be split into {batch} equal batch elements")
            }
            SamplingError::BadCoordinate { what, index, value } => {
                write!(f, "{what} {index} has coordinates {value:?}: each must be finite with magnitude <= {MAX_COORD:e}")
            }
            SamplingError::TooManySamples { npoint, n } => {
                write!(f, "farthest point sampling of {npoint} points from {n} per batch element")
            }
            SamplingError::BadRadius { min_radius, max_radius } => {
                write!(f, "ball query radii must be finite with 0 <= min_radius < max_radius, got {min_radius} and {max_radius}")
            }
            SamplingError::ZeroSamples => f.write_str("ball query with nsample = 0"),
            SamplingError::TooLarge { what } => write!(f, "{what} too large"),
        }
    }
}
impl std::error::Error for SamplingError {}

/// PointNet++'s sampling and grouping ops (CPU here, GPU in the gpu crate), mmcv's semantics.
pub trait SamplingOps {
    /// Farthest point sampling of `npoint` points from each of `batch` clouds of equal size
    /// (`points.len() / batch`): `batch * npoint` indices into each cloud, batch-major.
    fn furthest_point_sample(&self, points: &[[f32; 3]], batch: usize, npoint: usize) -> Result<Vec<u32>, SamplingError>;

    /// For each of the `batch * m` centres (`m = centres.len() / batch`), `nsample` indices into
    /// its batch element's points: `batch * m * nsample` values, batch-major.
    fn ball_query(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        batch: usize,
        min_radius: f32,
        max_radius: f32,
        nsample: usize,
    ) -> Result<Vec<u32>, SamplingError>;

    /// For each unknown point, the squared distances and indices of its 3 nearest known points
    /// of the same batch element (nearest first).
    #[allow(clippy::type_complexity)]
    fn three_nn(&self, unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize) -> Result<(Vec<[f32; 3]>, Vec<[u32; 3]>), SamplingError>;

    /// How many calls were answered by a fallback instead of this implementation; 0 for
    /// implementations that cannot fall back.
    fn fallbacks(&self) -> u64 {
        0
    }
}

/// The squared distance of the arithmetic contract (no FMA: Rust never contracts `a*b + c`).
#[inline(always)]
pub fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    (dx * dx + dy * dy) + dz * dz
}

/// mmcv's FPS block size for `n` points: `max(min(1 << floor(log2 n), 1024), 1)`, with log2 taken
/// as mmcv does (`log(n) / log(2.0)` in f64, truncated).
pub fn fps_block_size(n: usize) -> usize {
    if n == 0 {
        return 1;
    }
    let pow2 = ((n as f64).ln() / 2f64.ln()) as u32;
    (1usize << pow2.min(10)).clamp(1, 1024)
}

/// `sqrt` of each distance: the value mmcv's Python `three_nn` returns.
pub fn three_nn_sqrt(dist2: &[[f32; 3]]) -> Vec<[f32; 3]> {
    dist2.iter().map(|d| [d[0].sqrt(), d[1].sqrt(), d[2].sqrt()]).collect()
}

/// `len / batch`, or the shape error; `batch == 0` requires `len == 0`.
pub fn per_batch(what: &'static str, len: usize, batch: usize) -> Result<usize, SamplingError> {
    if batch == 0 {
        return if len == 0 { Ok(0) } else { Err(SamplingError::Shape { what, len, batch }) };
    }
    if !len.is_multiple_of(batch) {
        return Err(SamplingError::Shape { what, len, batch });
    }
    Ok(len / batch)
}

/// Every coordinate finite and within [`MAX_COORD`].
pub fn check_coords(what: &'static str, pts: &[[f32; 3]]) -> Result<(), SamplingError> {
    // `!(a <= b)` is deliberate: it is true for NaN.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    let bad = pts.iter().position(|p| p.iter().any(|c| !(c.abs() <= MAX_COORD)));
    match bad {
        None => Ok(()),
        Some(index) => Err(SamplingError::BadCoordinate { what, index, value: pts[index] }),
    }
}

/// Checks of [`SamplingOps::furthest_point_sample`]'s inputs; returns `n` per batch element.
pub fn check_fps(points: &[[f32; 3]], batch: usize, npoint: usize) -> Result<usize, SamplingError> {
    let n = per_batch("points", points.len(), batch)?;
    // More samples than points is mmcv's behaviour too (the released box net asks 32 of as few
    // as 16): once every point is chosen all distances are 0 and index 0 repeats. Only an empty
    // cloud has nothing to sample.
    if n == 0 && npoint > 0 && batch > 0 {
        return Err(SamplingError::TooManySamples { npoint, n });
    }
    if n > u32::MAX as usize || npoint > MAX_FPS_SAMPLES || batch.checked_mul(npoint).is_none() {
        return Err(SamplingError::TooLarge { what: "farthest point sampling" });
    }
    check_coords("point", points)?;
    Ok(n)
}

/// Checks of [`SamplingOps::ball_query`]'s inputs; returns `(n, m)` per batch element.
pub fn check_ball_query(
    points: &[[f32; 3]],
    centres: &[[f32; 3]],
    batch: usize,
    min_radius: f32,
    max_radius: f32,
    nsample: usize,
) -> Result<(usize, usize), SamplingError> {
    let n = per_batch("points", points.len(), batch)?;
    let m = per_batch("centres", centres.len(), batch)?;
    if nsample == 0 {
        return Err(SamplingError::ZeroSamples);
    }
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(0.0 <= min_radius && min_radius < max_radius && (max_radius * max_radius).is_finite()) {
        return Err(SamplingError::BadRadius { min_radius, max_radius });
    }
    if n > u32::MAX as usize || centres.len().checked_mul(nsample).is_none_or(|v| v > isize::MAX as usize / 4) {
        return Err(SamplingError::TooLarge { what: "ball query" });
    }
    check_coords("point", points)?;
    check_coords("centre", centres)?;
    Ok((n, m))
}

/// Checks of [`SamplingOps::three_nn`]'s inputs; returns `(n unknown, m known)` per batch element.
pub fn check_three_nn(unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize) -> Result<(usize, usize), SamplingError> {
    let n = per_batch("unknown points", unknown.len(), batch)?;
    let m = per_batch("known points", known.len(), batch)?;
    if m > u32::MAX as usize {
        return Err(SamplingError::TooLarge { what: "three nn" });
    }
    check_coords("unknown point", unknown)?;
    check_coords("known point", known)?;
    Ok((n, m))
}

/// CPU twin, following mmcv's kernels step by step (FPS: thread by thread). Batch elements
/// (FPS), centres (ball query) and query points (three NN) run in parallel on rayon's pool, each
/// exactly as the kernel computes it, so the results do not depend on the thread count.
#[derive(Debug, Clone, Copy, Default)]
pub struct CpuSamplingOps;

/// Centres or query points per parallel task (each scans up to a whole cloud).
const POINTS_PER_TASK: usize = 64;

impl SamplingOps for CpuSamplingOps {
    fn furthest_point_sample(&self, points: &[[f32; 3]], batch: usize, npoint: usize) -> Result<Vec<u32>, SamplingError> {
        let n = check_fps(points, batch, npoint)?;
        if npoint == 0 || batch == 0 {
            return Ok(Vec::new());
        }
        let t = fps_block_size(n);
        let mut out = vec![0u32; batch * npoint];
        let scratch = || (vec![FPS_INIT_DIST; n], vec![0f32; t], vec![0u32; t]);
        out.par_chunks_mut(npoint).zip(points.par_chunks_exact(n)).for_each_init(scratch, |(temp, best, besti), (chosen, cloud)| {
            temp.fill(FPS_INIT_DIST);
            let mut old = 0usize;
            chosen[0] = 0;
            for slot in chosen[1..].iter_mut() {
                let p = cloud[old];
                // Each of the block's threads: its first strict maximum over k = tid + r*t.
                for tid in 0..t {
                    let (mut b, mut bi) = (-1f32, 0u32);
                    for k in (tid..n).step_by(t) {
                        let d = dist2(cloud[k], p);
                        let d2 = d.min(temp[k]);
                        temp[k] = d2;
                        if d2 > b {
                            b = d2;
                            bi = k as u32;
                        }
                    }
                    best[tid] = b;
                    besti[tid] = bi;
                }
                // The block's tree reduction: slot s keeps its own candidate unless s + h is larger.
                let mut h = t / 2;
                while h >= 1 {
                    for s in 0..h {
                        let (v1, v2) = (best[s], best[s + h]);
                        if v2 > v1 {
                            best[s] = v2;
                            besti[s] = besti[s + h];
                        }
                    }
                    h /= 2;
                }
                old = besti[0] as usize;
                *slot = old as u32;
            }
        });
        Ok(out)
    }

    fn ball_query(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        batch: usize,
        min_radius: f32,
        max_radius: f32,
        nsample: usize,
    ) -> Result<Vec<u32>, SamplingError> {
        let (n, m) = check_ball_query(points, centres, batch, min_radius, max_radius, nsample)?;
        let (min_r2, max_r2) = (min_radius * min_radius, max_radius * max_radius);
        let mut out = vec![0u32; centres.len() * nsample];
        out.par_chunks_mut(nsample).zip(centres.par_iter()).enumerate().with_min_len(POINTS_PER_TASK).for_each(|(i, (slots, c))| {
            let b = i.checked_div(m).unwrap_or(0);
            let cloud = &points[b * n..(b + 1) * n];
            let mut cnt = 0;
            for (k, p) in cloud.iter().enumerate() {
                let d2 = dist2(*c, *p);
                if d2 == 0.0 || (d2 >= min_r2 && d2 < max_r2) {
                    if cnt == 0 {
                        slots.fill(k as u32);
                    }
                    slots[cnt] = k as u32;
                    cnt += 1;
                    if cnt >= nsample {
                        break;
                    }
                }
            }
        });
        Ok(out)
    }

    fn three_nn(&self, unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize) -> Result<(Vec<[f32; 3]>, Vec<[u32; 3]>), SamplingError> {
        let (n, m) = check_three_nn(unknown, known, batch)?;
        Ok(unknown
            .par_iter()
            .enumerate()
            .with_min_len(POINTS_PER_TASK)
            .map(|(i, u)| {
                let b = i.checked_div(n).unwrap_or(0);
                let cloud = &known[b * m..(b + 1) * m];
                let (mut d, mut id) = ([f32::INFINITY; 3], [0u32; 3]);
                for (k, p) in cloud.iter().enumerate() {
                    let v = dist2(*u, *p);
                    let k = k as u32;
                    if v < d[0] {
                        d = [v, d[0], d[1]];
                        id = [k, id[0], id[1]];
                    } else if v < d[1] {
                        d = [d[0], v, d[1]];
                        id = [id[0], k, id[1]];
                    } else if v < d[2] {
                        d[2] = v;
                        id[2] = k;
                    }
                }
                (d, id)
            })
            .unzip())
    }
}
