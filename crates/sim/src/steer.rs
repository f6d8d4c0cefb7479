//! Choosers for `rollout`: the oracle (true quality by simulation) and two critic-like heuristics that use
//! only what the images show (object positions) and the chunk itself.

use crate::geom::*;
use crate::policy::{BasePolicy, Chunk};
use crate::rng::stream_rng;
use crate::world::{Goal, GraspQuality, Rest, World};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OracleConfig {
    /// Steps of noiseless base policy after the candidate's executed half chunk.
    pub lookahead_steps: usize,
    /// Each subtask completed t seconds into the look-ahead is worth discount^t.
    pub discount_per_s: f32,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig { lookahead_steps: 30, discount_per_s: 0.8 }
    }
}

/// First index of the highest score (ties to the lower index).
pub fn argmax(scores: &[f32]) -> usize {
    scores.iter().enumerate().fold(0, |best, (i, &s)| if s > scores[best] { i } else { best })
}

/// True quality of each candidate: clone the world, execute the candidate's first H/2 steps, continue with
/// the noiseless script for `lookahead_steps`, and sum discounted subtask completions plus the discounted
/// progress within the subtask that is active at the end. A sloppy grasp slips within the look-ahead, a
/// wrong placement must be undone in it, so both score low.
pub fn oracle_scores(world: &World, candidates: &[Chunk], oc: &OracleConfig) -> Vec<f32> {
    let cfg = world.config();
    let guide = BasePolicy::noiseless(cfg);
    let every = cfg.replan_every();
    let gamma = oc.discount_per_s.powf(cfg.dt());
    candidates
        .iter()
        .map(|cand| {
            let mut w = world.clone();
            // The noiseless script draws but ignores its randomness.
            let mut rng = stream_rng(0, 7);
            let mut score = 0.0f32;
            let mut disc = 1.0f32;
            let mut plan: Vec<[f32; 14]> = cand.actions[..every.min(cand.actions.len())].to_vec();
            let total = plan.len() + oc.lookahead_steps;
            let mut t = 0;
            while t < total && !w.done() {
                if plan.is_empty() {
                    plan = guide.propose(&w, &mut rng).actions[..every].to_vec();
                }
                let before = w.completed_subtasks();
                w.step(&plan.remove(0));
                t += 1;
                disc *= gamma;
                score += disc * (w.completed_subtasks() - before) as f32;
            }
            if !w.success() {
                score += disc * subtask_progress(&w);
            }
            score
        })
        .collect()
}

/// Shaped progress in [0, 1) within the active subtask, from the true state (grasp quality included).
pub fn subtask_progress(w: &World) -> f32 {
    let Some(goal) = w.active_goal() else { return 0.0 };
    let b = goal.block();
    let block = w.blocks()[b];
    let arm = w.arms()[w.arm_for_block(b)];
    let held = arm.held.filter(|h| h.block == b);
    let closeness = |d: f32| 1.0 - (d / 0.5).min(1.0);
    match goal {
        Goal::Pick { .. } => match held {
            Some(h) if h.quality == GraspQuality::Firm => {
                0.8 + 0.1 * ((block.pos[2] - h.grasp_z) / PICK_LIFT).clamp(0.0, 1.0)
            }
            Some(_) => 0.3,
            None => 0.5 * closeness(dist(arm.pos, block.pos)) * if arm.grip < 0.5 { 1.0 } else { 0.8 },
        },
        Goal::Place { tray, .. } => {
            let c = w.trays()[tray].center;
            match held {
                Some(h) if h.quality == GraspQuality::Firm => {
                    0.5 + 0.4 * closeness(dist_xy(block.pos, [c[0], c[1], 0.0]))
                }
                Some(_) => 0.2,
                None if matches!(block.rest, Rest::Tray(_)) => 0.0,
                None => 0.1 * closeness(dist(arm.pos, block.pos)),
            }
        }
    }
}

