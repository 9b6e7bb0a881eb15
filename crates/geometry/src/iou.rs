//! Overlaps: axis-aligned 2D IoU, rotated bird's-eye-view IoU and 3D IoU.
//!
//! The rotated overlap is hand-written (convex polygon clipping of two rectangles) rather than
//! taken from `geo`: evaluation calls it millions of times and a general boolean-ops library is
//! orders of magnitude slower for two convex quadrilaterals. `geo` checks it in the tests.

use crate::{Box2d, Box3d};

/// Axis-aligned IoU without the "+1" (pixels are continuous).
pub fn iou_2d(a: &Box2d, b: &Box2d) -> f64 {
    let iw = a.x2.min(b.x2) - a.x1.max(b.x1);
    let ih = a.y2.min(b.y2) - a.y1.max(b.y1);
    if iw <= 0.0 || ih <= 0.0 {
        return 0.0;
    }
    let inter = iw * ih;
    let union = a.area() + b.area() - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// Corners of a rectangle with centre (cx, cy), length `l` along the heading `yaw`, width `w`,
/// counter-clockwise.
pub fn rotated_rect(cx: f64, cy: f64, l: f64, w: f64, yaw: f64) -> [(f64, f64); 4] {
    let (s, c) = yaw.sin_cos();
    let (hl, hw) = (l * 0.5, w * 0.5);
    let local = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)];
    local.map(|(x, y)| (cx + x * c - y * s, cy + x * s + y * c))
}

/// Shoelace area (positive for counter-clockwise order).
pub fn convex_polygon_area(poly: &[(f64, f64)]) -> f64 {
    let n = poly.len();
    let mut a = 0.0;
    for i in 0..n {
        let (x0, y0) = poly[i];
        let (x1, y1) = poly[(i + 1) % n];
        a += x0 * y1 - x1 * y0;
    }
    a * 0.5
}

fn ensure_ccw(mut p: [(f64, f64); 4]) -> [(f64, f64); 4] {
    if convex_polygon_area(&p) < 0.0 {
        p.reverse();
    }
    p
}

/// Area of the intersection of two convex quadrilaterals (Sutherland-Hodgman clipping of `a`
/// by each edge of `b`). Either orientation is accepted.
pub fn bev_intersection_area(a: &[(f64, f64); 4], b: &[(f64, f64); 4]) -> f64 {
    let a = ensure_ccw(*a);
    let b = ensure_ccw(*b);
    // At most 4 + 4 vertices survive clipping a convex quad by a convex quad.
    let mut poly: Vec<(f64, f64)> = a.to_vec();
    let mut next: Vec<(f64, f64)> = Vec::with_capacity(8);
    for i in 0..4 {
        let (ex0, ey0) = b[i];
        let (ex1, ey1) = b[(i + 1) % 4];
        let side = |p: (f64, f64)| (ex1 - ex0) * (p.1 - ey0) - (ey1 - ey0) * (p.0 - ex0);
        next.clear();
        let n = poly.len();
        for j in 0..n {
            let cur = poly[j];
            let prev = poly[(j + n - 1) % n];
            let (sc, sp) = (side(cur), side(prev));
            if sc >= 0.0 {
                if sp < 0.0 {
                    let t = sp / (sp - sc);
                    next.push((prev.0 + (cur.0 - prev.0) * t, prev.1 + (cur.1 - prev.1) * t));
                }
                next.push(cur);
            } else if sp >= 0.0 {
                let t = sp / (sp - sc);
                next.push((prev.0 + (cur.0 - prev.0) * t, prev.1 + (cur.1 - prev.1) * t));
            }
        }
        std::mem::swap(&mut poly, &mut next);
        if poly.len() < 3 {
            return 0.0;
        }
    }
    convex_polygon_area(&poly).max(0.0)
}

/// Rotated IoU of the boxes' footprints in the LiDAR x-y plane.
pub fn bev_iou(a: &Box3d, b: &Box3d) -> f64 {
    let inter = bev_intersection_area(&a.bev_corners(), &b.bev_corners());
    let union = a.l * a.w + b.l * b.w - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// 3D IoU: footprint intersection times the overlap of the [z, z + h] intervals.
pub fn iou_3d(a: &Box3d, b: &Box3d) -> f64 {
    let dz = (a.z + a.h).min(b.z + b.h) - a.z.max(b.z);
    if dz <= 0.0 {
        return 0.0;
    }
    let inter = bev_intersection_area(&a.bev_corners(), &b.bev_corners()) * dz;
    let union = a.volume() + b.volume() - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}
