//! Where a network runs, as a plain type: the CPU, or a CUDA GPU when the crate is built
//! with its `cuda` feature.

use std::fmt;
use std::str::FromStr;

use crate::NetError;

/// A compute device: `cpu`, `cuda` (GPU 0) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ComputeDevice {
    /// The host CPU (the default; every network and op).
    #[default]
    Cpu,
    /// The CUDA GPU of this ordinal (the FFB6D network; needs the `cuda` feature).
    Cuda(usize),
}

impl ComputeDevice {
    /// True when this build can run CUDA devices (the crate's `cuda` feature).
    pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

    /// The candle device: an error when this build has no CUDA, or the driver or the GPU
    /// is not there.
    pub(crate) fn candle(self) -> Result<candle_core::Device, NetError> {
        match self {
            Self::Cpu => Ok(candle_core::Device::Cpu),
            Self::Cuda(n) => {
                if !Self::CUDA_BUILT {
                    return Err(NetError::Device(format!(
                        "{self}: this build has no CUDA support; rebuild with `--features cuda` \
                         (scripts/cuda-toolchain.sh sets up the toolchain)"
                    )));
                }
                candle_core::Device::new_cuda(n).map_err(|e| {
                    // candle may append a backtrace to the driver's message: keep the message
                    let e = e.to_string();
                    let first = e.lines().next().unwrap_or("").trim_end();
                    NetError::Device(format!("{self}: no usable CUDA device: {first}"))
                })
            }
        }
    }

    /// The device a candle device is (CUDA ordinals from its location).
    pub(crate) fn of(d: &candle_core::Device) -> Self {
        match d.location() {
            candle_core::DeviceLocation::Cuda { gpu_id } => Self::Cuda(gpu_id),
            _ => Self::Cpu,
        }
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl FromStr for ComputeDevice {
    type Err = NetError;

    fn from_str(s: &str) -> Result<Self, NetError> {
        let bad =
            || NetError::Device(format!("unknown device {s:?}: expected cpu, cuda or cuda:N"));
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            t => match t.strip_prefix("cuda:") {
                Some(n) => n.parse().map(Self::Cuda).map_err(|_| bad()),
                None => Err(bad()),
            },
        }
    }
}

// As its text (`"cpu"`, `"cuda:0"`), in run configs.
impl serde::Serialize for ComputeDevice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for ComputeDevice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_devices() {
        for (s, d) in [
            ("cpu", ComputeDevice::Cpu),
            ("CUDA", ComputeDevice::Cuda(0)),
            ("cuda:3", ComputeDevice::Cuda(3)),
        ] {
            assert_eq!(s.parse::<ComputeDevice>().unwrap(), d);
            assert_eq!(d.to_string().parse::<ComputeDevice>().unwrap(), d);
        }
        for bad in ["", "tpu", "cuda:", "cuda:-1", "cuda:x"] {
            let e = bad.parse::<ComputeDevice>().unwrap_err().to_string();
            assert!(e.contains("unknown device"), "{bad}: {e}");
        }
        assert!(ComputeDevice::Cpu.candle().unwrap().is_cpu());
        let j = serde_json::to_string(&ComputeDevice::Cuda(1)).unwrap();
        assert_eq!(j, "\"cuda:1\"");
        assert_eq!(serde_json::from_str::<ComputeDevice>(&j).unwrap(), ComputeDevice::Cuda(1));
        assert!(serde_json::from_str::<ComputeDevice>("\"npu\"").is_err());
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_build_it() {
        let e = ComputeDevice::Cuda(0).candle().unwrap_err().to_string();
        assert!(e.contains("--features cuda"), "{e}");
    }
}
