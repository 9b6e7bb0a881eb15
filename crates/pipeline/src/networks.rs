//! The networks of a `detect` or `bench` run, loaded once on one device with the point ops and
//! the localizer that share it.

use crate::branches::{score_thresholds, LIDAR_SCORE_THRESHOLDS};
use crate::device::{self, DeviceChoice};
use crate::localizer::{frustum_localizer, frustum_localizer_from_bytes, localizer_config, random_localizer_bytes};
use crate::panics::with_quiet;
use crate::weights::{classes_of, contract_of, faster_rcnn_config, net_weights, pointpillars_config, WeightSource};
use anyhow::{bail, Context, Result};
use fusion::localizer::{GeometricBaseline, Localizer};
use geometry::Class;
use models::faster_rcnn::FasterRcnn;
use std::path::PathBuf;

/// The networks' weights and settings (what `hlcf detect` and `hlcf bench` take; with the
/// `clap` feature, their command-line flags).
#[derive(Debug, Clone)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct NetSettings {
    /// PointPillars weights (mmdet3d .pth or weights_convert's .safetensors); required but with
    /// `hlcf bench --random-weights`.
    #[cfg_attr(feature = "clap", arg(long))]
    pub lidar_weights: Option<PathBuf>,
    /// PointPillars model config (JSON); default: the stock KITTI 3-class model.
    #[cfg_attr(feature = "clap", arg(long))]
    pub lidar_model_config: Option<PathBuf>,
    /// The key list a PointPillars .pth must match; default: the stock model's.
    #[cfg_attr(feature = "clap", arg(long))]
    pub lidar_keys: Option<PathBuf>,
    /// Keep LiDAR boxes with at least these scores (Pedestrian, Cyclist, Car), as `hlcf lidar`.
    #[cfg_attr(feature = "clap", arg(long, value_delimiter = ',', default_values_t = LIDAR_SCORE_THRESHOLDS))]
    pub lidar_score_thresholds: Vec<f64>,
    /// Faster R-CNN weights (mmdet .pth or .safetensors); required but with `hlcf bench
    /// --random-weights`.
    #[cfg_attr(feature = "clap", arg(long))]
    pub rgb_weights: Option<PathBuf>,
    /// Faster R-CNN model config (JSON); default: the release's.
    #[cfg_attr(feature = "clap", arg(long))]
    pub rgb_model_config: Option<PathBuf>,
    /// The key list a Faster R-CNN .pth must match; default: the release model's.
    #[cfg_attr(feature = "clap", arg(long))]
    pub rgb_keys: Option<PathBuf>,
    /// Detection Recovery's localizer (Frustum PointNet weights); default: the geometric baseline.
    #[cfg_attr(feature = "clap", arg(long))]
    pub localizer: Option<PathBuf>,
}

impl Default for NetSettings {
    fn default() -> Self {
        NetSettings {
            lidar_weights: None,
            lidar_model_config: None,
            lidar_keys: None,
            lidar_score_thresholds: LIDAR_SCORE_THRESHOLDS.to_vec(),
            rgb_weights: None,
            rgb_model_config: None,
            rgb_keys: None,
            localizer: None,
        }
    }
}

impl NetSettings {
    /// Every file the settings read (an output must not overwrite any of them).
    pub fn inputs(&self) -> Vec<&std::path::Path> {
        [&self.lidar_weights, &self.rgb_weights, &self.lidar_model_config, &self.rgb_model_config, &self.localizer]
            .into_iter()
            .filter_map(|p| p.as_deref())
            .collect()
    }
}

/// Where the networks came from, to load them again on the CPU: kept under `--device auto` on a
/// GPU, so that a GPU failing at run time moves the rest of the run to the CPU engine (as `hlcf
/// lidar` and `hlcf rgb` do). The weights are read (or drawn from the seed) again then, not held.
struct CpuTwin {
    settings: NetSettings,
    /// The seed and localizer layout of random weights; `None`: the files.
    random: Option<(u64, Option<String>)>,
}

/// The three networks of a run on one device.
struct Models {
    pp: models::PointPillars,
    frcnn: FasterRcnn,
    loc: Measured,
}

/// A localizer whose batches are measured (wall time, device reads): the benchmark's
/// localizer row, the part of Detection Recovery the network takes.
pub struct Measured {
    inner: Box<dyn Localizer>,
    batches: std::sync::Mutex<Vec<(f64, u64)>>,
}

impl Measured {
    fn new(inner: Box<dyn Localizer>) -> Self {
        Measured { inner, batches: Default::default() }
    }

