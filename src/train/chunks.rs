//! Action chunks and the TD timeline (SPEC §3, §4), as pure functions.
//!
//! A chunk at frame t is the next H actions `a_t .. a_{t+H-1}` expressed as **chunk-wise deltas** relative to
//! the current state `s_t`, in the 14-D bimanual end-effector layout
//! `[left xyz, left rpy, left grip, right xyz, right rpy, right grip]`:
//! - positions: `a - s`;
//! - each rpy triple: the extrinsic-xyz Euler angles of `R(a) · R(s)^-1` (extrinsic xyz is scipy's
//!   `Rotation.from_euler('xyz', ...)`: `R = Rz(yaw) · Ry(pitch) · Rx(roll)`);
//! - grippers: absolute.
//!
//! Only `round(fps * T)` leading steps are valid (T = `chunk_seconds`, 1 s in the paper), capped at H and at the
//! frames left in the episode; masked trailing steps are zero.
//!
//! "round" is round-half-to-even, as Python's `round`, so 12.5 steps round to 12 as in the reference code.

use anyhow::{anyhow, ensure, Result};

use super::dataset::Episode;

/// Width of one bimanual end-effector action: `[xyz, rpy, grip] x 2 arms`.
pub const ACTION_DIM: usize = 14;
/// Offsets of each arm's block of 7 in [`ACTION_DIM`].
pub const ARM_OFFSETS: [usize; 2] = [0, 7];

/// A 3x3 rotation matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// Below this `cos(pitch)` the extrinsic-xyz decomposition is in gimbal lock.
const GIMBAL_EPS: f64 = 1e-9;

/// Rotation about x by `a` radians.
pub fn rot_x(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}

/// Rotation about y by `a` radians.
pub fn rot_y(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// Rotation about z by `a` radians.
pub fn rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// `a · b`.
pub fn matmul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// `m^T`, which is `m^-1` for a rotation.
pub fn transpose(m: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[j][i];
        }
    }
    out
}

/// Extrinsic-xyz Euler angles `[roll, pitch, yaw]` -> rotation: `Rz(yaw) · Ry(pitch) · Rx(roll)`.
pub fn euler_xyz_to_matrix(rpy: [f64; 3]) -> Mat3 {
    matmul(&rot_z(rpy[2]), &matmul(&rot_y(rpy[1]), &rot_x(rpy[0])))
}

/// Rotation -> extrinsic-xyz Euler angles `[roll, pitch, yaw]`, roll and yaw in (-pi, pi], pitch in
/// [-pi/2, pi/2]. In gimbal lock (pitch = ±pi/2) yaw is set to 0, as scipy does.
pub fn matrix_to_euler_xyz(m: &Mat3) -> [f64; 3] {
    // m = Rz(c) Ry(b) Rx(a): m[2][0] = -sin b, m[2][1] = sin a cos b, m[2][2] = cos a cos b,
    // m[0][0] = cos b cos c, m[1][0] = cos b sin c.
    let cos_b = m[0][0].hypot(m[1][0]);
    let pitch = (-m[2][0]).atan2(cos_b);
    if cos_b > GIMBAL_EPS {
        [m[2][1].atan2(m[2][2]), pitch, m[1][0].atan2(m[0][0])]
    } else if m[2][0] < 0.0 {
        // pitch = +pi/2: m[0][1] = sin(a - c), m[0][2] = cos(a - c); with c = 0, a = atan2(m01, m02).
        [m[0][1].atan2(m[0][2]), pitch, 0.0]
    } else {
        // pitch = -pi/2: m[0][1] = -sin(a + c), m[0][2] = -cos(a + c).
        [(-m[0][1]).atan2(-m[0][2]), pitch, 0.0]
    }
}

/// The extrinsic-xyz Euler angles of `R(action) · R(state)^-1`.
pub fn relative_rpy(action: [f64; 3], state: [f64; 3]) -> [f64; 3] {
    let r = matmul(&euler_xyz_to_matrix(action), &transpose(&euler_xyz_to_matrix(state)));
    matrix_to_euler_xyz(&r)
}

fn triple(v: &[f32], at: usize) -> [f64; 3] {
    [v[at] as f64, v[at + 1] as f64, v[at + 2] as f64]
}

/// One absolute 14-D action -> its delta relative to the absolute 14-D state `state`.
pub fn delta_action(action: &[f32], state: &[f32]) -> Result<[f32; ACTION_DIM]> {
    ensure!(
        action.len() == ACTION_DIM && state.len() == ACTION_DIM,
        "chunk-wise deltas need {ACTION_DIM}-D end-effector actions and states \
         ([left xyz, rpy, grip, right xyz, rpy, grip]), got action dim {} and state dim {}",
        action.len(),
        state.len()
    );
    let mut out = [0f32; ACTION_DIM];
    for arm in ARM_OFFSETS {
        for i in 0..3 {
            out[arm + i] = action[arm + i] - state[arm + i];
        }
        let rpy = relative_rpy(triple(action, arm + 3), triple(state, arm + 3));
        for (i, v) in rpy.iter().enumerate() {
            out[arm + 3 + i] = *v as f32;
        }
        out[arm + 6] = action[arm + 6];
    }
    Ok(out)
}

