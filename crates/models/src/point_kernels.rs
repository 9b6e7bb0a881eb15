//! PointNet++'s three point ops (farthest point sampling, ball query, three nearest neighbours)
//! on Burn's own wgpu device, on Burn tensors: the WGSL kernels of `shaders/` (the ones
//! `gpu::GpuSamplingOps` runs on its own buffers), launched through cubecl as lazy operations
//! of Burn's fused backend. Their inputs and outputs never leave the device, so a localizer
//! forward on wgpu reads back only what the host needs (the object mask and the outputs).
//!
//! Same kernels, same arithmetic contract as `point_ops::sampling` (bit-equal distances, equal
//! indices; the tie rules are spelled out there). Inputs are NOT validated here: checking that
//! every coordinate is finite would need the values on the host. A non-finite coordinate cannot
//! index out of bounds (every index the kernels write is below the cloud's size); it gives
//! meaningless picks, and the localizer's box check downstream refuses the non-finite box.
//!
//! Hand-written glue, and why: Burn launches precompiled WGSL only behind its `template` feature
//! (cubecl's, whose change rebuilds cubecl and all of Burn), and its backend-extension macro
//! makes lazy fused operations only behind Burn's `fusion` feature (which rebuilds the dispatch
//! crate and everything above it). Both amount to the small wrappers [`WgslKernel`] and
//! [`lazy`] here, on the public APIs of cubecl-runtime and burn-fusion.

use burn::backend::ops::IntTensorOps;
use burn::backend::tensor::{FloatTensor, IntTensor};
use burn::backend::{backend_extension, Backend, Dispatch};
use burn::tensor::{DType, Device, Int, Shape, Tensor, TensorData};
use burn_cubecl::cubecl::ir::settings::Dim3;
use burn_cubecl::cubecl::ir::{ElemType, UIntKind};
use burn_cubecl::cubecl::server::KernelArguments;
use burn_cubecl::cubecl::prelude::*;
use burn_cubecl::cubecl::{CubeKernel, PrecompiledSource};
use burn_cubecl::fusion::{CubeFusionHandle, FusionCubeRuntime};
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;
use burn_cubecl::CubeBackend;
use burn_fusion::custom::{CustomOpIr, HandleContainer, OperationFn, OperationIr, StreamId, TensorIr};
use burn_fusion::FusionTensor;

use gpu::sampling::{BALL_QUERY_WGSL, FPS_WGSL, THREE_NN_NONE, THREE_NN_WGSL, WORKGROUP_SIZE as WORKGROUP};
/// The most workgroups one dispatch dimension may have (WebGPU's guaranteed limit); the
/// kernels stride over the rest.
const MAX_WORKGROUPS: u32 = 65535;

/// The raw launches, one per kernel, on cubecl's wgpu runtime. Shapes and parameters are the
/// caller's to get right ([`fps`], [`ball_query`], [`three_nn`] do).
#[backend_extension(Cube)]
pub trait PointKernels: Backend {
    /// `points` `[batch * n, 3]`; `params` as furthest_point_sample.wgsl's; `[batch * npoint]`
    /// indices (per batch element), I32.
    fn fps_kernel(points: FloatTensor<Self>, params: [u32; 8], batch: usize, npoint: usize) -> IntTensor<Self>;
    /// `points` `[batch * n, 3]`, `centres` `[batch * m, 3]`; `params` as ball_query.wgsl's;
    /// `[batch * m * nsample]` indices, I32.
    fn ball_query_kernel(points: FloatTensor<Self>, centres: FloatTensor<Self>, params: [u32; 8], out_len: usize) -> IntTensor<Self>;
    /// `unknown` `[rows, 3]`, `known`; `params` as three_nn.wgsl's; the packed `[rows, 6]`
    /// output read as floats (the distances are columns 0..3) and as I32 (the indices, 3..6).
    fn three_nn_kernel(unknown: FloatTensor<Self>, known: FloatTensor<Self>, params: [u32; 8], rows: usize) -> (FloatTensor<Self>, IntTensor<Self>);
}

/// A WGSL kernel as cubecl launches hand-written text: entry point `main`, bindings in the order
/// of the launch's buffers.
struct WgslKernel {
    name: &'static str,
    source: &'static str,
}

