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

/// A float tensor's values on the host.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, Error> {
    t.into_data().try_into_vec::<f32>().map_err(|e| Error::Backend(format!("{e:?}")))
}
