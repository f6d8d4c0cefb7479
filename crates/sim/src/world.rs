//! The world: two kinematic end-effectors with grippers over a table with coloured blocks and trays, an
//! instruction of 2-3 pick-and-place steps, and the bookkeeping of its subtasks.

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::config::{GraspTolerance, TaskConfig};
use crate::geom::*;
use crate::rng::{stream_rng, uniform};

pub const LEFT: usize = 0;
pub const RIGHT: usize = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Color {
    Red,
    Green,
    Blue,
    Yellow,
}

impl Color {
    pub const ALL: [Color; 4] = [Color::Red, Color::Green, Color::Blue, Color::Yellow];

    pub fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Yellow => "yellow",
        }
    }

    pub fn rgb(self) -> [u8; 3] {
        match self {
            Color::Red => [220, 40, 40],
            Color::Green => [40, 170, 60],
            Color::Blue => [40, 80, 220],
            Color::Yellow => [235, 205, 40],
        }
    }
}

/// Every word the instructions and subtasks are made of, for a word-level tokenizer: each instruction is
/// "put the C block in the C tray" with ", then the C block in the C tray" per further step, and each subtask
/// "pick up the C block" or "place the C block in the C tray".
pub fn vocabulary() -> Vec<&'static str> {
    let mut words = vec!["put", "the", "block", "in", "tray", "then", "pick", "up", "place"];
    words.extend(Color::ALL.map(Color::name));
    words
}

/// Where a block is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rest {
    Table,
    Tray(usize),
    Held(usize),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    pub color: Color,
    /// Centre of the cube.
    pub pos: V3,
    pub rest: Rest,
    /// Set once the block's place subtask is complete: the instruction step is done and grippers ignore it.
    pub locked: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tray {
    pub color: Color,
    pub center: [f32; 2],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraspQuality {
    Firm,
    Sloppy,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Held {
    pub block: usize,
    /// Block centre minus grasp point, fixed at the grasp: an off-centre grasp carries the block off-centre.
    pub offset: V3,
    pub quality: GraspQuality,
    /// Block centre height when grasped (the pick subtask needs a lift above it).
    pub grasp_z: f32,
    /// Steps until a sloppy grasp slips.
    pub slip_in: Option<u32>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arm {
    /// Grasp point (between the finger tips).
    pub pos: V3,
    pub rpy: V3,
    /// Closure: 0 open, 1 closed.
    pub grip: f32,
    pub held: Option<Held>,
}

/// One instruction step: put `block` in `tray`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlaceStep {
    pub block: usize,
    pub tray: usize,
}

/// What the active subtask asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Goal {
    Pick { block: usize, tray: usize },
    Place { block: usize, tray: usize },
}

impl Goal {
    pub fn block(self) -> usize {
        match self {
            Goal::Pick { block, .. } | Goal::Place { block, .. } => block,
        }
    }

    pub fn tray(self) -> usize {
        match self {
            Goal::Pick { tray, .. } | Goal::Place { tray, .. } => tray,
        }
    }
}

/// What happened during one step (for tests and diagnostics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    Grasp { arm: usize, block: usize, quality: GraspQuality },
    Miss { arm: usize },
    Slip { arm: usize, block: usize, landed: Rest },
    Release { arm: usize, block: usize, landed: Rest },
    SubtaskDone { index: usize },
}

/// An explicit scene, for tests and hand-made episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub blocks: Vec<(Color, [f32; 2])>,
    pub trays: Vec<(Color, [f32; 2])>,
    pub steps: Vec<PlaceStep>,
}

#[derive(Debug, Clone)]
pub struct World {
    cfg: TaskConfig,
    arms: [Arm; 2],
    blocks: Vec<Block>,
    trays: Vec<Tray>,
    steps: Vec<PlaceStep>,
    instruction: String,
    subtasks: Vec<String>,
    /// Index of the active subtask; == subtasks.len() once all are done.
    active: usize,
    step_count: u32,
    /// Physics randomness (how long a sloppy grasp holds); cloned with the world.
    rng: ChaCha8Rng,
    events: Vec<Event>,
}

impl World {
    /// A random scene and instruction drawn from `seed`.
    pub fn new(seed: u64, cfg: &TaskConfig) -> World {
        let mut rng = stream_rng(seed, 0);
        let layout = random_layout(&mut rng);
        World::build(layout, cfg, rng)
    }

