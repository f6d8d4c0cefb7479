//! seeq-serve: serving infrastructure for SeeQ critics.
//!
//! - [`model`]: the critic itself (candle), batched across robots.
//! - [`preprocess`]: requests -> validated model inputs.
//! - [`checkpoint`]: loading a checkpoint into a ready-to-run critic.
//! - [`engine`]: queue, batcher and the backend thread that owns the compute.
//! - [`server`]: the tonic services, auth, metrics and the `serve` entry point.

pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod demo;
pub mod engine;
pub mod error;
pub mod model;
pub mod preprocess;
pub mod proto;
pub mod server;
pub mod train;

pub use error::{Error, InputError, Result};
