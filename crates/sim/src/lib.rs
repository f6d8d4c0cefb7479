//! `seeq-sim`: a deterministic, seeded, pure-Rust simulated bimanual tabletop task for SeeQ steering
//! experiments, with a noisy scripted base policy whose failures a critic can see.
//!
//! - [`World`]: two kinematic EEs with grippers, 2-4 blocks, 2-3 trays, an instruction of 2-3
//!   pick-and-place steps (4 or 6 subtasks). Actions are absolute 14-D targets, tracked with velocity limits.
//! - [`World::render`]: `base_0_rgb`, `left_wrist_0_rgb`, `right_wrist_0_rgb` as flat-shaded RGB8 images.
//! - [`BasePolicy`]: proposes H-step chunks from the true state; N draws at one state differ.
//! - [`rollout`]: the replan-every-H/2 loop with a pluggable chooser, recording frames.
//! - [`steer`]: the oracle and heuristic choosers; [`stats`]: the Wilson interval of success tables.

pub mod config;
pub mod geom;
pub mod policy;
pub mod render;
pub mod rng;
pub mod rollout;
pub mod stats;
pub mod steer;
pub mod world;

pub use config::{GraspTolerance, NoiseConfig, TaskConfig};
pub use policy::{BasePolicy, Chunk};
pub use render::{Camera, Rgb8Image};
pub use rollout::{rollout, rollout_world, Episode, Frame, RolloutOptions};
pub use world::{vocabulary, Color, Goal, Layout, PlaceStep, World};
