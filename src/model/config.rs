//! Checkpoint configuration: the HF `PaliGemmaConfig` fields (with transformers' defaults, so a hub
//! `config.json` that omits them still parses) plus the `"seeq"` object.

use serde::{Deserialize, Serialize};

/// `config.json` of a SeeQ checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CheckpointConfig {
    #[serde(default = "default_model_type")]
    pub model_type: String,
    #[serde(default = "default_architectures")]
    pub architectures: Vec<String>,
    pub text_config: TextConfig,
    pub vision_config: VisionConfig,
    /// Width of the projector output; equals the text hidden size for PaliGemma.
    #[serde(default)]
    pub projection_dim: Option<usize>,
    /// Token id transformers uses as the image placeholder. Unused here (image features are spliced in by
    /// position) but kept so transformers can load the backbone from the same directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_token_index: Option<u32>,
    pub seeq: SeeqConfig,
}

fn default_model_type() -> String {
    "paligemma".into()
}

fn default_architectures() -> Vec<String> {
    vec!["PaliGemmaForConditionalGeneration".into()]
}

/// Gemma decoder shape. Defaults are transformers' `GemmaConfig` defaults for Gemma-2B.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TextConfig {
    #[serde(default = "TextConfig::default_model_type")]
    pub model_type: String,
    #[serde(default = "TextConfig::default_hidden")]
    pub hidden_size: usize,
    #[serde(default = "TextConfig::default_intermediate")]
    pub intermediate_size: usize,
    #[serde(default = "TextConfig::default_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "TextConfig::default_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "TextConfig::default_kv_heads")]
    pub num_key_value_heads: usize,
    #[serde(default = "TextConfig::default_head_dim")]
    pub head_dim: usize,
    #[serde(default = "TextConfig::default_vocab")]
    pub vocab_size: usize,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    /// transformers 4 writes `rope_theta`; transformers 5 writes `rope_parameters.rope_theta`.
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<RopeParameters>,
    #[serde(default = "default_activation")]
    pub hidden_activation: Option<String>,
    #[serde(default = "TextConfig::default_max_pos")]
    pub max_position_embeddings: usize,
}

impl TextConfig {
    fn default_model_type() -> String {
        "gemma".into()
    }
    fn default_hidden() -> usize {
        2048
    }
    fn default_intermediate() -> usize {
        16384
    }
    fn default_layers() -> usize {
        18
    }
    fn default_heads() -> usize {
        8
    }
    fn default_kv_heads() -> usize {
        1
    }
    fn default_head_dim() -> usize {
        256
    }
    fn default_vocab() -> usize {
        257152
    }
    /// RoPE max wavelength, wherever the config put it (10000 by default).
    pub fn rope_theta(&self) -> f64 {
        self.rope_theta.or(self.rope_parameters.as_ref().and_then(|r| r.rope_theta)).unwrap_or(10000.0)
    }
    fn default_max_pos() -> usize {
        8192
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RopeParameters {
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub rope_type: Option<String>,
}

/// SigLIP vision tower shape. Defaults are SigLIP So400m/14 at 224x224, as in PaliGemma-3B.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct VisionConfig {
    #[serde(default = "VisionConfig::default_model_type")]
    pub model_type: String,
    #[serde(default = "VisionConfig::default_hidden")]
    pub hidden_size: usize,
    #[serde(default = "VisionConfig::default_intermediate")]
    pub intermediate_size: usize,
    #[serde(default = "VisionConfig::default_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "VisionConfig::default_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "VisionConfig::default_channels")]
    pub num_channels: usize,
    #[serde(default = "VisionConfig::default_image_size")]
    pub image_size: usize,
    #[serde(default = "VisionConfig::default_patch")]
    pub patch_size: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_activation")]
    pub hidden_act: Option<String>,
    /// SigLIP's pooling head, which PaliGemma's tower does not have; written (false) because transformers
    /// otherwise builds one and then finds no weights for it.
    #[serde(default)]
    pub vision_use_head: bool,
}

impl VisionConfig {
    fn default_model_type() -> String {
        "siglip_vision_model".into()
    }
    fn default_hidden() -> usize {
        1152
    }
    fn default_intermediate() -> usize {
        4304
    }
    fn default_layers() -> usize {
        27
    }
    fn default_heads() -> usize {
        16
    }
    fn default_channels() -> usize {
        3
    }
    fn default_image_size() -> usize {
        224
    }
    fn default_patch() -> usize {
        14
    }

