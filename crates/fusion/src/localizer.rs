//! The Frustum Localizer of Detection Recovery: a trait (the models crate implements it with the
//! Frustum PointNet on the GPU) and the paper's geometric "RGB baseline" (its Table 6), which needs
//! no network, so that Detection Recovery runs end to end without weights.

use crate::recovery::frustum::{pixel_ray, point_from_frustum_frame, to_frustum_frame};
use geometry::{Box2d, Box3d, Calib, Class, ImageSize, View};

/// One frustum proposal, as a localizer sees it.
#[derive(Debug, Clone)]
pub struct Frustum<'a> {
    /// The proposal's points in the FRUSTUM frame (the LiDAR frame turned by -`yaw` about z):
    /// `(x, y, z, intensity, L)`, L the Gaussian mask channel. Never empty when it comes from
    /// [`crate::recovery::recover`] (it holds more than `p_min` points).
    pub points: Vec<[f32; 5]>,
    /// This frustum's own label (the recovered label: see `recovery::score::label_and_score`).
    pub class: Class,
    /// The ORIGINAL (not enlarged) left and right image boxes.
    pub left: Box2d,
    pub right: Box2d,
    /// Sizes of the left and right images.
    pub left_size: ImageSize,
    pub right_size: ImageSize,
    /// Yaw of the frustum frame (the ray through the left box centre), LiDAR frame.
    pub yaw: f64,
    pub calib: &'a Calib,
}

impl Frustum<'_> {
    /// The class one-hot vector of THIS frustum (0 Pedestrian, 1 Cyclist, 2 Car).
    pub fn one_hot(&self) -> [f32; 3] {
        self.class.one_hot()
    }
}

/// Localizes the object of a frustum proposal.
pub trait Localizer {
    /// A 3D box (bottom centre, as [`Box3d`]) in the FRUSTUM frame, or `None` when there is no
    /// object to localize. An error (a network that failed on its device, say) fails the frame:
    /// it is never taken for "no object".
    fn localize(&self, frustum: &Frustum) -> Result<Option<Box3d>, String>;

    /// All frustums of a frame at once (a network runs them as one batch); one answer each, in
    /// order. The default calls [`Localizer::localize`] on each.
    fn localize_batch(&self, frustums: &[Frustum]) -> Result<Vec<Option<Box3d>>, String> {
        frustums.iter().map(|f| self.localize(f)).collect()
    }
}

/// Anchor sizes (l, w, h) per class: Pedestrian, Cyclist, Car (the released size clusters).
pub const ANCHOR_SIZES: [[f64; 3]; 3] = [[0.8, 0.6, 1.73], [1.76, 0.6, 1.73], [3.9, 1.6, 1.56]];

/// The paper's geometric "RGB baseline" localizer (Table 6 and the text before it):
/// - BEV centre: the mean of the two BEV intersections of the frustums' bottom lines: the ray
///   through the bottom-left corner (x1, y2) of the left box with the ray through the bottom-left
///   corner of the right box, and the same for the bottom-right corners (x2, y2), each pair
///   intersected in the LiDAR x-y plane. (For an object seen off-axis these are two opposite
///   corners of its footprint, so their mean is close to the centre.)
/// - Size: the class anchor.
/// - Yaw: 0 if the frustum points whose depth (LiDAR x) lies between the two intersections'
///   depths (widened by `depth_margin` on each side) spread more along x than along y, else pi/2;
///   0 when fewer than two such points.
/// - Height: the mean z of the frustum points in the box's vertical column is taken as the
///   gravity centre (bottom = mean - h/2); with no point in the column, the height of the bottom
///   ray at the nearer intersection (the box's bottom edge is the image of the nearest bottom
///   corner).
///
/// Addition to the paper (truncated objects): a vertical box edge within `border_px` of its
/// image's border in either view is the image's edge, not the object's, and its intersection
/// means nothing; so is an edge whose rays do not meet ahead of both cameras. With one such edge,
/// the centre comes from the other edge alone: its intersection is the footprint corner that
/// bounds the silhouette on that side (leftmost image edge = the corner of largest bearing), so
/// the centre is that corner moved by half the anchor's extents (for the chosen yaw) into the
/// object; the yaw test then uses the depths the anchor could span from that corner. With no
/// usable edge there is no box.
#[derive(Debug, Clone, PartialEq)]
pub struct GeometricBaseline {
    pub anchors: [[f64; 3]; 3],
    /// Metres added on both sides of the depth interval of the yaw test.
    pub depth_margin: f64,
    /// A vertical box edge this close (pixels) to its image's border counts as truncated.
    pub border_px: f64,
}

impl Default for GeometricBaseline {
    fn default() -> Self {
        GeometricBaseline { anchors: ANCHOR_SIZES, depth_margin: 0.0, border_px: 1.0 }
    }
}

/// Where two BEV rays (origin o, direction d, z ignored) meet ahead of both origins:
/// (x, y, and the height of the first ray there). `None` when they are parallel or meet behind
/// either camera.
// `!(a > b)` is deliberate throughout: it is true for NaN.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn bev_ray_intersection(ol: [f64; 3], dl: [f64; 3], or: [f64; 3], dr: [f64; 3]) -> Option<[f64; 3]> {
    // ol + s dl = or + t dr in x-y:  [dl  -dr] [s t]^T = or - ol.
    let (ax, ay, bx, by) = (dl[0], dl[1], -dr[0], -dr[1]);
    let (cx, cy) = (or[0] - ol[0], or[1] - ol[1]);
    let det = ax * by - ay * bx;
    let scale = (ax.hypot(ay) * bx.hypot(by)).max(f64::MIN_POSITIVE);
    if !(det.abs() > 1e-12 * scale) {
        return None;
    }
    let s = (cx * by - cy * bx) / det;
    let t = (ax * cy - ay * cx) / det;
    if !(s > 0.0 && t > 0.0) {
        return None;
    }
    let p = [ol[0] + s * dl[0], ol[1] + s * dl[1], ol[2] + s * dl[2]];
    p.iter().all(|v| v.is_finite()).then_some(p)
}

