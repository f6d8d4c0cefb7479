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
    #[serde(default)]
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
    /// True only for the built-in random demo model.
    #[serde(default)]
    pub demo: bool,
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
        if s.network != "target" && s.network != "online" {
            return Err(format!("seeq.network = {:?}; expected \"target\" or \"online\"", s.network));
        }
        Ok(())
    }

    pub fn hidden_size(&self) -> usize {
        self.text_config.hidden_size
    }
}
