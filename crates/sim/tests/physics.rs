//! Kinematics, grasp tolerance bands, slips, releases and wrong placements.

mod common;

use common::*;
use seeq_sim::geom::*;
use seeq_sim::world::{Event, GraspQuality, Rest, RIGHT};
use seeq_sim::{TaskConfig, World};

#[test]
fn tracking_respects_velocity_limits() {
    let cfg = TaskConfig::default();
    let mut w = world(two_step_layout());
    let s0 = w.state();
    let mut a = s0;
    a[0] += 1.0; // far beyond one step: clamped by the workspace, then by the speed limit
    a[1] += 0.5;
    a[3] = 1.0; // roll
    a[5] = -3.0; // yaw, the short way round is positive (-3.0 + 2pi)... either way at most one step
    a[6] = 1.0;
    w.step(&a);
    let s1 = w.state();
    let moved = dist([s1[0], s1[1], s1[2]], [s0[0], s0[1], s0[2]]);
    assert!((moved - cfg.max_linear_speed * cfg.dt()).abs() < 1e-5, "moved {moved}");
    // Direction: toward the (workspace-clamped) target.
    let goal = clamp_to_workspace([a[0], a[1], a[2]]);
    let d = sub(goal, [s0[0], s0[1], s0[2]]);
    let m = sub([s1[0], s1[1], s1[2]], [s0[0], s0[1], s0[2]]);
    let cos = (d[0] * m[0] + d[1] * m[1] + d[2] * m[2]) / (norm(d) * norm(m));
    assert!(cos > 0.9999, "direction cos {cos}");
    let max_ang = cfg.max_angular_speed * cfg.dt();
    assert!((s1[3] - max_ang).abs() < 1e-5, "roll {}", s1[3]);
    assert!((s1[5].abs() - max_ang).abs() < 1e-5, "yaw {}", s1[5]);
    assert!((s1[6] - cfg.max_grip_speed * cfg.dt()).abs() < 1e-5, "grip {}", s1[6]);
    // The right arm was told to stay and stayed.
    assert_eq!(&s1[7..], &s0[7..]);
    // A target within one step is reached exactly.
    let mut b = w.state();
    b[9] -= 0.01;
    w.step(&b);
    assert!((w.state()[9] - b[9]).abs() < 1e-7);
}

#[test]
fn non_finite_actions_hold_the_pose() {
    let mut w = world(two_step_layout());
    let s0 = w.state();
    w.step(&[f32::NAN; 14]);
    assert_eq!(w.state(), s0);
}

/// Open gripper at `offset` from the red block's centre, then close; the grasp outcome.
fn grasp_at(offset: [f32; 3]) -> (World, Option<Event>) {
    let mut w = world(two_step_layout());
    let b = w.blocks()[0].pos;
    let p = add(b, offset);
    drive(&mut w, RIGHT, [p[0], p[1], p[2] + 0.05], 0.0, 100); // from above
    drive(&mut w, RIGHT, p, 0.0, 100);
    let ev =
        drive(&mut w, RIGHT, p, 1.0, 20).into_iter().find(|e| matches!(e, Event::Grasp { .. } | Event::Miss { .. }));
    (w, ev)
}

#[test]
fn grasp_tolerance_bands_on_the_table() {
    let t = TaskConfig::default().table_grasp;
    let firm = |e: Option<Event>| matches!(e, Some(Event::Grasp { quality: GraspQuality::Firm, .. }));
    let sloppy = |e: Option<Event>| matches!(e, Some(Event::Grasp { quality: GraspQuality::Sloppy, .. }));
    let miss = |e: Option<Event>| matches!(e, Some(Event::Miss { .. }));
    assert!(firm(grasp_at([0.0, 0.0, 0.0]).1));
    assert!(firm(grasp_at([0.7 * t.firm_xy, 0.0, 0.0]).1));
    assert!(firm(grasp_at([0.0, -0.7 * t.firm_xy, 0.7 * t.firm_z]).1));
    let mid = 0.5 * (t.firm_xy + t.sloppy_xy);
    assert!(sloppy(grasp_at([mid, 0.0, 0.0]).1));
    assert!(sloppy(grasp_at([0.0, 0.0, 0.5 * (t.firm_z + t.sloppy_z)]).1));
    assert!(miss(grasp_at([1.3 * t.sloppy_xy, 0.0, 0.0]).1));
    assert!(miss(grasp_at([0.0, 0.0, 1.3 * t.sloppy_z]).1));
    // Closing in the air, far from everything.
    let mut w = world(two_step_layout());
    let ev = drive(&mut w, RIGHT, [0.3, -0.3, 0.2], 1.0, 100);
    assert!(ev.contains(&Event::Miss { arm: RIGHT }));
    assert!(w.arms()[RIGHT].held.is_none());
}