impl KernelMetadata for WgslKernel {
    fn id(&self) -> KernelId {
        // every compilation cache (cubecl's on disk too) is keyed by the id: it covers the text
        KernelId::new::<Self>().info((self.name, fnv1a(self.source)))
    }
    fn address_type(&self) -> ElemType {
        UIntKind::U32.into()
    }
}

impl CubeKernel for WgslKernel {
    fn define(&self) -> KernelDefinition {
        // no IR: the text is the kernel, the definition only keys caches
        let settings = KernelSettings::new(Dim3::new_1d(WORKGROUP), ExecutionMode::Checked, AddressType::U32);
        KernelDefinition { body: Scope::root(settings.clone()), settings, info: Default::default() }
    }
    fn source(&self) -> Option<PrecompiledSource> {
        Some(PrecompiledSource { source: self.source.to_string(), entrypoint_name: "main".into(), lang: "wgsl" })
    }
}

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

/// Dispatch `kernel` on `buffers` (bound in order) and the params.
fn launch(kernel: WgslKernel, groups: u32, buffers: &[&CubeTensor], params: [u32; 8]) {
    let first = buffers[0];
    let params = CubeBackend::int_from_data(TensorData::new(params.to_vec(), [8]), &first.device);
    let bindings = buffers.iter().copied().chain([&params]).map(|t| t.handle.clone().binding()).collect();
    first.client.launch(Box::new(kernel), CubeCount::Static(groups.clamp(1, MAX_WORKGROUPS), 1, 1), KernelArguments::new().with_buffers(bindings));
}

fn output(like: &CubeTensor, shape: impl Into<Shape>, dtype: DType) -> CubeTensor {
    empty_device_contiguous_dtype(like.client.clone(), like.device.clone(), shape.into(), dtype)
}

fn groups_for(items: usize) -> u32 {
    (items as u32).div_ceil(WORKGROUP)
}

type Lazy = FusionTensor<FusionCubeRuntime>;

/// Queue `run` on the fused backend's stream as one opaque operation over `inputs` (float
/// tensors), with `outputs` of the given shapes and dtypes: nothing waits for the device.
fn lazy(
    name: &'static str,
    inputs: Vec<Lazy>,
    outputs: Vec<(Shape, DType)>,
    run: impl Fn(Vec<CubeTensor>) -> Vec<CubeTensor> + Send + Sync + 'static,
) -> Vec<Lazy> {
    let client = inputs[0].client.clone();
    let ins: Vec<TensorIr> = inputs.into_iter().map(|t| t.into_ir()).collect();
    let outs: Vec<TensorIr> = outputs.into_iter().map(|(s, d)| TensorIr::uninit(client.create_empty_handle(), s, d)).collect();
    let ir = OperationIr::Custom(CustomOpIr::new(name, &ins, &outs));
    let op = OperationFn(move |h: &mut HandleContainer<CubeFusionHandle>| {
        let tensors = ins.iter().map(|t| into_contiguous(h.get_float_tensor::<CubeBackend>(t))).collect();
        for (o, t) in outs.iter().zip(run(tensors)) {
            if t.dtype.is_float() {
                h.register_float_tensor::<CubeBackend>(&o.id, t);
            } else {
                h.register_int_tensor::<CubeBackend>(&o.id, t);
            }
        }
        Ok(())
    });
    client.register(StreamId::current(), ir, op)
}

impl PointKernels for burn_cubecl::Cube {
    fn fps_kernel(points: FloatTensor<Self>, params: [u32; 8], batch: usize, npoint: usize) -> IntTensor<Self> {
        let out = vec![([batch * npoint].into(), DType::I32)];
        let mut o = lazy("hlcf_furthest_point_sample", vec![points], out, move |t| {
            let p = &t[0];
            let temp = output(p, [p.meta.shape().num_elements() / 3], DType::F32);
            let idx = output(p, [batch * npoint], DType::I32);
            launch(WgslKernel { name: "furthest_point_sample", source: FPS_WGSL }, batch as u32, &[p, &temp, &idx], params);
            vec![idx]
        });
        o.pop().expect("one output")
    }

    fn ball_query_kernel(points: FloatTensor<Self>, centres: FloatTensor<Self>, params: [u32; 8], out_len: usize) -> IntTensor<Self> {
        let centres_n = centres.shape.num_elements() / 3;
        let out = vec![([out_len].into(), DType::I32)];
        let mut o = lazy("hlcf_ball_query", vec![points, centres], out, move |t| {
            let idx = output(&t[0], [out_len], DType::I32);
            launch(WgslKernel { name: "ball_query", source: BALL_QUERY_WGSL }, groups_for(centres_n), &[&t[0], &t[1], &idx], params);
            vec![idx]
        });
        o.pop().expect("one output")
    }

