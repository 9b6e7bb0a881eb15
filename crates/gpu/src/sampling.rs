//! GPU twin of `point_ops::sampling::CpuSamplingOps`: PointNet++'s farthest point sampling, ball
//! query and three nearest neighbours as WGSL kernels (`shaders/furthest_point_sample.wgsl`,
//! `ball_query.wgsl`, `three_nn.wgsl`) on the shared device, with mmcv's semantics and the CPU
//! twin's f32 arithmetic: identical results (indices equal, distances bit-equal).

use super::{bind_group, pipeline, FallbackGuard, GpuContext, GpuError, Reusable, MAX_WORKGROUPS, WORKGROUP};
use point_ops::sampling::{check_ball_query, check_fps, check_three_nn, fps_block_size, CpuSamplingOps, SamplingError, SamplingOps};
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

/// The kernels' sources (also launched on Burn's tensors by `models::point_kernels`).
pub const FPS_WGSL: &str = include_str!("../../../shaders/furthest_point_sample.wgsl");
pub const BALL_QUERY_WGSL: &str = include_str!("../../../shaders/ball_query.wgsl");
pub const THREE_NN_WGSL: &str = include_str!("../../../shaders/three_nn.wgsl");
/// three_nn.wgsl's start value for neighbours never found; each launcher turns it into +inf.
pub const THREE_NN_NONE: f32 = 3e38;
/// The workgroup size every kernel declares (`@workgroup_size(256)`).
pub const WORKGROUP_SIZE: u32 = super::WORKGROUP;

struct Buffers {
    a: Reusable,
    b: Reusable,
    temp: Reusable,
    out: Reusable,
    params: wgpu::Buffer,
}

/// GPU twin of `CpuSamplingOps` on the shared device. Buffers are kept between calls.
///
/// As `GpuPointOps`: the `SamplingOps` methods never fail on the GPU's account (a GPU error, or
/// an input too large for one binding, is answered by the CPU twin with a one-line notice, and
/// counted in [`GpuSamplingOps::fallbacks`]); `try_furthest_point_sample` / `try_ball_query` /
/// `try_three_nn` run on the GPU or return the error, never the CPU's answer. Invalid inputs
/// (see `point_ops::sampling`) are the CPU twin's [`SamplingError`] from both, never a fallback.
pub struct GpuSamplingOps {
    ctx: Arc<GpuContext>,
    fps: wgpu::ComputePipeline,
    ball: wgpu::ComputePipeline,
    nn: wgpu::ComputePipeline,
    bufs: Mutex<Buffers>,
    guard: FallbackGuard,
}

/// A sampling call's failure: the input is refused, or the GPU failed.
#[derive(Debug)]
pub enum SamplingGpuError {
    Input(SamplingError),
    Gpu(GpuError),
}

impl std::fmt::Display for SamplingGpuError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SamplingGpuError::Input(e) => e.fmt(f),
            SamplingGpuError::Gpu(e) => e.fmt(f),
        }
    }
}
impl std::error::Error for SamplingGpuError {}
impl From<GpuError> for SamplingGpuError {
    fn from(e: GpuError) -> Self {
        SamplingGpuError::Gpu(e)
    }
}
impl From<SamplingError> for SamplingGpuError {
    fn from(e: SamplingError) -> Self {
        SamplingGpuError::Input(e)
    }
}

type NnResult = (Vec<[f32; 3]>, Vec<[u32; 3]>);

