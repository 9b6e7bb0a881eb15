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

/// An integer tensor's values on the host (one counted read on a GPU).
pub fn to_ints<const D: usize>(t: burn::tensor::Tensor<D, burn::tensor::Int>) -> Result<Vec<i64>, Error> {
    if t.device() != burn::tensor::Device::flex() {
        gpu::count_device_read();
    }
    let data = t.try_into_data().map_err(|e| Error::Backend(format!("reading a tensor back: {e:?}")))?;
    data.convert::<i64>().try_into_vec::<i64>().map_err(|e| Error::Backend(format!("reading a tensor back: {e:?}")))
}

/// Several float tensors' values on the host with ONE read of device memory: flattened and
/// concatenated on their device, read, then split (each read from a GPU is a synchronisation,
/// so outputs needed together come back together).
pub fn to_vecs<const D: usize>(ts: Vec<Tensor<D>>) -> Result<Vec<Vec<f32>>, Error> {
    let lens: Vec<usize> = ts.iter().map(|t| t.dims().iter().product()).collect();
    let flat: Vec<Tensor<1>> = ts.into_iter().zip(&lens).filter(|(_, &n)| n > 0).map(|(t, &n)| t.reshape([n])).collect();
    let mut all = match flat.len() {
        0 => Vec::new(),
        1 => to_vec(flat.into_iter().next().expect("one tensor"))?,
        _ => to_vec(Tensor::cat(flat, 0))?,
    };
    if all.len() != lens.iter().sum::<usize>() {
        return Err(Error::Backend(format!("reading tensors back: {} values for {}", all.len(), lens.iter().sum::<usize>())));
    }
    let mut out = Vec::with_capacity(lens.len());
    for &n in lens.iter().rev() {
        out.push(all.split_off(all.len() - n));
    }
    out.reverse();
    Ok(out)
}
