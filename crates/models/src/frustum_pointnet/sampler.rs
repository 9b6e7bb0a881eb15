//! Where the localizer's point ops (farthest point sampling, ball query, three nearest
//! neighbours) run, and their results as the network uses them: row indices into batch-major
//! `[batch * n, C]` maps, on the device.
//!
//! - [`PointOps::Host`]: through [`SamplingOps`] (the CPU twin, or `gpu::GpuSamplingOps` on its
//!   own buffers) on host copies of the coordinates; the indices are uploaded. Training takes
//!   this path (its autodiff device has no kernels of its own).
//! - [`PointOps::Device`]: the same WGSL kernels on Burn's wgpu device ([`crate::point_kernels`]);
//!   coordinates and indices stay there, so no point op waits for the device.
//!
//! Both give the same indices (the kernels' contract), and the same interpolation weights up to
//! the device's f32 division and square root.

use crate::point_kernels;
use crate::Error;
use burn::tensor::{Device, Int, Tensor, TensorData};
use point_ops::sampling::{three_nn_sqrt, SamplingOps};
use std::sync::Arc;

/// Where a localizer runs its point ops.
#[derive(Clone)]
pub enum PointOps {
    /// [`SamplingOps`] on host coordinates.
    Host(Arc<dyn SamplingOps + Send + Sync>),
    /// The WGSL kernels on the network's own wgpu device; inference only.
    Device,
}

impl std::fmt::Debug for PointOps {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PointOps::Host(_) => "PointOps::Host",
            PointOps::Device => "PointOps::Device",
        })
    }
}

impl<T: SamplingOps + Send + Sync + 'static> From<Arc<T>> for PointOps {
    fn from(ops: Arc<T>) -> Self {
        PointOps::Host(ops)
    }
}

impl From<Arc<dyn SamplingOps + Send + Sync>> for PointOps {
    fn from(ops: Arc<dyn SamplingOps + Send + Sync>) -> Self {
        PointOps::Host(ops)
    }
}

impl PointOps {
    /// The borrowed form one forward uses.
    pub fn sampler(&self) -> Sampler<'_> {
        match self {
            PointOps::Host(ops) => Sampler::Host(ops.as_ref()),
            PointOps::Device => Sampler::Device,
        }
    }

    /// Whether these ops can serve a network on `device`.
    pub fn check(&self, device: &Device) -> Result<(), Error> {
        match self {
            PointOps::Device if !point_kernels::available(device) => Err(Error::Config(format!(
                "the point kernels run on Burn's wgpu device at inference; {device:?} needs host point ops"
            ))),
            _ => Ok(()),
        }
    }
}

/// The point ops of one forward.
#[derive(Clone, Copy)]
pub enum Sampler<'a> {
    Host(&'a dyn SamplingOps),
    Device,
}

impl<'a> From<&'a dyn SamplingOps> for Sampler<'a> {
    fn from(ops: &'a dyn SamplingOps) -> Self {
        Sampler::Host(ops)
    }
}

/// Point coordinates `[batch * n, 3]` on the device, with their host copy where the host ops
/// have one (they never read the device for it when it is there).
#[derive(Debug, Clone)]
pub struct Xyz {
    pub t: Tensor<2>,
    pub host: Option<Vec<[f32; 3]>>,
}

impl Xyz {
    fn host(&self) -> Result<std::borrow::Cow<'_, [[f32; 3]]>, Error> {
        match &self.host {
            Some(h) => Ok(std::borrow::Cow::Borrowed(h)),
            None => {
                let v = crate::to_vec(self.t.clone())?;
                Ok(std::borrow::Cow::Owned(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()))
            }
        }
    }
}

fn failed(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Backend(format!("{what}: {e}"))
}

/// Global rows from per-element indices: entry i of `local` belongs to batch element `i / per`
/// and picks its point `local[i]` of `n`.
fn global_rows(local: Tensor<1, Int>, batch: usize, per: usize, n: usize) -> Tensor<1, Int> {
    let device = local.device();
    let first = Tensor::<1, Int>::arange(0..batch as i64, &device).mul_scalar(n as i64).reshape([batch, 1]);
    (local.reshape([batch, per]) + first).reshape([batch * per])
}

/// [`global_rows`] of host indices, uploaded.
pub(crate) fn host_rows(idx: &[u32], per: usize, n: usize, device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = idx.chunks(per.max(1)).enumerate().flat_map(|(b, ks)| ks.iter().map(move |&k| (b * n + k as usize) as i64)).collect();
    Tensor::from_data(TensorData::new(v, [idx.len()]), device)
}

