//! Gemma decoder with explicit per-token positions, an explicit attention mask and a KV cache that
//! several suffixes can read at once (transformers' `GemmaModel` semantics, bias-free projections,
//! GeGLU with tanh-GELU, RMSNorm by (1 + w), rotate-half RoPE, tied LM head).

use std::sync::Arc;

use candle_core::{DType, IndexOp, Module, Result, Tensor, D};
use candle_nn::{Embedding, VarBuilder};
use seeq_kernels::Int8Screen;

use super::config::TextConfig;
use super::ops::{self, Linear, Weights};

/// Gemma RMSNorm: x / rms(x) * (1 + w). For [`Weights::Fixed`] the (1 + w) is formed once at load; a live
/// weight changes in place (the optimizer, the target's moving average), so it is shifted on every pass instead.
#[derive(Debug, Clone)]
pub struct GemmaRmsNorm {
    weight: Tensor,
    shifted: Option<Tensor>,
    eps: f64,
}

impl GemmaRmsNorm {
    pub fn load(vb: VarBuilder, size: usize, eps: f64, weights: Weights) -> Result<Self> {
        let weight = vb.get(size, "weight")?;
        let shifted = match weights {
            Weights::Fixed => Some((&weight + 1.0)?),
            Weights::Live => None,
        };
        Ok(Self { weight, shifted, eps })
    }
}

impl Module for GemmaRmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.shifted {
            Some(w) => ops::rms_norm(x, w, self.eps),
            None => ops::rms_norm(x, &(&self.weight + 1.0)?, self.eps),
        }
    }
}

#[derive(Debug, Clone)]
struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    fn load(vb: VarBuilder, cfg: &TextConfig, weights: Weights) -> Result<Self> {
        let (h, m) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_proj: ops::linear(h, m, false, vb.pp("gate_proj"), weights)?,
            up_proj: ops::linear(h, m, false, vb.pp("up_proj"), weights)?,
            down_proj: ops::linear(m, h, false, vb.pp("down_proj"), weights)?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gated = ops::gelu_mul(&self.gate_proj.forward(x)?, &self.up_proj.forward(x)?)?;
        self.down_proj.forward(&gated)
    }
}

#[derive(Debug, Clone)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn load(vb: VarBuilder, cfg: &TextConfig, weights: Weights) -> Result<Self> {
        let (h, hd) = (cfg.hidden_size, cfg.head_dim);
        let (heads, kv_heads) = (cfg.num_attention_heads, cfg.num_key_value_heads);
        Ok(Self {
            q_proj: ops::linear(h, heads * hd, false, vb.pp("q_proj"), weights)?,
            k_proj: ops::linear(h, kv_heads * hd, false, vb.pp("k_proj"), weights)?,
            v_proj: ops::linear(h, kv_heads * hd, false, vb.pp("v_proj"), weights)?,
            o_proj: ops::linear(heads * hd, h, false, vb.pp("o_proj"), weights)?,
            heads,
            kv_heads,
            head_dim: hd,
        })
    }

    /// Returns the output and this layer's keys/values for context + new tokens.
    fn forward(
        &self,
        x: &Tensor,
        rope: &(Tensor, Tensor),
        mask: &Tensor,
        past: Option<&LayerKv>,
    ) -> Result<(Tensor, LayerKv)> {
        let (b, t, _) = x.dims3()?;
        let split = |y: Tensor, n: usize| y.reshape((b, t, n, self.head_dim))?.transpose(1, 2);
        let q = split(self.q_proj.forward(x)?, self.heads)?;
        let k = split(self.k_proj.forward(x)?, self.kv_heads)?;
        let v = split(self.v_proj.forward(x)?, self.kv_heads)?.contiguous()?;
        let q = ops::apply_rope(&q, &rope.0, &rope.1)?;
        let k = ops::apply_rope(&k, &rope.0, &rope.1)?;
        let (k, v) = match past {
            Some(p) => (Tensor::cat(&[&p.k, &k], 2)?, Tensor::cat(&[&p.v, &v], 2)?),
            None => (k, v),
        };
        let scale = (self.head_dim as f64).powf(-0.5);
        let out = ops::attention(&q, &k, &v, scale, Some(mask))?;
        let out = out.transpose(1, 2)?.reshape((b, t, self.heads * self.head_dim))?;
        Ok((self.o_proj.forward(&out)?, LayerKv { k, v }))
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    input_layernorm: GemmaRmsNorm,
    self_attn: Attention,
    post_attention_layernorm: GemmaRmsNorm,
    mlp: Mlp,
}

