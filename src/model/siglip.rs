//! SigLIP vision tower (no pooling head) and the PaliGemma projector.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use super::config::VisionConfig;
use super::ops::{self, Linear, Weights};

#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    fn load(vb: VarBuilder, size: usize, eps: f64) -> Result<Self> {
        Ok(Self { weight: vb.get(size, "weight")?, bias: vb.get(size, "bias")?, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

#[derive(Debug, Clone)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: usize,
    head_dim: usize,
}

impl Attention {
    fn load(vb: VarBuilder, cfg: &VisionConfig, weights: Weights) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            q_proj: ops::linear(h, h, true, vb.pp("q_proj"), weights)?,
            k_proj: ops::linear(h, h, true, vb.pp("k_proj"), weights)?,
            v_proj: ops::linear(h, h, true, vb.pp("v_proj"), weights)?,
            out_proj: ops::linear(h, h, true, vb.pp("out_proj"), weights)?,
            heads: cfg.num_attention_heads,
            head_dim: h / cfg.num_attention_heads,
        })
    }
}

impl Module for Attention {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, h) = x.dims3()?;
        let split = |y: Tensor| y.reshape((b, t, self.heads, self.head_dim))?.transpose(1, 2);
        let q = split(self.q_proj.forward(x)?)?;
        let k = split(self.k_proj.forward(x)?)?;
        let v = split(self.v_proj.forward(x)?)?;
        let out = ops::attention(&q, &k, &v, (self.head_dim as f64).powf(-0.5), None)?;
        self.out_proj.forward(&out.transpose(1, 2)?.reshape((b, t, h))?)
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    self_attn: Attention,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Module for EncoderLayer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.self_attn.forward(&self.layer_norm1.forward(x)?)?)?;
        let h = ops::gelu(&self.fc1.forward(&self.layer_norm2.forward(&x)?)?)?;
        x + self.fc2.forward(&h)?
    }
}

/// SigLIP encoder plus the linear projector into the language model's width.
#[derive(Debug, Clone)]
pub struct VisionTower {
    patch_embedding: Conv2d,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
    projector: Linear,
    cfg: VisionConfig,
}

impl VisionTower {
    /// `vb` points at the SigLIP root (holding `embeddings`, `encoder`, `post_layernorm`); `projector_vb` at
    /// the projector's `linear`.
    pub fn load(
        vb: VarBuilder,
        projector_vb: VarBuilder,
        cfg: &VisionConfig,
        out_dim: usize,
        weights: Weights,
    ) -> Result<Self> {
        let h = cfg.hidden_size;
        let conv_cfg = Conv2dConfig { stride: cfg.patch_size, ..Default::default() };
        let patch_embedding =
            candle_nn::conv2d(cfg.num_channels, h, cfg.patch_size, conv_cfg, vb.pp("embeddings.patch_embedding"))?;
        let position_embedding = vb.pp("embeddings.position_embedding").get((cfg.tokens_per_image(), h), "weight")?;
        let ln = |name: &str, vb: &VarBuilder| LayerNorm::load(vb.pp(name), h, cfg.layer_norm_eps);
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let vb = vb.pp(format!("encoder.layers.{i}"));
                Ok(EncoderLayer {
                    layer_norm1: ln("layer_norm1", &vb)?,
                    self_attn: Attention::load(vb.pp("self_attn"), cfg, weights)?,
                    layer_norm2: ln("layer_norm2", &vb)?,
                    fc1: ops::linear(h, cfg.intermediate_size, true, vb.pp("mlp.fc1"), weights)?,
                    fc2: ops::linear(cfg.intermediate_size, h, true, vb.pp("mlp.fc2"), weights)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_embedding,
            position_embedding,
            layers,
            post_layernorm: ln("post_layernorm", &vb)?,
            projector: ops::linear(h, out_dim, true, projector_vb, weights)?,
            cfg: cfg.clone(),
        })
    }

    /// Image features [n, tokens_per_image, out_dim] for pixel values [n, 3, size, size] in [-1, 1].
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let patches = self.patch_embedding.forward(pixels)?.flatten_from(2)?.transpose(1, 2)?;
        let mut x = patches.broadcast_add(&self.position_embedding)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        self.projector.forward(&self.post_layernorm.forward(&x)?)
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }
}
