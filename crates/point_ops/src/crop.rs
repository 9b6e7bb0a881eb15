//! Point-cloud kernels of Detection Recovery behind one trait, so that a GPU (WGSL) twin in the
//! gpu crate (`gpu::GpuPointOps`) can replace the CPU implementation here and give IDENTICAL results.
//!
//! # Arithmetic contract (what a twin must reproduce bit for bit)
//! All per-point arithmetic is IEEE-754 binary32 with round-to-nearest-even, every operation
//! rounded separately (no fused multiply-add, no reassociation), in exactly the order written
//! below. The per-frame and per-box parameters are computed ONCE on the host, in f64, by the
//! public functions [`projection_matrices_f32`], [`ImageBoxF32::new`] and [`BoxParamsF32::new`],
//! then rounded to f32; a twin uploads those same values (it does not recompute them).
//!
//! **Projection** (`frustum_crop`): `M = calib.lidar_to_image(view)` (P * R0_rect *
//! Tr_velo_to_cam, f64) rounded element-wise to f32, row-major `m[0..12]`. For a point (x, y, z):
//! ```text
//! q_i = ((m[4i]*x + m[4i+1]*y) + m[4i+2]*z) + m[4i+3]      for i = 0, 1, 2
//! ```
//! The point is in front of the camera when `q2 > 0`. It is inside the image box (x1, y1, x2, y2)
//! (bounds inclusive, f32) when
//! ```text
//! x1*q2 <= q0  &&  q0 <= x2*q2  &&  y1*q2 <= q1  &&  q1 <= y2*q2
//! ```
//! which is `x1 <= u = q0/q2 <= x2` (and the same for v) written without the division: WGSL only
//! promises 2.5 ULP for `/`, while `+`, `-`, `*` and comparisons are correctly rounded, so the
//! division-free form is the one a shader can reproduce exactly. A NaN coordinate fails every
//! comparison, so such a point is in no box.
//!
//! **Points in boxes** (`points_in_boxes`): per box, f32 parameters
//! `cx, cy, z0 = z, z1 = z + h, hl = l/2, hw = w/2, c = cos yaw, s = sin yaw` (all computed in
//! f64, then rounded). For a point (x, y, z):
//! ```text
//! dx = x - cx;  dy = y - cy;  lx = dx*c + dy*s;  ly = dy*c - dx*s
//! inside  <=>  |lx| <= hl && |ly| <= hw && z >= z0 && z <= z1
//! ```
//! (the f32 twin of [`geometry::Box3d::contains`], bounds inclusive).
//!
//! Shader compilers may contract `a*b + c` into an FMA unless told not to (SPIR-V
//! `NoContraction`); a twin must prevent that (or its agreement test on real frames will show
//! the rare boundary points where it differs).

use geometry::{Box2d, Box3d, Calib, View};

/// Point-cloud kernels used by Detection Recovery (CPU here, GPU in the gpu crate).
///
/// Points are `[x, y, z, intensity]` in the LiDAR frame. See the module documentation for the
/// exact arithmetic an implementation must follow.
pub trait PointOps {
    /// For each pair of (left, right) image boxes (used as given: the caller enlarges them), the
    /// indices, ascending, of the points in front of both cameras (`q2 > 0` in both views) whose
    /// projections fall inside both boxes, bounds inclusive. Returns `pairs.len()` lists.
    fn frustum_crop(&self, points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Vec<Vec<u32>>;

    /// For each box, how many points it contains; for each point, the index of the first box that
    /// contains it, or -1.
    fn points_in_boxes(&self, points: &[[f32; 4]], boxes: &[Box3d]) -> (Vec<u32>, Vec<i32>);

    /// How many calls were answered by a fallback instead of this implementation (a GPU one
    /// that fell back to the CPU twin); 0 for implementations that cannot fall back.
    fn fallbacks(&self) -> u64 {
        0
    }
}

/// The two LiDAR-to-image matrices (left = P2, right = P3), row-major, rounded to f32.
pub fn projection_matrices_f32(calib: &Calib) -> [[f32; 12]; 2] {
    let conv = |view: View| {
        let m = calib.lidar_to_image(view);
        let mut out = [0f32; 12];
        for r in 0..3 {
            for c in 0..4 {
                out[4 * r + c] = m[(r, c)] as f32;
            }
        }
        out
    };
    [conv(View::Left), conv(View::Right)]
}

/// An image box rounded to f32, as the projection test uses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageBoxF32 {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl ImageBoxF32 {
    pub fn new(b: &Box2d) -> Self {
        ImageBoxF32 { x1: b.x1 as f32, y1: b.y1 as f32, x2: b.x2 as f32, y2: b.y2 as f32 }
    }
    /// Is the homogeneous image point (q0, q1, q2), q2 > 0, inside (bounds inclusive)?
    #[inline(always)]
    pub fn contains_h(&self, q0: f32, q1: f32, q2: f32) -> bool {
        self.x1 * q2 <= q0 && q0 <= self.x2 * q2 && self.y1 * q2 <= q1 && q1 <= self.y2 * q2
    }
}

/// A 3D box's parameters for the f32 containment test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxParamsF32 {
    pub cx: f32,
    pub cy: f32,
    pub z0: f32,
    pub z1: f32,
    pub hl: f32,
    pub hw: f32,
    pub c: f32,
    pub s: f32,
}

