//! Where the work runs: the process's one GPU context (point kernels and networks share it), or
//! the CPU.

use anyhow::Result;
use fusion::point_ops::{CpuPointOps, PointOps};
use std::sync::Arc;

#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum DeviceChoice {
    Auto,
    Gpu,
    Cpu,
}

/// The GPU context for `choice`: `None` for the CPU. `Auto` falls back to the CPU with a
/// one-line notice naming `what` when no working GPU is found (no Vulkan driver, or one that
/// fails the self-check); `Gpu` makes that an error.
pub fn gpu_context(choice: DeviceChoice, what: &str) -> Result<Option<Arc<gpu::GpuContext>>> {
    match choice {
        DeviceChoice::Cpu => Ok(None),
        DeviceChoice::Gpu => gpu::GpuContext::new().map(Some).map_err(|e| anyhow::anyhow!("--device gpu: {e}")),
        DeviceChoice::Auto => match gpu::GpuContext::new() {
            Ok(ctx) => Ok(Some(ctx)),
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

/// PointPillars weights as safetensors bytes: a file weights_convert wrote, or an mmdet3d `.pth`
/// checkpoint converted in memory with the same allow-list reader, budgets and key/shape checks.
pub fn pointpillars_weights(path: &std::path::Path, keys: Option<&std::path::Path>) -> Result<Vec<u8>> {
    weights_bytes(path, weights_convert::Model::PointPillarsKitti3Class, keys)
}

/// A model's weights as safetensors bytes (see [`pointpillars_weights`]).
pub fn weights_bytes(path: &std::path::Path, model: weights_convert::Model, keys: Option<&std::path::Path>) -> Result<Vec<u8>> {
    let is_pth = path.extension().is_some_and(|e| e == "pth" || e == "pt");
    if !is_pth {
        return std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: cannot read weights: {e}", path.display()));
    }
    let contract = match keys {
        Some(k) => model.contract_from_file(k).map_err(|e| anyhow::anyhow!("{e}"))?,
        None => model.contract(),
    };
    let (bytes, _) = weights_convert::convert_to_bytes(path, &contract).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(bytes)
}

/// The Frustum PointNet localizer from `path` (safetensors, or the release's `.pth` converted in
/// memory), on `ctx`'s GPU with the GPU point ops, or on the CPU with their CPU twin.
pub fn frustum_localizer(
    path: &std::path::Path,
    ctx: Option<&Arc<gpu::GpuContext>>,
    choice: DeviceChoice,
) -> Result<models::frustum_pointnet::FrustumPointNet> {
    use models::frustum_pointnet::{FrustumPointNet, FrustumPointNetConfig};
    let bytes = weights_bytes(path, weights_convert::Model::FrustumPointNetRelease, None)?;
    // a training checkpoint (`hlcf train-localizer`'s last.safetensors) also holds AdamW's state
    let bytes = train::checkpoint::strip_optimizer(bytes, &path.display().to_string())?;
    let device = burn_device_on(ctx, choice)?;
    let ops: Arc<dyn fusion::sampling::SamplingOps + Send + Sync> = match ctx.filter(|_| is_gpu(&device)) {
        Some(ctx) => Arc::new(gpu::GpuSamplingOps::new(ctx.clone())),
        None => Arc::new(fusion::sampling::CpuSamplingOps),
    };
    let what = path.display().to_string();
    let loc = FrustumPointNet::load_bytes(FrustumPointNetConfig::release(), bytes, &what, &device, ops)
        .map_err(|e| crate::panics::with_quiet(e.into()))?;
    eprintln!("localizer: Frustum PointNet ({what}) on {}", if is_gpu(&device) { "the GPU (wgpu)" } else { "the CPU (flex)" });
    Ok(loc)
}
