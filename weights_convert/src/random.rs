//! Seeded random weights in a contract's keys and shapes, as the safetensors bytes a converted
//! checkpoint would give: to time a full-size network (`hlcf bench --random-weights`) on a
//! machine that has no checkpoint files. The detections such weights give are meaningless.
//!
//! The values keep every activation of order one, so that timing runs the same arithmetic a
//! trained network would (no overflow, no NaN, no degenerate boxes that the post-processing
//! would drop early): convolution and linear weights are uniform with He's variance (2 / fan-in,
//! fan-in being the product of every dimension after the first), biases zero, BatchNorm the
//! identity (running mean 0, variance 1, gamma 1, beta 0). In a residual block the branch adds
//! its input's variance again at every block, which over ResNet-101's 33 bottlenecks would grow
//! the maps by 2^16; the BatchNorm that closes each bottleneck branch (mmdet's `bn3`) has gamma
//! 0.25 instead, so the variance grows by about 6% a block.

use crate::convert::dropped;
use crate::Contract;
use rand::{Rng, SeedableRng};
use std::collections::HashSet;

/// Gamma of the BatchNorm that closes a residual branch (see the module doc).
const RESIDUAL_GAMMA: f32 = 0.25;

/// The tensors of `contract` with seeded values (module doc), as safetensors bytes under the
/// contract's key names; the training-only keys that conversion drops are left out as it does.
pub fn random_weights(contract: &Contract, seed: u64) -> Vec<u8> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let keys: HashSet<&str> = contract.entries.iter().map(|e| e.key.as_str()).collect();
    let is_norm = |key: &str, suffix: &str| {
        key.strip_suffix(suffix).is_some_and(|p| keys.contains(format!("{p}.running_mean").as_str()))
    };
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for e in contract.entries.iter().filter(|e| !dropped(&e.key)) {
        let n: usize = e.shape.iter().product();
        let fill = |v: f32| vec![v; n];
        let values = if e.key.ends_with(".running_var") {
            fill(1.0)
        } else if e.key.ends_with(".running_mean") || is_norm(&e.key, ".bias") {
            fill(0.0)
        } else if is_norm(&e.key, ".weight") {
            fill(if e.key.ends_with(".bn3.weight") { RESIDUAL_GAMMA } else { 1.0 })
        } else if e.shape.len() >= 2 {
            let fan_in: usize = e.shape[1..].iter().product::<usize>().max(1);
            // uniform on [-a, a] has variance a^2 / 3
            let a = (6.0 / fan_in as f64).sqrt() as f32;
            (0..n).map(|_| rng.random_range(-a..=a)).collect()
        } else {
            fill(0.0)
        };
        tensors.push((e.key.clone(), e.shape.clone(), values));
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(k, shape, v)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytemuck::cast_slice(v))
                .expect("a contract's shape holds exactly its values");
            (k.clone(), view)
        })
        .collect();
    // one entry: a map of several would serialise in a random order
    let meta = std::collections::HashMap::from([("source".to_string(), format!("random weights of {}, seed {seed}", contract.name))]);
    safetensors::serialize(views, Some(meta)).expect("safetensors of in-memory f32 tensors")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Model;

    #[test]
    fn random_weights_follow_the_contract_and_the_seed() {
        let contract = Model::PointPillarsKitti3Class.contract();
        let a = random_weights(&contract, 7);
        assert_eq!(a, random_weights(&contract, 7), "the same seed, the same bytes");
        assert_ne!(a, random_weights(&contract, 8));
        let st = safetensors::SafeTensors::deserialize(&a).unwrap();
        let kept: Vec<_> = contract.entries.iter().filter(|e| !dropped(&e.key)).collect();
        assert_eq!(st.len(), kept.len());
        for e in kept {
            let t = st.tensor(&e.key).unwrap();
            assert_eq!(t.shape(), e.shape.as_slice(), "{}", e.key);
        }
        let values = |k: &str| -> Vec<f32> { st.tensor(k).unwrap().data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect() };
        assert!(values("backbone.blocks.0.1.running_var").iter().all(|&v| v == 1.0));
        assert!(values("backbone.blocks.0.1.weight").iter().all(|&v| v == 1.0), "BatchNorm gamma");
        let w = values("backbone.blocks.0.0.weight");
        let var = w.iter().map(|v| (v * v) as f64).sum::<f64>() / w.len() as f64;
        assert!((var * 64.0 * 9.0 / 2.0 - 1.0).abs() < 0.05, "He's variance: {var}");
    }

    #[test]
    fn a_bottleneck_closes_with_a_small_gamma() {
        let st_bytes = random_weights(&Model::FasterRcnnR101FpnKitti3Class.contract(), 1);
        let st = safetensors::SafeTensors::deserialize(&st_bytes).unwrap();
        let first = |k: &str| f32::from_le_bytes(st.tensor(k).unwrap().data()[..4].try_into().unwrap());
        assert_eq!(first("backbone.layer1.0.bn3.weight"), RESIDUAL_GAMMA);
        assert_eq!(first("backbone.layer1.0.bn2.weight"), 1.0);
    }
}
