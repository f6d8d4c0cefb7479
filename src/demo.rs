//! The built-in checkpoints.
//!
//! - `demo`: a tiny PaliGemma-shaped critic with deterministic random weights, a Gemma-style tokenizer and
//!   norm stats, written in the real checkpoint format. It has the real input shapes (three 224x224 cameras,
//!   60x14 action chunks) so every serving path runs on it, but it is **not** SeeQ-3B and its scores are
//!   meaningless.
//! - `sim`: the critic of `seeq sim`'s task, trained by the README's recipe and shipped in
//!   `assets/critics/sim/` (embedded in the binary): its scores steer the sim's base policy.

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
/// takes ~12 GB in f32). `Sim` is the critic of `seeq sim`'s task (32x32 cameras in 8x8 patches, 10-step
/// chunks, a word-level tokenizer of the task's words, 1.8M parameters), what `seeq train` starts from there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    Demo,
    Small,
    Medium,
    Seeq3b,
    Sim,
}

impl Preset {
    /// PaliGemma's text vocabulary. The benchmark presets have it in full (its LM head is what each decode step
    /// pays for, the tokenizer's ids being a subset); the demo keeps just its tokenizer's.
    pub const PALIGEMMA_VOCAB: usize = 257_152;

    /// The preset's config, for a tokenizer of `tokenizer_vocab` tokens.
    pub fn config(self, tokenizer_vocab: usize) -> CheckpointConfig {
        let vocab_size = match self {
            Preset::Demo | Preset::Sim => tokenizer_vocab,
            _ => Self::PALIGEMMA_VOCAB.max(tokenizer_vocab),
        };
        // The sim critic reads what the sim renders and scores the chunks its policy proposes.
        let sim_task = seeq_sim::TaskConfig::default();
        let (vision, text) = match self {
            Preset::Demo => (vision(64, 128, 2, 4), text(128, 256, 2, 4, 32, vocab_size)),
            Preset::Small => (vision(384, 1536, 6, 6), text(512, 2048, 6, 8, 64, vocab_size)),
            Preset::Medium => (vision(384, 1536, 6, 6), text(1024, 4096, 8, 8, 128, vocab_size)),
            Preset::Seeq3b => (vision(1152, 4304, 27, 16), text(2048, 16384, 18, 8, 256, vocab_size)),
            Preset::Sim => {
                let vision = VisionConfig { image_size: sim_task.image_size, patch_size: 8, ..vision(96, 384, 2, 4) };
                (vision, text(160, 640, 4, 4, 40, vocab_size))
            }
        };
        let (action_horizon, max_subtask_tokens, max_task_tokens) = match self {
            Preset::Sim => (sim_task.horizon, 12, 48),
            _ => (60, 16, 128),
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
                action_horizon,
                camera_names: CAMERA_NAMES.iter().map(|c| c.to_string()).collect(),
                max_subtask_tokens,
                chunk_seconds: 1.0,
                norm_clip: 1.25,
                max_task_tokens,
                network: "target".into(),
                subtask_conditioning: true,
                // Every preset's weights are random: its scores mean nothing, whatever its size.
                demo: true,
                action_space: ActionSpace::default(),
                trained: None,
            },
        }
    }

    /// The tokenizer a checkpoint of this preset ships.
    pub fn tokenizer(self) -> Result<Tokenizer> {
        match self {
            Preset::Sim => word_tokenizer(&seeq_sim::vocabulary(), &["put", "pick", "place"]),
            _ => demo_tokenizer(),
        }
    }

    /// The action quantiles a checkpoint of this preset ships.
    pub fn norm_stats(self, action_dim: usize) -> NormStats {
        match self {
            // One chunk of the sim moves an arm at most max_linear_speed x 1 s = 0.25 m; its wrists barely turn.
            Preset::Sim => eef_norm_stats(action_dim, [0.25, 0.1]),
            _ => eef_norm_stats(action_dim, [0.05, 0.3]),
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
    word_tokenizer(&[], &[])
}

/// The demo tokenizer plus one token per word of `words` after a space ("▁word"), and per word of
/// `leading` at the very start of a text ("word"): BPE merges that grow each word a character at a time,
/// the "▁" words ranked first so that a word after a space always becomes its "▁" token. Any other text
/// still encodes, character by character.
pub fn word_tokenizer(words: &[&str], leading: &[&str]) -> Result<Tokenizer> {
    let mut vocab: Vec<String> =
        ["<pad>", "<eos>", "<bos>", "<unk>", "\n", "▁"].iter().map(|s| s.to_string()).collect();
    vocab.extend((0..=255u8).map(|b| format!("<0x{b:02X}>")));
    vocab.extend((33u8..=126).map(|c| (c as char).to_string()));
    let mut merges: Vec<(String, String)> = Vec::new();
    let spaced = words.iter().map(|w| format!("▁{w}"));
    for word in spaced.chain(leading.iter().map(|w| w.to_string())) {
        let chars: Vec<char> = word.chars().collect();
        for k in 1..chars.len() {
            let (left, right): (String, String) = (chars[..k].iter().collect(), chars[k].to_string());
            let joined = format!("{left}{right}");
            if !vocab.contains(&joined) {
                vocab.push(joined);
                merges.push((left, right));
            }
        }
    }
    let ids: tokenizers::models::bpe::Vocab = vocab.iter().enumerate().map(|(i, t)| (t.clone(), i as u32)).collect();
    let err = |e: tokenizers::Error| Error::Tokenizer(e.to_string());
    let bpe = BPE::builder()
        .vocab_and_merges(ids, merges)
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

/// Bimanual EEF delta-action quantiles: positions within ±`spans[0]` metres, rotations within ±`spans[1]`
/// radians, grippers 0..1.
fn eef_norm_stats(action_dim: usize, spans: [f32; 2]) -> NormStats {
    let span = |d: usize| match d % 7 {
        0..=2 => spans[0],
        3..=5 => spans[1],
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
        let tokenizer = preset.tokenizer()?;
        let config = preset.config(tokenizer.get_vocab_size(true));
        let tensors = expected_tensors(&config)
            .iter()
            .map(|s| Ok((s.name.clone(), Tensor::from_vec(random_values(s, seed), s.shape.as_slice(), &Device::Cpu)?)))
            .collect::<Result<HashMap<String, Tensor>>>()?;
        let tokenizer_json = tokenizer.to_string(true).map_err(|e| Error::Tokenizer(e.to_string()))?;
        let norm_stats_json =
            serde_json::to_vec_pretty(&preset.norm_stats(config.seeq.action_dim)).expect("norm stats serialize");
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
    checkpoint_or_builtin(spec, Builtin::Demo)
}

/// The checkpoint to load: `spec` (a directory or hub id), or `builtin` when it is absent or empty.
pub fn checkpoint_or_builtin(spec: Option<&str>, builtin: Builtin) -> Result<String> {
    match spec.filter(|s| !s.is_empty()) {
        Some(spec) => Ok(spec.to_string()),
        None => Ok(builtin.dir()?.display().to_string()),
    }
}

/// A checkpoint that ships with the binary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Builtin {
    /// Random weights with SeeQ-3B's input shapes: every serving path, no meaning.
    #[default]
    Demo,
    /// The trained critic of `seeq sim`'s task (32x32 cameras, 10-step chunks).
    Sim,
}

/// The sim critic's files, as the README's recipe wrote them.
const SIM_CRITIC: [(&str, &[u8]); 4] = [
    (CONFIG_FILE, include_bytes!("../assets/critics/sim/config.json")),
    (crate::model::checkpoint::WEIGHTS_FILE, include_bytes!("../assets/critics/sim/model.safetensors")),
    (crate::model::checkpoint::TOKENIZER_FILE, include_bytes!("../assets/critics/sim/tokenizer.json")),
    (crate::model::checkpoint::NORM_STATS_FILE, include_bytes!("../assets/critics/sim/norm_stats.json")),
];

impl Builtin {
    /// Where the checkpoint lives under the system temp directory (nothing is written: see [`Self::dir`]).
    pub fn path(self) -> std::path::PathBuf {
        let name = match self {
            Builtin::Demo => format!("seeq-demo-{}-{DEMO_SEED:x}", env!("CARGO_PKG_VERSION")),
            Builtin::Sim => format!("seeq-{}", self.version()),
        };
        std::env::temp_dir().join(name)
    }

    /// The checkpoint directory, materialised once at [`Self::path`] so that it loads through the same path as
    /// any other checkpoint. Concurrent starts agree on one complete copy.
    pub fn dir(self) -> Result<std::path::PathBuf> {
        let dir = self.path();
        if dir.join(CONFIG_FILE).is_file() {
            return Ok(dir);
        }
        let written = match self {
            Builtin::Demo => {
                let random = RandomCheckpoint::new(Preset::Demo, DEMO_SEED)?;
                crate::durable::create_dir(&dir, |staging| write_files(staging, &random.contents()))
            }
            Builtin::Sim => crate::durable::create_dir(&dir, |staging| {
                SIM_CRITIC.iter().try_for_each(|(name, bytes)| std::fs::write(staging.join(name), bytes))?;
                Ok(())
            }),
        };
        written.map_err(|e| Error::checkpoint(&dir, format!("writing the built-in {self:?} checkpoint: {e:#}")))?;
        Ok(dir)
    }

    /// The version it is served under: `demo-<seed>`, `sim-<first 8 bytes of its files' SHA-256>` (hashed once).
    pub fn version(self) -> String {
        static SIM_VERSION: std::sync::OnceLock<String> = std::sync::OnceLock::new();
        match self {
            Builtin::Demo => format!("demo-{DEMO_SEED:x}"),
            Builtin::Sim => SIM_VERSION
                .get_or_init(|| {
                    use sha2::Digest;
                    let mut hash = sha2::Sha256::new();
                    SIM_CRITIC.iter().for_each(|(_, bytes)| hash.update(bytes));
                    let digest = hash.finalize();
                    format!("sim-{}", digest[..8].iter().map(|b| format!("{b:02x}")).collect::<String>())
                })
                .clone(),
        }
    }

    /// The built-in checkpoint materialised at `dir`, if it is one.
    pub fn at(dir: &Path) -> Option<Builtin> {
        [Builtin::Demo, Builtin::Sim].into_iter().find(|b| b.path() == dir)
    }
}

/// The built-in demo checkpoint's directory ([`Builtin::dir`]).
pub fn builtin_demo_dir() -> Result<std::path::PathBuf> {
    Builtin::Demo.dir()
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

    #[test]
    fn the_sim_tokenizer_has_a_token_per_word_and_still_encodes_anything() {
        let tokenizer = Preset::Sim.tokenizer().unwrap();
        let encode = |s: &str| tokenizer.encode_fast(s, false).unwrap().get_ids().to_vec();
        let subtask = "place the yellow block in the green tray";
        assert_eq!(encode(subtask).len(), 8, "one token per word");
        let task = "put the red block in the blue tray, then the green block in the red tray";
        assert_eq!(encode(task).len(), 17, "{:?}", tokenizer.encode_fast(task, false).unwrap().get_tokens());
        for text in [subtask, task, "fold the towel, then 3 more"] {
            assert_eq!(tokenizer.decode(&encode(text), true).unwrap(), text);
        }
        assert_eq!(encode("\n").len(), 1);
        // The demo tokenizer is this one without the words: the same ids for everything it has.
        let demo = demo_tokenizer().unwrap();
        assert_eq!(demo.encode_fast("pick", false).unwrap().get_ids().len(), 4);
        assert!(tokenizer.get_vocab_size(true) > demo.get_vocab_size(true));
        for (token, id) in demo.get_vocab(true) {
            assert_eq!(tokenizer.token_to_id(&token), Some(id), "{token}");
        }
    }

    #[test]
    fn the_sim_preset_fits_the_sim_and_its_size_limit() {
        let cfg = Preset::Sim.config(Preset::Sim.tokenizer().unwrap().get_vocab_size(true));
        let task = seeq_sim::TaskConfig::default();
        assert_eq!(cfg.vision_config.image_size, task.image_size);
        assert_eq!(cfg.seeq.action_horizon, task.horizon);
        assert_eq!(cfg.seeq.camera_names, seeq_sim::Camera::ALL.map(|c| c.name()));
        // The longest subtask, in words, fits the decode budget.
        assert!(cfg.seeq.max_subtask_tokens >= 8);
        // Shipped in the repository: at most 20 MB of f32 weights.
        let params = crate::model::manifest::parameter_count(&cfg);
        assert!(params * 4 <= 20 << 20, "{params} parameters");
    }

    #[test]
    fn the_built_in_sim_critic_is_the_sim_preset_trained() {
        let dir = Builtin::Sim.dir().unwrap();
        let cfg: CheckpointConfig = serde_json::from_slice(&std::fs::read(dir.join(CONFIG_FILE)).unwrap()).unwrap();
        let preset = Preset::Sim.config(Preset::Sim.tokenizer().unwrap().get_vocab_size(true));
        assert_eq!(cfg.text_config, preset.text_config);
        assert_eq!(cfg.vision_config, preset.vision_config);
        assert_eq!(cfg.seeq.action_horizon, preset.seeq.action_horizon);
        assert!(!cfg.seeq.demo && cfg.seeq.trained.is_some(), "the shipped sim critic is a trained one");
        assert_eq!(Builtin::Sim.dir().unwrap(), dir, "materialised once");
        assert!(Builtin::Sim.version().starts_with("sim-") && Builtin::Sim.version().len() == 20);
    }

    fn demo_tokenizer_vocab() -> usize {
        demo_tokenizer().unwrap().get_vocab_size(true)
    }
}
