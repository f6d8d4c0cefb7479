//! Scene geometry (metres; x to the right, y away from the robot, z up from the table top) and small vector
//! helpers.

/// The table (and the base camera's view) spans x, y in [-TABLE_HALF, TABLE_HALF].
pub const TABLE_HALF: f32 = 0.33;
/// Blocks are cubes of this half-size.
pub const BLOCK_HALF: f32 = 0.025;
/// Trays are square wells sunk into the table: a rim of half-size TRAY_HALF around a floor of half-size
/// TRAY_INNER_HALF, the floor below the table top (so a block in a tray sits deeper and renders darker).
pub const TRAY_HALF: f32 = 0.065;
pub const TRAY_INNER_HALF: f32 = 0.045;
pub const TRAY_RIM_Z: f32 = 0.01;
pub const TRAY_FLOOR_Z: f32 = -0.015;
/// Centre height of a block resting on the table / in a tray.
pub const BLOCK_TABLE_Z: f32 = BLOCK_HALF;
pub const BLOCK_TRAY_Z: f32 = TRAY_FLOOR_Z + BLOCK_HALF;
/// A pick is complete once the held block is this far above where it was grasped.
pub const PICK_LIFT: f32 = 0.04;
/// EE workspace limits.
pub const EE_Z_MIN: f32 = 0.0;
pub const EE_Z_MAX: f32 = 0.30;
/// Where the arms rest (left, right).
pub const HOME: [[f32; 3]; 2] = [[-0.18, -0.28, 0.16], [0.18, -0.28, 0.16]];
/// Scripted-policy heights: hover this far above a block's top before descending; carry at this height;
/// release with the block's bottom this far above the tray rim; drop an unwanted block from this centre height.
pub const HOVER_CLEARANCE: f32 = 0.06;
pub const CARRY_Z: f32 = 0.13;
pub const RELEASE_CLEARANCE: f32 = 0.015;
pub const RELEASE_BLOCK_Z: f32 = TRAY_RIM_Z + RELEASE_CLEARANCE + BLOCK_HALF;
pub const DROP_BLOCK_Z: f32 = 0.06;
/// Gripper fingers: a pad of this half-size (x across the jaw, y along it), centred at this lateral distance
/// from the grasp point when open / closed, with its top this far above the grasp point.
pub const FINGER_HALF: [f32; 2] = [0.01, 0.02];
pub const FINGER_OPEN_X: f32 = 0.045;
pub const FINGER_CLOSED_X: f32 = 0.035;
pub const FINGER_TOP_DZ: f32 = 0.03;
/// Wrist cameras sit this far above the grasp point, looking straight down, with tan(half field of view).
pub const WRIST_CAM_UP: f32 = 0.12;
pub const WRIST_TAN_HALF_FOV: f32 = 0.55;

pub type V3 = [f32; 3];

pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn norm(a: V3) -> f32 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

pub fn dist(a: V3, b: V3) -> f32 {
    norm(sub(a, b))
}

pub fn dist_xy(a: V3, b: V3) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Move `from` toward `to` by at most `max_step` (Euclidean).
pub fn step_toward(from: V3, to: V3, max_step: f32) -> V3 {
    let d = sub(to, from);
    let n = norm(d);
    if n <= max_step || n == 0.0 {
        to
    } else {
        let s = max_step / n;
        [from[0] + d[0] * s, from[1] + d[1] * s, from[2] + d[2] * s]
    }
}

/// Wrap an angle to [-pi, pi).
pub fn wrap_angle(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    (a + std::f32::consts::PI).rem_euclid(tau) - std::f32::consts::PI
}

/// Move angle `from` toward `to` (the short way round) by at most `max_step`.
pub fn angle_step_toward(from: f32, to: f32, max_step: f32) -> f32 {
    let d = wrap_angle(to - from);
    wrap_angle(from + d.clamp(-max_step, max_step))
}

pub fn clamp_to_workspace(p: V3) -> V3 {
    [p[0].clamp(-TABLE_HALF, TABLE_HALF), p[1].clamp(-TABLE_HALF, TABLE_HALF), p[2].clamp(EE_Z_MIN, EE_Z_MAX)]
}
