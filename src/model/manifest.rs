//! The tensors a checkpoint must hold for a given config, by name (hub layout) and shape. Used to write
//! new checkpoints (demo, random benchmark models) and to check incoming ones before they are served.

use super::config::CheckpointConfig;
use super::critic::TensorPrefixes;

/// How a tensor is initialised when a checkpoint is made from scratch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Weight of a projection with this fan-in.
    Projection { fan_in: usize },
    /// Token embeddings (tied with the LM head).
    Embedding,
    /// Gemma RMSNorm weight, applied as (1 + w): near zero.
    GemmaNorm,
    /// LayerNorm weight: near one.
    LayerNormWeight,
    /// Biases and LayerNorm shifts: near zero.
    Bias,
    /// Learned embeddings read directly (positions, the value token).
    Learned,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

/// Every tensor of a SeeQ checkpoint with `cfg`, in the hub layout.
pub fn expected_tensors(cfg: &CheckpointConfig) -> Vec<TensorSpec> {
    let p = TensorPrefixes::hub();
    let (v, t, s) = (&cfg.vision_config, &cfg.text_config, &cfg.seeq);
    let mut out = Vec::new();
    let mut add =
        |name: String, shape: &[usize], init: Init| out.push(TensorSpec { name, shape: shape.to_vec(), init });
    let proj = |fan_in| Init::Projection { fan_in };

    let (vh, vm) = (v.hidden_size, v.intermediate_size);
    let patch_fan_in = v.num_channels * v.patch_size * v.patch_size;
    add(
        format!("{}.embeddings.patch_embedding.weight", p.vision),
        &[vh, v.num_channels, v.patch_size, v.patch_size],
        proj(patch_fan_in),
    );
    add(format!("{}.embeddings.patch_embedding.bias", p.vision), &[vh], Init::Bias);
    add(format!("{}.embeddings.position_embedding.weight", p.vision), &[v.tokens_per_image(), vh], Init::Learned);
    for i in 0..v.num_hidden_layers {
        let l = format!("{}.encoder.layers.{i}", p.vision);
        for ln in ["layer_norm1", "layer_norm2"] {
            add(format!("{l}.{ln}.weight"), &[vh], Init::LayerNormWeight);
            add(format!("{l}.{ln}.bias"), &[vh], Init::Bias);
        }
        for proj_name in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            add(format!("{l}.self_attn.{proj_name}.weight"), &[vh, vh], proj(vh));
            add(format!("{l}.self_attn.{proj_name}.bias"), &[vh], Init::Bias);
        }
        add(format!("{l}.mlp.fc1.weight"), &[vm, vh], proj(vh));
        add(format!("{l}.mlp.fc1.bias"), &[vm], Init::Bias);
        add(format!("{l}.mlp.fc2.weight"), &[vh, vm], proj(vm));
        add(format!("{l}.mlp.fc2.bias"), &[vh], Init::Bias);
    }
    add(format!("{}.post_layernorm.weight", p.vision), &[vh], Init::LayerNormWeight);
    add(format!("{}.post_layernorm.bias", p.vision), &[vh], Init::Bias);

    let (h, m, hd) = (t.hidden_size, t.intermediate_size, t.head_dim);
    add(format!("{}.weight", p.projector), &[h, vh], proj(vh));
    add(format!("{}.bias", p.projector), &[h], Init::Bias);
    add(format!("{}.embed_tokens.weight", p.text), &[t.vocab_size, h], Init::Embedding);
    for i in 0..t.num_hidden_layers {
        let l = format!("{}.layers.{i}", p.text);
        add(format!("{l}.input_layernorm.weight"), &[h], Init::GemmaNorm);
        add(format!("{l}.post_attention_layernorm.weight"), &[h], Init::GemmaNorm);
        add(format!("{l}.self_attn.q_proj.weight"), &[t.num_attention_heads * hd, h], proj(h));
        add(format!("{l}.self_attn.k_proj.weight"), &[t.num_key_value_heads * hd, h], proj(h));
        add(format!("{l}.self_attn.v_proj.weight"), &[t.num_key_value_heads * hd, h], proj(h));
        add(format!("{l}.self_attn.o_proj.weight"), &[h, t.num_attention_heads * hd], proj(t.num_attention_heads * hd));
        add(format!("{l}.mlp.gate_proj.weight"), &[m, h], proj(h));
        add(format!("{l}.mlp.up_proj.weight"), &[m, h], proj(h));
        add(format!("{l}.mlp.down_proj.weight"), &[h, m], proj(m));
    }
    add(format!("{}.norm.weight", p.text), &[h], Init::GemmaNorm);

    add("seeq.action_proj.weight".into(), &[h, s.action_dim], proj(s.action_dim));
    add("seeq.action_proj.bias".into(), &[h], Init::Bias);
    add("seeq.value_token".into(), &[h], Init::Learned);
    add("seeq.q_head.weight".into(), &[1, h], proj(h));
    add("seeq.q_head.bias".into(), &[1], Init::Bias);
    out
}

/// Parameter count of a checkpoint with `cfg`.
pub fn parameter_count(cfg: &CheckpointConfig) -> usize {
    expected_tensors(cfg).iter().map(|t| t.shape.iter().product::<usize>()).sum()
}
