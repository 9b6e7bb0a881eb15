//! Train-mode dropout whose mask is drawn in parallel on Burn's CPU backend.
//!
//! Why: Burn's `Dropout` draws its Bernoulli mask element by element from the device's single
//! generator, on one thread, then multiplies and scales in two more passes. The localizer's
//! segmentation head drops a `[batch * n, 128]` map every training step, and that draw alone
//! took about 5 ms of a step on one core while the other waited. On flex the mask here is drawn
//! in fixed chunks, each from its own generator seeded from a 64-bit seed made of two draws of
//! the device's generator, so a seeded device gives the same masks on any number of threads
//! (not Burn's masks: those take one draw per element); its values are already
//! `0` or `1 / (1 - p)` (the same products as Burn's `x * mask * (1 / (1 - p))`, whose middle
//! factor is exactly 0 or 1), applied in one multiplication. Other devices keep Burn's layer.

use burn::nn::Dropout;
use burn::tensor::{Distribution, Tensor, TensorData};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

/// Mask values per generator (and per parallel task).
const CHUNK: usize = 64 * 1024;

/// `layer`'s forward: identity unless the layer is in training on an autodiff device with a
/// nonzero probability (Burn's rule); then each value is kept with probability `1 - p` and
/// scaled by `1 / (1 - p)`, or zeroed.
pub fn dropout<const D: usize>(layer: &Dropout, x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if !layer.training.is_enabled() || !device.is_autodiff() || layer.prob == 0.0 {
        return x;
    }
    if !crate::batch_norm_relu::supported(&device) {
        return layer.forward(x);
    }
    let shape = x.shape();
    let mask = mask(stream_seed(&device), shape.num_elements(), layer.prob);
    x * Tensor::from_data(TensorData::new(mask, shape), &device)
}

/// A 64-bit seed from the device's generator (two uniform draws' bits), so that seeding the
/// device fixes the masks as it fixes Burn's.
fn stream_seed(device: &burn::tensor::Device) -> u64 {
    let draws: Vec<f32> = Tensor::<1>::random([2], Distribution::Default, device).into_data().try_into_vec().expect("two f32 draws");
    (u64::from(draws[0].to_bits()) << 32) | u64::from(draws[1].to_bits())
}

/// `len` mask values of dropout probability `p`: `1 / (1 - p)` where kept, `0` where dropped;
/// chunk `i` from its own generator seeded with `seed` and `i`.
fn mask(seed: u64, len: usize, p: f64) -> Vec<f32> {
    let keep = 1.0 - p;
    let scale = (1.0 / keep) as f32;
    let mut mask = vec![0f32; len];
    mask.par_chunks_mut(CHUNK).enumerate().for_each(|(i, chunk)| {
        let mut rng = StdRng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for v in chunk {
            *v = if rng.random_bool(keep) { scale } else { 0.0 };
        }
    });
    mask
}

#[cfg(test)]
mod tests {
    use super::{dropout, mask};
    use burn::nn::DropoutConfig;
    use burn::tensor::{Device, Tensor, TensorData};

    /// On flex in training: every value is either dropped or exactly Burn's kept value
    /// (`x * (1 / (1 - p))`); the dropped fraction is within 5 standard deviations of `p`; the
    /// gradient is the mask (0 where dropped, `1 / (1 - p)` where kept); the same device seed
    /// gives the same mask, another seed another one.
    #[test]
    fn drops_at_its_rate_keeps_burns_values_and_follows_the_device_seed() {
        let dev = Device::flex().autodiff();
        let p = 0.3;
        let layer = DropoutConfig::new(p).init();
        let n = 300_000;
        let values = testdata::uniform(n, 7);
        let run = |seed: u64| {
            dev.seed(seed);
            let x = Tensor::<1>::from_data(TensorData::new(values.clone(), [n]), &dev).require_grad();
            let y = dropout(&layer, x.clone());
            let grads = y.clone().sum().backward();
            let g: Vec<f32> = x.grad(&grads).expect("x's gradient").into_data().try_into_vec().unwrap();
            let y: Vec<f32> = y.into_data().try_into_vec().unwrap();
            (y, g)
        };
        let (y, g) = run(11);
        let scale = (1.0 / (1.0 - p)) as f32;
        let mut dropped = 0usize;
        for i in 0..n {
            if g[i] == 0.0 {
                dropped += 1;
                assert_eq!(y[i], 0.0, "value {i} dropped but {}", y[i]);
            } else {
                assert_eq!(g[i], scale, "gradient {i}");
                assert_eq!(y[i], values[i] * scale, "value {i} kept as {} for {}", y[i], values[i]);
            }
        }
        let rate = dropped as f64 / n as f64;
        let sd = (p * (1.0 - p) / n as f64).sqrt();
        println!("dropped {dropped} of {n}: {rate:.4} against p = {p} (sd {sd:.5})");
        assert!((rate - p).abs() < 5.0 * sd, "dropped fraction {rate} for p = {p}");
        assert_eq!(run(11), (y.clone(), g.clone()), "the same seed gave another mask");
        assert_ne!(run(12).1, g, "another seed gave the same mask");
    }

    /// The mask does not depend on the thread count (chunks have their own generators).
    #[test]
    fn the_mask_is_the_same_on_one_thread() {
        let many = mask(5, 200_000, 0.5);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| mask(5, 200_000, 0.5));
        assert_eq!(many, one);
    }

    /// Identity in eval mode, on a device without autodiff, and at probability 0.
    #[test]
    fn identity_outside_training() {
        let values = testdata::uniform(1000, 3);
        let check = |layer: &burn::nn::Dropout, dev: &Device| {
            let x = Tensor::<1>::from_data(TensorData::new(values.clone(), [1000]), dev);
            let y: Vec<f32> = dropout(layer, x).into_data().try_into_vec().unwrap();
            assert_eq!(y, values);
        };
        let train = DropoutConfig::new(0.3).init();
        check(&train, &Device::flex());
        check(&DropoutConfig::new(0.0).init(), &Device::flex().autodiff());
        let mut eval = DropoutConfig::new(0.3).init();
        eval.training = eval.training.with_value(false);
        check(&eval, &Device::flex().autodiff());
    }
}
