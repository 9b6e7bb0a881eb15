//! Shared by the GPU tests and the kernel benchmark.

use geometry::{Box2d, Box3d, Calib, ImageSize, View};

/// A frame's ground truth as kernel inputs: per object its 3D box, and the pair (label box,
/// the 3D box projected into image_3), both enlarged 5% as Detection Recovery does.
pub fn gt_inputs(labels: &[kitti::Object], calib: &Calib, size: ImageSize) -> (Vec<(Box2d, Box2d)>, Vec<Box3d>) {
    let mut pairs = Vec::new();
    let mut boxes = Vec::new();
    for o in labels.iter().filter(|o| o.class().is_some()) {
        let b = o.box3d(calib);
        boxes.push(b);
        if let Some(r) = calib.project_box(View::Right, &b, size) {
            pairs.push((o.bbox.enlarge(0.05), r.enlarge(0.05)));
        }
    }
    (pairs, boxes)
}

/// The test process's GPU context, or: in CI a loud failure, elsewhere a printed skip.
#[allow(dead_code)]
pub fn gpu_context() -> Option<std::sync::Arc<gpu::GpuContext>> {
    static CTX: std::sync::OnceLock<Option<std::sync::Arc<gpu::GpuContext>>> = std::sync::OnceLock::new();
    CTX.get_or_init(|| match gpu::GpuContext::new() {
        Ok(ctx) => {
            eprintln!("GPU: {}", ctx.describe());
            Some(ctx)
        }
        Err(e) if testdata::in_ci() => panic!("CI must run the GPU tests on a Vulkan driver: {e}"),
        Err(e) => {
            eprintln!("SKIPPED (no usable GPU here, and not CI): {e}");
            None
        }
    })
    .clone()
}
