//! Weight loading from safetensors with the release's names (as `weights_convert --model
//! frustum-pointnet-release` writes them). The one rename: mmcv's `Sequential` entries
//! `layer<k>` are `Vec` indices here. Every gap is an error naming the release's keys
//! ([`crate::weights::check_named`]).

use super::network::FrustumPointNetNet;
use crate::weights::{Naming, Source};
use crate::Error;
use burn::store::ApplyResult;
use std::path::Path;

/// The release's keys: `layer<k>` entries are indices, BN's weight/bias are gamma/beta.
pub const RELEASE: Naming = Naming { remap: Some((r"\.layer(\d+)\.", ".$1.")), checkpoint_name: release_name };

/// A Burn path back to the release's key: `mlps.0.1.conv` -> `mlps.0.layer1.conv` in the SA
/// modules, `mlps.1.conv` -> `mlps.layer1.conv` in the FP modules, BN's gamma/beta -> weight/bias.
pub fn release_name(path: &str) -> String {
    let path = crate::weights::torch_name(path);
    let parts: Vec<&str> = path.split('.').collect();
    let mut out: Vec<String> = Vec::with_capacity(parts.len());
    let mut i = 0;
    while i < parts.len() {
        out.push(parts[i].to_string());
        if parts[i] == "mlps" {
            let in_sa = i >= 2 && parts[i - 2] == "SA_modules";
            // SA: mlps.<scale>.<layer>; FP: mlps.<layer>
            let layer_at = if in_sa { i + 2 } else { i + 1 };
            if in_sa && i + 1 < parts.len() {
                out.push(parts[i + 1].to_string());
            }
            if layer_at < parts.len() && parts[layer_at].chars().all(|c| c.is_ascii_digit()) {
                out.push(format!("layer{}", parts[layer_at]));
                i = layer_at + 1;
                continue;
            }
            i = if in_sa { i + 2 } else { i + 1 };
            continue;
        }
        i += 1;
    }
    out.join(".")
}

/// Load `path` into `net`, checking that every key is accounted for.
pub fn load_safetensors(net: &mut FrustumPointNetNet, path: &Path) -> Result<ApplyResult, Error> {
    crate::weights::load(net, Source::File(path), RELEASE)
}

/// Load safetensors bytes into `net` (same checks as [`load_safetensors`]).
pub fn load_safetensors_bytes(net: &mut FrustumPointNetNet, bytes: Vec<u8>, what: &str) -> Result<ApplyResult, Error> {
    crate::weights::load(net, Source::Bytes(bytes, what), RELEASE)
}

#[cfg(test)]
mod tests {
    use super::release_name;

    #[test]
    fn burn_paths_map_back_to_release_keys() {
        assert_eq!(
            release_name("seg_backbone.SA_modules.0.mlps.2.1.conv.weight"),
            "seg_backbone.SA_modules.0.mlps.2.layer1.conv.weight"
        );
        assert_eq!(release_name("seg_decode_head.FP_modules.1.mlps.0.bn.gamma"), "seg_decode_head.FP_modules.1.mlps.layer0.bn.weight");
        assert_eq!(release_name("tnet.bn4.beta"), "tnet.bn4.bias");
        assert_eq!(release_name("fc_layers.0.weight"), "fc_layers.0.weight");
    }
}