/// Python's `round` (half to even) of `fps * chunk_seconds`: the control steps one chunk spans.
pub fn steps_per_chunk(fps: f64, chunk_seconds: f64) -> usize {
    (fps * chunk_seconds).round_ties_even().max(0.0) as usize
}

/// Valid leading steps of a chunk at a frame with `frames_left` frames from it to the episode end (itself
/// included): `min(round(fps * T), horizon, frames_left)`.
pub fn valid_steps(fps: f64, chunk_seconds: f64, horizon: usize, frames_left: usize) -> usize {
    steps_per_chunk(fps, chunk_seconds).min(horizon).min(frames_left)
}

/// One action chunk in the model's delta representation.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// `[horizon, ACTION_DIM]`, row-major; steps at and after `valid_steps` are zero.
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub valid_steps: usize,
}

impl Chunk {
    /// Step `i` (`ACTION_DIM` floats).
    pub fn step(&self, i: usize) -> &[f32] {
        &self.actions[i * ACTION_DIM..(i + 1) * ACTION_DIM]
    }
}

/// The chunk at frame `t` of absolute `actions` / `states` recorded at `fps`.
pub fn chunk_from(
    actions: &[Vec<f32>],
    states: &[Vec<f32>],
    fps: f64,
    t: usize,
    horizon: usize,
    chunk_seconds: f64,
) -> Result<Chunk> {
    ensure!(actions.len() == states.len(), "{} actions but {} states", actions.len(), states.len());
    ensure!(t < actions.len(), "frame {t} is past the episode end ({} frames)", actions.len());
    ensure!(horizon > 0, "the horizon must be at least 1");
    let valid = valid_steps(fps, chunk_seconds, horizon, actions.len() - t);
    let mut out = vec![0f32; horizon * ACTION_DIM];
    for (i, action) in actions[t..t + valid].iter().enumerate() {
        out[i * ACTION_DIM..(i + 1) * ACTION_DIM].copy_from_slice(&delta_action(action, &states[t])?);
    }
    Ok(Chunk { actions: out, horizon, valid_steps: valid })
}

/// The chunk at frame `t` of `episode` (see [`chunk_from`]).
pub fn chunk_at(episode: &Episode, t: usize, horizon: usize, chunk_seconds: f64) -> Result<Chunk> {
    chunk_from(&episode.actions, &episode.states, episode.fps, t, horizon, chunk_seconds)
        .map_err(|e| anyhow!("episode {} frame {t}: {e:#}", episode.index))
}

// ---------------------------------------------------------------------------------------------------------
// The TD timeline.