    /// A given scene; `seed` drives only the physics randomness. Panics on an inconsistent layout.
    pub fn from_layout(layout: Layout, cfg: &TaskConfig, seed: u64) -> World {
        assert!(!layout.steps.is_empty(), "a layout needs at least one step");
        for (i, s) in layout.steps.iter().enumerate() {
            assert!(s.block < layout.blocks.len() && s.tray < layout.trays.len(), "step {i} out of range");
            assert!(layout.steps[..i].iter().all(|p| p.block != s.block), "block used twice in the steps");
        }
        World::build(layout, cfg, stream_rng(seed, 0))
    }

    fn build(layout: Layout, cfg: &TaskConfig, rng: ChaCha8Rng) -> World {
        let blocks = layout
            .blocks
            .iter()
            .map(|&(color, xy)| Block { color, pos: [xy[0], xy[1], BLOCK_TABLE_Z], rest: Rest::Table, locked: false })
            .collect::<Vec<_>>();
        let trays = layout.trays.iter().map(|&(color, center)| Tray { color, center }).collect::<Vec<_>>();
        let name = |s: &PlaceStep| (blocks[s.block].color.name(), trays[s.tray].color.name());
        let mut instruction = String::new();
        let mut subtasks = Vec::new();
        for (i, s) in layout.steps.iter().enumerate() {
            let (b, t) = name(s);
            if i == 0 {
                instruction += &format!("put the {b} block in the {t} tray");
            } else {
                instruction += &format!(", then the {b} block in the {t} tray");
            }
            subtasks.push(format!("pick up the {b} block"));
            subtasks.push(format!("place the {b} block in the {t} tray"));
        }
        let arm = |home: V3| Arm { pos: home, rpy: [0.0; 3], grip: 0.0, held: None };
        World {
            cfg: *cfg,
            arms: [arm(HOME[LEFT]), arm(HOME[RIGHT])],
            blocks,
            trays,
            steps: layout.steps,
            instruction,
            subtasks,
            active: 0,
            step_count: 0,
            rng,
            events: Vec::new(),
        }
    }

    pub fn config(&self) -> &TaskConfig {
        &self.cfg
    }

    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    pub fn subtasks(&self) -> &[String] {
        &self.subtasks
    }

    /// Index of the active subtask, None once the task is complete.
    pub fn active_subtask(&self) -> Option<usize> {
        (self.active < self.subtasks.len()).then_some(self.active)
    }

    /// Subtasks completed so far.
    pub fn completed_subtasks(&self) -> usize {
        self.active
    }

    pub fn active_goal(&self) -> Option<Goal> {
        let i = self.active_subtask()?;
        let s = self.steps[i / 2];
        Some(if i % 2 == 0 {
            Goal::Pick { block: s.block, tray: s.tray }
        } else {
            Goal::Place { block: s.block, tray: s.tray }
        })
    }

    /// `[left xyz, left rpy, left grip, right xyz, right rpy, right grip]`, the action layout.
    pub fn state(&self) -> [f32; 14] {
        let mut s = [0.0; 14];
        for (i, a) in self.arms.iter().enumerate() {
            s[i * 7..i * 7 + 3].copy_from_slice(&a.pos);
            s[i * 7 + 3..i * 7 + 6].copy_from_slice(&a.rpy);
            s[i * 7 + 6] = a.grip;
        }
        s
    }

    pub fn arms(&self) -> &[Arm; 2] {
        &self.arms
    }

    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    pub fn trays(&self) -> &[Tray] {
        &self.trays
    }

    pub fn steps(&self) -> &[PlaceStep] {
        &self.steps
    }

    pub fn step_count(&self) -> u32 {
        self.step_count
    }

    /// This episode's time limit (s).
    pub fn time_limit_s(&self) -> f32 {
        self.cfg.max_steps(self.steps.len()) as f32 * self.cfg.dt()
    }

    pub fn time_s(&self) -> f32 {
        self.step_count as f32 * self.cfg.dt()
    }

    /// Events of the last `step`.
    pub fn events(&self) -> &[Event] {
        &self.events
    }

    pub fn success(&self) -> bool {
        self.active == self.subtasks.len()
    }

    pub fn done(&self) -> bool {
        self.success() || self.step_count >= self.cfg.max_steps(self.steps.len())
    }

    /// The arm that works a block: the one holding it, else the one on its side of the table (x < 0: left).
    pub fn arm_for_block(&self, block: usize) -> usize {
        match self.blocks[block].rest {
            Rest::Held(arm) => arm,
            _ if self.blocks[block].pos[0] < 0.0 => LEFT,
            _ => RIGHT,
        }
    }

