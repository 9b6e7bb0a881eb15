//! hlcf's GPU plumbing without Burn: the one wgpu device of the process, and the WGSL point kernels of `shaders/` on it.
//!
//! [`GpuContext`] opens a headless device (Vulkan, Metal or DX12; Mesa's lavapipe under test).
//! The networks' Burn wgpu backend is to be handed this same device and queue, so kernels and
//! networks share one GPU context. [`GpuPointOps`] is the GPU twin of
//! `point_ops::crop::CpuPointOps`: same inputs, the same f32 arithmetic contract, identical
//! results (tested on real frames). [`GpuSamplingOps`] (module `sampling`) is the GPU twin of
//! `point_ops::sampling::CpuSamplingOps`: PointNet++'s farthest point sampling, ball query and
//! three-NN with mmcv's semantics.

use bytemuck::{Pod, Zeroable};
use point_ops::crop::{projection_matrices_f32, BoxParamsF32, CpuPointOps, ImageBoxF32, PointOps};
use geometry::{Box2d, Box3d, Calib};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

mod adapter;
mod readback;
pub mod sampling;
pub use adapter::{choose_adapter, AdapterChoice, AdapterPolicy, AdapterSummary};
pub use readback::{count_device_read, device_reads};
pub use sampling::{GpuSamplingOps, SamplingGpuError};

const FRUSTUM_CROP_WGSL: &str = include_str!("../../../shaders/frustum_crop.wgsl");
const POINTS_IN_BOXES_WGSL: &str = include_str!("../../../shaders/points_in_boxes.wgsl");
const SUM_CHECK_WGSL: &str = include_str!("../../../shaders/sum_check.wgsl");
const WORKGROUP: u32 = 256;
/// Dispatch at most this many workgroups; the kernels loop with a grid stride beyond.
const MAX_WORKGROUPS: u32 = 4096;

/// The native backends hlcf runs on (no GL: its compute support is too thin).
const BACKENDS: wgpu::Backends = wgpu::Backends::VULKAN.union(wgpu::Backends::METAL).union(wgpu::Backends::DX12);

/// A wgpu instance of the native backends, without a window.
fn native_instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = BACKENDS;
    wgpu::Instance::new(desc)
}

#[derive(Debug)]
pub struct GpuError(pub String);

/// The start of the error [`GpuContext::open`] gives when [`AdapterPolicy::HardwareOnly`] found
/// only software adapters: callers that fall back to the CPU say so in their own words.
pub const SOFTWARE_ONLY: &str = "only a software GPU was found";

impl GpuError {
    fn software_only(names: Vec<String>) -> GpuError {
        GpuError(format!("{SOFTWARE_ONLY} ({})", names.join("; ")))
    }
    /// Whether this is the error of a machine whose only adapters are software ones.
    pub fn is_software_only(&self) -> bool {
        self.0.starts_with(SOFTWARE_ONLY)
    }
}

impl std::fmt::Display for GpuError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for GpuError {}

/// The process's GPU device and queue. `instance` and `adapter` are kept so that Burn's wgpu
/// runtime can be handed this same device (`burn::tensor::wgpu::WgpuSetup`): one GPU context.
pub struct GpuContext {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
}

impl GpuContext {
    /// Open the best GPU adapter of a native backend (no window, no GL), software ones
    /// included ([`AdapterPolicy::Any`], what `--device gpu` asks for), then run
    /// [`GpuContext::self_check`]: a driver that miscomputes is refused.
    pub fn new() -> Result<Arc<GpuContext>, GpuError> {
        Self::open(AdapterPolicy::Any, None)
    }