#[test]
fn held_block_moves_with_the_gripper_and_firm_grasps_do_not_slip() {
    let (mut w, ev) = grasp_at([0.004, 0.0, 0.0]);
    assert!(matches!(ev, Some(Event::Grasp { quality: GraspQuality::Firm, .. })));
    let p = w.arms()[RIGHT].pos;
    drive(&mut w, RIGHT, [p[0], p[1], 0.15], 1.0, 100);
    let events = hold(&mut w, 60);
    assert!(events.iter().all(|(_, e)| !matches!(e, Event::Slip { .. })), "{events:?}");
    let arm = w.arms()[RIGHT];
    let block = w.blocks()[0];
    assert_eq!(block.rest, Rest::Held(RIGHT));
    // The off-centre grasp carries the block off-centre.
    assert!((block.pos[0] - (arm.pos[0] - 0.004)).abs() < 1e-5 && (block.pos[2] - arm.pos[2]).abs() < 1e-5);
}

#[test]
fn sloppy_grasps_slip_within_the_configured_window_and_drop_in_place() {
    let cfg = TaskConfig::default();
    let mid = 0.5 * (cfg.table_grasp.firm_xy + cfg.table_grasp.sloppy_xy);
    let lo = (cfg.slip_after_s[0] * cfg.fps).round() as usize;
    let hi = (cfg.slip_after_s[1] * cfg.fps).round() as usize;
    let mut delays = Vec::new();
    for seed in 0..12 {
        let mut w = World::from_layout(two_step_layout(), &cfg, seed);
        let b = w.blocks()[0].pos;
        let p = [b[0] + mid, b[1], b[2]];
        drive(&mut w, RIGHT, [p[0], p[1], 0.1], 0.0, 100);
        drive(&mut w, RIGHT, p, 0.0, 100);
        // Close; once grasped, lift and drift left so the drop point differs from the pick point.
        let mut grasped_at = None;
        let mut slipped = None;
        for i in 0..60 {
            let goal = if grasped_at.is_some() { [p[0] - 0.05, p[1], 0.1] } else { p };
            let a = target(&w, RIGHT, goal, 1.0);
            w.step(&a);
            for e in w.events() {
                match *e {
                    Event::Grasp { quality, .. } => {
                        assert_eq!(quality, GraspQuality::Sloppy);
                        grasped_at = Some(i);
                    }
                    Event::Slip { block, landed, .. } => slipped = Some((i, block, landed)),
                    _ => {}
                }
            }
            if slipped.is_some() {
                break;
            }
        }
        let g = grasped_at.expect("grasped");
        let (s, block, landed) = slipped.expect("a sloppy grasp slips");
        assert_eq!(landed, Rest::Table);
        let bp = w.blocks()[block].pos;
        let ee = w.arms()[RIGHT].pos;
        assert!((bp[0] - (ee[0] - mid)).abs() < 1e-5 && (bp[2] - BLOCK_TABLE_Z).abs() < 1e-6, "drops straight down");
        assert!(w.arms()[RIGHT].held.is_none());
        let delay = s - g;
        assert!((lo..=hi).contains(&delay), "slip after {delay} steps, window {lo}..={hi}");
        delays.push(delay);
    }
    delays.sort();
    delays.dedup();
    assert!(delays.len() > 2, "the hold time is drawn, not fixed: {delays:?}");
}

/// Grasp the red block precisely and carry it over tray `k` at release height.
fn carry_red_over(w: &mut World, k: usize) {
    let b = w.blocks()[0].pos;
    drive(w, RIGHT, [b[0], b[1], 0.1], 0.0, 100);
    drive(w, RIGHT, b, 0.0, 100);
    drive(w, RIGHT, b, 1.0, 20);
    assert!(w.arms()[RIGHT].held.is_some());
    let c = w.trays()[k].center;
    drive(w, RIGHT, [b[0], b[1], CARRY_Z], 1.0, 100);
    drive(w, RIGHT, [c[0], c[1], CARRY_Z], 1.0, 100);
    drive(w, RIGHT, [c[0], c[1], RELEASE_BLOCK_Z], 1.0, 100);
}

#[test]
fn releasing_over_the_right_tray_places_and_locks_the_block() {
    let mut w = world(two_step_layout());
    carry_red_over(&mut w, 0);
    assert_eq!(w.active_subtask(), Some(1));
    let c = w.trays()[0].center;
    let ev = drive(&mut w, RIGHT, [c[0], c[1], RELEASE_BLOCK_Z], 0.0, 20);
    assert!(ev.contains(&Event::Release { arm: RIGHT, block: 0, landed: Rest::Tray(0) }), "{ev:?}");
    assert!(ev.contains(&Event::SubtaskDone { index: 1 }));
    let b = w.blocks()[0];
    assert!(b.locked && (b.pos[2] - BLOCK_TRAY_Z).abs() < 1e-6);
    // A placed block is done: closing on it again grasps nothing.
    drive(&mut w, RIGHT, b.pos, 0.0, 100);
    let ev = drive(&mut w, RIGHT, b.pos, 1.0, 20);
    assert!(ev.contains(&Event::Miss { arm: RIGHT }), "{ev:?}");
}

