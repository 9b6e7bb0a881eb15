//! The release's learning-rate schedule (mmengine's `LinearLR` then `ReduceOnPlateauLR`):
//! a linear warm-up over the first `warmup_iters` iterations from `warmup_start` times the base
//! rate, and a halving whenever the validation IoU_3D has not improved for more than `patience`
//! validations (relative threshold 1e-4, never below `min_lr`).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScheduleConfig {
    pub base_lr: f64,
    pub warmup_iters: u64,
    pub warmup_start: f64,
    pub factor: f64,
    pub patience: u32,
    /// Relative improvement a new best needs (mmengine's `threshold`, rule "greater").
    pub threshold: f64,
    pub min_lr: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig { base_lr: 5e-4, warmup_iters: 1000, warmup_start: 0.001, factor: 0.5, patience: 5, threshold: 1e-4, min_lr: 1e-5 }
    }
}

/// The schedule's state (saved in checkpoints as JSON: counts and f32 metrics, which survive the
/// round trip exactly, so a resumed run takes the same rates).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    pub config: ScheduleConfig,
    /// Plateau reductions so far.
    pub reductions: u32,
    pub best: Option<f32>,
    pub bad_validations: u32,
}

impl Schedule {
    pub fn new(config: ScheduleConfig) -> Self {
        Schedule { config, reductions: 0, best: None, bad_validations: 0 }
    }

    /// The rate after the plateau reductions (the warm-up multiplies it).
    pub fn plateau_lr(&self) -> f64 {
        let c = &self.config;
        (c.base_lr * c.factor.powi(self.reductions as i32)).max(c.min_lr.min(c.base_lr))
    }

    /// The rate of iteration `iter` (0-based). mmengine's `LinearLR` over `[0, warmup_iters)`
    /// reaches the full rate at its LAST iteration (`total_iters = end - begin - 1`): the
    /// factor of iteration k is `start + (1 - start) * k / (warmup_iters - 1)`.
    pub fn lr(&self, iter: u64) -> f64 {
        let c = &self.config;
        if c.warmup_iters <= 1 || iter + 1 >= c.warmup_iters {
            return self.plateau_lr();
        }
        let t = iter as f64 / (c.warmup_iters - 1) as f64;
        self.plateau_lr() * (c.warmup_start + (1.0 - c.warmup_start) * t)
    }

    /// A validation result; returns true when it halved the rate.
    pub fn validated(&mut self, metric: f32) -> bool {
        let c = &self.config;
        let improved = match self.best {
            None => true,
            Some(b) => metric as f64 > b as f64 * (1.0 + c.threshold),
        };
        if improved {
            self.best = Some(metric);
            self.bad_validations = 0;
            return false;
        }
        self.bad_validations += 1;
        if self.bad_validations > c.patience {
            self.bad_validations = 0;
            let before = self.plateau_lr();
            self.reductions += 1;
            if self.plateau_lr() < before {
                return true;
            }
            // at the floor already: do not count further reductions
            self.reductions -= 1;
            return false;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_up_is_linear_from_the_start_factor() {
        let s = Schedule::new(ScheduleConfig::default());
        // mmengine's rates (LinearLR start_factor 0.001, end 1000): 5e-7 * (k + 1)
        for (k, lr) in [(0, 5e-7), (1, 1e-6), (2, 1.5e-6), (3, 2.0000000000000003e-6), (4, 2.5000000000000006e-6)] {
            assert!((s.lr(k) - lr).abs() <= 1e-15 * lr, "iteration {k}: {} vs mmengine's {lr}", s.lr(k));
        }
        assert!((s.lr(998) - 4.995e-4).abs() < 1e-15);
        assert_eq!(s.lr(999), 5e-4);
        assert_eq!(s.lr(1000), 5e-4);
        assert_eq!(s.lr(50_000), 5e-4);
    }

    #[test]
    fn the_rate_halves_after_more_than_patience_bad_validations() {
        let mut s = Schedule::new(ScheduleConfig::default());
        assert!(!s.validated(0.5));
        for _ in 0..5 {
            assert!(!s.validated(0.5));
        }
        assert!(s.validated(0.49), "the sixth validation without improvement halves");
        assert_eq!(s.lr(2000), 2.5e-4);
        // an improvement resets the count
        assert!(!s.validated(0.6));
        assert_eq!(s.bad_validations, 0);
        // never below min_lr
        let mut s = Schedule::new(ScheduleConfig { base_lr: 1.5e-5, ..ScheduleConfig::default() });
        s.validated(0.1);
        for _ in 0..6 {
            s.validated(0.1);
        }
        assert_eq!(s.plateau_lr(), 1e-5);
    }
}
