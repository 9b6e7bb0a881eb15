//! Where the work runs: the process's one GPU context (point kernels and networks share it), or
//! the CPU.

use anyhow::Result;
use point_ops::crop::{CpuPointOps, PointOps};
use std::sync::Arc;

/// Where the work runs, as `--device` says it.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum DeviceChoice {
    /// A hardware GPU when a working one is found, else the CPU with a one-line notice (a
    /// software Vulkan such as lavapipe is skipped).
    Auto,
    /// Any adapter, software ones included; an error without one.
    Gpu,
    Cpu,
}

/// The vector width of Mesa's software Vulkan (lavapipe, which only `--device gpu` takes): it
/// JIT-compiles every compute shader with LLVM, and cubecl's matmul kernels took 10-45 s each at
/// its default 256-bit vectors (LLVM's coroutine lowering of their barriers dominates). At 64
/// bits a cold run of the tiny PointPillars on wgpu takes 52 s instead of 309 s, with the same
/// outputs (32 crashes the driver). Hardware drivers ignore the variable; a value the user set
/// wins. Called first thing in `main`, before any thread exists or any Vulkan instance reads it.
pub fn software_vulkan_defaults() {
    if std::env::var_os("LP_NATIVE_VECTOR_WIDTH").is_none() {
        std::env::set_var("LP_NATIVE_VECTOR_WIDTH", "64");
    }
}

/// The GPU context for `choice`: `None` for the CPU. `Auto` opens hardware only: with no GPU,
/// a software one (lavapipe: correct, but it compiles shaders for minutes before the first
/// frame), or one that fails the self-check, it is a one-line notice naming `what` and the CPU.
/// `Gpu` opens any adapter, software ones included, and makes their absence an error.
pub fn gpu_context(choice: DeviceChoice, what: &str) -> Result<Option<Arc<gpu::GpuContext>>> {
    match choice {
        DeviceChoice::Cpu => Ok(None),
        DeviceChoice::Gpu => gpu::GpuContext::open(gpu::AdapterPolicy::Any, None)
            .map(Some)
            .map_err(|e| anyhow::anyhow!("--device gpu: {e}")),
        DeviceChoice::Auto => match gpu::GpuContext::open(gpu::AdapterPolicy::HardwareOnly, None) {
            Ok(ctx) => Ok(Some(ctx)),
            Err(e) if e.is_software_only() => {
                eprintln!("notice: {e}; {what} run on the CPU (--device gpu takes it)");
                Ok(None)
            }
            Err(e) => {
                eprintln!("notice: no usable GPU ({e}); {what} run on the CPU");
                Ok(None)
            }
        },
    }
}

/// The point kernels on `ctx` (the GPU) or the CPU twin.
pub fn point_ops_on(ctx: Option<&Arc<gpu::GpuContext>>) -> Box<dyn PointOps> {
    match ctx {
        Some(ctx) => {
            eprintln!("point kernels on {}", ctx.describe());
            Box::new(gpu::GpuPointOps::new(ctx.clone()))
        }
        None => Box::new(CpuPointOps),
    }
}

/// The Burn device for the networks: `ctx`'s GPU (the same device as the point kernels) or
/// flex. With `Auto`, a GPU that Burn cannot use is a notice and the CPU.
pub fn burn_device_on(ctx: Option<&Arc<gpu::GpuContext>>, choice: DeviceChoice) -> Result<burn::tensor::Device> {
    let Some(ctx) = ctx else { return Ok(burn::tensor::Device::flex()) };
    match models::burn_device_on(ctx) {
        Ok(d) => {
            eprintln!("networks on {}", ctx.describe());
            Ok(d)
        }
        Err(e) if choice == DeviceChoice::Auto => {
            eprintln!("notice: {}; the networks run on the CPU", crate::panics::one_line(&crate::panics::with_quiet(e.into())));
            Ok(burn::tensor::Device::flex())
        }
        Err(e) => Err(crate::panics::with_quiet(e.into())),
    }
}

/// The Burn device for `choice`.
pub fn burn_device(choice: DeviceChoice) -> Result<burn::tensor::Device> {
    burn_device_on(gpu_context(choice, "the networks")?.as_ref(), choice)
}

/// A network loaded by `load` on `device`; with `--device auto`, a GPU that cannot take it is a
/// one-line notice and the CPU takes over.
pub fn load_network<M>(device: &burn::tensor::Device, choice: DeviceChoice, what: &str, load: impl Fn(&burn::tensor::Device) -> Result<M>) -> Result<M> {
    match load(device) {
        Ok(m) => Ok(m),
        Err(e) if falls_back(device, choice) => {
            eprintln!("notice: {}; {what} runs on the CPU", crate::panics::one_line(&e));
            load(&burn::tensor::Device::flex())
        }
        Err(e) => Err(e),
    }
}

/// Whether a network's failure on `device` moves it to the CPU: a GPU under `--device auto`
/// (under `--device gpu` the frame fails instead, naming the stage).
pub fn falls_back(device: &burn::tensor::Device, choice: DeviceChoice) -> bool {
    is_gpu(device) && choice == DeviceChoice::Auto
}

/// Whether `d` is a GPU device (not flex).
pub fn is_gpu(d: &burn::tensor::Device) -> bool {
    *d != burn::tensor::Device::flex()
}

/// A sampling-ops handle the networks and training share across threads.
pub type SharedSamplingOps = Arc<dyn point_ops::SamplingOps + Send + Sync>;

/// The device for training and its point ops: the GPU of `choice` (as the networks take it), or
/// the CPU; with a description for the terminal.
pub fn training_device(choice: DeviceChoice) -> Result<(burn::tensor::Device, SharedSamplingOps, String)> {
    let cpu = || -> (burn::tensor::Device, SharedSamplingOps, String) {
        (burn::tensor::Device::flex(), Arc::new(point_ops::CpuSamplingOps), "the CPU (flex)".into())
    };
    let ctx = match choice {
        DeviceChoice::Cpu => return Ok(cpu()),
        _ => gpu_context(choice, "training")?,
    };
    let Some(ctx) = ctx else { return Ok(cpu()) };
    let device = burn_device_on(Some(&ctx), choice)?;
    if !is_gpu(&device) {
        return Ok(cpu());
    }
    let what = ctx.describe();
    Ok((device, Arc::new(gpu::GpuSamplingOps::new(ctx)), what))
}