#[test]
fn wrong_placement_must_be_undone_with_a_more_precise_grasp() {
    let cfg = TaskConfig::default();
    let mut w = world(two_step_layout());
    carry_red_over(&mut w, 1);
    let c1 = w.trays()[1].center;
    let ev = drive(&mut w, RIGHT, [c1[0], c1[1], RELEASE_BLOCK_Z], 0.0, 20);
    assert!(ev.contains(&Event::Release { arm: RIGHT, block: 0, landed: Rest::Tray(1) }), "{ev:?}");
    // Still the place subtask; the block sits deeper and needs the tray tolerance.
    assert_eq!(w.active_subtask(), Some(1));
    let b = w.blocks()[0];
    assert_eq!(b.rest, Rest::Tray(1));
    assert!(!b.locked && (b.pos[2] - BLOCK_TRAY_Z).abs() < 1e-6);
    assert_eq!(w.grasp_tolerance(0), cfg.tray_grasp);
    // An offset that is firm on the table is only sloppy in the tray.
    let e = 0.5 * (cfg.tray_grasp.firm_xy + cfg.table_grasp.firm_xy);
    assert!(e > cfg.tray_grasp.firm_xy && e < cfg.table_grasp.firm_xy);
    let mut probe = w.clone();
    let p = [b.pos[0] + e, b.pos[1], b.pos[2]];
    drive(&mut probe, RIGHT, [p[0], p[1], 0.1], 0.0, 100);
    drive(&mut probe, RIGHT, p, 0.0, 100);
    let ev = drive(&mut probe, RIGHT, p, 1.0, 20);
    assert!(ev.iter().any(|e| matches!(e, Event::Grasp { quality: GraspQuality::Sloppy, .. })), "{ev:?}");
    // A precise grasp takes it out; carried to the right tray, the step is done.
    drive(&mut w, RIGHT, [b.pos[0], b.pos[1], 0.1], 0.0, 100);
    drive(&mut w, RIGHT, b.pos, 0.0, 100);
    let ev = drive(&mut w, RIGHT, b.pos, 1.0, 20);
    assert!(ev.iter().any(|e| matches!(e, Event::Grasp { quality: GraspQuality::Firm, .. })), "{ev:?}");
    let c0 = w.trays()[0].center;
    drive(&mut w, RIGHT, [b.pos[0], b.pos[1], CARRY_Z], 1.0, 100);
    drive(&mut w, RIGHT, [c0[0], c0[1], CARRY_Z], 1.0, 100);
    let ev = drive(&mut w, RIGHT, [c0[0], c0[1], CARRY_Z], 0.0, 20);
    assert!(ev.contains(&Event::Release { arm: RIGHT, block: 0, landed: Rest::Tray(0) }), "{ev:?}");
    assert_eq!(w.active_subtask(), Some(2));
}

#[test]
fn releasing_beside_a_tray_drops_the_block_on_the_table() {
    let mut w = world(two_step_layout());
    carry_red_over(&mut w, 0);
    let c = w.trays()[0].center;
    let beside = [c[0] + TRAY_HALF + 0.02, c[1], RELEASE_BLOCK_Z];
    drive(&mut w, RIGHT, beside, 1.0, 20);
    let ev = drive(&mut w, RIGHT, beside, 0.0, 20);
    assert!(ev.contains(&Event::Release { arm: RIGHT, block: 0, landed: Rest::Table }), "{ev:?}");
    assert_eq!(w.active_subtask(), Some(1));
    assert!((w.blocks()[0].pos[2] - BLOCK_TABLE_Z).abs() < 1e-6);
}

#[test]
fn the_episode_ends_at_the_time_limit() {
    let cfg = TaskConfig::default();
    let mut w = world(two_step_layout());
    let limit = cfg.max_steps(2);
    assert_eq!(limit as f32, (2.0 * cfg.time_per_step_s * cfg.fps).round());
    for _ in 0..limit {
        assert!(!w.done());
        let a = w.state();
        w.step(&a);
    }
    assert!(w.done() && !w.success());
    let s = w.state();
    let mut a = s;
    a[0] += 0.1;
    w.step(&a);
    assert_eq!(w.state(), s, "a finished episode does not move");
    assert_eq!(w.step_count(), limit);
}