    /// Tokens one camera contributes: (image_size / patch_size)^2, 256 for 224/14.
    pub fn tokens_per_image(&self) -> usize {
        let side = self.image_size / self.patch_size;
        side * side
    }
}

fn default_eps() -> f64 {
    1e-6
}

fn default_activation() -> Option<String> {
    Some("gelu_pytorch_tanh".into())
}

/// The `"seeq"` object: what the critic adds to PaliGemma.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SeeqConfig {
    pub action_dim: usize,
    pub action_horizon: usize,
    pub camera_names: Vec<String>,
    #[serde(default = "SeeqConfig::default_max_subtask_tokens")]
    pub max_subtask_tokens: usize,
    #[serde(default = "SeeqConfig::default_chunk_seconds")]
    pub chunk_seconds: f64,
    #[serde(default = "SeeqConfig::default_norm_clip")]
    pub norm_clip: f32,
    /// Longest task prompt accepted, in tokens (BOS and the trailing space included).
    #[serde(default = "SeeqConfig::default_max_task_tokens")]
    pub max_task_tokens: usize,
    /// Which network of the source checkpoint these weights are: `target` (what the paper scores with)
    /// or `online`.
    #[serde(default = "SeeqConfig::default_network")]
    pub network: String,
    /// Whether the action tokens and the CLS see the subtask (SeeQ: yes). False for the paper's ablations
    /// that keep the subtask for the next-token loss but hide it from the value (and shift the action and
    /// CLS positions back as if it were absent).
    #[serde(default = "SeeqConfig::default_subtask_conditioning")]
    pub subtask_conditioning: bool,
    /// True for checkpoints whose weights were never trained (the built-in demo and every random preset).
    #[serde(default)]
    pub demo: bool,
    /// What the candidates' values mean (SeeQ: chunk-wise EEF deltas); checkpoints without it are SeeQ's.
    #[serde(default)]
    pub action_space: ActionSpace,
    /// For a trained checkpoint: what it was trained from, and how.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained: Option<TrainedFrom>,
}

/// What one action step's values mean.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ActionSpace {
    /// `eef_chunk_delta`: end-effector poses as chunk-wise deltas relative to the current state.
    pub kind: String,
    /// One name per value of a step; empty = the 14 bimanual EEF names (`left_x` ... `right_gripper`).
    #[serde(default)]
    pub dimension_names: Vec<String>,
}

/// SeeQ's action space.
pub const EEF_CHUNK_DELTA: &str = "eef_chunk_delta";

impl Default for ActionSpace {
    fn default() -> Self {
        Self { kind: EEF_CHUNK_DELTA.into(), dimension_names: Vec::new() }
    }
}

impl ActionSpace {
    /// The dimension names, filled in for `action_dim` values when the config leaves them out.
    pub fn names(&self, action_dim: usize) -> Vec<String> {
        if !self.dimension_names.is_empty() {
            return self.dimension_names.clone();
        }
        if action_dim == 14 {
            let arm = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"];
            return ["left", "right"].iter().flat_map(|side| arm.iter().map(move |d| format!("{side}_{d}"))).collect();
        }
        (0..action_dim).map(|i| format!("a{i}")).collect()
    }
}

/// The lineage of a trained checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainedFrom {
    /// The model version (or checkpoint location) the training started from.
    pub init: String,
    /// Whether that starting point had random weights (the demo or a random preset).
    pub init_random: bool,
    /// The objective, e.g. `seeq-td-bon`.
    pub objective: String,
    /// Optimizer steps.
    pub steps: u64,
}

impl SeeqConfig {
    fn default_max_subtask_tokens() -> usize {
        16
    }
    fn default_chunk_seconds() -> f64 {
        1.0
    }
    fn default_norm_clip() -> f32 {
        1.25
    }
    fn default_max_task_tokens() -> usize {
        128
    }
    fn default_network() -> String {
        "target".into()
    }
    fn default_subtask_conditioning() -> bool {
        true
    }
}

