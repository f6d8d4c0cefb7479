//! Loading a checkpoint into a ready-to-run critic: resolve the files, read the config, map the weights,
//! build the model and its preprocessor.

use std::str::FromStr;

use candle_core::{DType, Device};

use crate::error::{Error, Result};
use crate::model::{CheckpointConfig, CheckpointFiles, Critic, TensorPrefixes};
use crate::preprocess::Preprocessor;

/// A critic with everything needed to serve it.
#[derive(Clone)]
pub struct LoadedCritic {
    pub critic: Critic,
    pub preprocessor: Preprocessor,
    pub config: CheckpointConfig,
    pub files: CheckpointFiles,
}

/// Weight precision: f32 and f16 everywhere, bf16 on CUDA (candle has no CPU bf16 matmul).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
    F16,
}

impl From<Precision> for DType {
    fn from(p: Precision) -> Self {
        match p {
            Precision::F32 => DType::F32,
            Precision::Bf16 => DType::BF16,
            Precision::F16 => DType::F16,
        }
    }
}

/// Where the model runs: `cpu` or `cuda[:N]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    #[default]
    Cpu,
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| format!("device {s:?}: expected cpu, cuda or cuda:N")),
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl<'de> serde::Deserialize<'de> for DeviceSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

impl serde::Serialize for DeviceSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl DeviceSpec {
    pub fn open(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(n) => Device::new_cuda(n)
                .map_err(|e| Error::Model(e.context("opening the CUDA device (build with --features cuda)"))),
        }
    }
}

impl LoadedCritic {
    /// Loads `spec` (a directory or a hub id) onto `device` in `precision`.
    pub fn load(spec: &str, device: &Device, precision: Precision) -> Result<Self> {
        let files = CheckpointFiles::resolve(spec)?;
        Self::from_files(files, device, precision)
    }

    pub fn from_files(files: CheckpointFiles, device: &Device, precision: Precision) -> Result<Self> {
        if device.is_cpu() && precision == Precision::Bf16 {
            return Err(Error::checkpoint(
                &files.config,
                "bf16 is not supported on the CPU (candle has no CPU bf16 matmul); use f32 or f16 there, or bf16 with --device cuda",
            ));
        }
        let config = files.read_config()?;
        let preprocessor = Preprocessor::load(&files, &config)?;
        let vb = files.var_builder(precision.into(), device)?;
        let prefixes = TensorPrefixes::detect(|name| vb.contains_tensor(name))
            .map_err(|m| Error::checkpoint(&files.weights[0], m))?;
        let critic = Critic::load(vb, &prefixes, &config, preprocessor.prompt().special_tokens())
            .map_err(|e| Error::checkpoint(&files.weights[0], format!("weights do not match config.json: {e}")))?;
        Ok(Self { critic, preprocessor, config, files })
    }
}
