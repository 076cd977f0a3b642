//! Where the learner runs: `learner.device` names a burn device, opened once per run.
//!
//! - `cpu` (default): burn's flex backend with autodiff, and the fused ops of
//!   [`crate::fused`] (one-pass gemm, activations, attention, GRU scan) on its tensors.
//! - `vulkan` (a build with `--features gpu`): burn's wgpu backend pinned to Vulkan
//!   (SPIR-V kernels). The networks and losses are the same code: every fused op takes
//!   burn's own ops for a tensor that is not on flex ([`crate::fused::kind_of`]), the path
//!   `fused::reference_ops` runs on the CPU in the tests.
//!
//! Checkpoints hold host-side arrays and load onto whichever device the resuming run names;
//! the ONNX export reads the weights back to the host, so a snapshot does not depend on the
//! device that trained it. CUDA is not offered: cubecl-cuda 0.11 (under burn 0.22's `cuda`)
//! always builds its LLVM PTX compiler, whose LLVM 23 comes from a download at build time
//! (docs/gpu-learner.md).
use crate::config::LearnerDevice;
use burn::tensor::Device;

/// The devices this build can open, in the order the docs list them.
pub const DEVICES: &[LearnerDevice] = if cfg!(feature = "gpu") {
    &[LearnerDevice::Cpu, LearnerDevice::Vulkan]
} else {
    &[LearnerDevice::Cpu]
};

/// The autodiff device `device` stands for; a GPU device in a build without it is an error
/// naming the feature to build with.
pub fn open(device: LearnerDevice) -> Result<Device, String> {
    if !DEVICES.contains(&device) {
        return Err(format!(
            "learner.device = {:?}: this gallop was built without the GPU learner (build it with `cargo build --release --features gpu`)",
            device.as_str()
        ));
    }
    match device {
        #[cfg(feature = "gpu")]
        LearnerDevice::Vulkan => open_vulkan(),
        _ => Ok(cpu()),
    }
}

/// The CPU autodiff device (burn's flex backend).
pub fn cpu() -> Device {
    Device::flex().autodiff()
}

/// The first discrete GPU on Vulkan, or the adapter `CUBECL_WGPU_DEFAULT_DEVICE` names
/// (e.g. `DiscreteGpu(1)`), tried with one small tensor so a machine without one fails here,
/// with its reason, instead of in the first update. Not wgpu's default pick: with no GPU
/// driver that is a software renderer (lavapipe), which crashes on burn's kernels.
#[cfg(feature = "gpu")]
fn open_vulkan() -> Result<Device, String> {
    use burn::tensor::{DeviceKind, Tensor, TensorData};
    let kind = if std::env::var_os("CUBECL_WGPU_DEFAULT_DEVICE").is_some() {
        DeviceKind::DefaultDevice
    } else {
        DeviceKind::DiscreteGpu(0)
    };
    let device = Device::vulkan(kind).autodiff();
    let probe = {
        let d = device.clone();
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
            Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 2.0], [2]), &d)
                .sum()
                .into_scalar::<f32>()
        }))
    };
    match probe {
        Ok(3.0) => Ok(device),
        Ok(x) => Err(format!("learner.device = \"vulkan\": the adapter computed 1 + 2 = {x}")),
        Err(e) => {
            let why = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Err(format!(
                "learner.device = \"vulkan\": no usable Vulkan adapter ({why}); a GPU container needs the NVIDIA runtime with the graphics capability (cluster/README.md)"
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_build_reads_both_names_and_opens_what_it_has() {
        assert!(open(LearnerDevice::Cpu).is_ok());
        assert_eq!("vulkan".parse::<LearnerDevice>(), Ok(LearnerDevice::Vulkan));
        let e = "tpu".parse::<LearnerDevice>().unwrap_err();
        assert!(e.contains("tpu") && e.contains("cpu or vulkan"), "{e}");
        if !cfg!(feature = "gpu") {
            let e = open(LearnerDevice::Vulkan).unwrap_err();
            assert!(e.contains("learner.device") && e.contains("--features gpu"), "{e}");
        }
    }
}