impl GeometricBaseline {
    /// The two bottom-line intersections (bottom-left corners, bottom-right corners), LiDAR frame;
    /// `None` for an edge whose rays do not meet ahead of both cameras.
    pub fn bottom_intersections(calib: &Calib, left: &Box2d, right: &Box2d) -> [Option<[f64; 3]>; 2] {
        let meet = |ul: f64, ur: f64| {
            let (ol, dl) = pixel_ray(calib, View::Left, ul, left.y2)?;
            let (or, dr) = pixel_ray(calib, View::Right, ur, right.y2)?;
            bev_ray_intersection(ol.into(), dl.into(), or.into(), dr.into())
        };
        [meet(left.x1, right.x1), meet(left.x2, right.x2)]
    }

    /// The box in the LiDAR frame.
    pub fn localize_lidar(&self, f: &Frustum) -> Option<Box3d> {
        let [ia, ib] = Self::bottom_intersections(f.calib, &f.left, &f.right);
        let near_border = |x: f64, size: ImageSize| x <= self.border_px || x >= size.w() - self.border_px;
        let a = ia.filter(|_| !near_border(f.left.x1, f.left_size) && !near_border(f.right.x1, f.right_size));
        let b = ib.filter(|_| !near_border(f.left.x2, f.left_size) && !near_border(f.right.x2, f.right_size));
        let [l, w, h] = self.anchors[f.class.index()];
        let pts: Vec<[f64; 3]> = f
            .points
            .iter()
            .map(|p| point_from_frustum_frame([p[0] as f64, p[1] as f64, p[2] as f64], f.yaw))
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        let cam_y = pixel_ray(f.calib, View::Left, 0.0, 0.0)?.0.y;

        // Depth interval of the yaw test.
        let (d0, d1) = match (a, b) {
            (Some(a), Some(b)) => (a[0].min(b[0]), a[0].max(b[0])),
            (Some(c), None) => {
                if c[1] > cam_y {
                    (c[0], c[0] + l.max(w))
                } else {
                    (c[0] - l.max(w), c[0])
                }
            }
            (None, Some(c)) => {
                if c[1] < cam_y {
                    (c[0], c[0] + l.max(w))
                } else {
                    (c[0] - l.max(w), c[0])
                }
            }
            (None, None) => return None,
        };
        let (d0, d1) = (d0 - self.depth_margin, d1 + self.depth_margin);
        let (mut xlo, mut xhi, mut ylo, mut yhi, mut n) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY, 0);
        for p in pts.iter().filter(|p| p[0] >= d0 && p[0] <= d1) {
            xlo = xlo.min(p[0]);
            xhi = xhi.max(p[0]);
            ylo = ylo.min(p[1]);
            yhi = yhi.max(p[1]);
            n += 1;
        }
        let yaw = if n >= 2 && xhi - xlo < yhi - ylo { std::f64::consts::FRAC_PI_2 } else { 0.0 };
        // Extents of the footprint along x and y for that yaw.
        let (ex, ey) = if yaw == 0.0 { (l, w) } else { (w, l) };

        let (cx, cy) = match (a, b) {
            (Some(a), Some(b)) => ((a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5),
            // Left image edge: the corner of largest bearing, (x - ex/2 if left of the camera
            // else x + ex/2, y + ey/2).
            (Some(c), None) => (if c[1] > cam_y { c[0] + ex * 0.5 } else { c[0] - ex * 0.5 }, c[1] - ey * 0.5),
            // Right image edge: the corner of smallest bearing.
            (None, Some(c)) => (if c[1] < cam_y { c[0] + ex * 0.5 } else { c[0] - ex * 0.5 }, c[1] + ey * 0.5),
            (None, None) => return None,
        };

        // Height from the points in the box's vertical column.
        let column = Box3d { x: cx, y: cy, z: -1e9, l, w, h: 2e9, yaw };
        let (mut zsum, mut zn) = (0.0, 0usize);
        for p in &pts {
            if column.contains(nalgebra::Vector3::new(p[0], p[1], p[2])) {
                zsum += p[2];
                zn += 1;
            }
        }
        // The bottom edge is the image of the nearest bottom corner: the bottom ray is at the
        // object's bottom at the nearer intersection.
        let ray_z = match (a, b) {
            (Some(a), Some(b)) => {
                if a[0] <= b[0] {
                    a[2]
                } else {
                    b[2]
                }
            }
            (Some(c), None) | (None, Some(c)) => c[2],
            (None, None) => return None,
        };
        let z = if zn > 0 { zsum / zn as f64 - h * 0.5 } else { ray_z };
        let out = Box3d { x: cx, y: cy, z, l, w, h, yaw };
        out.is_finite().then_some(out)
    }
}

impl GeometricBaseline {
    /// The baseline's box in the frustum frame (it cannot fail).
    pub fn localize(&self, f: &Frustum) -> Option<Box3d> {
        self.localize_lidar(f).map(|b| to_frustum_frame(&b, f.yaw))
    }
}

impl Localizer for GeometricBaseline {
    fn localize(&self, f: &Frustum) -> Result<Option<Box3d>, String> {
        Ok(GeometricBaseline::localize(self, f))
    }
}
