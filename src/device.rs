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
