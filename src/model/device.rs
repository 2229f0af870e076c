//! Where the model's tensors live. `cpu` runs our own kernels (`model::kernels`) where they
//! apply; `cuda` (a build with `--features cuda`) runs every op on candle's CUDA kernels: the
//! fast CPU extractor and caption paths step aside for weights that are not on the CPU
//! (`Extractor::set_conv_backend`, `CaptionModel::set_backend`), so one model serves both.

use anyhow::{bail, Context};
use candle_core::Device;

/// The names `--device` takes.
pub const CHOICES: &str = "cpu, cuda or cuda:N";

/// Open the device a `--device` value names: `cpu`, `cuda` (GPU 0) or `cuda:N`.
pub fn open(name: &str) -> anyhow::Result<Device> {
    let name = name.trim();
    let ordinal = match name {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        _ => match name.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => bail!("--device {name:?}: expected {CHOICES}"),
        },
    };
    if !cfg!(feature = "cuda") {
        bail!("--device {name}: this build has no CUDA support (build with `cargo build --release --features cuda`)");
    }
    Device::new_cuda(ordinal).with_context(|| format!("--device {name}: no usable CUDA GPU {ordinal}"))
}

/// The device as `--device` names it (`cpu`, `cuda:0`), for reports and `GET /v1/model`.
pub fn name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_opens_and_bad_names_are_refused_with_the_choices() {
        assert!(open("cpu").unwrap().is_cpu());
        assert_eq!(name(&open(" cpu ").unwrap()), "cpu");
        for bad in ["gpu", "cuda:", "cuda:x", "CPU0", ""] {
            let e = open(bad).unwrap_err().to_string();
            assert!(e.contains(CHOICES), "{bad:?}: {e}");
        }
    }

    /// Without the feature, a CUDA request says how to get one instead of failing deep in candle.
    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_build_it() {
        for n in ["cuda", "cuda:1"] {
            let e = open(n).unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{n}: {e}");
        }
    }
}
