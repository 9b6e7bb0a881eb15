//! Box and detection types.

use nalgebra::Vector3;

/// The three detected classes, in mmdet3d's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Class {
    Pedestrian = 0,
    Cyclist = 1,
    Car = 2,
}

impl Class {
    pub const ALL: [Class; 3] = [Class::Pedestrian, Class::Cyclist, Class::Car];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn from_index(i: usize) -> Option<Class> {
        Self::ALL.get(i).copied()
    }

    /// The class as the localizer's one-hot vector (index order: Pedestrian, Cyclist, Car).
    pub fn one_hot(self) -> [f32; 3] {
        let mut v = [0.0; 3];
        v[self.index()] = 1.0;
        v
    }

    /// KITTI's type string.
    pub fn name(self) -> &'static str {
        match self {
            Class::Pedestrian => "Pedestrian",
            Class::Cyclist => "Cyclist",
            Class::Car => "Car",
        }
    }

    /// Parse a KITTI type string; other KITTI classes (Van, Misc, DontCare, ...) give `None`.
    pub fn from_name(s: &str) -> Option<Class> {
        match s {
            "Pedestrian" => Some(Class::Pedestrian),
            "Cyclist" => Some(Class::Cyclist),
            "Car" => Some(Class::Car),
            _ => None,
        }
    }
}

impl std::fmt::Display for Class {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Axis-aligned image box in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box2d {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

impl Box2d {
    pub fn new(x1: f64, y1: f64, x2: f64, y2: f64) -> Self {
        Box2d { x1, y1, x2, y2 }
    }
    pub fn width(&self) -> f64 {
        self.x2 - self.x1
    }
    pub fn height(&self) -> f64 {
        self.y2 - self.y1
    }
    pub fn area(&self) -> f64 {
        self.width().max(0.0) * self.height().max(0.0)
    }
    pub fn centre(&self) -> (f64, f64) {
        ((self.x1 + self.x2) * 0.5, (self.y1 + self.y2) * 0.5)
    }
    /// A box is non-empty (and so "in view" after clamping) when x1 < x2 and y1 < y2.
    pub fn is_nonempty(&self) -> bool {
        self.x1 < self.x2 && self.y1 < self.y2
    }
    /// Clamp to [0, w] x [0, h].
    pub fn clamp(&self, w: f64, h: f64) -> Box2d {
        Box2d {
            x1: self.x1.clamp(0.0, w),
            y1: self.y1.clamp(0.0, h),
            x2: self.x2.clamp(0.0, w),
            y2: self.y2.clamp(0.0, h),
        }
    }
    /// Grow by `frac` of the width and height in total (frac/2 on each side), centre fixed.
    pub fn enlarge(&self, frac: f64) -> Box2d {
        let dx = self.width() * frac * 0.5;
        let dy = self.height() * frac * 0.5;
        Box2d { x1: self.x1 - dx, y1: self.y1 - dy, x2: self.x2 + dx, y2: self.y2 + dy }
    }
    /// The four corners in a fixed order: (x1,y1), (x2,y1), (x2,y2), (x1,y2).
    pub fn corners(&self) -> [(f64, f64); 4] {
        [(self.x1, self.y1), (self.x2, self.y1), (self.x2, self.y2), (self.x1, self.y2)]
    }
    pub fn is_finite(&self) -> bool {
        self.x1.is_finite() && self.y1.is_finite() && self.x2.is_finite() && self.y2.is_finite()
    }
}

/// 3D box in the LiDAR frame: (x, y, z) is the centre of the bottom face.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3d {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub l: f64,
    pub w: f64,
    pub h: f64,
    pub yaw: f64,
}

impl Box3d {
    pub fn bottom_centre(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z)
    }
    pub fn gravity_centre(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z + self.h * 0.5)
    }
    /// From the networks' f32 layout `(x, y, z, l, w, h, yaw)` (mmdet3d's LiDAR box tensor).
    pub fn from_f32(b: [f32; 7]) -> Box3d {
        let [x, y, z, l, w, h, yaw] = b.map(|v| v as f64);
        Box3d { x, y, z, l, w, h, yaw }
    }
    /// To the networks' f32 layout `(x, y, z, l, w, h, yaw)`.
    pub fn to_f32(&self) -> [f32; 7] {
        [self.x, self.y, self.z, self.l, self.w, self.h, self.yaw].map(|v| v as f32)
    }
    pub fn volume(&self) -> f64 {
        self.l * self.w * self.h
    }
    /// The four BEV corners (x, y), counter-clockwise, starting at front-left.
    pub fn bev_corners(&self) -> [(f64, f64); 4] {
        crate::iou::rotated_rect(self.x, self.y, self.l, self.w, self.yaw)
    }
    /// The eight corners: the bottom face (z) then the top face (z + h), each counter-clockwise.
    pub fn corners(&self) -> [Vector3<f64>; 8] {
        let bev = self.bev_corners();
        let mut out = [Vector3::zeros(); 8];
        for (i, (x, y)) in bev.iter().enumerate() {
            out[i] = Vector3::new(*x, *y, self.z);
            out[i + 4] = Vector3::new(*x, *y, self.z + self.h);
        }
        out
    }
    /// The 12 edges as pairs of indices into [`Box3d::corners`].
    pub const EDGES: [(usize, usize); 12] = [
        (0, 1), (1, 2), (2, 3), (3, 0),
        (4, 5), (5, 6), (6, 7), (7, 4),
        (0, 4), (1, 5), (2, 6), (3, 7),
    ];
    /// Is the point inside the box (bounds inclusive)?
    pub fn contains(&self, p: Vector3<f64>) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let dx = p.x - self.x;
        let dy = p.y - self.y;
        let lx = dx * c + dy * s;
        let ly = -dx * s + dy * c;
        lx.abs() <= self.l * 0.5 && ly.abs() <= self.w * 0.5 && p.z >= self.z && p.z <= self.z + self.h
    }
    pub fn is_finite(&self) -> bool {
        [self.x, self.y, self.z, self.l, self.w, self.h, self.yaw].iter().all(|v| v.is_finite())
    }
}

/// A 3D detection in the LiDAR frame. Scores of fused boxes may exceed 1: they only rank.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Det3d {
    pub bbox: Box3d,
    pub class: Class,
    pub score: f64,
}

/// A 2D detection in one image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Det2d {
    pub bbox: Box2d,
    pub class: Class,
    pub score: f64,
}
