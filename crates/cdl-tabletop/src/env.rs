//! [`TableTopEnv`]: `B` scenes stepped in parallel, each with its own seeded stream.

use cdl_parallel::Pool;
use rand::{Rng, RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;

use crate::TableTopError;
use crate::layout::*;
use crate::scene::{Noise, Scene};

/// Envs per work item of the thread pool.
const BLOCK: usize = 64;

/// The random stream `stream` (0: dynamics, 1: ground-truth check) of `seed`.
pub(crate) fn stream(seed: u64, stream: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(seed ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15).rotate_left(17))
}

/// The step noise, drawn in a fixed order (so that two scenes given the same stream state take
/// the same random-walk steps whatever their states: common random numbers).
pub fn draw_noise<R: Rng>(rng: &mut R) -> Noise {
    let mut n = || -> f32 { rng.sample(StandardNormal) };
    let rand = [n() * RAND_STEP_STD, n() * RAND_STEP_STD];
    let markers = std::array::from_fn(|_| [n() * MARKER_STEP_STD, n() * MARKER_STEP_STD]);
    Noise { rand, markers }
}

/// A state from the reset distribution: the three cubes uniform in the object range with
/// centres at least `min_separation` apart (rejection sampling), resting on the table; the
/// markers uniform in their range; the end-effector uniform in its reset box; the gripper open.
pub fn reset_state<R: Rng>(rng: &mut R, min_separation: f32, state: &mut [f32]) {
    let cubes = loop {
        let xy: [[f32; 2]; 3] = std::array::from_fn(|_| {
            [
                rng.random_range(OBJECT_LOW.x..OBJECT_HIGH.x),
                rng.random_range(OBJECT_LOW.y..OBJECT_HIGH.y),
            ]
        });
        let far = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) >= min_separation;
        if far(xy[0], xy[1]) && far(xy[0], xy[2]) && far(xy[1], xy[2]) {
            break xy;
        }
    };
    for (k, at) in [MOV, UNM, RAND].into_iter().enumerate() {
        state[at..at + 3].copy_from_slice(&[cubes[k][0], cubes[k][1], CUBE_HALF]);
    }
    for at in MARKERS {
        state[at] = rng.random_range(MARKER_LOW.x..MARKER_HIGH.x);
        state[at + 1] = rng.random_range(MARKER_LOW.y..MARKER_HIGH.y);
        state[at + 2] = MARKER_Z;
    }
    for k in 0..3 {
        state[EEF + k] = rng.random_range(EEF_RESET_LOW[k]..EEF_RESET_HIGH[k]);
    }
    state[GRIPPER_L] = FINGER_OPEN;
    state[GRIPPER_R] = -FINGER_OPEN;
}

fn check_len(
    name: &'static str,
    got: usize,
    envs: usize,
    width: usize,
) -> Result<(), TableTopError> {
    if got != envs * width {
        return Err(TableTopError::Shape {
            name,
            expected: envs * width,
            got,
        });
    }
    Ok(())
}

/// The batch's saved state (see [`TableTopEnv::snapshot`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    /// The `[B, 23]` states.
    pub states: Vec<f32>,
    /// Steps taken in each env's episode.
    pub steps: Vec<u32>,
    /// Envs whose episode ended at the last step.
    pub needs_reset: Vec<bool>,
    /// Each env's stream state.
    pub rng_states: Vec<u128>,
}

/// `B` table-top scenes with one seeded stream each and gymnasium's NEXT_STEP autoreset.
///
/// Results do not depend on the number of threads or on how the batch is split: env `i`'s
/// trajectory is a function of its seed and its actions only.
pub struct TableTopEnv {
    num_envs: usize,
    episode_length: u32,
    min_separation: f32,
    pool: Pool,
    scenes: Vec<Scene>,
    states: Vec<f32>,
    steps: Vec<u32>,
    needs_reset: Vec<bool>,
    rngs: Vec<Pcg64Mcg>,
}