    fn three_nn_kernel(unknown: FloatTensor<Self>, known: FloatTensor<Self>, params: [u32; 8], rows: usize) -> (FloatTensor<Self>, IntTensor<Self>) {
        let out = vec![([rows, 6].into(), DType::F32), ([rows, 6].into(), DType::I32)];
        let mut o = lazy("hlcf_three_nn", vec![unknown, known], out, move |t| {
            let packed = output(&t[0], [rows, 6], DType::F32);
            launch(WgslKernel { name: "three_nn", source: THREE_NN_WGSL }, groups_for(rows), &[&t[0], &t[1], &packed], params);
            // one buffer, two views: the distances' bits as floats, the indices as integers
            let as_int = CubeTensor::new(packed.client.clone(), packed.handle.clone(), (*packed.meta).clone(), packed.device.clone(), DType::I32);
            vec![packed, as_int]
        });
        let idx = o.pop().expect("two outputs");
        (o.pop().expect("two outputs"), idx)
    }
}

/// Whether the point kernels can run on `device` (a cubecl device: Burn's wgpu).
pub fn available(device: &Device) -> bool {
    *device != Device::flex() && !device.is_autodiff()
}

/// Local indices (I32) as the device's integer type.
fn as_default_int<const D: usize>(t: Tensor<D, Int>) -> Tensor<D, Int> {
    let default = Tensor::<1, Int>::empty([1], &t.device()).dtype();
    if t.dtype() == default {
        t
    } else {
        t.cast(default)
    }
}

/// Farthest point sampling of `npoint` points from each of `batch` clouds of `n` points
/// (`points` `[batch * n, 3]`): `[batch * npoint]` indices into each cloud, batch-major.
pub fn fps(points: Tensor<2>, batch: usize, n: usize, npoint: usize) -> Tensor<1, Int> {
    let block = point_ops::sampling::fps_block_size(n) as u32;
    let params = [batch as u32, n as u32, npoint as u32, block, 0, 0, 0, 0];
    let out = Dispatch::fps_kernel(points.into_dispatch(), params, batch, npoint);
    as_default_int(Tensor::from_dispatch(out))
}

/// Ball query: for each of the `batch * m` centres, `nsample` indices into its cloud's `n`
/// points, `[batch * m * nsample]`, batch-major.
#[allow(clippy::too_many_arguments)]
pub fn ball_query(points: Tensor<2>, centres: Tensor<2>, batch: usize, n: usize, m: usize, min_radius: f32, max_radius: f32, nsample: usize) -> Tensor<1, Int> {
    let (min_r2, max_r2) = (min_radius * min_radius, max_radius * max_radius);
    let total = (batch * m) as u32;
    let params = [batch as u32, n as u32, m as u32, nsample as u32, min_r2.to_bits(), max_r2.to_bits(), 0, total];
    let out = Dispatch::ball_query_kernel(points.into_dispatch(), centres.into_dispatch(), params, batch * m * nsample);
    as_default_int(Tensor::from_dispatch(out))
}

/// Three nearest neighbours: for each of the `batch * n` unknown points, the squared distances
/// `[batch * n, 3]` (+inf for neighbours that do not exist) and indices `[batch * n, 3]` of its 3
/// nearest among its batch element's `m` known points, nearest first.
pub fn three_nn(unknown: Tensor<2>, known: Tensor<2>, batch: usize, n: usize, m: usize) -> (Tensor<2>, Tensor<2, Int>) {
    let rows = batch * n;
    let params = [batch as u32, n as u32, m as u32, 0, rows as u32, 0, 0, 0];
    let (d, i) = Dispatch::three_nn_kernel(unknown.into_dispatch(), known.into_dispatch(), params, rows);
    let d = Tensor::<2>::from_dispatch(d).narrow(1, 0, 3);
    let none = d.clone().greater_equal_elem(THREE_NN_NONE);
    let d = d.mask_fill(none, f32::INFINITY);
    (d, as_default_int(Tensor::<2, Int>::from_dispatch(i).narrow(1, 3, 3)))
}
