//! Which wgpu adapter the process takes.
//!
//! A software rasteriser (Mesa's lavapipe / llvmpipe, SwiftShader, WARP) reports itself as
//! `DeviceType::Cpu`. It computes correctly, but every compute shader is JIT-compiled on the CPU
//! and cubecl tunes each new kernel shape by timing candidates, so a first run spends many
//! minutes compiling before its first frame: slower than the CPU engine by orders of magnitude.
//! `--device auto` therefore takes hardware only; `--device gpu` takes whatever there is (the
//! tests run the GPU path on lavapipe that way).

/// Which adapters may be opened.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum AdapterPolicy {
    /// Hardware GPUs only (discrete, integrated, virtual, unknown): what `--device auto` opens.
    HardwareOnly,
    /// Any adapter, software ones last: what `--device gpu` opens.
    Any,
}

/// What the choice looks at in an adapter.
#[derive(Clone, PartialEq, Eq, Debug)]
pub struct AdapterSummary {
    pub name: String,
    pub device_type: wgpu::DeviceType,
}

impl AdapterSummary {
    pub fn of(info: &wgpu::AdapterInfo) -> AdapterSummary {
        AdapterSummary { name: format!("{} ({:?}, {})", info.name, info.backend, info.driver_info), device_type: info.device_type }
    }
}

/// The outcome of [`choose_adapter`].
#[derive(Clone, PartialEq, Eq, Debug)]
pub enum AdapterChoice {
    /// Open the adapter at this index.
    Use(usize),
    /// The policy wants hardware and these software adapters are all there is.
    OnlySoftware(Vec<String>),
    /// No adapter at all (no driver).
    NoAdapter,
}

/// Preference among device types: a discrete GPU first, a software one last.
fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// The adapter `policy` opens among `adapters` (in the driver's enumeration order, which breaks
/// ties between adapters of one type).
pub fn choose_adapter(policy: AdapterPolicy, adapters: &[AdapterSummary]) -> AdapterChoice {
    let admitted = |a: &AdapterSummary| policy == AdapterPolicy::Any || a.device_type != wgpu::DeviceType::Cpu;
    let best = adapters.iter().enumerate().filter(|(_, a)| admitted(a)).min_by_key(|(i, a)| (rank(a.device_type), *i));
    match best {
        Some((i, _)) => AdapterChoice::Use(i),
        None if adapters.is_empty() => AdapterChoice::NoAdapter,
        None => AdapterChoice::OnlySoftware(adapters.iter().map(|a| a.name.clone()).collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::DeviceType::*;

    fn adapters(types: &[wgpu::DeviceType]) -> Vec<AdapterSummary> {
        types.iter().enumerate().map(|(i, &t)| AdapterSummary { name: format!("adapter {i} ({t:?})"), device_type: t }).collect()
    }

    #[test]
    fn auto_skips_a_software_adapter() {
        let only_lavapipe = adapters(&[Cpu]);
        assert_eq!(
            choose_adapter(AdapterPolicy::HardwareOnly, &only_lavapipe),
            AdapterChoice::OnlySoftware(vec!["adapter 0 (Cpu)".into()])
        );
        // --device gpu takes it
        assert_eq!(choose_adapter(AdapterPolicy::Any, &only_lavapipe), AdapterChoice::Use(0));
    }

    #[test]
    fn a_hardware_gpu_wins_over_a_software_one_whatever_the_order() {
        for policy in [AdapterPolicy::HardwareOnly, AdapterPolicy::Any] {
            assert_eq!(choose_adapter(policy, &adapters(&[Cpu, DiscreteGpu])), AdapterChoice::Use(1));
            assert_eq!(choose_adapter(policy, &adapters(&[DiscreteGpu, Cpu])), AdapterChoice::Use(0));
            assert_eq!(choose_adapter(policy, &adapters(&[Cpu, IntegratedGpu, DiscreteGpu])), AdapterChoice::Use(2));
            assert_eq!(choose_adapter(policy, &adapters(&[Cpu, VirtualGpu])), AdapterChoice::Use(1));
            // two of a kind: the driver's first
            assert_eq!(choose_adapter(policy, &adapters(&[IntegratedGpu, DiscreteGpu, DiscreteGpu])), AdapterChoice::Use(1));
        }
    }

    #[test]
    fn no_adapter_is_not_a_software_one() {
        for policy in [AdapterPolicy::HardwareOnly, AdapterPolicy::Any] {
            assert_eq!(choose_adapter(policy, &[]), AdapterChoice::NoAdapter);
        }
    }
}