/// Farthest point sampling's picks.
pub struct Picks {
    /// Per batch element, into its `n` points, `[batch * npoint]`.
    pub local: Tensor<1, Int>,
    /// The same as rows of the `[batch * n, C]` maps.
    pub rows: Tensor<1, Int>,
    /// The picked points' coordinates.
    pub xyz: Xyz,
}

impl Sampler<'_> {
    pub fn furthest_point_sample(&self, xyz: &Xyz, batch: usize, n: usize, npoint: usize) -> Result<Picks, Error> {
        let device = xyz.t.device();
        match self {
            Sampler::Host(ops) => {
                let host = xyz.host()?;
                let fps = ops.furthest_point_sample(&host, batch, npoint).map_err(|e| failed("farthest point sampling", e))?;
                let new_xyz: Vec<[f32; 3]> = fps.iter().enumerate().map(|(i, &k)| host[(i / npoint) * n + k as usize]).collect();
                let rows = host_rows(&fps, npoint, n, &device);
                let local: Vec<i64> = fps.iter().map(|&k| k as i64).collect();
                let local = Tensor::from_data(TensorData::new(local, [fps.len()]), &device);
                Ok(Picks { local, xyz: Xyz { t: xyz.t.clone().select(0, rows.clone()), host: Some(new_xyz) }, rows })
            }
            Sampler::Device => {
                let local = point_kernels::fps(xyz.t.clone(), batch, n, npoint);
                let rows = global_rows(local.clone(), batch, npoint, n);
                Ok(Picks { local, xyz: Xyz { t: xyz.t.clone().select(0, rows.clone()), host: None }, rows })
            }
        }
    }

    /// Ball query's groups as rows of `points`' maps: `[batch * m * nsample]`.
    #[allow(clippy::too_many_arguments)]
    pub fn ball_query(&self, points: &Xyz, centres: &Xyz, batch: usize, n: usize, m: usize, radius: f32, nsample: usize) -> Result<Tensor<1, Int>, Error> {
        let device = points.t.device();
        match self {
            Sampler::Host(ops) => {
                let idx = ops
                    .ball_query(&points.host()?, &centres.host()?, batch, 0.0, radius, nsample)
                    .map_err(|e| failed("ball query", e))?;
                Ok(host_rows(&idx, m * nsample, n, &device))
            }
            Sampler::Device => {
                let local = point_kernels::ball_query(points.t.clone(), centres.t.clone(), batch, n, m, 0.0, radius, nsample);
                Ok(global_rows(local, batch, m * nsample, n))
            }
        }
    }

    /// Three-NN interpolation of `unknown`'s `n` points (per batch element) from `known`'s `m`:
    /// mmdet3d's weights `(1 / (d + 1e-8)) / sum` (d the distance, f32) `[batch * n, 3]`, and the
    /// three neighbours as rows of `known`'s maps.
    pub fn three_nn(&self, unknown: &Xyz, known: &Xyz, batch: usize, n: usize, m: usize) -> Result<(Tensor<2>, [Tensor<1, Int>; 3]), Error> {
        let device = unknown.t.device();
        match self {
            Sampler::Host(ops) => {
                let (d2, idx) = ops.three_nn(&unknown.host()?, &known.host()?, batch).map_err(|e| failed("three nearest neighbours", e))?;
                let mut w = Vec::with_capacity(3 * d2.len());
                for d in three_nn_sqrt(&d2) {
                    let r = d.map(|v| 1.0f32 / (v + 1e-8));
                    let norm = r[0] + r[1] + r[2];
                    w.extend(r.map(|v| v / norm));
                }
                let w = Tensor::<2>::from_data(TensorData::new(w, [batch * n, 3]), &device);
                let rows = std::array::from_fn(|k| {
                    let col: Vec<u32> = idx.iter().map(|i| i[k]).collect();
                    host_rows(&col, n, m, &device)
                });
                Ok((w, rows))
            }
            Sampler::Device => {
                let (d2, idx) = point_kernels::three_nn(unknown.t.clone(), known.t.clone(), batch, n, m);
                // the host's order of operations: r = 1 / (sqrt(d2) + 1e-8), norm = (r0 + r1) + r2
                let r = d2.sqrt().add_scalar(1e-8).recip();
                let norm = (r.clone().narrow(1, 0, 1) + r.clone().narrow(1, 1, 1)) + r.clone().narrow(1, 2, 1);
                let w = r / norm;
                let rows = std::array::from_fn(|k| global_rows(idx.clone().narrow(1, k, 1).reshape([batch * n]), batch, n, m));
                Ok((w, rows))
            }
        }
    }
}