    /// As [`GpuContext::new`], with the adapters `policy` admits and the device's features given
    /// (`None`: what Burn needs, [`GpuContext::features_for_burn`]). Fewer features are for the
    /// point kernels alone; the tests open such a device to check that Burn's failure on it is
    /// an error, not a panic.
    pub fn open(policy: AdapterPolicy, features: Option<wgpu::Features>) -> Result<Arc<GpuContext>, GpuError> {
        let instance = native_instance();
        let mut adapters = pollster::block_on(instance.enumerate_adapters(BACKENDS));
        let infos: Vec<AdapterSummary> = adapters.iter().map(|a| AdapterSummary::of(&a.get_info())).collect();
        let adapter = match choose_adapter(policy, &infos) {
            AdapterChoice::Use(i) => adapters.swap_remove(i),
            AdapterChoice::OnlySoftware(names) => return Err(GpuError::software_only(names)),
            AdapterChoice::NoAdapter => {
                return Err(GpuError(
                    "no GPU adapter: install a Vulkan driver (on Debian/Ubuntu without a GPU: mesa-vulkan-drivers, Mesa >= 25)".into(),
                ))
            }
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("hlcf"),
            required_features: features.unwrap_or_else(|| Self::features_for_burn(&adapter)),
            required_limits: limits.clone(),
            // Burn's runtime batches its own allocations (as its own device does).
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            ..Default::default()
        }))
        .map_err(|e| GpuError(format!("cannot open {} ({:?}): {e}", info.name, info.backend)))?;
        let ctx = Arc::new(GpuContext { instance, adapter, device, queue, info, limits });
        ctx.self_check()?;
        Ok(ctx)
    }

    /// What [`GpuContext::open`] chooses among: every adapter of the native backends, in the
    /// drivers' order (empty without a Vulkan / Metal / DX12 driver).
    pub fn adapters() -> Vec<AdapterSummary> {
        pollster::block_on(native_instance().enumerate_adapters(BACKENDS)).iter().map(|a| AdapterSummary::of(&a.get_info())).collect()
    }

    /// Whether the device is a software rasteriser (lavapipe / llvmpipe, SwiftShader, WARP).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The features the device is opened with: everything the adapter offers, as Burn's own
    /// wgpu device does. cubecl decides from the *adapter's* features what it uses (timestamp
    /// queries for profiling, f16, subgroups), so a device opened with fewer makes its first
    /// profiled launch fail validation. Left out: mappable primary buffers (Burn leaves them
    /// out too) and wgpu's experimental features (they need an unsafe opt-in we do not give).
    pub fn features_for_burn(adapter: &wgpu::Adapter) -> wgpu::Features {
        adapter.features() - wgpu::Features::MAPPABLE_PRIMARY_BUFFERS - wgpu::Features::all_experimental_mask()
    }

    /// One line naming the device and driver.
    pub fn describe(&self) -> String {
        format!("{} ({:?}, {} {})", self.info.name, self.info.backend, self.info.driver, self.info.driver_info)
    }

    /// Sum 2^20 ones on the device. Debian 12's Mesa 22 lavapipe returns 2^18 here.
    pub fn self_check(&self) -> Result<(), GpuError> {
        let n = 1u32 << 20;
        let got = self.sum_ones(n);
        if got != n {
            return Err(GpuError(format!(
                "{} miscomputes: a sum of {n} ones gave {got}; Mesa's lavapipe needs version 25 or newer (Debian 12: bookworm-backports)",
                self.describe()
            )));
        }
        Ok(())
    }

    /// Sum of `n` ones computed on the device (the self-check's kernel).
    pub fn sum_ones(&self, n: u32) -> u32 {
        let d = &self.device;
        let per_thread = 4u32;
        let values = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("ones"),
            contents: bytemuck::cast_slice(&vec![1u32; n as usize]),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let total = storage_init(d, "total", &[0u32]);
        let params = uniform(d, &[n, per_thread, 0, 0]);
        let pipeline = pipeline(d, SUM_CHECK_WGSL, "sum_check");
        let bg = bind_group(d, &pipeline, &[&values, &total, &params]);
        let mut enc = d.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bg, &[]);
            pass.dispatch_workgroups(n.div_ceil(WORKGROUP * per_thread), 1, 1);
        }
        self.read_u32(enc, &total, 1).map(|v| v[0]).unwrap_or(0)
    }

    /// Submit `enc` plus a copy of the first `len` u32 of `src` to a staging buffer; wait; read.
    fn read_u32(&self, mut enc: wgpu::CommandEncoder, src: &wgpu::Buffer, len: usize) -> Result<Vec<u32>, GpuError> {
        if len == 0 {
            self.queue.submit([enc.finish()]);
            return Ok(Vec::new());
        }
        count_device_read();
        let bytes = (len * 4) as u64;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        enc.copy_buffer_to_buffer(src, 0, &staging, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        slice.map_async(wgpu::MapMode::Read, |_| {});
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError(format!("waiting for the GPU failed: {e}")))?;
        let out = match slice.get_mapped_range() {
            Ok(view) => bytemuck::cast_slice(&view).to_vec(),
            Err(e) => return Err(GpuError(format!("mapping a GPU read-back buffer failed: {e:?}"))),
        };
        staging.unmap();
        Ok(out)
    }

    /// Run `f` with validation and out-of-memory errors captured (wgpu's default would panic).
    fn checked<T>(&self, f: impl FnOnce() -> Result<T, GpuError>) -> Result<T, GpuError> {
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let out = f();
        if let Some(e) = pollster::block_on(oom.pop()) {
            return Err(GpuError(format!("GPU out of memory: {e}")));
        }
        if let Some(e) = pollster::block_on(validation.pop()) {
            return Err(GpuError(format!("GPU validation error: {e}")));
        }
        out
    }
}