    /// Advance one control step toward the absolute targets `action` (layout of `state()`), within the
    /// velocity limits. A no-op once `done()`. Non-finite entries keep the current value.
    pub fn step(&mut self, action: &[f32; 14]) {
        self.events.clear();
        if self.done() {
            return;
        }
        let dt = self.cfg.dt();
        for i in 0..2 {
            let a = &action[i * 7..i * 7 + 7];
            let keep = |v: f32, cur: f32| if v.is_finite() { v } else { cur };
            let arm = self.arms[i];
            let target = clamp_to_workspace([keep(a[0], arm.pos[0]), keep(a[1], arm.pos[1]), keep(a[2], arm.pos[2])]);
            let pos = step_toward(arm.pos, target, self.cfg.max_linear_speed * dt);
            let mut rpy = arm.rpy;
            for k in 0..3 {
                rpy[k] = angle_step_toward(rpy[k], keep(a[3 + k], rpy[k]), self.cfg.max_angular_speed * dt);
            }
            let grip_target = keep(a[6], arm.grip).clamp(0.0, 1.0);
            let max_g = self.cfg.max_grip_speed * dt;
            let grip = arm.grip + (grip_target - arm.grip).clamp(-max_g, max_g);
            self.arms[i].pos = pos;
            self.arms[i].rpy = rpy;
            self.arms[i].grip = grip;
            if let Some(h) = self.arms[i].held {
                self.blocks[h.block].pos = add(pos, h.offset);
            }
            self.tick_slip(i);
            if arm.grip < 0.5 && grip >= 0.5 && self.arms[i].held.is_none() {
                self.try_grasp(i);
            } else if arm.grip >= 0.5 && grip < 0.5 {
                if let Some(h) = self.arms[i].held.take() {
                    let landed = self.land(h.block);
                    self.events.push(Event::Release { arm: i, block: h.block, landed });
                }
            }
        }
        self.step_count += 1;
        self.update_subtasks();
    }

    fn tick_slip(&mut self, arm: usize) {
        let Some(h) = self.arms[arm].held.as_mut() else { return };
        let Some(n) = h.slip_in.as_mut() else { return };
        *n = n.saturating_sub(1);
        if *n == 0 {
            let block = h.block;
            self.arms[arm].held = None;
            let landed = self.land(block);
            self.events.push(Event::Slip { arm, block, landed });
        }
    }

