//! The one checkpoint loader: resolve the files (a directory, a hub id, or the built-in demo), read and check the
//! config, build the preprocessor, then either map the weights into a ready-to-run critic ([`LoadedCritic`], for
//! serving and scoring) or read them as tensors ([`CheckpointSource::tensors`], for the trainer, which makes
//! trainable variables of them).

use std::collections::HashMap;
use std::str::FromStr;

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::model::{CheckpointConfig, CheckpointFiles, Critic, TensorPrefixes, Weights};
use crate::preprocess::Preprocessor;

/// A resolved checkpoint with its config and preprocessor, weights not yet read.
#[derive(Clone)]
pub struct CheckpointSource {
    pub files: CheckpointFiles,
    pub config: CheckpointConfig,
    pub preprocessor: Preprocessor,
}

impl CheckpointSource {
    /// Resolves `spec` (a directory or a hub id), or the built-in demo when `spec` is None.
    pub fn open(spec: Option<&str>) -> Result<Self> {
        let spec = crate::demo::checkpoint_or_demo(spec)?;
        Self::from_files(CheckpointFiles::resolve(&spec)?)
    }

    pub fn from_files(files: CheckpointFiles) -> Result<Self> {
        let config = files.read_config()?;
        let preprocessor = Preprocessor::load(&files, &config)?;
        Ok(Self { files, config, preprocessor })
    }

    /// Every tensor of the weight files, converted to `dtype` on `device`.
    pub fn tensors(&self, dtype: DType, device: &Device) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for file in &self.files.weights {
            let tensors = candle_core::safetensors::load(file, device)
                .map_err(|e| Error::checkpoint(file, format!("cannot read weights: {e}")))?;
            for (name, t) in tensors {
                out.insert(name, t.to_dtype(dtype)?);
            }
        }
        Ok(out)
    }

    /// The tensor-name layout of these weights, from the names `has` reports.
    pub fn prefixes(&self, has: impl Fn(&str) -> bool) -> Result<TensorPrefixes> {
        TensorPrefixes::detect(has).map_err(|m| Error::checkpoint(&self.files.weights[0], m))
    }
}

/// A critic with everything needed to serve it.
#[derive(Clone)]
pub struct LoadedCritic {
    /// The network that scores.
    pub network: Critic,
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
    /// Loads `spec` (a directory or a hub id; None: the built-in demo) onto `device` in `precision`.
    pub fn load(spec: Option<&str>, device: &Device, precision: Precision) -> Result<Self> {
        Self::from_source(CheckpointSource::open(spec)?, device, precision)
    }

    pub fn from_source(source: CheckpointSource, device: &Device, precision: Precision) -> Result<Self> {
        let CheckpointSource { files, config, preprocessor } = source;
        if device.is_cpu() && precision == Precision::Bf16 {
            return Err(Error::checkpoint(
                &files.config,
                "bf16 is not supported on the CPU (candle has no CPU bf16 matmul); use f32 or f16 there, or bf16 with --device cuda",
            ));
        }
        let vb = files.var_builder(precision.into(), device)?;
        let prefixes = TensorPrefixes::detect(|name| vb.contains_tensor(name))
            .map_err(|m| Error::checkpoint(&files.weights[0], m))?;
        let network = Critic::load(vb, &prefixes, &config, preprocessor.prompt().special_tokens(), Weights::Fixed)
            .map_err(|e| Error::checkpoint(&files.weights[0], format!("weights do not match config.json: {e}")))?;
        Ok(Self { network, preprocessor, config, files })
    }
}
