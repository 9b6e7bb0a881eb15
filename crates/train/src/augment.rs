//! The release's training augmentation, per frustum, seeded (the same seed gives the same sample):
//! - object noise (mmdet3d's `ObjectNoise`): the object's points and its box turned about the box's
//!   vertical axis by U(-pi/20, pi/20) and moved by N(0, [0.1, 0.1, 0.01]) metres (one object per
//!   frustum, so its first try never collides);
//! - a BEV horizontal flip with probability 0.5 (y -> -y, yaw -> -yaw);
//! - a scale of U(0.95, 1.05) on the points and the box;
//! - the points shuffled.
//!
//! The intensity and the mask channel L are left as they are (the release does the same).

use crate::dataset::Sample;
use geometry::Box3d;
use rand::seq::SliceRandom;
use rand::Rng;
use rand_distr::{Distribution, Normal};

#[derive(Debug, Clone, PartialEq)]
pub struct AugmentConfig {
    pub rotation: f64,
    pub translation_std: [f64; 3],
    pub flip_probability: f64,
    pub scale: (f64, f64),
    pub shuffle: bool,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            rotation: std::f64::consts::PI / 20.0,
            translation_std: [0.1, 0.1, 0.01],
            flip_probability: 0.5,
            scale: (0.95, 1.05),
            shuffle: true,
        }
    }
}

/// An augmented copy of `s`'s points, labels and box.
pub fn augment(s: &Sample, cfg: &AugmentConfig, rng: &mut impl Rng) -> (Vec<[f32; 5]>, Vec<u8>, Box3d) {
    let mut points = s.points.clone();
    let mut seg = s.seg.clone();
    let mut b = s.target;

    // object noise: the points inside the box move with it
    let rot = rng.random_range(-cfg.rotation..=cfg.rotation);
    let t: [f64; 3] = std::array::from_fn(|k| match cfg.translation_std[k] {
        0.0 => 0.0,
        std => Normal::new(0.0, std).expect("a positive deviation").sample(rng),
    });
    let (sin, cos) = rot.sin_cos();
    for (p, &inside) in points.iter_mut().zip(&seg) {
        if inside == 0 {
            continue;
        }
        let (dx, dy) = (p[0] as f64 - b.x, p[1] as f64 - b.y);
        p[0] = (b.x + cos * dx - sin * dy + t[0]) as f32;
        p[1] = (b.y + sin * dx + cos * dy + t[1]) as f32;
        p[2] = (p[2] as f64 + t[2]) as f32;
    }
    b.x += t[0];
    b.y += t[1];
    b.z += t[2];
    b.yaw += rot;

    if rng.random_bool(cfg.flip_probability) {
        for p in points.iter_mut() {
            p[1] = -p[1];
        }
        b.y = -b.y;
        b.yaw = -b.yaw;
    }

    let s_ = rng.random_range(cfg.scale.0..=cfg.scale.1);
    for p in points.iter_mut() {
        for v in &mut p[..3] {
            *v = (*v as f64 * s_) as f32;
        }
    }
    b = Box3d { x: b.x * s_, y: b.y * s_, z: b.z * s_, l: b.l * s_, w: b.w * s_, h: b.h * s_, yaw: b.yaw };

    if cfg.shuffle {
        let mut order: Vec<usize> = (0..points.len()).collect();
        order.shuffle(rng);
        points = order.iter().map(|&i| points[i]).collect();
        seg = order.iter().map(|&i| seg[i]).collect();
    }
    (points, seg, b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use geometry::Class;
    use rand::SeedableRng;

    fn sample() -> Sample {
        let target = Box3d { x: 10.0, y: 0.5, z: -1.6, l: 3.9, w: 1.6, h: 1.5, yaw: 0.3 };
        let mut points = Vec::new();
        let mut seg = Vec::new();
        for i in 0..200 {
            let f = i as f32 / 200.0;
            let p = [8.0 + 4.0 * f, -2.0 + 5.0 * (1.0 - f) * f * 4.0, -1.0 + f, 0.3, 0.9];
            seg.push(target.contains(nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)) as u8);
            points.push(p);
        }
        let b = geometry::Box2d { x1: 0.0, y1: 0.0, x2: 10.0, y2: 10.0 };
        Sample { frame: "x".into(), object: 0, class: Class::Car, points, seg, target, yaw: 0.0, left: b, right: b }
    }

    #[test]
    fn labels_follow_the_augmented_box_and_the_seed_decides() {
        let s = sample();
        assert!(s.seg.iter().any(|&v| v == 1) && s.seg.iter().any(|&v| v == 0));
        let cfg = AugmentConfig::default();
        for seed in 0..20 {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let (p, seg, b) = augment(&s, &cfg, &mut rng);
            assert_eq!(p.len(), s.points.len());
            assert_eq!(seg.iter().map(|&v| v as usize).sum::<usize>(), s.seg.iter().map(|&v| v as usize).sum::<usize>());
            // the object's points are still in the (moved, turned, scaled, maybe mirrored) box
            let big = Box3d { l: b.l + 1e-3, w: b.w + 1e-3, h: b.h + 1e-3, z: b.z - 5e-4, ..b };
            for (q, &inside) in p.iter().zip(&seg) {
                let q = nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                if inside == 1 {
                    assert!(big.contains(q), "seed {seed}: an object point left its box");
                }
            }
            assert!((b.l / s.target.l - b.h / s.target.h).abs() < 1e-12, "one scale for all dims");
            let mut again = rand::rngs::StdRng::seed_from_u64(seed);
            assert_eq!(augment(&s, &cfg, &mut again), (p, seg, b));
        }
    }
}
