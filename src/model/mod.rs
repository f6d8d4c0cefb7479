//! The SeeQ critic on candle: SigLIP + projector, a Gemma decoder with explicit positions and masks, a
//! shareable KV cache, and the SeeQ heads. Knows nothing of gRPC, tokio or tokenizers.

pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod gemma;
pub mod layout;
pub mod manifest;
mod ops;
pub mod siglip;

pub use ops::Weights;

pub use checkpoint::CheckpointFiles;
pub use config::{CheckpointConfig, SeeqConfig, TextConfig, VisionConfig};
pub use critic::{
    best_index, Candidates, Critic, CriticInput, CriticOutput, Interval, PassBatching, Passes, Prefix, SpecialTokens,
    TensorPrefixes,
};
