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
    let (bytes, _) = weights_convert::convert_to_bytes(path, &contract(model, keys)?).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(bytes)
}

/// `model`'s key list: the built-in one, or the file `keys` (a shape-reduced variant).
pub fn contract(model: weights_convert::Model, keys: Option<&std::path::Path>) -> Result<weights_convert::Contract> {
    match keys {
        Some(k) => model.contract_from_file(k).map_err(|e| anyhow::anyhow!("{e}")),
        None => Ok(model.contract()),
    }
}

/// Seeded random weights in `model`'s key list (or `keys`), as the safetensors bytes a converted
/// checkpoint gives (`weights_convert::random_weights`).
pub fn random_weights(model: weights_convert::Model, keys: Option<&std::path::Path>, seed: u64) -> Result<Vec<u8>> {
    Ok(weights_convert::random_weights(&contract(model, keys)?, seed))
}

/// The PointPillars config of a `--model-config` file, or mmdet3d's stock KITTI 3-class model.
pub fn pointpillars_config(file: Option<&std::path::Path>) -> Result<models::PointPillarsConfig> {
    Ok(match file {
        Some(p) => models::PointPillarsConfig::from_json_file(p)?,
        None => models::PointPillarsConfig::kitti_3class(),
    })
}

/// The Faster R-CNN config of a `--model-config` file, or the release's R101-FPN.
pub fn faster_rcnn_config(file: Option<&std::path::Path>) -> Result<models::faster_rcnn::FasterRcnnConfig> {
    Ok(match file {
        Some(p) => models::faster_rcnn::FasterRcnnConfig::from_json_file(p)?,
        None => models::faster_rcnn::FasterRcnnConfig::release(),
    })
}

/// The Frustum PointNet localizer from `path` (safetensors, or the release's `.pth` converted in
/// memory), on `ctx`'s GPU with the GPU point ops, or on the CPU with their CPU twin.
pub fn frustum_localizer(
    path: &std::path::Path,
    ctx: Option<&Arc<gpu::GpuContext>>,
    choice: DeviceChoice,
) -> Result<models::frustum_pointnet::FrustumPointNet> {
    let bytes = weights_bytes(path, weights_convert::Model::FrustumPointNetRelease, None)?;
    // a training checkpoint (`hlcf train-localizer`'s last.safetensors) also holds AdamW's state
    let bytes = train::checkpoint::strip_optimizer(bytes, &path.display().to_string())?;
    let cfg = models::frustum_pointnet::FrustumPointNetConfig::release();
    frustum_localizer_from_bytes(cfg, bytes, &path.display().to_string(), ctx, choice)
}

/// A Frustum PointNet localizer of layout `cfg` from safetensors bytes (`what` names them), on
/// `ctx`'s GPU with the GPU point ops, or on the CPU with their CPU twin.
pub fn frustum_localizer_from_bytes(
    cfg: models::frustum_pointnet::FrustumPointNetConfig,
    bytes: Vec<u8>,
    what: &str,
    ctx: Option<&Arc<gpu::GpuContext>>,
    choice: DeviceChoice,
) -> Result<models::frustum_pointnet::FrustumPointNet> {
    use models::frustum_pointnet::FrustumPointNet;
    let device = burn_device_on(ctx, choice)?;
    let ops: Arc<dyn fusion::sampling::SamplingOps + Send + Sync> = match ctx.filter(|_| is_gpu(&device)) {
        Some(ctx) => Arc::new(gpu::GpuSamplingOps::new(ctx.clone())),
        None => Arc::new(fusion::sampling::CpuSamplingOps),
    };
    let loc = FrustumPointNet::load_bytes(cfg, bytes, what, &device, ops)
        .map_err(|e| crate::panics::with_quiet(e.into()))?;
    eprintln!("localizer: Frustum PointNet ({what}) on {}", if is_gpu(&device) { "the GPU (wgpu)" } else { "the CPU (flex)" });
    Ok(loc)
}

/// The Frustum PointNet layout of a name: `release` (the release's widths) or `tiny`.
pub fn localizer_config(name: &str) -> Result<models::frustum_pointnet::FrustumPointNetConfig> {
    use models::frustum_pointnet::FrustumPointNetConfig;
    match name {
        "release" => Ok(FrustumPointNetConfig::release()),
        "tiny" => Ok(FrustumPointNetConfig::tiny()),
        other => anyhow::bail!("unknown localizer layout {other:?} (release or tiny)"),
    }
}

/// Seeded random localizer weights of layout `cfg` (Burn's initialisers on the CPU backend,
/// BatchNorm the identity) as the safetensors bytes `FrustumPointNet::load_bytes` takes: for
/// timing and device checks without a trained checkpoint.
pub fn random_localizer_bytes(cfg: &models::frustum_pointnet::FrustumPointNetConfig, seed: u64) -> Result<Vec<u8>> {
    let flex = burn::tensor::Device::flex();
    flex.seed(seed);
    let net = models::frustum_pointnet::FrustumPointNetNet::init(cfg, &flex);
    Ok(train::checkpoint::to_bytes(&net, None, &serde_json::json!({ "random_weights_seed": seed }))?)
}
