//! Helpers to drive the world by hand.
#![allow(dead_code)]

use seeq_sim::world::{Event, PlaceStep};
use seeq_sim::{Color, Layout, TaskConfig, World};

/// The current state with one arm's position and grip replaced: a target for that arm, the other holds.
pub fn target(w: &World, arm: usize, pos: [f32; 3], grip: f32) -> [f32; 14] {
    let mut a = w.state();
    a[arm * 7..arm * 7 + 3].copy_from_slice(&pos);
    a[arm * 7 + 6] = grip;
    a
}

/// Step toward `pos`/`grip` until reached (or `max` steps); returns every event on the way.
pub fn drive(w: &mut World, arm: usize, pos: [f32; 3], grip: f32, max: usize) -> Vec<Event> {
    let mut events = Vec::new();
    for _ in 0..max {
        let s = w.state();
        let reached = (0..3).all(|k| (s[arm * 7 + k] - pos[k]).abs() < 1e-6) && (s[arm * 7 + 6] - grip).abs() < 1e-6;
        if reached {
            break;
        }
        let a = target(w, arm, pos, grip);
        w.step(&a);
        events.extend_from_slice(w.events());
    }
    events
}

/// Hold everything still for `n` steps; returns the events with their step offsets.
pub fn hold(w: &mut World, n: usize) -> Vec<(usize, Event)> {
    let mut out = Vec::new();
    for i in 0..n {
        let a = w.state();
        w.step(&a);
        out.extend(w.events().iter().map(|e| (i, *e)));
    }
    out
}

/// A red block right of centre (worked by the right arm), a second green block, a blue and a yellow tray;
/// steps: red -> blue, green -> yellow.
pub fn two_step_layout() -> Layout {
    Layout {
        blocks: vec![(Color::Red, [0.15, 0.05]), (Color::Green, [-0.15, -0.05])],
        trays: vec![(Color::Blue, [-0.15, 0.18]), (Color::Yellow, [0.15, 0.2])],
        steps: vec![PlaceStep { block: 0, tray: 0 }, PlaceStep { block: 1, tray: 1 }],
    }
}

pub fn world(layout: Layout) -> World {
    World::from_layout(layout, &TaskConfig::default(), 7)
}
