//! The training worker: finetunes SeeQ critics with the paper's objectives on LeRobot v3.0 and v2.1 datasets (image or video cameras) and
//! pushes checkpoints to a running server.

pub mod chunks;
pub mod config;
pub mod dataset;
pub mod eval;
pub mod objective;
pub mod optim;
pub mod run_log;
pub mod synthetic;
pub mod tfevents;
pub mod trainer;
