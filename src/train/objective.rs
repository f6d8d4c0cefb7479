//! The training objectives of SPEC §4 (Table 1 of the paper) and their TD targets, as pure functions of the
//! dataset's timeline so that every number can be checked by hand.

use serde::{Deserialize, Serialize};

/// Which objective to train with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// SeeQ: subtask-level TD with a best-of-N backup over cached base-policy candidates, NTP 0.1.
    #[default]
    SeeqTdBon,
    /// Subtask-level SARSA: backs up the data's next chunk.
    SubtaskSarsa,
    /// Task-level Monte-Carlo return, no bootstrapping, no subtask.
    TaskMc,
    /// Task-level TD with a best-of-N backup, no subtask.
    TaskTdBon,
    /// Subtask TD-BoN with the next-token loss but the value blind to the subtask.
    NtpNoConditioning,
    /// Subtask TD-BoN with neither the next-token loss nor subtask conditioning.
    Neither,
}

/// Where a return ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// At the end of the active subtask.
    Subtask,
    /// At the end of the episode.
    Task,
}

/// What the target bootstraps from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backup {
    /// The best of the cached candidates at s_{t+H}, under the target network.
    BestOfN,
    /// The chunk the data actually took at s_{t+H}.
    NextAction,
    /// Nothing: the discounted return to the boundary.
    MonteCarlo,
}

/// One row of Table 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectiveSpec {
    pub scope: Scope,
    pub backup: Backup,
    /// Discount per 1/c seconds.
    pub gamma: f64,
    /// Weight of the next-token loss.
    pub ntp_weight: f64,
    /// Whether the value sees the subtask.
    pub subtask_conditioning: bool,
}

impl Objective {
    pub fn spec(self) -> ObjectiveSpec {
        let (scope, backup, gamma, ntp_weight, subtask_conditioning) = match self {
            Objective::SeeqTdBon => (Scope::Subtask, Backup::BestOfN, 0.999, 0.1, true),
            Objective::SubtaskSarsa => (Scope::Subtask, Backup::NextAction, 0.999, 0.1, true),
            Objective::TaskMc => (Scope::Task, Backup::MonteCarlo, 0.9995, 0.0, false),
            Objective::TaskTdBon => (Scope::Task, Backup::BestOfN, 0.9995, 0.0, false),
            Objective::NtpNoConditioning => (Scope::Subtask, Backup::BestOfN, 0.999, 0.1, false),
            Objective::Neither => (Scope::Subtask, Backup::BestOfN, 0.999, 0.0, false),
        };
        ObjectiveSpec { scope, backup, gamma, ntp_weight, subtask_conditioning }
    }
}

/// The discounting clock: discounts are defined at `reference_hz` (150 Hz in the paper) whatever the
/// dataset's frame rate, so 30 fps and 50 fps data share one timeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clock {
    pub reference_hz: f64,
    /// Wall-clock span of one chunk (T).
    pub chunk_seconds: f64,
}

impl Clock {
    /// gamma^(c * seconds).
    pub fn discount(&self, gamma: f64, seconds: f64) -> f64 {
        gamma.powf(self.reference_hz * seconds)
    }

    /// Frames one chunk spans at `fps`: round(fps * T).
    pub fn window(&self, fps: f64) -> usize {
        super::chunks::steps_per_chunk(fps, self.chunk_seconds)
    }
}

/// The TD structure of one sample: what it earns within its window and whether it bootstraps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub frame: usize,
    /// Reward within the window: the boundary's reward discounted to now, or 0.
    pub reward: f64,
    /// Bootstrapping: the frame of s_{t+H} and the discount gamma^(cT) applied to Q there.
    pub bootstrap: Option<(usize, f64)>,
}

impl Transition {
    /// `y = r + discount * Q(next)` (Q(next) ignored when terminal).
    pub fn target(&self, next_q: Option<f64>) -> f64 {
        match (self.bootstrap, next_q) {
            (Some((_, discount)), Some(q)) => self.reward + discount * q,
            _ => self.reward,
        }
    }
}

/// Where a return ends: the first frame past the active subtask (or the episode), and whether getting there
/// earns the reward. It does not where a failed episode ran out of time with that subtask still active.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Boundary {
    pub frame: usize,
    pub rewarded: bool,
}

impl Boundary {
    /// A subtask (or task) completed at `frame`.
    pub fn reached(frame: usize) -> Self {
        Self { frame, rewarded: true }
    }

    /// The discounted reward for a return from `frame` at `fps`: gamma^(c * dt_boundary), or 0 when unrewarded.
    pub fn reward(&self, spec: &ObjectiveSpec, clock: &Clock, fps: f64, frame: usize) -> f64 {
        if self.rewarded {
            clock.discount(spec.gamma, (self.frame - frame) as f64 / fps)
        } else {
            0.0
        }
    }
}

/// The transition at `frame` of an episode whose return ends at `boundary`, at `fps`.
///
/// The reward 1 arrives when the boundary is crossed: if that happens within this chunk's window the
/// transition is terminal with reward gamma^(c * dt_boundary) (0 if the boundary is a time-out); otherwise it
/// earns 0 and bootstraps from the frame one window later with discount gamma^(cT). Monte-Carlo never
/// bootstraps.
pub fn transition(spec: &ObjectiveSpec, clock: &Clock, fps: f64, frame: usize, boundary: Boundary) -> Transition {
    let to_boundary = boundary.reward(spec, clock, fps, frame);
    let next = frame + clock.window(fps);
    if spec.backup == Backup::MonteCarlo || boundary.frame <= next {
        return Transition { frame, reward: to_boundary, bootstrap: None };
    }
    Transition { frame, reward: 0.0, bootstrap: Some((next, clock.discount(spec.gamma, clock.chunk_seconds))) }
}