/// One layer's cached keys and values, [batch, kv_heads, columns, head_dim].
#[derive(Debug, Clone)]
pub struct LayerKv {
    pub k: Tensor,
    pub v: Tensor,
}

/// Keys and values of every layer for a batch of rows, with the validity of each column per row.
///
/// Columns are padding wherever a row is shorter than the longest one, or where a row stopped decoding
/// while others went on; such columns are invalid and hidden by the mask, so a row's result does not depend
/// on what else shares its batch.
#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<LayerKv>,
    valid: Vec<Vec<bool>>,
}

impl KvCache {
    /// Column validity per row.
    pub fn valid(&self) -> &[Vec<bool>] {
        &self.valid
    }

    pub fn batch(&self) -> usize {
        self.valid.len()
    }

    /// Columns every row has.
    pub fn columns(&self) -> usize {
        self.valid.first().map_or(0, Vec::len)
    }

    /// A cache of only `rows` (so that work on some rows does not run over the others).
    pub fn select_rows(&self, rows: &[usize]) -> Result<Self> {
        let device = self.layers.first().map(|l| l.k.device().clone()).unwrap_or(candle_core::Device::Cpu);
        let idx = Tensor::new(rows.iter().map(|&r| r as u32).collect::<Vec<_>>().as_slice(), &device)?;
        let layers = self
            .layers
            .iter()
            .map(|l| Ok(LayerKv { k: l.k.index_select(&idx, 0)?, v: l.v.index_select(&idx, 0)? }))
            .collect::<Result<_>>()?;
        Ok(Self { layers, valid: rows.iter().map(|&r| self.valid[r].clone()).collect() })
    }

    /// The rows of several caches as one, in order; a cache with fewer columns is padded with invalid ones.
    pub fn concat_rows(parts: &[&KvCache]) -> Result<Self> {
        let columns = parts.iter().map(|c| c.columns()).max().unwrap_or(0);
        let layers = parts.first().map_or(0, |c| c.layers.len());
        let pad = |t: &Tensor, c: &KvCache| t.pad_with_zeros(2, 0, columns - c.columns());
        let layers = (0..layers)
            .map(|i| {
                let k = parts.iter().map(|c| pad(&c.layers[i].k, c)).collect::<Result<Vec<_>>>()?;
                let v = parts.iter().map(|c| pad(&c.layers[i].v, c)).collect::<Result<Vec<_>>>()?;
                Ok(LayerKv { k: Tensor::cat(&k, 0)?, v: Tensor::cat(&v, 0)? })
            })
            .collect::<Result<_>>()?;
        let valid = parts
            .iter()
            .flat_map(|c| {
                c.valid.iter().map(|v| v.iter().copied().chain(std::iter::repeat(false)).take(columns).collect())
            })
            .collect();
        Ok(Self { layers, valid })
    }

    /// Puts back `sub`, a [`KvCache::select_rows`] of `rows` that has since grown by some columns; the other
    /// rows get those columns as invalid padding.
    pub fn merge_rows(&self, rows: &[usize], sub: &KvCache) -> Result<Self> {
        let extra = sub.columns() - self.columns();
        let slot = |r: usize| rows.iter().position(|&x| x == r);
        let merge = |full: &Tensor, part: &Tensor| -> Result<Tensor> {
            let padded = full.pad_with_zeros(2, 0, extra)?;
            let rows = (0..self.batch())
                .map(|r| match slot(r) {
                    Some(j) => part.i(j),
                    None => padded.i(r),
                })
                .collect::<Result<Vec<_>>>()?;
            Tensor::stack(&rows, 0)
        };
        let layers = self
            .layers
            .iter()
            .zip(&sub.layers)
            .map(|(f, p)| Ok(LayerKv { k: merge(&f.k, &p.k)?, v: merge(&f.v, &p.v)? }))
            .collect::<Result<_>>()?;
        let valid = (0..self.batch())
            .map(|r| match slot(r) {
                Some(j) => sub.valid[j].clone(),
                None => self.valid[r].iter().copied().chain(std::iter::repeat_n(false, extra)).collect(),
            })
            .collect();
        Ok(Self { layers, valid })
    }
}

