//! The built-in demo checkpoint: a tiny PaliGemma-shaped critic with deterministic random weights, a
//! Gemma-style tokenizer and norm stats, written in the real checkpoint format. It has the real input
//! shapes (three 224x224 cameras, 60x14 action chunks) so every serving path runs on it, but it is
//! **not** SeeQ-3B and its scores are meaningless.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokenizers::decoders::byte_fallback::ByteFallback;
use tokenizers::decoders::fuse::Fuse;
use tokenizers::decoders::sequence::Sequence;
use tokenizers::decoders::DecoderWrapper;
use tokenizers::models::bpe::BPE;
use tokenizers::normalizers::replace::Replace;
use tokenizers::{AddedToken, Tokenizer};

use crate::error::{Error, Result};
use crate::model::checkpoint::write::{write_checkpoint, write_files, CheckpointContents};
use crate::model::checkpoint::CONFIG_FILE;
use crate::model::config::{ActionSpace, CheckpointConfig, SeeqConfig, TextConfig, VisionConfig};
use crate::model::manifest::{expected_tensors, Init, TensorSpec};
use crate::preprocess::actions::{EmbodimentStats, NormStats, QuantileTable, Quantiles};

/// The seed every demo checkpoint is made from.
pub const DEMO_SEED: u64 = 0x5EE9;
/// The demo's only embodiment.
pub const DEMO_EMBODIMENT: &str = "bimanual_eef";
pub const CAMERA_NAMES: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// Model sizes with PaliGemma's structure. `Demo` is what `serve` runs by default; `Small` (165M, most of it
/// the 257152-token vocabulary), `Medium` and `Seeq3b` exist for benchmarks (random weights, never in CI: 3B
/// takes ~12 GB in f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    Demo,
    Small,
    Medium,
    Seeq3b,
}

impl Preset {
    /// PaliGemma's text vocabulary. The benchmark presets have it in full (its LM head is what each decode step
    /// pays for, the tokenizer's ids being a subset); the demo keeps just its tokenizer's.
    pub const PALIGEMMA_VOCAB: usize = 257_152;

    /// The preset's config, for a tokenizer of `tokenizer_vocab` tokens.
    pub fn config(self, tokenizer_vocab: usize) -> CheckpointConfig {
        let vocab_size = match self {
            Preset::Demo => tokenizer_vocab,
            _ => Self::PALIGEMMA_VOCAB.max(tokenizer_vocab),
        };
        let (vision, text) = match self {
            Preset::Demo => (vision(64, 128, 2, 4), text(128, 256, 2, 4, 32, vocab_size)),
            Preset::Small => (vision(384, 1536, 6, 6), text(512, 2048, 6, 8, 64, vocab_size)),
            Preset::Medium => (vision(384, 1536, 6, 6), text(1024, 4096, 8, 8, 128, vocab_size)),
            Preset::Seeq3b => (vision(1152, 4304, 27, 16), text(2048, 16384, 18, 8, 256, vocab_size)),
        };
        CheckpointConfig {
            model_type: "paligemma".into(),
            architectures: vec!["PaliGemmaForConditionalGeneration".into()],
            projection_dim: Some(text.hidden_size),
            image_token_index: None,
            text_config: text,
            vision_config: vision,
            seeq: SeeqConfig {
                action_dim: 14,
                action_horizon: 60,
                camera_names: CAMERA_NAMES.iter().map(|c| c.to_string()).collect(),
                max_subtask_tokens: 16,
                chunk_seconds: 1.0,
                norm_clip: 1.25,
                max_task_tokens: 128,
                network: "target".into(),
                subtask_conditioning: true,
                // Every preset's weights are random: its scores mean nothing, whatever its size.
                demo: true,
                action_space: ActionSpace::default(),
                trained: None,
            },
        }
    }
}

fn vision(hidden: usize, mlp: usize, layers: usize, heads: usize) -> VisionConfig {
    VisionConfig {
        model_type: "siglip_vision_model".into(),
        hidden_size: hidden,
        intermediate_size: mlp,
        num_hidden_layers: layers,
        num_attention_heads: heads,
        num_channels: 3,
        image_size: 224,
        patch_size: 14,
        layer_norm_eps: 1e-6,
        hidden_act: Some("gelu_pytorch_tanh".into()),
        vision_use_head: false,
    }
}