    fn try_grasp(&mut self, arm: usize) {
        let p = self.arms[arm].pos;
        let nearest = (0..self.blocks.len())
            .filter(|&j| !self.blocks[j].locked && !matches!(self.blocks[j].rest, Rest::Held(_)))
            .map(|j| (j, dist(p, self.blocks[j].pos)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        // Nothing within reach of the fingers: a miss whatever the tolerance.
        let Some((j, _)) = nearest.filter(|&(_, d)| d <= 0.06) else {
            self.events.push(Event::Miss { arm });
            return;
        };
        let block = self.blocks[j];
        let tol = self.grasp_tolerance(j);
        let exy = dist_xy(p, block.pos);
        let ez = (p[2] - block.pos[2]).abs();
        let quality = if exy <= tol.firm_xy && ez <= tol.firm_z {
            GraspQuality::Firm
        } else if exy <= tol.sloppy_xy && ez <= tol.sloppy_z {
            GraspQuality::Sloppy
        } else {
            self.events.push(Event::Miss { arm });
            return;
        };
        let slip_in = (quality == GraspQuality::Sloppy).then(|| {
            let [lo, hi] = self.cfg.slip_after_s;
            let s = lo + (hi - lo) * uniform(&mut self.rng);
            ((s * self.cfg.fps).round() as u32).max(1)
        });
        self.arms[arm].held =
            Some(Held { block: j, offset: sub(block.pos, p), quality, grasp_z: block.pos[2], slip_in });
        self.blocks[j].rest = Rest::Held(arm);
        self.events.push(Event::Grasp { arm, block: j, quality });
    }

    /// The tolerance band for grasping block `j` where it rests now.
    pub fn grasp_tolerance(&self, j: usize) -> GraspTolerance {
        match self.blocks[j].rest {
            Rest::Tray(_) => self.cfg.tray_grasp,
            _ => self.cfg.table_grasp,
        }
    }

    /// Drop a block straight down: into a tray if its centre is over one (it slides onto the floor), else
    /// onto the table.
    fn land(&mut self, j: usize) -> Rest {
        let [x, y, _] = self.blocks[j].pos;
        let tray = self
            .trays
            .iter()
            .position(|t| (x - t.center[0]).abs() <= TRAY_HALF && (y - t.center[1]).abs() <= TRAY_HALF);
        let b = &mut self.blocks[j];
        b.rest = match tray {
            Some(k) => {
                let c = self.trays[k].center;
                let m = TRAY_INNER_HALF - BLOCK_HALF;
                b.pos = [x.clamp(c[0] - m, c[0] + m), y.clamp(c[1] - m, c[1] + m), BLOCK_TRAY_Z];
                Rest::Tray(k)
            }
            None => {
                let m = TABLE_HALF - BLOCK_HALF;
                b.pos = [x.clamp(-m, m), y.clamp(-m, m), BLOCK_TABLE_Z];
                Rest::Table
            }
        };
        b.rest
    }

    /// Advance the active subtask while its condition holds: a pick is done when its block is held and
    /// lifted PICK_LIFT above where it was grasped; a place when its block rests in its tray.
    fn update_subtasks(&mut self) {
        while let Some(goal) = self.active_goal() {
            let met = match goal {
                Goal::Pick { block, .. } => self.arms.iter().any(|a| {
                    a.held.is_some_and(|h| h.block == block && self.blocks[block].pos[2] - h.grasp_z >= PICK_LIFT)
                }),
                Goal::Place { block, tray } => self.blocks[block].rest == Rest::Tray(tray),
            };
            if !met {
                break;
            }
            if let Goal::Place { block, .. } = goal {
                self.blocks[block].locked = true;
            }
            self.events.push(Event::SubtaskDone { index: self.active });
            self.active += 1;
        }
    }
}

/// 2-3 trays, 2-4 blocks (distinct colours within each kind), 2-3 steps, non-overlapping placement.
fn random_layout(rng: &mut ChaCha8Rng) -> Layout {
    let n_trays = if uniform(rng) < 0.5 { 2 } else { 3 };
    let n_blocks = rng.random_range(2..=4usize);
    let n_steps = if n_blocks == 2 { 2 } else { rng.random_range(2..=3usize) };
    let mut tray_colors = Color::ALL;
    tray_colors.shuffle(rng);
    let mut block_colors = Color::ALL;
    block_colors.shuffle(rng);
    'retry: loop {
        let mut trays: Vec<[f32; 2]> = Vec::new();
        while trays.len() < n_trays {
            let Some(p) = sample_spot(rng, [-0.25, 0.25], [-0.12, 0.25], |p| {
                trays.iter().all(|t| cheb(p, *t) >= 2.0 * TRAY_HALF + 0.04)
            }) else {
                continue 'retry;
            };
            trays.push(p);
        }
        let mut blocks: Vec<[f32; 2]> = Vec::new();
        while blocks.len() < n_blocks {
            let Some(p) = sample_spot(rng, [-0.28, 0.28], [-0.17, 0.28], |p| {
                p[0].abs() >= 0.04
                    && trays.iter().all(|t| cheb(p, *t) >= TRAY_HALF + BLOCK_HALF + 0.02)
                    && blocks.iter().all(|b| ((p[0] - b[0]).powi(2) + (p[1] - b[1]).powi(2)).sqrt() >= 0.09)
            }) else {
                continue 'retry;
            };
            blocks.push(p);
        }
        let mut order: Vec<usize> = (0..n_blocks).collect();
        order.shuffle(rng);
        let steps =
            order[..n_steps].iter().map(|&block| PlaceStep { block, tray: rng.random_range(0..n_trays) }).collect();
        return Layout {
            blocks: blocks.iter().zip(block_colors).map(|(p, c)| (c, *p)).collect(),
            trays: trays.iter().zip(tray_colors).map(|(p, c)| (c, *p)).collect(),
            steps,
        };
    }
}

fn cheb(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).abs().max((a[1] - b[1]).abs())
}

fn sample_spot(rng: &mut ChaCha8Rng, xr: [f32; 2], yr: [f32; 2], ok: impl Fn([f32; 2]) -> bool) -> Option<[f32; 2]> {
    (0..200).find_map(|_| {
        let p = [xr[0] + (xr[1] - xr[0]) * uniform(rng), yr[0] + (yr[1] - yr[0]) * uniform(rng)];
        ok(p).then_some(p)
    })
}
