//! The devkit's own overlap definitions (`imageBoxOverlap`, `groundBoxOverlap`, `box3DOverlap` of
//! `evaluate_object.cpp`), on KITTI camera-frame objects.
//!
//! * image: axis-aligned IoU of the 2D boxes, no "+1"; 0 when the boxes do not overlap.
//! * ground (BEV): the footprint in the camera x-z plane, corners
//!   `R(ry) * (±l/2, ±w/2) + (x, z)` with `R = [[cos, sin], [-sin, cos]]` (the devkit's matrix;
//!   it is the true footprint of a KITTI box, whose heading in x-z is `(cos ry, -sin ry)`). The
//!   rotation sign matters: with `+ry` instead of the devkit's matrix two boxes at different
//!   positions would overlap differently. Union = area(a) + area(b) - intersection (the area of
//!   boost's union polygon for two convex polygons).
//! * 3D: footprint intersection times the overlap of the camera-y intervals `[y - h, y]` (the
//!   camera y axis points down and `y` is the bottom); union = h*w*l (det) + h*w*l (gt) - inter.
//!
//! "Relative to the detection" (`criterion = 0` in the devkit) divides by the detection's area or
//! volume instead of the union: the devkit uses it for DontCare regions.

use crate::Object;

/// A footprint with the data every overlap needs, computed once per object.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Footprint {
    pub poly: [(f64, f64); 4],
    /// Axis-aligned bounds of `poly`: min x, min z, max x, max z.
    pub aabb: [f64; 4],
    pub area: f64,
    /// Camera y of the bottom (`loc[1]`) and the height.
    pub y: f64,
    pub h: f64,
    pub vol: f64,
}

/// The devkit's `toPolygon`, operation for operation.
pub(crate) fn footprint(o: &Object) -> Footprint {
    let [h, w, l] = o.hwl;
    let (s, c) = o.ry.sin_cos();
    let local = [(l / 2.0, w / 2.0), (l / 2.0, -w / 2.0), (-l / 2.0, -w / 2.0), (-l / 2.0, w / 2.0)];
    let poly = local.map(|(a, b)| (c * a + s * b + o.loc[0], -s * a + c * b + o.loc[2]));
    let mut aabb = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for &(x, z) in &poly {
        aabb[0] = aabb[0].min(x);
        aabb[1] = aabb[1].min(z);
        aabb[2] = aabb[2].max(x);
        aabb[3] = aabb[3].max(z);
    }
    Footprint { poly, aabb, area: (l * w).abs(), y: o.loc[1], h, vol: h * l * w }
}

/// Whether the axis-aligned bounds of two footprints touch or overlap (the rotated intersection
/// is zero otherwise). NaN bounds count as overlapping, so nothing is ever pruned wrongly.
#[inline]
pub(crate) fn aabb_touch(a: &Footprint, b: &Footprint) -> bool {
    !(a.aabb[2] < b.aabb[0] || b.aabb[2] < a.aabb[0] || a.aabb[3] < b.aabb[1] || b.aabb[3] < a.aabb[1])
}

#[inline]
pub(crate) fn footprint_intersection(d: &Footprint, g: &Footprint) -> f64 {
    geometry::bev_intersection_area(&d.poly, &g.poly)
}

/// BEV overlap from a footprint intersection area.
#[inline]
pub(crate) fn ground_from_inter(inter: f64, d: &Footprint, g: &Footprint, relative_to_det: bool) -> f64 {
    if relative_to_det {
        inter / d.area
    } else {
        inter / (d.area + g.area - inter)
    }
}

/// 3D overlap from a footprint intersection area.
#[inline]
pub(crate) fn box3d_from_inter(inter: f64, d: &Footprint, g: &Footprint, relative_to_det: bool) -> f64 {
    let ymax = d.y.min(g.y);
    let ymin = (d.y - d.h).max(g.y - g.h);
    let inter_vol = inter * (ymax - ymin).max(0.0);
    if relative_to_det {
        inter_vol / d.vol
    } else {
        inter_vol / (d.vol + g.vol - inter_vol)
    }
}

/// The devkit's `imageBoxOverlap` (`relative_to_det`: its criterion 0, else 1 - union).
#[inline]
pub(crate) fn image_overlap(d: &Object, g: &Object, relative_to_det: bool) -> f64 {
    let (a, b) = (&d.bbox, &g.bbox);
    let w = a.x2.min(b.x2) - a.x1.max(b.x1);
    let h = a.y2.min(b.y2) - a.y1.max(b.y1);
    if w <= 0.0 || h <= 0.0 {
        return 0.0;
    }
    let inter = w * h;
    let a_area = (a.x2 - a.x1) * (a.y2 - a.y1);
    if relative_to_det {
        inter / a_area
    } else {
        let b_area = (b.x2 - b.x1) * (b.y2 - b.y1);
        inter / (a_area + b_area - inter)
    }
}

/// The devkit's 2D box IoU of a detection and a ground-truth object.
pub fn image_iou(det: &Object, gt: &Object) -> f64 {
    image_overlap(det, gt, false)
}

/// The devkit's bird's-eye-view IoU (camera x-z plane).
pub fn ground_iou(det: &Object, gt: &Object) -> f64 {
    let (d, g) = (footprint(det), footprint(gt));
    ground_from_inter(footprint_intersection(&d, &g), &d, &g, false)
}

/// The devkit's 3D IoU.
pub fn box3d_iou(det: &Object, gt: &Object) -> f64 {
    let (d, g) = (footprint(det), footprint(gt));
    box3d_from_inter(footprint_intersection(&d, &g), &d, &g, false)
}
