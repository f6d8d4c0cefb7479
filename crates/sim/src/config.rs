//! Task parameters: timing, velocity limits, grasp tolerance bands and the base policy's noise.

/// How precisely a gripper must close around a block (distances in metres, from the EE grasp point to the
/// block centre).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspTolerance {
    /// Within both of these the grasp is firm: the block stays held until released.
    pub firm_xy: f32,
    pub firm_z: f32,
    /// Within both of these (and outside firm) the grasp is sloppy: the block is held briefly, then slips.
    /// Beyond either, the gripper misses.
    pub sloppy_xy: f32,
    pub sloppy_z: f32,
}

/// The base policy's noise. Every chunk draws its own sample of each term, so N proposals at one state differ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseConfig {
    /// Grasp-target offset per axis (m): a mixture of a precise and an imprecise Gaussian; the imprecise
    /// tail is what causes slips and misses.
    pub grasp_sigma: f32,
    pub grasp_sigma_bad: f32,
    pub grasp_bad_prob: f32,
    /// z sigma as a fraction of the xy sigma.
    pub grasp_z_scale: f32,
    /// Release-point offset over the tray (m), same mixture shape; the tail drops the block beside the tray.
    pub release_sigma: f32,
    pub release_sigma_bad: f32,
    pub release_bad_prob: f32,
    /// Chance that a chunk heads for the wrong block (before grasping) or the wrong tray (while carrying).
    pub wrong_target_prob: f32,
    /// Extra wrong-target chance when some other block/tray is nearer than the right one (a distractor pull),
    /// which makes the mistake persist across replans once the arm drifts toward it.
    pub distractor_pull_prob: f32,
    /// Chance that a chunk hesitates: it moves at a fraction of its speed, drawn from `hesitate_speed`.
    pub hesitate_prob: f32,
    pub hesitate_speed: [f32; 2],
    /// Orientation jitter (rad) around the nominal top-down pose; it has no effect on grasps.
    pub rpy_sigma: f32,
}

impl NoiseConfig {
    /// A perfect scripted policy (used by the oracle's look-ahead and by tests).
    pub fn none() -> Self {
        NoiseConfig {
            grasp_sigma: 0.0,
            grasp_sigma_bad: 0.0,
            grasp_bad_prob: 0.0,
            grasp_z_scale: 0.0,
            release_sigma: 0.0,
            release_sigma_bad: 0.0,
            release_bad_prob: 0.0,
            wrong_target_prob: 0.0,
            distractor_pull_prob: 0.0,
            hesitate_prob: 0.0,
            hesitate_speed: [1.0, 1.0],
            rpy_sigma: 0.0,
        }
    }
}

impl Default for NoiseConfig {
    fn default() -> Self {
        NoiseConfig {
            grasp_sigma: 0.004,
            grasp_sigma_bad: 0.025,
            grasp_bad_prob: 0.7,
            grasp_z_scale: 0.5,
            release_sigma: 0.012,
            release_sigma_bad: 0.06,
            release_bad_prob: 0.35,
            wrong_target_prob: 0.03,
            distractor_pull_prob: 0.05,
            hesitate_prob: 0.3,
            hesitate_speed: [0.1, 0.4],
            rpy_sigma: 0.02,
        }
    }
}

/// Everything that defines the task apart from the episode seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskConfig {
    /// Side of the square camera images, in pixels.
    pub image_size: usize,
    /// Control steps per chunk (H). The robot executes H/2 of each chosen chunk, then replans.
    pub horizon: usize,
    /// Control rate (Hz).
    pub fps: f32,
    /// Time budget per instruction step (s of sim time): an episode of k pick-and-place steps ends after
    /// k times this, so 2- and 3-step instructions are about equally hard.
    pub time_per_step_s: f32,
    /// Velocity limits of the EE tracking: linear (m/s, norm of the xyz velocity), angular (rad/s per
    /// axis) and gripper (closure units per second; closure runs 0 = open to 1 = closed).
    pub max_linear_speed: f32,
    pub max_angular_speed: f32,
    pub max_grip_speed: f32,
    /// Grasp tolerance for a block on the table, and for one sitting deep in a tray (tighter: undoing a
    /// wrong placement is slow).
    pub table_grasp: GraspTolerance,
    pub tray_grasp: GraspTolerance,
    /// A sloppy grasp holds for a time drawn uniformly from this range (s), then the block drops.
    pub slip_after_s: [f32; 2],
    pub noise: NoiseConfig,
}

impl Default for TaskConfig {
    fn default() -> Self {
        TaskConfig {
            image_size: 32,
            horizon: 10,
            fps: 10.0,
            time_per_step_s: 9.0,
            max_linear_speed: 0.25,
            max_angular_speed: 1.5,
            max_grip_speed: 3.5,
            table_grasp: GraspTolerance { firm_xy: 0.010, firm_z: 0.010, sloppy_xy: 0.022, sloppy_z: 0.018 },
            tray_grasp: GraspTolerance { firm_xy: 0.006, firm_z: 0.007, sloppy_xy: 0.014, sloppy_z: 0.012 },
            slip_after_s: [0.3, 1.2],
            noise: NoiseConfig::default(),
        }
    }
}

impl TaskConfig {
    pub fn dt(&self) -> f32 {
        1.0 / self.fps
    }

    /// Steps executed from each chosen chunk before the next replan (H/2, at least 1).
    pub fn replan_every(&self) -> usize {
        (self.horizon / 2).max(1)
    }

    /// Control steps allowed for an instruction of `instruction_steps` pick-and-place steps.
    pub fn max_steps(&self, instruction_steps: usize) -> u32 {
        (self.time_per_step_s * instruction_steps as f32 * self.fps).round() as u32
    }
}