impl BoxParamsF32 {
    pub fn new(b: &Box3d) -> Self {
        let (s, c) = b.yaw.sin_cos();
        BoxParamsF32 {
            cx: b.x as f32,
            cy: b.y as f32,
            z0: b.z as f32,
            z1: (b.z + b.h) as f32,
            hl: (b.l * 0.5) as f32,
            hw: (b.w * 0.5) as f32,
            c: c as f32,
            s: s as f32,
        }
    }
    #[inline(always)]
    pub fn contains(&self, x: f32, y: f32, z: f32) -> bool {
        let dx = x - self.cx;
        let dy = y - self.cy;
        let lx = dx * self.c + dy * self.s;
        let ly = dy * self.c - dx * self.s;
        lx.abs() <= self.hl && ly.abs() <= self.hw && z >= self.z0 && z <= self.z1
    }
}

#[inline(always)]
fn row(m: &[f32; 12], r: usize, x: f32, y: f32, z: f32) -> f32 {
    ((m[4 * r] * x + m[4 * r + 1] * y) + m[4 * r + 2] * z) + m[4 * r + 3]
}

/// Single-threaded CPU implementation: one pass over the points per call, each projection
/// computed at most once per point and tested against every pair (after a pre-test against the
/// union of each view's boxes, which cannot change the result).
#[derive(Debug, Clone, Copy, Default)]
pub struct CpuPointOps;

impl PointOps for CpuPointOps {
    // `!(a > b)` is deliberate: it is true for NaN.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    fn frustum_crop(&self, points: &[[f32; 4]], calib: &Calib, pairs: &[(Box2d, Box2d)]) -> Vec<Vec<u32>> {
        let mut out: Vec<Vec<u32>> = vec![Vec::new(); pairs.len()];
        if pairs.is_empty() || points.is_empty() {
            return out;
        }
        let [ml, mr] = projection_matrices_f32(calib);
        let left: Vec<ImageBoxF32> = pairs.iter().map(|(l, _)| ImageBoxF32::new(l)).collect();
        let right: Vec<ImageBoxF32> = pairs.iter().map(|(_, r)| ImageBoxF32::new(r)).collect();
        // Union of each view's boxes: a conservative pre-test. For q2 > 0, rounding of a product
        // is monotonic in the factor, so a point inside some box always passes its view's union
        // test: the result is exactly the per-box test's.
        let union = |bs: &[ImageBoxF32]| {
            let mut u =
                ImageBoxF32 { x1: f32::INFINITY, y1: f32::INFINITY, x2: f32::NEG_INFINITY, y2: f32::NEG_INFINITY };
            for b in bs {
                u.x1 = u.x1.min(b.x1);
                u.y1 = u.y1.min(b.y1);
                u.x2 = u.x2.max(b.x2);
                u.y2 = u.y2.max(b.y2);
            }
            u
        };
        let (ul, ur) = (union(&left), union(&right));
        // Blocks of points: first the left projection and the left union test for the whole
        // block, branch-free, then the right projection and the per-pair tests for the survivors
        // only (most points of a raw sweep are behind the camera or outside every left box).
        const BLOCK: usize = 64;
        let (mut q0, mut q1, mut q2) = ([0f32; BLOCK], [0f32; BLOCK], [0f32; BLOCK]);
        let mut pass = [false; BLOCK];
        for (bi, block) in points.chunks(BLOCK).enumerate() {
            for (j, p) in block.iter().enumerate() {
                let (x, y, z) = (p[0], p[1], p[2]);
                let l2 = row(&ml, 2, x, y, z);
                let l0 = row(&ml, 0, x, y, z);
                let l1 = row(&ml, 1, x, y, z);
                q0[j] = l0;
                q1[j] = l1;
                q2[j] = l2;
                pass[j] =
                    (l2 > 0.0) & (ul.x1 * l2 <= l0) & (l0 <= ul.x2 * l2) & (ul.y1 * l2 <= l1) & (l1 <= ul.y2 * l2);
            }
            for (j, p) in block.iter().enumerate() {
                if !pass[j] {
                    continue;
                }
                let (x, y, z) = (p[0], p[1], p[2]);
                let r2 = row(&mr, 2, x, y, z);
                if !(r2 > 0.0) {
                    continue;
                }
                let r0 = row(&mr, 0, x, y, z);
                let r1 = row(&mr, 1, x, y, z);
                if !ur.contains_h(r0, r1, r2) {
                    continue;
                }
                let i = (bi * BLOCK + j) as u32;
                for (k, (bl, br)) in left.iter().zip(&right).enumerate() {
                    if bl.contains_h(q0[j], q1[j], q2[j]) && br.contains_h(r0, r1, r2) {
                        out[k].push(i);
                    }
                }
            }
        }
        out
    }

    fn points_in_boxes(&self, points: &[[f32; 4]], boxes: &[Box3d]) -> (Vec<u32>, Vec<i32>) {
        let params: Vec<BoxParamsF32> = boxes.iter().map(BoxParamsF32::new).collect();
        let mut counts = vec![0u32; boxes.len()];
        let mut first = vec![-1i32; points.len()];
        for (i, p) in points.iter().enumerate() {
            for (k, b) in params.iter().enumerate() {
                if b.contains(p[0], p[1], p[2]) {
                    counts[k] += 1;
                    if first[i] < 0 {
                        first[i] = k as i32;
                    }
                }
            }
        }
        (counts, first)
    }
}
