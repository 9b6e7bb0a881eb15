//! Choosing where the point kernels run: the GPU through wgpu, or the CPU twin.

use anyhow::Result;
use fusion::point_ops::{CpuPointOps, PointOps};

#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum DeviceChoice {
    Auto,
    Gpu,
    Cpu,
}

/// The kernels for `choice`. `Auto` falls back to the CPU with a one-line notice on stderr when
/// no working GPU is found (no Vulkan driver, or one that fails the self-check).
pub fn point_ops(choice: DeviceChoice) -> Result<Box<dyn PointOps>> {
    match choice {
        DeviceChoice::Cpu => Ok(Box::new(CpuPointOps)),
        DeviceChoice::Gpu => {
            let ctx = gpu::GpuContext::new().map_err(|e| anyhow::anyhow!("--device gpu: {e}"))?;
            eprintln!("point kernels on {}", ctx.describe());
            Ok(Box::new(gpu::GpuPointOps::new(ctx)))
        }
        DeviceChoice::Auto => match gpu::GpuContext::new() {
            Ok(ctx) => {
                eprintln!("point kernels on {}", ctx.describe());
                Ok(Box::new(gpu::GpuPointOps::new(ctx)))
            }
            Err(e) => {
                eprintln!("notice: no usable GPU ({e}); point kernels run on the CPU");
                Ok(Box::new(CpuPointOps))
            }
        },
    }
}

/// The Burn device for the networks. The GPU one runs on the same wgpu device as the point
/// kernels (`gpu::GpuContext`, handed to Burn's runtime), so the process has one GPU context.
pub fn burn_device(choice: DeviceChoice) -> Result<burn::tensor::Device> {
    let on_gpu = |ctx: std::sync::Arc<gpu::GpuContext>| -> Result<burn::tensor::Device> {
        let setup = burn::tensor::wgpu::WgpuSetup {
            instance: ctx.instance.clone(),
            adapter: ctx.adapter.clone(),
            device: ctx.device.clone(),
            queue: ctx.queue.clone(),
            backend: ctx.info.backend,
        };
        eprintln!("networks on {}", ctx.describe());
        burn::tensor::Device::wgpu_options().setup(setup).init().map_err(|e| anyhow::anyhow!("Burn on {}: {e}", ctx.describe()))
    };
    match choice {
        DeviceChoice::Cpu => Ok(burn::tensor::Device::flex()),
        DeviceChoice::Gpu => on_gpu(gpu::GpuContext::new().map_err(|e| anyhow::anyhow!("--device gpu: {e}"))?),
        DeviceChoice::Auto => match gpu::GpuContext::new() {
            Ok(ctx) => on_gpu(ctx),
            Err(e) => {
                eprintln!("notice: no usable GPU ({e}); the networks run on the CPU");
                Ok(burn::tensor::Device::flex())
            }
        },
    }
}

/// PointPillars weights as safetensors bytes: a file weights_convert wrote, or an mmdet3d `.pth`
/// checkpoint converted here with the same allow-list reader and key/shape checks.
pub fn pointpillars_weights(path: &std::path::Path, keys: Option<&std::path::Path>) -> Result<Vec<u8>> {
    let is_pth = path.extension().is_some_and(|e| e == "pth" || e == "pt");
    if !is_pth {
        return std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: cannot read weights: {e}", path.display()));
    }
    let tmp = std::env::temp_dir().join(format!("hlcf-{}-pointpillars.safetensors", std::process::id()));
    let model = weights_convert::Model::PointPillarsKitti3Class;
    let contract = match keys {
        Some(k) => model.contract_from_file(k).map_err(|e| anyhow::anyhow!("{e}"))?,
        None => model.contract(),
    };
    let res = weights_convert::convert(path, &contract, &tmp)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .and_then(|_| std::fs::read(&tmp).map_err(|e| anyhow::anyhow!("{}: {e}", tmp.display())));
    let _ = std::fs::remove_file(&tmp);
    res
}