/// The Gemma language model.
#[derive(Debug, Clone)]
pub struct Gemma {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: GemmaRmsNorm,
    lm_head: candle_nn::Linear,
    /// The LM head's int8 screen for greedy decoding, when [`Gemma::set_greedy_screen`] built one.
    greedy_screen: Option<Arc<Int8Screen>>,
    cfg: TextConfig,
}

impl Gemma {
    /// `vb` points at the decoder root (the one holding `embed_tokens`, `layers`, `norm`).
    pub fn load(vb: VarBuilder, cfg: &TextConfig, weights: Weights) -> Result<Self> {
        let embed_tokens = candle_nn::embedding(cfg.vocab_size, cfg.hidden_size, vb.pp("embed_tokens"))?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                Ok(DecoderLayer {
                    input_layernorm: GemmaRmsNorm::load(
                        vb.pp("input_layernorm"),
                        cfg.hidden_size,
                        cfg.rms_norm_eps,
                        weights,
                    )?,
                    self_attn: Attention::load(vb.pp("self_attn"), cfg, weights)?,
                    post_attention_layernorm: GemmaRmsNorm::load(
                        vb.pp("post_attention_layernorm"),
                        cfg.hidden_size,
                        cfg.rms_norm_eps,
                        weights,
                    )?,
                    mlp: Mlp::load(vb.pp("mlp"), cfg, weights)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = GemmaRmsNorm::load(vb.pp("norm"), cfg.hidden_size, cfg.rms_norm_eps, weights)?;
        let lm_head = candle_nn::Linear::new(embed_tokens.embeddings().clone(), None);
        let mut gemma = Self { embed_tokens, layers, norm, lm_head, greedy_screen: None, cfg: cfg.clone() };
        // Fixed weights never change: greedy decoding may read the head's int8 screen.
        gemma.set_greedy_screen(weights == Weights::Fixed)?;
        Ok(gemma)
    }

    /// Text embeddings, scaled by sqrt(hidden) as Gemma does for text (and only for text).
    pub fn embed_text(&self, ids: &Tensor) -> Result<Tensor> {
        let emb = self.embed_tokens.forward(ids)?;
        emb * (self.cfg.hidden_size as f64).sqrt()
    }

    /// Logits of the tied LM head for final-normed hidden states [.., hidden].
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(hidden)
    }

    /// With `enabled`, builds the int8 screen that greedy decoding then reads instead of the whole LM head (a
    /// quarter of its bytes, for the same tokens), on the CPU in f32 only: there a decode step is bound by
    /// reading the head from memory. Costs an int8 copy of the embeddings; the weights must not change
    /// afterwards, so [`Gemma::load`] enables it for [`Weights::Fixed`] ones. Elsewhere, for a table without
    /// finite values, or with `enabled` false, decoding multiplies the full head.
    pub fn set_greedy_screen(&mut self, enabled: bool) -> Result<()> {
        let table = self.embed_tokens.embeddings();
        self.greedy_screen = match enabled && table.device().is_cpu() && table.dtype() == DType::F32 {
            true => Int8Screen::from_tensor(table)?.map(Arc::new),
            false => None,
        };
        Ok(())
    }

    /// The greedy next token for each final-normed hidden state [rows, hidden]: the argmax of its logits. Through
    /// the screen, only the rows it cannot rule out are multiplied, the same way the full head multiplies them.
    pub fn greedy_tokens(&self, hidden: &Tensor) -> Result<Vec<u32>> {
        let Some(screen) = &self.greedy_screen else {
            return self.logits(hidden)?.argmax(D::Minus1)?.to_vec1();
        };
        let queries = hidden.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let table = self.embed_tokens.embeddings();
        screen
            .candidates(&queries)
            .into_iter()
            .enumerate()
            .map(|(row, candidates)| {
                let query = hidden.narrow(0, row, 1)?;
                let argmax = |logits: Tensor| logits.argmax(D::Minus1)?.squeeze(0)?.to_scalar::<u32>();
                match candidates {
                    Some(ids) => {
                        let rows = table.index_select(&Tensor::new(ids.as_slice(), hidden.device())?, 0)?;
                        Ok(ids[argmax(query.matmul(&rows.t()?)?)? as usize])
                    }
                    None => argmax(self.logits(&query)?),
                }
            })
            .collect()
    }

    /// An empty cache for `batch` rows.
    pub fn empty_cache(&self, batch: usize) -> KvCache {
        KvCache { layers: Vec::new(), valid: vec![Vec::new(); batch] }
    }

    /// Runs new tokens `embeds` [b, t, hidden] on top of `cache`, with `positions` [b, t] (f32) and an
    /// additive `mask` [b, 1, t, cache columns + t]. Returns the final-normed hidden states and the cache
    /// extended by the new columns (`new_valid` gives their validity); callers that only read the cache
    /// (scoring suffixes) drop the extension.
    pub fn forward(
        &self,
        embeds: &Tensor,
        positions: &Tensor,
        mask: &Tensor,
        cache: &KvCache,
        new_valid: &[Vec<bool>],
    ) -> Result<(Tensor, KvCache)> {
        let rope = ops::rope_tables(positions, self.cfg.head_dim, self.cfg.rope_theta(), embeds.dtype())?;
        let mask = ops::attention_mask(mask, self.cfg.num_attention_heads, embeds)?;
        let mut x = embeds.clone();
        let mut layers = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            let h = layer.input_layernorm.forward(&x)?;
            let (h, kv) = layer.self_attn.forward(&h, &rope, &mask, cache.layers.get(i))?;
            x = (x + h)?;
            let h = layer.mlp.forward(&layer.post_attention_layernorm.forward(&x)?)?;
            x = (x + h)?;
            layers.push(kv);
        }
        let valid =
            cache.valid.iter().zip(new_valid).map(|(old, new)| old.iter().chain(new).copied().collect()).collect();
        Ok((self.norm.forward(&x)?, KvCache { layers, valid }))
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    #[test]
    fn the_screened_head_decodes_the_tokens_of_the_full_one() {
        let cfg: TextConfig = serde_json::from_value(serde_json::json!({
            "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 1, "num_attention_heads": 2,
            "num_key_value_heads": 1, "head_dim": 32, "vocab_size": 30000
        }))
        .unwrap();
        let varmap = candle_nn::VarMap::new();
        let mut gemma =
            Gemma::load(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu), &cfg, Weights::Live).unwrap();
        // Final-normed states of random activations, and one zero row: that one ties every token, is not
        // screened, and takes the full product's first maximum.
        let x = Tensor::randn(0f32, 1.0, (1, 40, 64), &Device::Cpu).unwrap();
        let hidden = gemma.norm.forward(&x).unwrap().squeeze(0).unwrap();
        let hidden = Tensor::cat(&[&hidden, &Tensor::zeros((1, 64), DType::F32, &Device::Cpu).unwrap()], 0).unwrap();
        let full = gemma.greedy_tokens(&hidden).unwrap();
        gemma.set_greedy_screen(true).unwrap();
        let screen = gemma.greedy_screen.as_ref().expect("built on the CPU in f32");
        let candidates = screen.candidates(&hidden.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert!(
            candidates[..40].iter().all(|c| c.as_ref().is_some_and(|c| c.len() < 300)),
            "the screen rules rows out"
        );
        assert!(candidates[40].is_none());
        assert_eq!(gemma.greedy_tokens(&hidden).unwrap(), full);
        assert_eq!(full[40], 0);
        gemma.set_greedy_screen(false).unwrap();
        assert!(gemma.greedy_screen.is_none());
    }
}