fn storage_init<T: Pod>(d: &wgpu::Device, label: &str, data: &[T]) -> wgpu::Buffer {
    // wgpu refuses zero-sized bindings: keep at least 16 bytes.
    let mut bytes = bytemuck::cast_slice::<T, u8>(data).to_vec();
    bytes.resize(bytes.len().max(16).next_multiple_of(4), 0);
    d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: &bytes,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
    })
}

fn uniform(d: &wgpu::Device, v: &[u32; 4]) -> wgpu::Buffer {
    d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("params"),
        contents: bytemuck::cast_slice(v),
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    })
}

fn pipeline(d: &wgpu::Device, src: &str, label: &str) -> wgpu::ComputePipeline {
    let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    })
}

fn bind_group(d: &wgpu::Device, p: &wgpu::ComputePipeline, bufs: &[&wgpu::Buffer]) -> wgpu::BindGroup {
    let layout = p.get_bind_group_layout(0);
    let entries: Vec<wgpu::BindGroupEntry> = bufs
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
        .collect();
    d.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &layout, entries: &entries })
}

/// A storage buffer reused across frames, reallocated only when a frame needs more room.
struct Reusable {
    label: &'static str,
    buf: Option<wgpu::Buffer>,
}

impl Reusable {
    const fn new(label: &'static str) -> Self {
        Reusable { label, buf: None }
    }
    /// A buffer of at least `bytes`, holding `data` at its start.
    fn upload(&mut self, ctx: &GpuContext, data: &[u8], bytes: u64) -> &wgpu::Buffer {
        let bytes = bytes.max(data.len() as u64).max(16).next_multiple_of(16);
        if self.buf.as_ref().is_none_or(|b| b.size() < bytes) {
            // Grow with headroom so that slowly growing frames do not reallocate every time, but
            // never past what one binding may hold (the whole buffer is bound).
            let cap = ctx.limits.max_storage_buffer_binding_size as u64 / 16 * 16;
            self.buf = Some(ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(self.label),
                size: (bytes + bytes / 2).min(cap).max(bytes),
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        let buf = self.buf.as_ref().unwrap();
        if !data.is_empty() {
            ctx.queue.write_buffer(buf, 0, data);
        }
        buf
    }
}

struct Buffers {
    points: Reusable,
    mats: Reusable,
    boxes: Reusable,
    counts: Reusable,
    offsets: Reusable,
    indices: Reusable,
    first: Reusable,
    params: wgpu::Buffer,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct BoxGpu {
    a: [f32; 4],
    b: [f32; 4],
}

/// GPU twin of `CpuPointOps` on the shared device. Buffers are kept between calls.
///
/// Two ways to call it: the `PointOps` methods never fail (a GPU error, or an input too large
/// for one binding, is answered by the CPU twin with a one-line notice, and counted in
/// [`GpuPointOps::fallbacks`]); `try_frustum_crop` / `try_points_in_boxes` run on the GPU or
/// return the error, never the CPU's answer: tests and benchmarks use those, so a GPU path that
/// silently falls back cannot pass for a working one.
pub struct GpuPointOps {
    ctx: Arc<GpuContext>,
    crop: wgpu::ComputePipeline,
    pib: wgpu::ComputePipeline,
    bufs: Mutex<Buffers>,
    guard: FallbackGuard,
}

/// What the GPU twins share: the cap on one binding's bytes, and the count and one-line notice
/// of the calls their CPU twin answered instead.
pub(crate) struct FallbackGuard {
    /// The largest buffer one binding may hold: the device's limit, or less (`cap`).
    max_binding: u64,
    fallbacks: AtomicU64,
    notice: std::sync::Once,
}

impl FallbackGuard {
    pub(crate) fn new(ctx: &GpuContext) -> FallbackGuard {
        let max_binding = (ctx.limits.max_storage_buffer_binding_size as u64).min(ctx.limits.max_buffer_size / 2);
        FallbackGuard { max_binding, fallbacks: AtomicU64::new(0), notice: std::sync::Once::new() }
    }

    pub(crate) fn cap(&mut self, bytes: u64) {
        self.max_binding = self.max_binding.min(bytes);
    }

    pub(crate) fn count(&self) -> u64 {
        self.fallbacks.load(Ordering::Relaxed)
    }

    /// An error unless `bytes` fit one storage binding.
    pub(crate) fn fits(&self, what: &str, bytes: u64) -> Result<(), GpuError> {
        if bytes <= self.max_binding {
            Ok(())
        } else {
            Err(GpuError(format!("{what} take {bytes} bytes, more than one GPU binding holds ({})", self.max_binding)))
        }
    }

    /// The CPU twin answers; counted, and said once per twin.
    pub(crate) fn fall_back<T>(&self, ctx: &GpuContext, what: &str, e: &GpuError, cpu: impl FnOnce() -> T) -> T {
        self.fallbacks.fetch_add(1, Ordering::Relaxed);
        self.notice.call_once(|| eprintln!("notice: GPU {what} on {} failed ({e}); the CPU twin answers instead", ctx.describe()));
        cpu()
    }
}

impl GpuPointOps {
    pub fn new(ctx: Arc<GpuContext>) -> GpuPointOps {
        let d = &ctx.device;
        let crop = pipeline(d, FRUSTUM_CROP_WGSL, "frustum_crop");
        let pib = pipeline(d, POINTS_IN_BOXES_WGSL, "points_in_boxes");
        let bufs = Buffers {
            points: Reusable::new("points"),
            mats: Reusable::new("matrices"),
            boxes: Reusable::new("boxes"),
            counts: Reusable::new("counts"),
            offsets: Reusable::new("offsets"),
            indices: Reusable::new("indices"),
            first: Reusable::new("first box"),
            params: uniform(d, &[0; 4]),
        };
        let guard = FallbackGuard::new(&ctx);
        GpuPointOps { ctx, crop, pib, bufs: Mutex::new(bufs), guard }
    }

    /// Cap the bytes one binding may hold below the device's limit (to bound GPU memory, and to
    /// exercise the fallback in tests). Inputs over the cap go to the CPU twin.
    pub fn with_max_binding(mut self, bytes: u64) -> GpuPointOps {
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

    /// Points inside both boxes of each stereo pair, computed on the GPU, or the error.
    pub fn try_frustum_crop(&self, points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Result<Vec<Vec<u32>>, GpuError> {
        if points.is_empty() || pairs.is_empty() {
            return Ok(vec![Vec::new(); pairs.len()]);
        }
        self.guard.fits("the points", (points.len() * 16) as u64)?;
        self.guard.fits("the box pairs", (pairs.len() * 32) as u64)?;
        self.ctx.checked(|| self.run_frustum_crop(points, calib, pairs))
    }

    /// Per-box point counts and each point's first box, computed on the GPU, or the error.
    pub fn try_points_in_boxes(&self, points: &[[f32; 4]], boxes: &[Box3d]) -> Result<(Vec<u32>, Vec<i32>), GpuError> {
        if points.is_empty() || boxes.is_empty() {
            return Ok((vec![0; boxes.len()], vec![-1; points.len()]));
        }
        self.guard.fits("the points", (points.len() * 16) as u64)?;
        self.guard.fits("the boxes", (boxes.len() * 32) as u64)?;
        self.ctx.checked(|| self.run_points_in_boxes(points, boxes))
    }

    fn workgroups(n: usize) -> u32 {
        (n as u32).div_ceil(WORKGROUP).clamp(1, MAX_WORKGROUPS)
    }

    fn dispatch(&self, enc: &mut wgpu::CommandEncoder, p: &wgpu::ComputePipeline, bg: &wgpu::BindGroup, n: usize) {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(p);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(Self::workgroups(n), 1, 1);
    }
}

impl PointOps for GpuPointOps {
    fn frustum_crop(&self, points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Vec<Vec<u32>> {
        self.try_frustum_crop(points, calib, pairs)
            .unwrap_or_else(|e| self.guard.fall_back(&self.ctx, "frustum crop", &e, || CpuPointOps.frustum_crop(points, calib, pairs)))
    }

    fn points_in_boxes(&self, points: &[[f32; 4]], boxes: &[Box3d]) -> (Vec<u32>, Vec<i32>) {
        self.try_points_in_boxes(points, boxes)
            .unwrap_or_else(|e| self.guard.fall_back(&self.ctx, "points in boxes", &e, || CpuPointOps.points_in_boxes(points, boxes)))
    }

    fn fallbacks(&self) -> u64 {
        GpuPointOps::fallbacks(self)
    }
}

impl GpuPointOps {
    fn run_frustum_crop(&self, points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Result<Vec<Vec<u32>>, GpuError> {
        let ctx = &*self.ctx;
        let mut b = self.bufs.lock().unwrap_or_else(|e| e.into_inner());
        let [ml, mr] = projection_matrices_f32(calib);
        let mats: Vec<f32> = ml.iter().chain(mr.iter()).copied().collect();
        let boxes: Vec<[f32; 4]> = pairs
            .iter()
            .flat_map(|(l, r)| {
                let (l, r) = (ImageBoxF32::new(l), ImageBoxF32::new(r));
                [[l.x1, l.y1, l.x2, l.y2], [r.x1, r.y1, r.x2, r.y2]]
            })
            .collect();
        let zeros = vec![0u32; pairs.len()];
        let k = pairs.len();
        let (n, kk) = (points.len() as u32, k as u32);
        b.points.upload(ctx, bytemuck::cast_slice(points), 0);
        b.mats.upload(ctx, bytemuck::cast_slice(&mats), 0);
        b.boxes.upload(ctx, bytemuck::cast_slice(&boxes), 0);
        b.counts.upload(ctx, bytemuck::cast_slice(&zeros), 0);
        b.offsets.upload(ctx, bytemuck::cast_slice(&zeros), 0);
        b.indices.upload(ctx, &[], 16);
        ctx.queue.write_buffer(&b.params, 0, bytemuck::cast_slice(&[n, kk, 0u32, 0u32]));
        let bind = |b: &Buffers| {
            let list = [&b.points, &b.mats, &b.boxes, &b.counts, &b.offsets, &b.indices];
            let mut bufs: Vec<&wgpu::Buffer> = list.iter().map(|r| r.buf.as_ref().unwrap()).collect();
            bufs.push(&b.params);
            bind_group(&ctx.device, &self.crop, &bufs)
        };
        // Pass 0: counts.
        let bg = bind(&*b);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.dispatch(&mut enc, &self.crop, &bg, points.len());
        let counts = ctx.read_u32(enc, b.counts.buf.as_ref().unwrap(), k)?;
        // Hits are at most points x pairs: sum in u64 and refuse what one binding cannot hold.
        let total: u64 = counts.iter().map(|&c| c as u64).sum();
        if total == 0 {
            return Ok(vec![Vec::new(); k]);
        }
        self.guard.fits("the frustums' hits", total * 4)?;
        let mut offsets = Vec::with_capacity(k);
        let mut acc = 0u32;
        for c in &counts {
            offsets.push(acc);
            acc += c;
        }
        // Pass 1: each hit's index into its pair's segment.
        b.counts.upload(ctx, bytemuck::cast_slice(&zeros), 0);
        b.offsets.upload(ctx, bytemuck::cast_slice(&offsets), 0);
        b.indices.upload(ctx, &[], total * 4);
        ctx.queue.write_buffer(&b.params, 0, bytemuck::cast_slice(&[n, kk, 0u32, 1u32]));
        let bg = bind(&*b);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.dispatch(&mut enc, &self.crop, &bg, points.len());
        let flat = ctx.read_u32(enc, b.indices.buf.as_ref().unwrap(), total as usize)?;
        Ok(offsets
            .iter()
            .zip(&counts)
            .map(|(&o, &c)| {
                let mut seg = flat[o as usize..(o + c) as usize].to_vec();
                // Atomic appends arrive in any order: the contract is ascending indices.
                seg.sort_unstable();
                seg
            })
            .collect())
    }

    fn run_points_in_boxes(&self, points: &[[f32; 4]], boxes: &[Box3d]) -> Result<(Vec<u32>, Vec<i32>), GpuError> {
        let ctx = &*self.ctx;
        let mut b = self.bufs.lock().unwrap_or_else(|e| e.into_inner());
        let params: Vec<BoxGpu> = boxes
            .iter()
            .map(|bx| {
                let p = BoxParamsF32::new(bx);
                BoxGpu { a: [p.cx, p.cy, p.z0, p.z1], b: [p.hl, p.hw, p.c, p.s] }
            })
            .collect();
        let zeros = vec![0u32; boxes.len()];
        b.points.upload(ctx, bytemuck::cast_slice(points), 0);
        b.boxes.upload(ctx, bytemuck::cast_slice(&params), 0);
        b.counts.upload(ctx, bytemuck::cast_slice(&zeros), 0);
        b.first.upload(ctx, &[], points.len() as u64 * 4);
        ctx.queue.write_buffer(&b.params, 0, bytemuck::cast_slice(&[points.len() as u32, boxes.len() as u32, 0u32, 0u32]));
        let bufs = [
            b.points.buf.as_ref().unwrap(),
            b.boxes.buf.as_ref().unwrap(),
            b.counts.buf.as_ref().unwrap(),
            b.first.buf.as_ref().unwrap(),
            &b.params,
        ];
        let bg = bind_group(&ctx.device, &self.pib, &bufs);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.dispatch(&mut enc, &self.pib, &bg, points.len());
        let counts = ctx.read_u32(enc, b.counts.buf.as_ref().unwrap(), boxes.len())?;
        let enc = ctx.device.create_command_encoder(&Default::default());
        let first = ctx.read_u32(enc, b.first.buf.as_ref().unwrap(), points.len())?;
        Ok((counts, first.into_iter().map(|v| v as i32).collect()))
    }
}