/// Index of the best candidate (the first on ties), as the best-of-N backup picks it.
pub fn argmax(q: &[f32]) -> Option<usize> {
    (!q.is_empty()).then(|| crate::model::best_index(q))
}

#[cfg(test)]
mod tests {
    use super::*;

    const CLOCK: Clock = Clock { reference_hz: 150.0, chunk_seconds: 1.0 };

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }

    #[test]
    fn boundary_inside_the_window_is_terminal_with_the_reward_discounted_to_it() {
        let spec = Objective::SeeqTdBon.spec();
        // 30 fps, window 30 frames; the subtask ends 12 frames = 0.4 s ahead: 0.999^(150*0.4) = 0.999^60.
        let t = transition(&spec, &CLOCK, 30.0, 100, Boundary::reached(112));
        close(t.reward, 0.999f64.powi(60));
        assert_eq!(t.bootstrap, None);
        close(t.target(Some(123.0)), 0.999f64.powi(60));
        // Exactly at the window's end still counts as inside: 30 frames = 1 s -> 0.999^150.
        let t = transition(&spec, &CLOCK, 30.0, 0, Boundary::reached(30));
        close(t.reward, 0.999f64.powi(150));
        assert_eq!(t.bootstrap, None);
    }

    #[test]
    fn boundary_past_the_window_bootstraps_with_gamma_to_the_c_t() {
        let spec = Objective::SeeqTdBon.spec();
        let t = transition(&spec, &CLOCK, 30.0, 10, Boundary::reached(41));
        assert_eq!(t.reward, 0.0);
        let (next, discount) = t.bootstrap.unwrap();
        assert_eq!(next, 40);
        close(discount, 0.999f64.powi(150));
        close(t.target(Some(0.5)), 0.5 * 0.999f64.powi(150));
    }

    #[test]
    fn thirty_and_fifty_fps_share_one_timeline() {
        let spec = Objective::SeeqTdBon.spec();
        // 0.6 s to the boundary is 18 frames at 30 fps and 30 frames at 50 fps: the same reward.
        let a = transition(&spec, &CLOCK, 30.0, 0, Boundary::reached(18));
        let b = transition(&spec, &CLOCK, 50.0, 0, Boundary::reached(30));
        close(a.reward, b.reward);
        close(a.reward, 0.999f64.powi(90));
        // One window is 30 frames at 30 fps and 50 at 50 fps: both bootstrap one second ahead.
        assert_eq!(transition(&spec, &CLOCK, 30.0, 0, Boundary::reached(100)).bootstrap.unwrap().0, 30);
        assert_eq!(transition(&spec, &CLOCK, 50.0, 0, Boundary::reached(100)).bootstrap.unwrap().0, 50);
        assert_eq!((CLOCK.window(30.0), CLOCK.window(50.0)), (30, 50));
    }

    #[test]
    fn task_scope_uses_its_own_gamma_and_mc_never_bootstraps() {
        let mc = Objective::TaskMc.spec();
        let t = transition(&mc, &CLOCK, 50.0, 0, Boundary::reached(500));
        close(t.reward, 0.9995f64.powf(150.0 * 10.0));
        assert_eq!(t.bootstrap, None);
        let td = transition(&Objective::TaskTdBon.spec(), &CLOCK, 50.0, 0, Boundary::reached(500));
        close(td.bootstrap.unwrap().1, 0.9995f64.powi(150));
    }

    #[test]
    fn a_time_out_earns_nothing() {
        let timeout = Boundary { frame: 20, rewarded: false };
        let spec = Objective::SeeqTdBon.spec();
        // Within the window: terminal with no reward. Beyond it: an ordinary bootstrap.
        assert_eq!(transition(&spec, &CLOCK, 30.0, 0, timeout), Transition { frame: 0, reward: 0.0, bootstrap: None });
        let far = Boundary { frame: 100, rewarded: false };
        assert_eq!(transition(&spec, &CLOCK, 30.0, 0, far).bootstrap.unwrap().0, 30);
        let mc = transition(&Objective::TaskMc.spec(), &CLOCK, 30.0, 0, far);
        assert_eq!((mc.reward, mc.bootstrap), (0.0, None));
    }

    #[test]
    fn the_table_of_objectives() {
        let s = Objective::Neither.spec();
        assert_eq!(
            (s.scope, s.backup, s.ntp_weight, s.subtask_conditioning),
            (Scope::Subtask, Backup::BestOfN, 0.0, false)
        );
        let s = Objective::NtpNoConditioning.spec();
        assert_eq!((s.ntp_weight, s.subtask_conditioning), (0.1, false));
        let s = Objective::SubtaskSarsa.spec();
        assert_eq!((s.backup, s.gamma), (Backup::NextAction, 0.999));
    }

    #[test]
    fn argmax_picks_the_best_candidate() {
        assert_eq!(argmax(&[0.1, 0.9, 0.3]), Some(1));
        assert_eq!(argmax(&[]), None);
    }
}