impl GpuSamplingOps {
    pub fn new(ctx: Arc<GpuContext>) -> GpuSamplingOps {
        let d = &ctx.device;
        let fps = pipeline(d, FPS_WGSL, "furthest_point_sample");
        let ball = pipeline(d, BALL_QUERY_WGSL, "ball_query");
        let nn = pipeline(d, THREE_NN_WGSL, "three_nn");
        let params = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("sampling params"),
            contents: &[0u8; 32],
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        });
        let bufs = Buffers {
            a: Reusable::new("sampling points"),
            b: Reusable::new("sampling centres"),
            temp: Reusable::new("fps distances"),
            out: Reusable::new("sampling output"),
            params,
        };
        let guard = FallbackGuard::new(&ctx);
        GpuSamplingOps { ctx, fps, ball, nn, bufs: Mutex::new(bufs), guard }
    }

    /// Cap the bytes one binding may hold below the device's limit (to bound GPU memory, and to
    /// exercise the fallback in tests). Inputs over the cap go to the CPU twin.
    pub fn with_max_binding(mut self, bytes: u64) -> GpuSamplingOps {
        self.guard.cap(bytes);
        self
    }

    /// How many calls the CPU twin answered instead of the GPU so far.
    pub fn fallbacks(&self) -> u64 {
        self.guard.count()
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Farthest point sampling on the GPU, or the error (input refused, or the GPU failed).
    pub fn try_furthest_point_sample(&self, points: &[[f32; 3]], batch: usize, npoint: usize) -> Result<Vec<u32>, SamplingGpuError> {
        let n = check_fps(points, batch, npoint)?;
        Ok(self.gpu_fps(points, batch, n, npoint)?)
    }

    /// Ball query on the GPU, or the error (input refused, or the GPU failed).
    pub fn try_ball_query(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        batch: usize,
        min_radius: f32,
        max_radius: f32,
        nsample: usize,
    ) -> Result<Vec<u32>, SamplingGpuError> {
        let (n, m) = check_ball_query(points, centres, batch, min_radius, max_radius, nsample)?;
        Ok(self.gpu_ball_query(points, centres, batch, n, m, min_radius, max_radius, nsample)?)
    }

    /// Three nearest neighbours on the GPU, or the error (input refused, or the GPU failed).
    pub fn try_three_nn(&self, unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize) -> Result<NnResult, SamplingGpuError> {
        let (n, m) = check_three_nn(unknown, known, batch)?;
        Ok(self.gpu_three_nn(unknown, known, batch, n, m)?)
    }

    fn gpu_fps(&self, points: &[[f32; 3]], batch: usize, n: usize, npoint: usize) -> Result<Vec<u32>, GpuError> {
        if batch == 0 || npoint == 0 {
            return Ok(Vec::new());
        }
        self.guard.fits("the points", points.len() as u64 * 12)?;
        self.guard.fits("the distances", points.len() as u64 * 4)?;
        self.guard.fits("the samples", (batch * npoint) as u64 * 4)?;
        let params = [batch as u32, n as u32, npoint as u32, fps_block_size(n) as u32, 0, 0, 0, 0];
        let groups = (batch as u32).min(self.ctx.limits.max_compute_workgroups_per_dimension).max(1);
        self.ctx.checked(|| {
            let mut b = self.bufs.lock().unwrap_or_else(|e| e.into_inner());
            let ctx = &*self.ctx;
            b.a.upload(ctx, bytemuck::cast_slice(points), 0);
            b.temp.upload(ctx, &[], points.len() as u64 * 4);
            b.out.upload(ctx, &[], (batch * npoint) as u64 * 4);
            self.run(&b, &self.fps, &[&b.a, &b.temp, &b.out], &params, groups, batch * npoint)
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn gpu_ball_query(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        batch: usize,
        n: usize,
        m: usize,
        min_radius: f32,
        max_radius: f32,
        nsample: usize,
    ) -> Result<Vec<u32>, GpuError> {
        if centres.is_empty() {
            return Ok(Vec::new());
        }
        self.guard.fits("the points", points.len() as u64 * 12)?;
        self.guard.fits("the centres", centres.len() as u64 * 12)?;
        let out_len = centres.len() * nsample;
        self.guard.fits("the groups", out_len as u64 * 4)?;
        let (min_r2, max_r2) = (min_radius * min_radius, max_radius * max_radius);
        let params =
            [batch as u32, n as u32, m as u32, nsample as u32, min_r2.to_bits(), max_r2.to_bits(), 0, centres.len() as u32];
        self.ctx.checked(|| {
            let mut b = self.bufs.lock().unwrap_or_else(|e| e.into_inner());
            let ctx = &*self.ctx;
            b.a.upload(ctx, bytemuck::cast_slice(points), 0);
            b.b.upload(ctx, bytemuck::cast_slice(centres), 0);
            b.out.upload(ctx, &[], out_len as u64 * 4);
            self.run(&b, &self.ball, &[&b.a, &b.b, &b.out], &params, Self::workgroups(centres.len()), out_len)
        })
    }

    fn gpu_three_nn(&self, unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize, n: usize, m: usize) -> Result<NnResult, GpuError> {
        if unknown.is_empty() {
            return Ok((Vec::new(), Vec::new()));
        }
        self.guard.fits("the unknown points", unknown.len() as u64 * 12)?;
        self.guard.fits("the known points", known.len() as u64 * 12)?;
        self.guard.fits("the neighbours", unknown.len() as u64 * 24)?;
        let params = [batch as u32, n as u32, m as u32, 0, unknown.len() as u32, 0, 0, 0];
        let flat = self.ctx.checked(|| {
            let mut b = self.bufs.lock().unwrap_or_else(|e| e.into_inner());
            let ctx = &*self.ctx;
            b.a.upload(ctx, bytemuck::cast_slice(unknown), 0);
            b.b.upload(ctx, bytemuck::cast_slice(known), 0);
            b.out.upload(ctx, &[], unknown.len() as u64 * 24);
            self.run(&b, &self.nn, &[&b.a, &b.b, &b.out], &params, Self::workgroups(unknown.len()), unknown.len() * 6)
        })?;
        let mut dists = Vec::with_capacity(unknown.len());
        let mut idx = Vec::with_capacity(unknown.len());
        for o in flat.chunks_exact(6) {
            let d = |v: u32| {
                let d = f32::from_bits(v);
                if d == THREE_NN_NONE {
                    f32::INFINITY
                } else {
                    d
                }
            };
            dists.push([d(o[0]), d(o[1]), d(o[2])]);
            idx.push([o[3], o[4], o[5]]);
        }
        Ok((dists, idx))
    }

    fn workgroups(n: usize) -> u32 {
        (n as u32).div_ceil(WORKGROUP).clamp(1, MAX_WORKGROUPS)
    }

    /// Bind `bufs` (their buffers) and the params, dispatch `groups` workgroups, read `len` u32
    /// of the last buffer.
    fn run(
        &self,
        b: &Buffers,
        p: &wgpu::ComputePipeline,
        bufs: &[&Reusable],
        params: &[u32; 8],
        groups: u32,
        len: usize,
    ) -> Result<Vec<u32>, GpuError> {
        let ctx = &*self.ctx;
        ctx.queue.write_buffer(&b.params, 0, bytemuck::cast_slice(params));
        let mut list: Vec<&wgpu::Buffer> = bufs.iter().map(|r| r.buf.as_ref().unwrap()).collect();
        list.push(&b.params);
        let bg = bind_group(&ctx.device, p, &list);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(p);
            pass.set_bind_group(0, &bg, &[]);
            pass.dispatch_workgroups(groups, 1, 1);
        }
        ctx.read_u32(enc, list[bufs.len() - 1], len)
    }
}

/// The GPU's answer, or (on a GPU failure only) the CPU twin's, counted.
fn answer<T>(
    ops: &GpuSamplingOps,
    what: &str,
    gpu: Result<T, SamplingGpuError>,
    cpu: impl FnOnce() -> Result<T, SamplingError>,
) -> Result<T, SamplingError> {
    match gpu {
        Ok(v) => Ok(v),
        Err(SamplingGpuError::Input(e)) => Err(e),
        Err(SamplingGpuError::Gpu(e)) => ops.guard.fall_back(&ops.ctx, what, &e, cpu),
    }
}

impl SamplingOps for GpuSamplingOps {
    fn furthest_point_sample(&self, points: &[[f32; 3]], batch: usize, npoint: usize) -> Result<Vec<u32>, SamplingError> {
        answer(self, "farthest point sampling", self.try_furthest_point_sample(points, batch, npoint), || {
            CpuSamplingOps.furthest_point_sample(points, batch, npoint)
        })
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
        answer(self, "ball query", self.try_ball_query(points, centres, batch, min_radius, max_radius, nsample), || {
            CpuSamplingOps.ball_query(points, centres, batch, min_radius, max_radius, nsample)
        })
    }

    fn three_nn(&self, unknown: &[[f32; 3]], known: &[[f32; 3]], batch: usize) -> Result<NnResult, SamplingError> {
        answer(self, "three nn", self.try_three_nn(unknown, known, batch), || CpuSamplingOps.three_nn(unknown, known, batch))
    }

    fn fallbacks(&self) -> u64 {
        GpuSamplingOps::fallbacks(self)
    }
}
