//! The networks' Burn device on the process's one GPU context, and the guard that keeps a GPU
//! failure inside Burn or cubecl from unwinding into the caller.

use crate::Error;
use burn::tensor::Device;
use std::sync::Arc;

/// A Burn wgpu device on `ctx`'s device and queue: the networks and the point kernels then share
/// one GPU context. `ctx` must have been opened with what Burn's runtime needs
/// (`gpu::GpuContext::new` does: `GpuContext::features_for_burn`).
pub fn burn_device_on(ctx: &Arc<gpu::GpuContext>) -> Result<Device, Error> {
    let setup = burn::tensor::wgpu::WgpuSetup {
        instance: ctx.instance.clone(),
        adapter: ctx.adapter.clone(),
        device: ctx.device.clone(),
        queue: ctx.queue.clone(),
        backend: ctx.info.backend,
    };
    Device::wgpu_options()
        .setup(setup)
        .init()
        .map_err(|e| Error::Backend(format!("Burn on {}: {e}", ctx.describe())))
}

/// Run `f`, one stage of a network on `device`, turning a panic from the GPU stack (Burn's and
/// cubecl's errors surface as panics) into an error that names the stage and the device.
pub fn guarded<T>(stage: &str, device: &Device, f: impl FnOnce() -> Result<T, Error>) -> Result<T, Error> {
    GUARD_DEPTH.with(|d| d.set(d.get() + 1));
    let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    GUARD_DEPTH.with(|d| d.set(d.get() - 1));
    let on = if *device == Device::flex() { "the CPU (flex)" } else { "the GPU (wgpu)" };
    match res {
        // a device error returned rather than panicked (a failed read-back): named here too,
        // unless an inner stage already named it
        Ok(Err(Error::Backend(m))) if !m.contains(STAGE_FAILED) => Err(Error::Backend(format!("{stage} on {on}{STAGE_FAILED}{m}"))),
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("(no message)");
            Err(Error::Backend(format!("{stage} on {on}{STAGE_FAILED}{msg}")))
        }
    }
}

/// What [`guarded`] writes between a stage's name and the device's message.
const STAGE_FAILED: &str = " failed: ";

thread_local! {
    static GUARD_DEPTH: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Whether this thread is inside [`guarded`]: a panic here becomes an error, so a program's
/// panic hook may keep quiet about it (the `hlcf` binary's does, and adds its message to the
/// error instead).
pub fn in_guarded_stage() -> bool {
    GUARD_DEPTH.with(|d| d.get() > 0)
}