/// The working arm's commitment point in a candidate: where it closes the gripper (picking) or opens it
/// (placing) within the chunk, else where the chunk ends; for a place, shifted by the held block's offset to
/// where the block would land. The flag says whether the chunk commits.
fn commit_point(w: &World, cand: &Chunk, goal: Goal) -> (V3, bool) {
    let arm = w.arm_for_block(goal.block());
    let a = w.arms()[arm];
    let g = |t: usize| cand.actions[t][arm * 7 + 6];
    let p = |t: usize| [cand.actions[t][arm * 7], cand.actions[t][arm * 7 + 1], cand.actions[t][arm * 7 + 2]];
    let n = cand.actions.len();
    let held = a.held.filter(|h| h.block == goal.block());
    let closing = held.is_none();
    let mut prev = a.grip;
    let commit = (0..n).find(|&t| {
        let before = std::mem::replace(&mut prev, g(t));
        if closing {
            before < 0.5 && g(t) >= 0.5
        } else {
            before >= 0.5 && g(t) < 0.5
        }
    });
    let point = p(commit.unwrap_or(n - 1));
    (held.map_or(point, |h| add(point, h.offset)), commit.is_some())
}

/// Minus the xy distance from each candidate's commitment point to the right target (block centre before
/// the grasp, tray centre while carrying): precise chunks first.
pub fn endpoint_scores(w: &World, candidates: &[Chunk]) -> Vec<f32> {
    let Some(goal) = w.active_goal() else { return vec![0.0; candidates.len()] };
    candidates.iter().map(|c| -dist_xy(commit_point(w, c, goal).0, target_of(w, goal))).collect()
}

fn target_of(w: &World, goal: Goal) -> V3 {
    let arm = w.arms()[w.arm_for_block(goal.block())];
    if arm.held.is_some_and(|h| h.block == goal.block()) {
        let c = w.trays()[goal.tray()].center;
        [c[0], c[1], 0.0]
    } else {
        w.blocks()[goal.block()].pos
    }
}

/// Obviously bad candidates, the gross errors one can see at a glance: the commitment point is nearer another
/// block/tray than the right one (a wrong target); the chunk closes the gripper off the block's footprint or
/// releases the block off the tray's (a certain miss); or the working arm barely moves while other
/// candidates do (hesitation).
pub fn obviously_bad(w: &World, candidates: &[Chunk]) -> Vec<bool> {
    let Some(goal) = w.active_goal() else { return vec![false; candidates.len()] };
    let every = w.config().replan_every();
    let arm = w.arm_for_block(goal.block());
    let holding = w.arms()[arm].held.is_some_and(|h| h.block == goal.block());
    let path = |c: &Chunk| {
        let mut prev = w.arms()[arm].pos;
        let mut len = 0.0;
        for a in &c.actions[..every.min(c.actions.len())] {
            let p = [a[arm * 7], a[arm * 7 + 1], a[arm * 7 + 2]];
            len += dist(prev, p);
            prev = p;
        }
        len
    };
    let paths: Vec<f32> = candidates.iter().map(path).collect();
    let longest = paths.iter().copied().fold(0.0, f32::max);
    let right = target_of(w, goal);
    candidates
        .iter()
        .zip(&paths)
        .map(|(c, &len)| {
            let (p, commits) = commit_point(w, c, goal);
            let d_right = dist_xy(p, right);
            let footprint = if holding { TRAY_HALF } else { BLOCK_HALF };
            let off = (p[0] - right[0]).abs().max((p[1] - right[1]).abs()) > footprint;
            let wrong = if holding {
                w.trays()
                    .iter()
                    .enumerate()
                    .any(|(k, t)| k != goal.tray() && dist_xy(p, [t.center[0], t.center[1], 0.0]) < d_right)
            } else {
                w.blocks().iter().enumerate().any(|(j, b)| {
                    j != goal.block() && !b.locked && !matches!(b.rest, Rest::Held(_)) && dist_xy(p, b.pos) < d_right
                })
            };
            let hesitant = longest > 0.02 && len < 0.35 * longest;
            wrong || hesitant || (commits && off)
        })
        .collect()
}

/// Chooser: the first candidate that is not obviously bad (candidates are i.i.d., so this is a random
/// acceptable one), else the first.
pub fn choose_avoid_bad(w: &World, candidates: &[Chunk]) -> usize {
    obviously_bad(w, candidates).iter().position(|b| !b).unwrap_or(0)
}

pub fn choose_endpoint(w: &World, candidates: &[Chunk]) -> usize {
    argmax(&endpoint_scores(w, candidates))
}

pub fn choose_oracle(w: &World, candidates: &[Chunk], oc: &OracleConfig) -> usize {
    argmax(&oracle_scores(w, candidates, oc))
}
