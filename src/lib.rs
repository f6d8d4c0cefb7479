//! seeq-serve: serving infrastructure for SeeQ critics.
//!
//! - [`model`]: the critic itself (candle), batched across robots.
//! - [`preprocess`]: requests -> validated model inputs.
//! - [`checkpoint`]: loading a checkpoint into a ready-to-run critic.

pub mod checkpoint;
pub mod cli;
pub mod demo;
pub mod error;
pub mod model;
pub mod preprocess;

pub use error::{Error, InputError, Result};
