//! What every network shares about running: which executor runs it, and the one way a tensor's
//! values come back to the host.

use crate::Error;
use burn::tensor::Tensor;

/// Which code runs the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// Burn tensors on the model's device (wgpu, or flex on the CPU).
    Burn,
    /// The CPU engine ([`crate::cpu_engine`]): channels-last maps, `gemm` and Winograd; CPU only,
    /// the default on `Device::flex()`.
    Host,
}

/// A float tensor's values on the host: the networks' one read of device memory (a read from a
/// GPU tensor is counted, [`gpu::device_reads`]).
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, Error> {
    if t.device() != burn::tensor::Device::flex() {
        gpu::count_device_read();
    }
    t.try_into_data()
        .map_err(|e| Error::Backend(format!("reading a tensor back: {e:?}")))?
        .try_into_vec::<f32>()
        .map_err(|e| Error::Backend(format!("reading a tensor back: {e:?}")))
}