impl TableTopEnv {
    /// `num_envs` scenes; env `i` is seeded with `seed + i` and reset; `episode_length` steps per
    /// episode; `min_separation` metres between the cubes' reset centres; `num_threads` None for
    /// rayon's global pool.
    pub fn new(
        num_envs: usize,
        episode_length: u32,
        min_separation: f32,
        seed: u64,
        num_threads: Option<usize>,
    ) -> Result<Self, TableTopError> {
        if num_envs == 0 {
            return Err(TableTopError::Invalid("num_envs must be >= 1".into()));
        }
        if episode_length == 0 {
            return Err(TableTopError::Invalid("episode_length must be >= 1".into()));
        }
        // Three centres at least `s` apart fit in the 0.6 x 0.8 range for s below ~0.5.
        if !(0.0..=0.4).contains(&min_separation) {
            return Err(TableTopError::Invalid(format!(
                "min_separation must be in [0, 0.4] metres, got {min_separation}"
            )));
        }
        let pool = Pool::new(num_threads).map_err(|e| TableTopError::ThreadPool(e.to_string()))?;
        let mut env = TableTopEnv {
            num_envs,
            episode_length,
            min_separation,
            pool,
            scenes: (0..num_envs).map(|_| Scene::new()).collect(),
            states: vec![0.0; num_envs * NUM_VARIABLES],
            steps: vec![0; num_envs],
            needs_reset: vec![false; num_envs],
            rngs: (0..num_envs)
                .map(|i| stream(seed.wrapping_add(i as u64), 0))
                .collect(),
        };
        env.reset(None, None)?;
        Ok(env)
    }

    /// Number of envs `B`.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Steps per episode.
    pub fn episode_length(&self) -> u32 {
        self.episode_length
    }

    /// Smallest distance between the cubes' reset centres.
    pub fn min_separation(&self) -> f32 {
        self.min_separation
    }

    /// The `[B, 23]` current states.
    pub fn states(&self) -> &[f32] {
        &self.states
    }

    /// Steps taken in each env's current episode.
    pub fn elapsed_steps(&self) -> &[u32] {
        &self.steps
    }

