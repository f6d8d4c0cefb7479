//! `seeq sim`: the product end to end on a simulated task (the `seeq-sim` crate: a seeded bimanual tabletop
//! task and a noisy scripted base policy).
//!
//! - [`record`]: rollouts of the base policy -> a LeRobot dataset with subtask annotations and cached
//!   candidates, which `seeq train` reads unchanged.
//! - [`eval`]: closed-loop success of the base policy against best-of-N steering through running `seeq serve`
//!   critics, over gRPC with the project's Rust client.
//!
//! A layer beside `train` and `server`: it uses the dataset writer and the client, never the server.

pub mod eval;
pub mod record;

use seeq_sim::{Camera, Chunk, World};

use crate::train::chunks::{delta_action, ACTION_DIM};

/// The task every `seeq sim` command runs: the crate's default.
pub fn task() -> seeq_sim::TaskConfig {
    seeq_sim::TaskConfig::default()
}

/// The camera images of `world`, in the critic's camera order: (name, RGB8 pixels).
pub fn camera_images(world: &World) -> Vec<(&'static str, Vec<u8>)> {
    Camera::ALL.iter().map(|&c| (c.name(), world.render(c).data)).collect()
}

/// A chunk of absolute targets as the critic's chunk-wise deltas from `state`, flattened `[step][dim]`.
pub fn chunk_deltas(chunk: &Chunk, state: &[f32; ACTION_DIM]) -> anyhow::Result<Vec<f32>> {
    let mut out = Vec::with_capacity(chunk.actions.len() * ACTION_DIM);
    for step in &chunk.actions {
        out.extend(delta_action(step, state)?);
    }
    Ok(out)
}