/// End of the subtask active at frame `t`: the first later frame whose annotation differs from frame t's, or
/// the episode length when the annotation does not change again.
pub fn subtask_end(subtask: &[Option<usize>], t: usize) -> usize {
    let Some(current) = subtask.get(t) else { return subtask.len() };
    subtask[t + 1..].iter().position(|s| s != current).map_or(subtask.len(), |i| t + 1 + i)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn euler_matrix_matches_scipy() {
        // scipy 1.17.1: Rotation.from_euler('xyz', [0.1, 0.2, 0.3]).as_matrix()
        let expect = [
            [0.9362933635841993, -0.27509584731824377, 0.21835066314633444],
            [0.2896294776255156, 0.9564250858492325, -0.03695701352462507],
            [-0.19866933079506122, 0.0978433950072557, 0.975170327201816],
        ];
        let m = euler_xyz_to_matrix([0.1, 0.2, 0.3]);
        for i in 0..3 {
            assert!(close(&m[i], &expect[i], 1e-12), "{m:?}");
        }
        assert!(close(&matrix_to_euler_xyz(&m), &[0.1, 0.2, 0.3], 1e-12));
    }

    #[test]
    fn relative_rpy_matches_scipy() {
        // Made with scipy 1.17.1 / numpy 2.4.6:
        //   (R.from_euler('xyz', a) * R.from_euler('xyz', s).inv()).as_euler('xyz')
        let cases: [([f64; 3], [f64; 3], [f64; 3]); 4] = [
            ([0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [0.1, 0.2, 0.3]),
            ([0.1, 0.2, 0.3], [0.05, -0.1, 0.2], [-0.0111931111, 0.303897146, 0.0957581308]),
            ([1.2, -0.7, 2.9], [-0.4, 0.3, -2.8], [-1.7959663754, 0.323158719, -0.5287269847]),
            ([3.0, 1.4, -3.0], [-3.0, -1.4, 3.0], [3.1408674918, -0.338140295, -2.8541591806]),
        ];
        for (a, s, expect) in cases {
            let got = relative_rpy(a, s);
            assert!(close(&got, &expect, 1e-9), "a={a:?} s={s:?}: {got:?} != {expect:?}");
        }
        // Identity: an action equal to the state has zero rotation delta.
        assert!(close(&relative_rpy([0.4, -1.1, 2.0], [0.4, -1.1, 2.0]), &[0.0; 3], 1e-12));
    }

    #[test]
    fn gimbal_lock_follows_scipy() {
        // scipy 1.17.1: R.from_euler('xyz', [0.3, ±pi/2, 0.5]).as_euler('xyz') (it warns and zeroes yaw)
        let half_pi = std::f64::consts::FRAC_PI_2;
        let up = matrix_to_euler_xyz(&euler_xyz_to_matrix([0.3, half_pi, 0.5]));
        assert!(close(&up, &[-0.2, half_pi, 0.0], 1e-7), "{up:?}");
        let down = matrix_to_euler_xyz(&euler_xyz_to_matrix([0.3, -half_pi, 0.5]));
        assert!(close(&down, &[0.8, -half_pi, 0.0], 1e-7), "{down:?}");
    }

    #[test]
    fn delta_action_layout() {
        let state: Vec<f32> = vec![0.1, 0.2, 0.3, 0.05, -0.1, 0.2, 0.9, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.1];
        let action: Vec<f32> = vec![0.2, 0.1, 0.5, 0.1, 0.2, 0.3, 0.25, 1.5, 2.0, 2.0, 0.1, 0.2, 0.3, 0.75];
        let d = delta_action(&action, &state).unwrap();
        // Left: position difference, the scipy case above, absolute grip. Right: the state's rotation is the
        // identity, so the rotation delta is the action's own angles.
        let left: [f64; 7] = [0.1, -0.1, 0.2, -0.0111931111, 0.303897146, 0.0957581308, 0.25];
        let right: [f64; 7] = [0.5, 0.0, -1.0, 0.1, 0.2, 0.3, 0.75];
        for (i, (g, e)) in d.iter().zip(left.iter().chain(&right)).enumerate() {
            assert!((*g as f64 - e).abs() < 1e-6, "dim {i}: {g} != {e}");
        }
        assert!(delta_action(&action[..13], &state).is_err());
    }

    #[test]
    fn rounding_is_half_to_even() {
        assert_eq!(steps_per_chunk(30.0, 1.0), 30);
        assert_eq!(steps_per_chunk(50.0, 1.0), 50);
        assert_eq!(steps_per_chunk(25.0, 0.5), 12); // Python round(12.5) == 12
        assert_eq!(steps_per_chunk(15.0, 0.5), 8); // round(7.5) == 8
        assert_eq!(steps_per_chunk(30.0, 0.51), 15); // 15.3
    }

    #[test]
    fn valid_steps_cap_at_horizon_and_episode_end() {
        assert_eq!(valid_steps(30.0, 1.0, 50, 1000), 30);
        assert_eq!(valid_steps(50.0, 1.0, 50, 1000), 50);
        assert_eq!(valid_steps(60.0, 1.0, 50, 1000), 50);
        assert_eq!(valid_steps(30.0, 1.0, 50, 7), 7);
        assert_eq!(valid_steps(50.0, 1.0, 60, 1000), 50);
    }

    fn straight_line(n: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let pose = |i: usize| {
            let x = i as f32 * 0.01;
            vec![x, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, -x, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25]
        };
        let states: Vec<_> = (0..n).map(pose).collect();
        let actions: Vec<_> = (0..n).map(|i| pose(i + 1)).collect();
        (actions, states)
    }

    #[test]
    fn chunk_masks_trailing_steps() {
        let (actions, states) = straight_line(100);
        let c = chunk_from(&actions, &states, 30.0, 10, 50, 1.0).unwrap();
        assert_eq!(c.valid_steps, 30);
        assert_eq!(c.actions.len(), 50 * ACTION_DIM);
        // step i is a_{t+i} - s_t = 0.01 * (i + 1) along left x.
        for i in 0..30 {
            assert!((c.step(i)[0] - 0.01 * (i as f32 + 1.0)).abs() < 1e-5);
            assert!((c.step(i)[7] + 0.01 * (i as f32 + 1.0)).abs() < 1e-5);
            assert_eq!(c.step(i)[6], 0.5);
        }
        assert!(c.actions[30 * ACTION_DIM..].iter().all(|v| *v == 0.0));
        // 50 fps fills the horizon; near the end only the frames left are valid.
        assert_eq!(chunk_from(&actions, &states, 50.0, 10, 50, 1.0).unwrap().valid_steps, 50);
        assert_eq!(chunk_from(&actions, &states, 50.0, 95, 50, 1.0).unwrap().valid_steps, 5);
        assert!(chunk_from(&actions, &states, 50.0, 100, 50, 1.0).is_err());
    }

    #[test]
    fn subtask_end_finds_the_next_change() {
        let s = [Some(0), Some(0), Some(0), Some(1), Some(1), None, None, Some(2)];
        assert_eq!(subtask_end(&s, 0), 3);
        assert_eq!(subtask_end(&s, 2), 3);
        assert_eq!(subtask_end(&s, 3), 5);
        assert_eq!(subtask_end(&s, 5), 7);
        assert_eq!(subtask_end(&s, 7), 8);
        assert_eq!(subtask_end(&s, 8), 8);
    }
}