fn text(hidden: usize, mlp: usize, layers: usize, heads: usize, head_dim: usize, vocab: usize) -> TextConfig {
    TextConfig {
        model_type: "gemma".into(),
        hidden_size: hidden,
        intermediate_size: mlp,
        num_hidden_layers: layers,
        num_attention_heads: heads,
        num_key_value_heads: 1,
        head_dim,
        vocab_size: vocab,
        rms_norm_eps: 1e-6,
        rope_theta: Some(10000.0),
        rope_parameters: None,
        hidden_activation: Some("gelu_pytorch_tanh".into()),
        max_position_embeddings: 8192,
    }
}

/// A Gemma-style tokenizer (BPE with byte fallback, spaces as "▁", BOS=2, EOS=1, PAD=0, "\n" one token)
/// over single characters: printable ASCII as tokens, everything else through byte fallback.
pub fn demo_tokenizer() -> Result<Tokenizer> {
    let mut vocab: Vec<String> =
        ["<pad>", "<eos>", "<bos>", "<unk>", "\n", "▁"].iter().map(|s| s.to_string()).collect();
    vocab.extend((0..=255u8).map(|b| format!("<0x{b:02X}>")));
    vocab.extend((33u8..=126).map(|c| (c as char).to_string()));
    let ids: tokenizers::models::bpe::Vocab = vocab.iter().enumerate().map(|(i, t)| (t.clone(), i as u32)).collect();
    let err = |e: tokenizers::Error| Error::Tokenizer(e.to_string());
    let bpe = BPE::builder()
        .vocab_and_merges(ids, vec![])
        .unk_token("<unk>".into())
        .byte_fallback(true)
        .fuse_unk(true)
        .build()
        .map_err(err)?;
    let mut tokenizer = Tokenizer::new(bpe);
    tokenizer.with_normalizer(Some(Replace::new(" ", "▁").map_err(err)?)).map_err(err)?;
    tokenizer.with_decoder(Some(Sequence::new(vec![
        DecoderWrapper::Replace(Replace::new("▁", " ").map_err(err)?),
        DecoderWrapper::ByteFallback(ByteFallback::new()),
        DecoderWrapper::Fuse(Fuse::new()),
    ])));
    tokenizer
        .add_special_tokens(["<pad>", "<eos>", "<bos>", "<unk>"].map(|t| AddedToken::from(t, true)))
        .map_err(err)?;
    Ok(tokenizer)
}

/// Plausible bimanual EEF delta-action quantiles: positions in metres, rotations in radians, grippers 0..1.
fn demo_norm_stats(action_dim: usize) -> NormStats {
    let span = |d: usize| match d % 7 {
        0..=2 => 0.05,
        3..=5 => 0.3,
        _ => 1.0,
    };
    let q01 = (0..action_dim).map(|d| if d % 7 == 6 { 0.0 } else { -span(d) }).collect();
    let q99 = (0..action_dim).map(span).collect();
    NormStats(
        [(
            DEMO_EMBODIMENT.to_string(),
            EmbodimentStats { actions: Quantiles { q01: QuantileTable::PerDim(q01), q99: QuantileTable::PerDim(q99) } },
        )]
        .into(),
    )
}

/// Deterministic values for one tensor: the same name and seed always give the same numbers.
pub fn random_values(spec: &TensorSpec, seed: u64) -> Vec<f32> {
    let name_hash =
        spec.name.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100000001b3));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ name_hash);
    let n: usize = spec.shape.iter().product();
    let (center, half_width) = match spec.init {
        // Uniform with std 1/sqrt(fan_in): activations keep their scale through the stack.
        Init::Projection { fan_in } => (0.0, (3.0 / fan_in as f32).sqrt()),
        Init::Embedding => (0.0, 0.5),
        Init::GemmaNorm => (0.0, 0.1),
        Init::LayerNormWeight => (1.0, 0.1),
        Init::Bias => (0.0, 0.02),
        Init::Learned => (0.0, 0.5),
    };
    (0..n).map(|_| center + rng.random_range(-half_width..=half_width)).collect()
}

/// Writes a complete checkpoint of `preset` shape with random weights from `seed` into `out`.
pub fn write_random_checkpoint(out: &Path, preset: Preset, seed: u64) -> Result<CheckpointConfig> {
    let random = RandomCheckpoint::new(preset, seed)?;
    write_checkpoint(out, &random.contents())?;
    Ok(random.config)
}