    /// Resets the envs of `mask` (all if None), re-seeding env `i` from `seeds[i]` first if
    /// given. Nothing changes when an argument is invalid.
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
    ) -> Result<(), TableTopError> {
        let b = self.num_envs;
        if let Some(s) = seeds {
            check_len("seeds", s.len(), b, 1)?;
        }
        if let Some(m) = mask {
            check_len("mask", m.len(), b, 1)?;
        }
        for i in (0..b).filter(|&i| mask.is_none_or(|m| m[i])) {
            if let Some(s) = seeds {
                self.rngs[i] = stream(s[i], 0);
            }
            let state = &mut self.states[i * NUM_VARIABLES..(i + 1) * NUM_VARIABLES];
            reset_state(&mut self.rngs[i], self.min_separation, state);
            self.steps[i] = 0;
            self.needs_reset[i] = false;
        }
        Ok(())
    }

    /// Writes the `[B, 23]` observations to `obs`.
    pub fn observe(&self, obs: &mut [f32]) -> Result<(), TableTopError> {
        check_len("obs", obs.len(), self.num_envs, NUM_VARIABLES)?;
        obs.copy_from_slice(&self.states);
        Ok(())
    }

    /// Steps every env with its action (`[B, 4]`, finite; values are clipped to `[-1, 1]`) and
    /// writes the successor states to `obs` and the episode ends to `truncated`. An env whose
    /// episode ended at the previous step ignores its action, resets and returns its first state
    /// (NEXT_STEP autoreset). Nothing changes when an argument is invalid.
    pub fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        truncated: &mut [bool],
    ) -> Result<(), TableTopError> {
        let b = self.num_envs;
        check_len("actions", actions.len(), b, ACTION_DIM)?;
        check_len("obs", obs.len(), b, NUM_VARIABLES)?;
        check_len("truncated", truncated.len(), b, 1)?;
        if let Some(k) = actions.iter().position(|a| !a.is_finite()) {
            let env = k / ACTION_DIM;
            return Err(TableTopError::Invalid(format!(
                "actions of env {env} are not finite: {:?}",
                &actions[env * ACTION_DIM..(env + 1) * ACTION_DIM]
            )));
        }
        let (episode, separation) = (self.episode_length, self.min_separation);
        let d = NUM_VARIABLES;
        let items: Vec<_> = self
            .scenes
            .chunks_mut(BLOCK)
            .zip(self.states.chunks_mut(BLOCK * d))
            .zip(self.steps.chunks_mut(BLOCK))
            .zip(self.needs_reset.chunks_mut(BLOCK))
            .zip(self.rngs.chunks_mut(BLOCK))
            .zip(actions.chunks(BLOCK * ACTION_DIM))
            .zip(obs.chunks_mut(BLOCK * d))
            .zip(truncated.chunks_mut(BLOCK))
            .collect();
        self.pool.for_each(
            items,
            |(((((((scenes, states), steps), resets), rngs), acts), obs), trunc)| {
                for i in 0..scenes.len() {
                    let state = &mut states[i * d..(i + 1) * d];
                    if resets[i] {
                        reset_state(&mut rngs[i], separation, state);
                        steps[i] = 0;
                        resets[i] = false;
                        trunc[i] = false;
                    } else {
                        let noise = draw_noise(&mut rngs[i]);
                        scenes[i].step(state, &acts[i * ACTION_DIM..(i + 1) * ACTION_DIM], &noise);
                        steps[i] += 1;
                        trunc[i] = steps[i] >= episode;
                        resets[i] = trunc[i];
                    }
                    obs[i * d..(i + 1) * d].copy_from_slice(state);
                }
            },
        );
        Ok(())
    }

    /// Puts env `i` into state `states[i]` (`[B, 23]`, finite) and starts a fresh episode there.
    /// Any finite state is accepted, also far outside the reset ranges (out-of-distribution
    /// states); overlapping shapes are pushed apart by the contact solver at the next step.
    pub fn set_state(&mut self, states: &[f32]) -> Result<(), TableTopError> {
        check_len("states", states.len(), self.num_envs, NUM_VARIABLES)?;
        if let Some(k) = states.iter().position(|s| !s.is_finite()) {
            return Err(TableTopError::Invalid(format!(
                "state of env {} is not finite (variable {} = {})",
                k / NUM_VARIABLES,
                VARIABLE_NAMES[k % NUM_VARIABLES],
                states[k]
            )));
        }
        self.states.copy_from_slice(states);
        self.steps.iter_mut().for_each(|s| *s = 0);
        self.needs_reset.iter_mut().for_each(|r| *r = false);
        Ok(())
    }

    /// Everything a later [`TableTopEnv::restore`] needs to continue exactly from here (the
    /// scenes keep nothing between steps but the states).
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            states: self.states.clone(),
            steps: self.steps.clone(),
            needs_reset: self.needs_reset.clone(),
            rng_states: self.rngs.iter().map(|r| r.state()).collect(),
        }
    }

    /// Restores a [`Snapshot`] of an env with the same number of envs.
    pub fn restore(&mut self, snapshot: &Snapshot) -> Result<(), TableTopError> {
        let b = self.num_envs;
        check_len("snapshot.states", snapshot.states.len(), b, NUM_VARIABLES)?;
        check_len("snapshot.steps", snapshot.steps.len(), b, 1)?;
        check_len("snapshot.needs_reset", snapshot.needs_reset.len(), b, 1)?;
        check_len("snapshot.rng_states", snapshot.rng_states.len(), b, 1)?;
        if snapshot.states.iter().any(|s| !s.is_finite()) {
            return Err(TableTopError::Invalid(
                "snapshot.states are not finite".into(),
            ));
        }
        self.states.copy_from_slice(&snapshot.states);
        self.steps.copy_from_slice(&snapshot.steps);
        self.needs_reset.copy_from_slice(&snapshot.needs_reset);
        for (rng, &state) in self.rngs.iter_mut().zip(&snapshot.rng_states) {
            *rng = Pcg64Mcg::new(state);
        }
        Ok(())
    }
}
