//! Rust client of the SeeQ critic served by `seeq serve`.
//!
//! [`proto`] is the tonic client and the messages, generated at build time from the repository's
//! `proto/seeq/v1/critic.proto`. [`CriticClient`] wraps it: deadlines per call (retries included), retries
//! with backoff on UNAVAILABLE only, TLS, bearer tokens, and [`ClientError`], one variant per status code
//! that a robot handles, carrying the server's message.
//!
//! ```no_run
//! # async fn run() -> Result<(), seeq_client::ClientError> {
//! use seeq_client::{CameraImage, Candidates, ClientOptions, CriticClient, Observation, ScoreOptions};
//! let critic = CriticClient::connect("127.0.0.1:50051", ClientOptions::default()).await?;
//! let rgb = vec![0u8; 224 * 224 * 3];
//! let obs = Observation::new("fold the towel")
//!     .embodiment("bimanual_eef")
//!     .image(CameraImage::raw("base_0_rgb", 224, 224, rgb)?);
//! let candidates = Candidates::new(8, 60, 14, vec![0.0; 8 * 60 * 14])?;
//! let scored = critic.score(&obs, &candidates, &ScoreOptions::default()).await?;
//! let best_chunk = candidates.chunk(scored.best_index);
//! # let _ = best_chunk; Ok(()) }
//! ```

mod client;
mod error;
mod types;

pub use client::{ClientOptions, CriticClient, RetryPolicy, TlsOptions};
pub use error::ClientError;
pub use types::{
    ActionSpace, CameraImage, Candidates, DecodeResult, ImageData, ModelInfo, Observation, ScoreOptions, ScoreResult,
};

/// The generated code.
pub mod proto {
    pub mod v1 {
        tonic::include_proto!("seeq.v1");
    }

    /// The encoded FileDescriptorSet of the protos (for reflection-based tooling, e.g. JSON mapping).
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/seeq_descriptor.bin"));
}