/// What a random checkpoint holds.
struct RandomCheckpoint {
    config: CheckpointConfig,
    tensors: HashMap<String, Tensor>,
    tokenizer_json: String,
    norm_stats_json: Vec<u8>,
}

impl RandomCheckpoint {
    fn new(preset: Preset, seed: u64) -> Result<Self> {
        let tokenizer = demo_tokenizer()?;
        let config = preset.config(tokenizer.get_vocab_size(true));
        let tensors = expected_tensors(&config)
            .iter()
            .map(|s| Ok((s.name.clone(), Tensor::from_vec(random_values(s, seed), s.shape.as_slice(), &Device::Cpu)?)))
            .collect::<Result<HashMap<String, Tensor>>>()?;
        let tokenizer_json = tokenizer.to_string(true).map_err(|e| Error::Tokenizer(e.to_string()))?;
        let norm_stats_json =
            serde_json::to_vec_pretty(&demo_norm_stats(config.seeq.action_dim)).expect("norm stats serialize");
        Ok(Self { config, tensors, tokenizer_json, norm_stats_json })
    }

    fn contents(&self) -> CheckpointContents<'_> {
        CheckpointContents {
            config: &self.config,
            tensors: &self.tensors,
            tokenizer_json: self.tokenizer_json.as_bytes(),
            norm_stats_json: &self.norm_stats_json,
        }
    }
}

/// Writes the demo checkpoint into `out`.
pub fn write_demo_checkpoint(out: &Path) -> Result<CheckpointConfig> {
    write_random_checkpoint(out, Preset::Demo, DEMO_SEED)
}

/// The checkpoint to load: `spec` (a directory or hub id), or the built-in demo when it is absent or empty.
pub fn checkpoint_or_demo(spec: Option<&str>) -> Result<String> {
    match spec.filter(|s| !s.is_empty()) {
        Some(spec) => Ok(spec.to_string()),
        None => Ok(builtin_demo_dir()?.display().to_string()),
    }
}

/// The built-in demo checkpoint, materialised once under the system temp directory so that it loads
/// through the same path as any other checkpoint. Concurrent starts agree on one complete copy.
pub fn builtin_demo_dir() -> Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("seeq-demo-{}-{DEMO_SEED:x}", env!("CARGO_PKG_VERSION")));
    if dir.join(CONFIG_FILE).is_file() {
        return Ok(dir);
    }
    let random = RandomCheckpoint::new(Preset::Demo, DEMO_SEED)?;
    crate::durable::create_dir(&dir, |staging| write_files(staging, &random.contents()))
        .map_err(|e| Error::checkpoint(&dir, format!("writing the demo checkpoint: {e:#}")))?;
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_marked_random_and_untrained() {
        for &preset in <Preset as clap::ValueEnum>::value_variants() {
            let cfg = preset.config(257_152);
            assert!(cfg.seeq.demo, "{preset:?}: random weights must say so (demo = true)");
            assert!(cfg.seeq.trained.is_none(), "{preset:?}");
        }
    }

    #[test]
    fn benchmark_presets_have_the_sizes_they_are_quoted_at() {
        let millions =
            |p: Preset| crate::model::manifest::parameter_count(&p.config(demo_tokenizer_vocab())) / 1_000_000;
        // Issue 9's checkpoints: 165M (SigLIP 384 x 6, Gemma 512 x 6, the full vocabulary) and 2.92B.
        assert_eq!(millions(Preset::Small), 165);
        assert_eq!(millions(Preset::Seeq3b), 2923);
        assert!(millions(Preset::Demo) < 2, "the demo stays tiny: {}M", millions(Preset::Demo));
    }

    #[test]
    fn written_configs_are_ones_transformers_loads() {
        // transformers 5 refuses `"image_token_index": null`, and builds SigLIP's pooling head (then finds no
        // weights for it) unless vision_use_head is false: benches/peer/bench.py loads these checkpoints in it.
        let json = serde_json::to_value(Preset::Small.config(demo_tokenizer_vocab())).unwrap();
        assert!(json.get("image_token_index").is_none(), "{json}");
        assert_eq!(json["vision_config"]["vision_use_head"], false);
    }

    fn demo_tokenizer_vocab() -> usize {
        demo_tokenizer().unwrap().get_vocab_size(true)
    }
}
