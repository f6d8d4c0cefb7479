//! The noisy scripted base policy. It reads the true state, decides each arm's role (work the active
//! subtask, put down a wrongly held block, or wait at home), draws its noise for the chunk, then plans the
//! chunk by running its script on an internal copy of the arm kinematics for H steps, so every target in the
//! chunk is reachable within the velocity limits. It does not know grasp quality: it learns of slips and
//! misses only from the state at the next replan.

use rand::Rng;

use crate::config::{NoiseConfig, TaskConfig};
use crate::geom::*;
use crate::rng::{normal, uniform};
use crate::world::{Goal, Rest, World};

/// H steps of absolute 14-D targets (the action layout of `World::state`).
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub actions: Vec<[f32; 14]>,
    /// What the policy drew for this chunk. Diagnostics and tests only: a critic must not see it.
    pub meta: ChunkMeta,
}

impl std::ops::Index<usize> for Chunk {
    type Output = [f32; 14];
    fn index(&self, t: usize) -> &[f32; 14] {
        &self.actions[t]
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ChunkMeta {
    pub arms: [ArmMeta; 2],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Role {
    #[default]
    Home,
    /// Lower and release a block that is not the active subtask's.
    DropHeld,
    /// Pick (if not holding) and place the active subtask's block.
    Work,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ArmMeta {
    pub role: Role,
    /// The block / tray this chunk aims for (None when not working).
    pub target_block: Option<usize>,
    pub target_tray: Option<usize>,
    /// The chunk aims for a block or tray other than the active subtask's.
    pub wrong_target: bool,
    /// Speed factor (< 1 when hesitating).
    pub speed: f32,
    pub grasp_offset: V3,
    pub release_offset: [f32; 2],
}

/// One chunk's random draws for one arm; always the same number of draws, whatever the state.
struct Draws {
    grasp_bad: f32,
    grasp_n: V3,
    release_bad: f32,
    release_n: [f32; 2],
    wrong: f32,
    wrong_pick: f32,
    hesitate: f32,
    hesitate_speed: f32,
    rpy_n: V3,
}

impl Draws {
    fn new<R: Rng + ?Sized>(rng: &mut R) -> Draws {
        Draws {
            grasp_bad: uniform(rng),
            grasp_n: [normal(rng), normal(rng), normal(rng)],
            release_bad: uniform(rng),
            release_n: [normal(rng), normal(rng)],
            wrong: uniform(rng),
            wrong_pick: uniform(rng),
            hesitate: uniform(rng),
            hesitate_speed: uniform(rng),
            rpy_n: [normal(rng), normal(rng), normal(rng)],
        }
    }
}

/// An in-progress release or close is finished in place when the current spot is within this of what the
/// new chunk intends (xy, m); otherwise every replan's fresh noise would make the arm dither.
const COMMIT_RADIUS: f32 = 0.025;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    Reach,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Open,
    Retreat,
    Reopen,
    LowerHere,
    OpenHere,
    Home,
}

#[derive(Debug, Clone)]
pub struct BasePolicy {
    cfg: TaskConfig,
    noise: NoiseConfig,
}

impl BasePolicy {
    /// The base policy with the task's noise.
    pub fn new(cfg: &TaskConfig) -> Self {
        BasePolicy { cfg: *cfg, noise: cfg.noise }
    }

    pub fn with_noise(cfg: &TaskConfig, noise: NoiseConfig) -> Self {
        BasePolicy { cfg: *cfg, noise }
    }

    /// The same script without noise.
    pub fn noiseless(cfg: &TaskConfig) -> Self {
        BasePolicy::with_noise(cfg, NoiseConfig::none())
    }

    pub fn propose_n<R: Rng + ?Sized>(&self, world: &World, n: usize, rng: &mut R) -> Vec<Chunk> {
        (0..n).map(|_| self.propose(world, rng)).collect()
    }

    /// One chunk of `horizon` absolute targets from the world's current state.
    pub fn propose<R: Rng + ?Sized>(&self, world: &World, rng: &mut R) -> Chunk {
        let draws = [Draws::new(rng), Draws::new(rng)];
        let h = self.cfg.horizon;
        let mut actions = vec![[0.0f32; 14]; h];
        let mut meta = ChunkMeta::default();
        for arm in 0..2 {
            let (plan, m) = self.plan_arm(world, arm, &draws[arm]);
            meta.arms[arm] = m;
            for (t, a) in plan.into_iter().enumerate() {
                actions[t][arm * 7..arm * 7 + 7].copy_from_slice(&a);
            }
        }
        Chunk { actions, meta }
    }

    fn plan_arm(&self, world: &World, arm: usize, d: &Draws) -> (Vec<[f32; 7]>, ArmMeta) {
        let n = &self.noise;
        let a = world.arms()[arm];
        let blocks = world.blocks();
        let trays = world.trays();
        let goal = world.active_goal();
        let held = a.held;
        let role = match (goal, held) {
            (g, Some(h)) if g.map(Goal::block) != Some(h.block) => Role::DropHeld,
            (Some(g), _) if world.arm_for_block(g.block()) == arm => Role::Work,
            _ => Role::Home,
        };
        let sigma = if d.grasp_bad < n.grasp_bad_prob { n.grasp_sigma_bad } else { n.grasp_sigma };
        let grasp_offset = [d.grasp_n[0] * sigma, d.grasp_n[1] * sigma, d.grasp_n[2] * sigma * n.grasp_z_scale];
        let rsigma = if d.release_bad < n.release_bad_prob { n.release_sigma_bad } else { n.release_sigma };
        let release_offset = [d.release_n[0] * rsigma, d.release_n[1] * rsigma];
        let speed = if d.hesitate < n.hesitate_prob {
            let [lo, hi] = n.hesitate_speed;
            lo + (hi - lo) * d.hesitate_speed
        } else {
            1.0
        };
        let rpy_target = d.rpy_n.map(|x| x * n.rpy_sigma);
        let mut meta = ArmMeta { role, speed, grasp_offset, release_offset, ..ArmMeta::default() };

        // Targets, with the wrong-target substitution: before grasping, another free block; while holding,
        // another tray. A distractor nearer than the right target makes the substitution likelier.
        let (mut block, mut tray) = goal.map_or((0, 0), |g| (g.block(), g.tray()));
        if role == Role::Work {
            if held.is_none() {
                let here = a.pos;
                let alts: Vec<usize> = (0..blocks.len())
                    .filter(|&j| j != block && !blocks[j].locked && !matches!(blocks[j].rest, Rest::Held(_)))
                    .collect();
                let d_alt = |j: usize| dist_xy(here, blocks[j].pos);
                if let Some(j) = self.substitute(&alts, d_alt, d_alt(block), d) {
                    block = j;
                    meta.wrong_target = true;
                }
            } else {
                let bp = blocks[block].pos;
                let alts: Vec<usize> = (0..trays.len()).filter(|&k| k != tray).collect();
                let d_alt = |k: usize| dist_xy(bp, [trays[k].center[0], trays[k].center[1], 0.0]);
                if let Some(k) = self.substitute(&alts, d_alt, d_alt(tray), d) {
                    tray = k;
                    meta.wrong_target = true;
                }
            }
            meta.target_block = Some(block);
            meta.target_tray = Some(tray);
        }

        let target_block = blocks[block];
        let mut grasp = add(target_block.pos, grasp_offset);
        let hover_z = target_block.pos[2] + BLOCK_HALF + HOVER_CLEARANCE;
        let tray_center = trays.get(tray).map_or([0.0; 2], |t| t.center);
        // Where this chunk means the block to land.
        let mut landing = [tray_center[0] + release_offset[0], tray_center[1] + release_offset[1]];

        let mut pos = a.pos;
        let mut rpy = a.rpy;
        let mut grip = a.grip;
        // Believed offset of the held block (block centre minus grasp point).
        let mut held_offset: Option<V3> = held.map(|h| h.offset);
        let mut stage = match role {
            Role::Home => Stage::Home,
            Role::DropHeld => Stage::LowerHere,
            Role::Work => match held_offset {
                Some(_) if matches!(goal, Some(Goal::Pick { .. })) => Stage::Lift,
                Some(off) => {
                    let block_xy = [pos[0] + off[0], pos[1] + off[1]];
                    let gap = ((block_xy[0] - landing[0]).powi(2) + (block_xy[1] - landing[1]).powi(2)).sqrt();
                    if gap <= COMMIT_RADIUS && pos[2] <= CARRY_Z + 0.005 {
                        // Close enough to what this chunk intends: release here rather than re-aim.
                        landing = block_xy;
                        Stage::Lower
                    } else {
                        Stage::Carry
                    }
                }
                None if grip >= 0.5 => Stage::Reopen,
                None if grip > 0.05
                    && dist_xy(pos, target_block.pos) <= COMMIT_RADIUS
                    && (pos[2] - target_block.pos[2]).abs() <= 0.02 =>
                {
                    // A close already under way: finish it where it is.
                    grasp = pos;
                    Stage::Close
                }
                None => Stage::Reach,
            },
        };
        let release_point = |off: V3| [landing[0] - off[0], landing[1] - off[1], RELEASE_BLOCK_Z - off[2]];

        let dt = self.cfg.dt();
        let max_step = self.cfg.max_linear_speed * dt * speed;
        let max_grip = self.cfg.max_grip_speed * dt * speed;
        let max_ang = self.cfg.max_angular_speed * dt * speed;
        let mut out = Vec::with_capacity(self.cfg.horizon);
        for _ in 0..self.cfg.horizon {
            // Settle the stage for the current internal state (a few transitions can chain).
            for _ in 0..4 {
                let r = held_offset.map(release_point);
                let next = match stage {
                    Stage::Reach if dist_xy(pos, grasp) <= 0.02 => Stage::Descend,
                    Stage::Descend if dist(pos, grasp) <= 0.0025 => Stage::Close,
                    Stage::Close if grip >= 0.999 => {
                        held_offset = Some(sub(target_block.pos, pos));
                        Stage::Lift
                    }
                    Stage::Lift if pos[2] >= CARRY_Z - 0.0025 => Stage::Carry,
                    Stage::Carry if r.is_some_and(|r| dist_xy(pos, r) <= 0.01) => Stage::Lower,
                    Stage::Lower if r.is_some_and(|r| (pos[2] - r[2]).abs() <= 0.0025) => Stage::Open,
                    Stage::Open | Stage::OpenHere if grip <= 0.001 => {
                        held_offset = None;
                        Stage::Retreat
                    }
                    Stage::Reopen if grip <= 0.05 => Stage::Reach,
                    Stage::LowerHere if pos[2] <= DROP_BLOCK_Z - held_offset.map_or(0.0, |o| o[2]) + 0.0025 => {
                        Stage::OpenHere
                    }
                    s => s,
                };
                if next == stage {
                    break;
                }
                stage = next;
            }
            let off = held_offset.unwrap_or([0.0; 3]);
            let r = release_point(off);
            let (waypoint, grip_target) = match stage {
                Stage::Reach => ([grasp[0], grasp[1], hover_z], 0.0),
                Stage::Descend => (grasp, 0.0),
                Stage::Close => (grasp, 1.0),
                Stage::Lift => ([pos[0], pos[1], CARRY_Z], 1.0),
                Stage::Carry => ([r[0], r[1], CARRY_Z], 1.0),
                Stage::Lower => (r, 1.0),
                Stage::Open | Stage::Reopen | Stage::OpenHere => (pos, 0.0),
                Stage::Retreat => ([pos[0], pos[1], CARRY_Z], 0.0),
                Stage::LowerHere => ([pos[0], pos[1], DROP_BLOCK_Z - off[2]], 1.0),
                Stage::Home => (HOME[arm], 0.0),
            };
            pos = step_toward(pos, clamp_to_workspace(waypoint), max_step);
            grip += (grip_target - grip).clamp(-max_grip, max_grip);
            for k in 0..3 {
                rpy[k] = angle_step_toward(rpy[k], rpy_target[k], max_ang);
            }
            out.push([pos[0], pos[1], pos[2], rpy[0], rpy[1], rpy[2], grip]);
        }
        (out, meta)
    }

    /// Whether this chunk swaps its target for an alternative, and which.
    fn substitute(&self, alts: &[usize], dist_of: impl Fn(usize) -> f32, right: f32, d: &Draws) -> Option<usize> {
        if alts.is_empty() {
            return None;
        }
        let nearest = alts.iter().copied().min_by(|&a, &b| dist_of(a).total_cmp(&dist_of(b)))?;
        let pulled = dist_of(nearest) < right;
        let p = self.noise.wrong_target_prob + if pulled { self.noise.distractor_pull_prob } else { 0.0 };
        if d.wrong >= p {
            return None;
        }
        Some(if pulled { nearest } else { alts[((d.wrong_pick * alts.len() as f32) as usize).min(alts.len() - 1)] })
    }
}
