//! One KITTI frame from files to fused boxes, and the loop over a split: what every `hlcf`
//! command runs (the binary parses arguments and prints).
//!
//! - [`device`]: the process's one device (a hardware GPU under `auto`, any adapter under `gpu`,
//!   else the CPU), the point ops on it, and the GPU-to-CPU fallback of a network.
//! - [`weights`]: weight files (`.pth` converted in memory, or safetensors), key lists, random
//!   weights, model configs; [`localizer`]: the Frustum PointNet on the device.
//! - [`branches`]: PointPillars and Faster R-CNN on a frame's sensors, as KITTI objects.
//! - [`inputs`]: any detector's result files as the fusion's input, and the fusion config.
//! - [`fuser`]: the fusion of one frame, whatever produced its detections.
//! - [`networks`], [`detect`]: the networks loaded once, and `detect`'s frame and loop.
//! - [`fuse`]: `fuse`'s loop over a split of result files; [`fit`]: `fuse-fit`'s split in memory,
//!   its training rows and the cross-validated choice of the fusion's settings.
//! - [`draw`]: pictures of a frame and of a training run; [`gpu_check`]: each network on the GPU
//!   against the CPU engine.
//! - [`batch`]: splits, shards, the progress bar and per-frame failures; [`stats`]: stage times
//!   and memory; [`panics`]: the GPU runtime's panics kept as error text.
//!
//! Detections cross from the branches to the fusion as typed values (`kitti::Object`, then
//! `Det3d` / `Det2d`), at the precision their result files hold, so a run in one process and a
//! run through files give the same results.

pub mod batch;
pub mod branches;
pub mod detect;
pub mod device;
pub mod draw;
pub mod fit;
pub mod fuse;
pub mod fuser;
pub mod gpu_check;
pub mod inputs;
pub mod localizer;
pub mod networks;
pub mod panics;
pub mod stats;
pub mod weights;

pub use device::DeviceChoice;