    /// The (ms, device reads) of each batch since the last call.
    pub fn take_batches(&self) -> Vec<(f64, u64)> {
        std::mem::take(&mut *self.batches.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

impl Localizer for Measured {
    fn localize(&self, frustum: &fusion::localizer::Frustum) -> Result<Option<geometry::Box3d>, String> {
        Ok(self.localize_batch(std::slice::from_ref(frustum))?.pop().flatten())
    }

    fn localize_batch(&self, frustums: &[fusion::localizer::Frustum]) -> Result<Vec<Option<geometry::Box3d>>, String> {
        let (t, r) = (std::time::Instant::now(), gpu::device_reads());
        let out = self.inner.localize_batch(frustums);
        let took = (t.elapsed().as_secs_f64() * 1e3, gpu::device_reads() - r);
        self.batches.lock().unwrap_or_else(|e| e.into_inner()).push(took);
        out
    }
}

/// Load the networks of `a` (or random weights, by `source`) on `device` (the GPU of `gpu`, or the
/// CPU).
fn load_models(
    a: &NetSettings,
    source: WeightSource<'_>,
    gpu: Option<&std::sync::Arc<gpu::GpuContext>>,
    device: &burn::tensor::Device,
    choice: DeviceChoice,
) -> Result<Models> {
    let pp_model = weights_convert::Model::PointPillarsKitti3Class;
    let (pp_bytes, pp_what) = net_weights(source, a.lidar_weights.as_deref(), "--lidar-weights", pp_model, a.lidar_keys.as_deref())?;
    let pp = models::PointPillars::load_bytes(pointpillars_config(a.lidar_model_config.as_deref())?, pp_bytes, device)
        .map_err(|e| with_quiet(e.into()))
        .with_context(|| format!("loading {pp_what}"))?;
    if let Some(why) = pp.engine_fallback() {
        eprintln!("notice: PointPillars: {why}");
    }
    let rgb_config = faster_rcnn_config(a.rgb_model_config.as_deref())?;
    let (rgb_bytes, rgb_what) =
        net_weights(source, a.rgb_weights.as_deref(), "--rgb-weights", contract_of(&rgb_config), a.rgb_keys.as_deref())?;
    let frcnn = FasterRcnn::load_bytes(rgb_config, rgb_bytes, &rgb_what, device).map_err(|e| with_quiet(e.into()))?;
    let loc = Measured::new(load_localizer(a.localizer.as_deref(), source, gpu, choice)?);
    Ok(Models { pp, frcnn, loc })
}

/// Detection Recovery's localizer for `source`: the Frustum PointNet of `file` or of random
/// weights, on `gpu` (or the CPU), or the geometric baseline.
fn load_localizer(
    file: Option<&std::path::Path>,
    source: WeightSource<'_>,
    gpu: Option<&std::sync::Arc<gpu::GpuContext>>,
    choice: DeviceChoice,
) -> Result<Box<dyn Localizer>> {
    Ok(match (source, file) {
        (WeightSource::Files, Some(p)) => Box::new(frustum_localizer(p, gpu, choice)?),
        (WeightSource::Files, None) | (WeightSource::Random(_, None), None) => Box::new(GeometricBaseline::default()),
        (WeightSource::Random(..), Some(p)) => bail!("--random-weights replaces --localizer ({} given)", p.display()),
        (WeightSource::Random(seed, Some(layout)), None) => {
            let cfg = localizer_config(layout)?;
            let bytes = random_localizer_bytes(&cfg, seed)?;
            let what = format!("random weights (seed {seed}) of the {layout} layout");
            Box::new(frustum_localizer_from_bytes(cfg, bytes, &what, gpu, choice)?)
        }
    })
}

/// Everything loaded once: the device, the networks, the point ops and the localizer.
pub struct Networks {
    pub device: burn::tensor::Device,
    pp: models::PointPillars,
    /// PointPillars' point cloud range (its input crop).
    pub range: [f32; 6],
    pub lidar_thresholds: [f64; 3],
    frcnn: FasterRcnn,
    /// Our class of each Faster R-CNN label.
    pub classes: Vec<Class>,
    pub ops: Box<dyn point_ops::PointOps>,
    loc: Measured,
    cpu_twin: Option<CpuTwin>,
    /// The networks on the CPU once the GPU failed (see [`CpuTwin`]); the reload is tried once.
    on_cpu: std::cell::OnceCell<Option<Models>>,
}

impl Networks {
    /// Load the networks of `a` (or random weights, by `source`) on the device of `choice`.
    pub fn load(a: &NetSettings, choice: DeviceChoice, source: WeightSource<'_>) -> Result<Self> {
        let lidar_thresholds = score_thresholds(&a.lidar_score_thresholds, "--lidar-score-thresholds")?;
        // one GPU context for the networks and the point kernels
        let gpu = device::gpu_context(choice, "the networks and point kernels")?;
        let device = device::burn_device_on(gpu.as_ref(), choice)?;
        let range = pointpillars_config(a.lidar_model_config.as_deref())?.point_cloud_range;
        let classes = classes_of(&faster_rcnn_config(a.rgb_model_config.as_deref())?)?;
        let Models { pp, frcnn, loc } = load_models(a, source, gpu.as_ref(), &device, choice)?;
        let ops = device::point_ops_on(gpu.as_ref());
        eprintln!("networks on {}", if device::is_gpu(&device) { "the GPU (wgpu)" } else { "the CPU" });
        let cpu_twin = device::falls_back(&device, choice).then(|| CpuTwin {
            settings: a.clone(),
            random: match source {
                WeightSource::Files => None,
                WeightSource::Random(seed, layout) => Some((seed, layout.map(String::from))),
            },
        });
        Ok(Networks { device, pp, range, lidar_thresholds, frcnn, classes, ops, loc, cpu_twin, on_cpu: Default::default() })
    }

    fn moved(&self) -> Option<&Models> {
        self.on_cpu.get().and_then(Option::as_ref)
    }

    /// PointPillars: on the device, or on the CPU after a fallback.
    pub fn pp(&self) -> &models::PointPillars {
        self.moved().map_or(&self.pp, |n| &n.pp)
    }

    /// Faster R-CNN: on the device, or on the CPU after a fallback.
    pub fn frcnn(&self) -> &FasterRcnn {
        self.moved().map_or(&self.frcnn, |n| &n.frcnn)
    }

    /// Detection Recovery's localizer: on the device, or on the CPU after a fallback.
    pub fn loc(&self) -> &dyn Localizer {
        self.measured()
    }

    fn measured(&self) -> &Measured {
        self.moved().map_or(&self.loc, |n| &n.loc)
    }

    /// The localizer's batches since the last call: (ms, device reads) each.
    pub fn localizer_batches(&self) -> Vec<(f64, u64)> {
        self.measured().take_batches()
    }

    /// Whether the networks were loaded on a GPU.
    pub fn on_gpu(&self) -> bool {
        device::is_gpu(&self.device)
    }

    /// Whether a GPU failure moved the networks to the CPU.
    pub fn fell_back(&self) -> bool {
        self.moved().is_some()
    }

    /// After a network failed with `e`: under `--device auto` on a GPU, the networks (and the
    /// localizer) on the CPU for the rest of the run, with a one-line notice (`true`: run the
    /// stage again); else `false` (the frame fails with `e`). The reload is tried once: a
    /// failed one is an error naming both failures, and later failures fail their frames.
    pub fn fall_back(&self, e: &anyhow::Error) -> Result<bool> {
        let Some(t) = &self.cpu_twin else { return Ok(false) };
        if self.on_cpu.get().is_some() {
            return Ok(false);
        }
        let source = match &t.random {
            None => WeightSource::Files,
            Some((seed, layout)) => WeightSource::Random(*seed, layout.as_deref()),
        };
        let reload = || load_models(&t.settings, source, None, &burn::tensor::Device::flex(), DeviceChoice::Cpu);
        match reload() {
            Ok(n) => {
                let _ = self.on_cpu.set(Some(n));
                eprintln!("notice: {}; the networks continue on the CPU", crate::panics::one_line(e));
                Ok(true)
            }
            Err(r) => {
                let _ = self.on_cpu.set(None);
                Err(r.context(format!("moving the networks to the CPU after the GPU failed ({})", crate::panics::one_line(e))))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// The fallback's mechanism on the CPU (a real GPU failure needs a hardware GPU under
    /// `--device auto`): without a CPU twin it declines (the frame fails); with one, both
    /// networks move to the CPU once and detect what the first copies did.
    #[test]
    fn a_fallback_moves_both_networks_to_the_cpu_once() {
        let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures");
        let s = NetSettings {
            lidar_weights: Some(fx.join("pointpillars/tiny.pth")),
            lidar_model_config: Some(fx.join("pointpillars/tiny_config.json")),
            lidar_keys: Some(fx.join("pointpillars/tiny_keys.tsv")),
            rgb_weights: Some(fx.join("faster_rcnn/tiny.pth")),
            rgb_model_config: Some(fx.join("faster_rcnn/tiny_config.json")),
            rgb_keys: Some(fx.join("faster_rcnn/tiny_keys.tsv")),
            ..NetSettings::default()
        };
        let mut nets = Networks::load(&s, DeviceChoice::Cpu, WeightSource::Files).unwrap();
        assert!(nets.cpu_twin.is_none(), "the CPU keeps no twin");
        assert!(!nets.fall_back(&anyhow::anyhow!("a frame's error")).unwrap());
        assert!(!nets.fell_back());

        nets.cpu_twin = Some(CpuTwin { settings: s.clone(), random: None });
        let points: Vec<[f32; 4]> = (0..400).map(|i| [5.0 + (i % 20) as f32, -4.0 + (i / 20) as f32 * 0.4, -1.0, 0.3]).collect();
        let before = nets.pp().detect(&points).unwrap();
        assert!(nets.fall_back(&anyhow::anyhow!("device lost")).unwrap());
        assert!(nets.fell_back());
        assert!(!std::ptr::eq(nets.pp(), &nets.pp), "PointPillars is the CPU copy now");
        assert!(!std::ptr::eq(nets.frcnn(), &nets.frcnn), "Faster R-CNN is the CPU copy now");
        assert_eq!(nets.pp().detect(&points).unwrap(), before);
        assert!(!nets.fall_back(&anyhow::anyhow!("again")).unwrap(), "once: a second failure fails its frame");
    }
}
