//! Episodes with the paper's cadence (SPEC §5): at every replan the base policy proposes N chunks, a chooser
//! picks one, and its first H/2 steps are executed. Frames carry what a dataset needs.

use crate::config::TaskConfig;
use crate::policy::{BasePolicy, Chunk};
use crate::render::{Camera, Rgb8Image};
use crate::rng::stream_rng;
use crate::world::{Event, World};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutOptions {
    /// Candidates per replan (N).
    pub n_candidates: usize,
    /// Mixed with the episode seed for the policy's draws; change it to get other executions of one scene.
    pub policy_seed: u64,
    /// Render the three cameras into every frame.
    pub record_images: bool,
    /// Store N base-policy candidates in every frame (the offered ones at replans, fresh draws from a
    /// separate stream elsewhere), as the TD-BoN backup's cache needs.
    pub record_candidates: bool,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        RolloutOptions { n_candidates: 8, policy_seed: 0, record_images: false, record_candidates: false }
    }
}

/// One control step: the observation before the step and the action executed from it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub step: u32,
    pub time_s: f32,
    pub state: [f32; 14],
    pub action: [f32; 14],
    /// Active subtask index before the step (None only after success, which ends the episode first).
    pub subtask: Option<usize>,
    /// In `Camera::ALL` order.
    pub images: Option<[Rgb8Image; 3]>,
    /// Whether a replan happened at this frame, and which candidate was chosen.
    pub chosen: Option<usize>,
    pub candidates: Option<Vec<Chunk>>,
    /// What the step did (grasps, slips, releases, subtask completions).
    pub events: Vec<Event>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub seed: u64,
    pub instruction: String,
    pub subtasks: Vec<String>,
    pub frames: Vec<Frame>,
    pub success: bool,
    /// Subtasks completed.
    pub completed: usize,
    pub duration_s: f32,
}

impl Episode {
    /// Every recorded number and byte, little-endian, in a fixed order: equal bytes mean equal episodes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend(self.seed.to_le_bytes());
        for s in std::iter::once(&self.instruction).chain(&self.subtasks) {
            b.extend((s.len() as u64).to_le_bytes());
            b.extend(s.as_bytes());
        }
        b.push(self.success as u8);
        b.extend((self.completed as u64).to_le_bytes());
        for f in &self.frames {
            b.extend(f.step.to_le_bytes());
            f.state.iter().chain(&f.action).for_each(|x| b.extend(x.to_le_bytes()));
            b.extend(f.subtask.map_or(-1i64, |s| s as i64).to_le_bytes());
            b.extend(f.chosen.map_or(-1i64, |s| s as i64).to_le_bytes());
            for img in f.images.iter().flatten() {
                b.extend(&img.data);
            }
            for c in f.candidates.iter().flatten() {
                c.actions.iter().flatten().for_each(|x| b.extend(x.to_le_bytes()));
            }
        }
        b
    }
}

/// splitmix64: decorrelates (episode seed, policy seed) pairs.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Run one episode of `World::new(seed, cfg)` to success or the time limit. `choose` sees the world and the
/// N candidates at each replan and returns the index to execute (out-of-range panics).
pub fn rollout(
    seed: u64,
    cfg: &TaskConfig,
    policy: &BasePolicy,
    opts: &RolloutOptions,
    choose: impl FnMut(&World, &[Chunk]) -> usize,
) -> Episode {
    rollout_world(World::new(seed, cfg), seed, policy, opts, choose)
}

/// `rollout` from a given world (e.g. `World::from_layout`); `seed` seeds the policy's draws.
pub fn rollout_world(
    mut world: World,
    seed: u64,
    policy: &BasePolicy,
    opts: &RolloutOptions,
    mut choose: impl FnMut(&World, &[Chunk]) -> usize,
) -> Episode {
    let cfg = *world.config();
    let base = mix_seed(seed, opts.policy_seed);
    let mut policy_rng = stream_rng(base, 1);
    let mut cache_rng = stream_rng(base, 2);
    let every = cfg.replan_every();
    let mut frames = Vec::new();
    let mut current: Option<Chunk> = None;
    let mut offset = 0usize;
    while !world.done() {
        let mut chosen = None;
        let mut offered = None;
        if current.is_none() || offset == every {
            let cands = policy.propose_n(&world, opts.n_candidates, &mut policy_rng);
            let k = choose(&world, &cands);
            assert!(k < cands.len(), "chooser returned {k} of {} candidates", cands.len());
            current = Some(cands[k].clone());
            chosen = Some(k);
            offered = Some(cands);
            offset = 0;
        }
        let action = current.as_ref().expect("a chunk is chosen")[offset];
        let candidates = match (opts.record_candidates, offered) {
            (false, _) => None,
            (true, Some(c)) => Some(c),
            (true, None) => Some(policy.propose_n(&world, opts.n_candidates, &mut cache_rng)),
        };
        let images = opts.record_images.then(|| Camera::ALL.map(|c| world.render(c)));
        frames.push(Frame {
            step: world.step_count(),
            time_s: world.time_s(),
            state: world.state(),
            action,
            subtask: world.active_subtask(),
            images,
            chosen,
            candidates,
            events: Vec::new(),
        });
        world.step(&action);
        frames.last_mut().expect("just pushed").events = world.events().to_vec();
        offset += 1;
    }
    Episode {
        seed,
        instruction: world.instruction().to_string(),
        subtasks: world.subtasks().to_vec(),
        frames,
        success: world.success(),
        completed: world.completed_subtasks(),
        duration_s: world.time_s(),
    }
}
