//! seeq-serve: serving infrastructure for SeeQ critics.
//!
//! Layers, each importing only from the ones above it in this list (ARCHITECTURE.md has the picture):
//! - [`model`]: the critic itself (candle), batched across robots, and the checkpoint format.
//! - [`preprocess`]: requests -> validated model inputs.
//! - [`load`]: the one checkpoint loader (files, config, preprocessor, weights).
//! - [`engine`]: admission, queue, batcher and the backend thread that owns the compute.
//! - [`push`]: the checkpoint push protocol, shared by the server and the trainer.
//! - [`server`]: the tonic services, auth, metrics and the `serve` entry point.
//! - [`train`]: the training worker (beside `server`, never importing it).
//! - [`sim`]: the simulated task's recorder and closed-loop evaluation (beside `server`: it uses `train`'s
//!   dataset writer and the client).
//! - [`cli`]: the `seeq` subcommands.
//!
//! Leaf utilities any layer may use: [`allocator`] (malloc settings for `main`), [`durable`] (atomic, fsynced
//! writes), [`error`], [`config`] (layered config), [`proto`] (generated gRPC code), [`demo`] (the built-in demo
//! checkpoint), [`plot`] (PNG charts).

pub mod allocator;
pub mod cli;
pub mod config;
pub mod demo;
pub mod durable;
pub mod engine;
pub mod error;
pub mod load;
pub mod model;
pub mod plot;
pub mod preprocess;
pub mod proto;
pub mod push;
pub mod server;
pub mod sim;
pub mod train;

pub use error::{Error, InputError, Result};