impl CheckpointConfig {
    /// Checks the invariants the model code relies on, so a malformed config fails at load with a message
    /// instead of a shape error deep in a forward pass.
    pub fn validate(&self) -> Result<(), String> {
        self.check_bounds()?;
        let t = &self.text_config;
        let v = &self.vision_config;
        let s = &self.seeq;
        if t.num_key_value_heads == 0 || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads) {
            return Err(format!(
                "text_config.num_attention_heads ({}) must be a multiple of num_key_value_heads ({})",
                t.num_attention_heads, t.num_key_value_heads
            ));
        }
        if !t.head_dim.is_multiple_of(2) {
            return Err(format!("text_config.head_dim ({}) must be even for RoPE", t.head_dim));
        }
        if let Some(kind) = t.rope_parameters.as_ref().and_then(|r| r.rope_type.as_deref()) {
            if kind != "default" {
                return Err(format!(
                    "text_config.rope_parameters.rope_type = {kind:?} is not supported (expected \"default\")"
                ));
            }
        }
        if v.num_attention_heads == 0 || !v.hidden_size.is_multiple_of(v.num_attention_heads) {
            return Err(format!(
                "vision_config.hidden_size ({}) must be a multiple of num_attention_heads ({})",
                v.hidden_size, v.num_attention_heads
            ));
        }
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return Err(format!(
                "vision_config.image_size ({}) must be a multiple of patch_size ({})",
                v.image_size, v.patch_size
            ));
        }
        if let Some(p) = self.projection_dim {
            if p != t.hidden_size {
                return Err(format!("projection_dim ({p}) must equal text_config.hidden_size ({})", t.hidden_size));
            }
        }
        for (name, act) in
            [("text_config.hidden_activation", &t.hidden_activation), ("vision_config.hidden_act", &v.hidden_act)]
        {
            match act.as_deref() {
                None | Some("gelu_pytorch_tanh") | Some("gelu_fast") | Some("gelu_new") => {}
                Some(other) => return Err(format!("{name} = {other:?} is not supported (expected gelu_pytorch_tanh)")),
            }
        }
        if s.action_dim == 0 || s.action_horizon == 0 {
            return Err("seeq.action_dim and seeq.action_horizon must be positive".into());
        }
        if s.camera_names.is_empty() {
            return Err("seeq.camera_names must list at least one camera".into());
        }
        if !s.action_space.dimension_names.is_empty() && s.action_space.dimension_names.len() != s.action_dim {
            return Err(format!(
                "seeq.action_space.dimension_names has {} names for action_dim {}",
                s.action_space.dimension_names.len(),
                s.action_dim
            ));
        }
        if s.network != "target" && s.network != "online" {
            return Err(format!("seeq.network = {:?}; expected \"target\" or \"online\"", s.network));
        }
        Ok(())
    }

    pub fn hidden_size(&self) -> usize {
        self.text_config.hidden_size
    }

    /// Every size within a bound far above any real PaliGemma critic (SeeQ-3B uses at most 27 layers, width
    /// 2048, MLP 16384, vocabulary 257152), so that a hostile or corrupt config is refused before anything is
    /// allocated from it. Within these bounds every shape product and the parameter count fit in a u64.
    fn check_bounds(&self) -> Result<(), String> {
        let (t, v, s) = (&self.text_config, &self.vision_config, &self.seeq);
        let within = |name: &str, value: usize, lo: usize, hi: usize| {
            if (lo..=hi).contains(&value) {
                Ok(())
            } else {
                Err(format!("{name} = {value} is outside {lo}..={hi}"))
            }
        };
        within("text_config.hidden_size", t.hidden_size, 1, 32768)?;
        within("text_config.intermediate_size", t.intermediate_size, 1, 262144)?;
        within("text_config.num_hidden_layers", t.num_hidden_layers, 1, 256)?;
        within("text_config.num_attention_heads", t.num_attention_heads, 1, 1024)?;
        within("text_config.num_key_value_heads", t.num_key_value_heads, 1, 1024)?;
        within("text_config.head_dim", t.head_dim, 1, 4096)?;
        within("text_config.vocab_size", t.vocab_size, 1, 1 << 21)?;
        within("vision_config.hidden_size", v.hidden_size, 1, 32768)?;
        within("vision_config.intermediate_size", v.intermediate_size, 1, 262144)?;
        within("vision_config.num_hidden_layers", v.num_hidden_layers, 1, 256)?;
        within("vision_config.num_attention_heads", v.num_attention_heads, 1, 1024)?;
        within("vision_config.num_channels", v.num_channels, 1, 4)?;
        within("vision_config.image_size", v.image_size, 1, 4096)?;
        within("vision_config.patch_size", v.patch_size, 1, 4096)?;
        within("seeq.action_dim", s.action_dim, 1, 1024)?;
        within("seeq.action_horizon", s.action_horizon, 1, 1024)?;
        within("seeq.camera_names (count)", s.camera_names.len(), 1, 16)?;
        within("seeq.max_subtask_tokens", s.max_subtask_tokens, 1, 256)?;
        within("seeq.max_task_tokens", s.max_task_tokens, 2, 4096)?;
        if !(s.norm_clip.is_finite() && s.norm_clip > 0.0) {
            return Err(format!("seeq.norm_clip = {} must be a positive number", s.norm_clip));
        }
        if !(s.chunk_seconds.is_finite() && s.chunk_seconds > 0.0) {
            return Err(format!("seeq.chunk_seconds = {} must be a positive number", s.chunk_seconds));
        }
        for (name, eps) in
            [("text_config.rms_norm_eps", t.rms_norm_eps), ("vision_config.layer_norm_eps", v.layer_norm_eps)]
        {
            if !(eps.is_finite() && eps > 0.0) {
                return Err(format!("{name} = {eps} must be a positive number"));
            }
        }
        if s.camera_names.iter().any(|c| c.is_empty() || c.len() > 128) {
            return Err("seeq.camera_names: each name must have 1 to 128 characters".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> serde_json::Value {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity/checkpoint/config.json");
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    fn validate(value: &serde_json::Value) -> Result<(), String> {
        serde_json::from_value::<CheckpointConfig>(value.clone()).map_err(|e| e.to_string())?.validate()
    }

    #[test]
    fn hostile_sizes_are_refused_before_anything_is_built_from_them() {
        assert!(validate(&fixture()).is_ok());
        let cases: [(&str, &str, serde_json::Value, &str); 8] = [
            ("text_config", "num_hidden_layers", 1_000_000.into(), "num_hidden_layers = 1000000 is outside"),
            ("text_config", "num_attention_heads", (1u64 << 59).into(), "num_attention_heads"),
            ("text_config", "head_dim", (1u64 << 40).into(), "head_dim"),
            ("seeq", "norm_clip", (-1.0).into(), "norm_clip = -1 must be a positive number"),
            ("seeq", "max_subtask_tokens", 100_000.into(), "max_subtask_tokens = 100000 is outside"),
            ("vision_config", "image_size", 1_000_000.into(), "image_size"),
            ("seeq", "chunk_seconds", 0.0.into(), "chunk_seconds"),
            ("text_config", "vocab_size", 0.into(), "vocab_size = 0"),
        ];
        for (section, key, value, want) in cases {
            let mut cfg = fixture();
            cfg[section][key] = value;
            let err = validate(&cfg).expect_err(key);
            assert!(err.contains(want), "{key}: {err}");
        }
    }

    #[test]
    fn the_largest_config_within_the_bounds_is_counted_without_overflow() {
        let mut cfg = fixture();
        for (section, key, value) in [
            ("text_config", "hidden_size", 32768u64),
            ("text_config", "intermediate_size", 262144),
            ("text_config", "num_hidden_layers", 256),
            ("text_config", "num_attention_heads", 1024),
            ("text_config", "num_key_value_heads", 1024),
            ("text_config", "head_dim", 4096),
            ("text_config", "vocab_size", 1 << 21),
            ("vision_config", "hidden_size", 32768),
            ("vision_config", "intermediate_size", 262144),
            ("vision_config", "num_hidden_layers", 256),
            ("vision_config", "num_attention_heads", 1024),
        ] {
            cfg[section][key] = value.into();
        }
        cfg["projection_dim"] = 32768.into();
        let cfg: CheckpointConfig = serde_json::from_value(cfg).unwrap();
        cfg.validate().unwrap();
        // Debug builds panic on overflow: this would fail if any product wrapped.
        let params = crate::model::manifest::parameter_count(&cfg);
        assert!(params > 1 << 40, "{params}");
    }
}
