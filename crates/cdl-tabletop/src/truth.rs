//! The scene's structural causal graph and an interventional check of it.
//!
//! **Structural graph** ([`structural_graph`]), the object-level truth of the robosuite scene
//! expanded to the 23 variables exactly as `cdl.envs.manipulation.ground_truth_graph()` does:
//! every variable of the interacting group {eef, gripper, mov} depends on every variable of the
//! group, on every variable of `unm` and `rand` (a blocker's full position decides a contact)
//! and on the action; every variable depends on itself (Assumption A3); `unm`, `rand` and the
//! markers depend on nothing else. In this scene the mechanism of [`crate::Scene::step`] reads
//! exactly these inputs: the fingers read the end-effector and the three cubes (a closing
//! finger stops at a cube between the fingers), the contact solver couples the gripper, `mov`,
//! `unm` and `rand`, and nothing reads a marker.
//!
//! **Interventional check** ([`check`]): from `samples` base states, for every column `i` (each
//! variable and the action) it sets `s_i` (or the action) to a new value and steps both the base
//! and the perturbed state with the same action and the same random-walk draws (common random
//! numbers; a step is a pure function of state, action and draws). An edge `i -> j` is *seen*
//! when `s_j(t+1)` differs by more than `tolerance` in some sample. The counts per edge say how
//! often; a structural edge that is never seen in `n` samples has, with 95% confidence, a
//! probability below `3 / n` of showing under the check's perturbations (rule of three), and an
//! edge outside the structural graph that is seen would be a bug of the mechanism.
//!
//! Half of the base states come from the reset distribution (where contacts are rare) and half
//! are *contact states*: the end-effector within a few centimetres of a randomly chosen cube,
//! the fingers at a random opening, `mov` next to `unm` or `rand` in half of them, so that the
//! rules that need a contact get exercised.

use cdl_parallel::Pool;
use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use crate::TableTopError;
use crate::env::{draw_noise, reset_state, stream};
use crate::layout::*;
use crate::scene::Scene;

/// The `(23, 24)` structural graph (row-major; row = effect, column = cause, last column = the
/// action), as documented in the module.
pub fn structural_graph() -> Vec<bool> {
    let d = NUM_VARIABLES;
    let mut g = vec![false; d * (d + 1)];
    let group = EEF..UNM; // eef, gripper, mov
    let blockers = UNM..MARKERS[0]; // unm, rand
    for j in group.clone() {
        for i in group.clone().chain(blockers.clone()) {
            g[j * (d + 1) + i] = true;
        }
        g[j * (d + 1) + d] = true;
    }
    for j in 0..d {
        g[j * (d + 1) + j] = true;
    }
    g
}

/// Settings of [`check`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CheckSettings {
    /// Base states (each is stepped once per column and once unperturbed).
    pub samples: usize,
    /// Seed of the states, actions, perturbations and draws.
    pub seed: u64,
    /// Smallest change of a next-state variable that counts as an effect (metres).
    pub tolerance: f32,
}

impl Default for CheckSettings {
    fn default() -> Self {
        CheckSettings {
            samples: 20_000,
            seed: 0,
            tolerance: 1e-5,
        }
    }
}

/// Result of [`check`]: how often each edge was seen.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckResult {
    /// Base states used.
    pub samples: usize,
    /// `(23, 24)` row-major counts: samples in which perturbing column `i` changed `s_j(t+1)`.
    pub seen: Vec<u32>,
    /// The structural graph the counts are compared with.
    pub structural: Vec<bool>,
}

impl CheckResult {
    /// Edges of the structural graph that were never seen.
    pub fn unseen_structural(&self) -> Vec<(usize, usize)> {
        self.pairs(|seen, structural| structural && seen == 0)
    }

    /// Edges outside the structural graph that were seen (empty for a correct mechanism).
    pub fn seen_outside(&self) -> Vec<(usize, usize)> {
        self.pairs(|seen, structural| !structural && seen > 0)
    }

    fn pairs(&self, pick: impl Fn(u32, bool) -> bool) -> Vec<(usize, usize)> {
        let w = NUM_VARIABLES + 1;
        (0..self.seen.len())
            .filter(|&k| pick(self.seen[k], self.structural[k]))
            .map(|k| (k / w, k % w))
            .collect()
    }
}

/// A contact state: the reset distribution with the end-effector moved next to a cube, the
/// fingers at a random opening, and in half of the states `mov` moved next to `unm` or `rand`.
fn contact_state(rng: &mut Pcg64Mcg, state: &mut [f32]) {
    reset_state(rng, 0.1, state);
    let cube = [MOV, UNM, RAND][rng.random_range(0..3usize)];
    for k in 0..2 {
        state[EEF + k] = state[cube + k] + rng.random_range(-0.05f32..0.05);
    }
    state[EEF + 2] = rng.random_range(0.0f32..0.08);
    let q = rng.random_range(FINGER_CLOSED..FINGER_OPEN);
    state[GRIPPER_L] = q;
    state[GRIPPER_R] = -q;
    if rng.random_bool(0.5) {
        let other = if rng.random_bool(0.5) { UNM } else { RAND };
        let axis = rng.random_range(0..2usize);
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        state.copy_within(other..other + 3, MOV);
        state[MOV + axis] += side * (2.0 * CUBE_HALF + rng.random_range(0.0f32..0.02));
        state[MOV + 1 - axis] += rng.random_range(-0.02f32..0.02);
    }
}

/// Sets column `i` of (`state`, `action`) to a new value: a position moves by up to 5 cm (up to
/// 2 cm for heights, which stay above the table), the finger joint takes a new value in its
/// range (both fingers), the action is drawn anew.
fn perturb(rng: &mut Pcg64Mcg, i: usize, state: &mut [f32], action: &mut [f32; 4]) {
    if i == NUM_VARIABLES {
        *action = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
    } else if i == GRIPPER_L || i == GRIPPER_R {
        let q = rng.random_range(FINGER_CLOSED..FINGER_OPEN);
        state[i] = if i == GRIPPER_L { q } else { -q };
    } else if (i - EEF) % 3 == 2 && i < MARKERS[0] && i != EEF + 2 {
        // Heights of the cubes.
        state[i] += rng.random_range(0.0f32..0.02);
    } else if i == EEF + 2 {
        state[i] = (state[i] + rng.random_range(-0.02f32..0.02)).max(0.0);
    } else {
        state[i] += rng.random_range(-0.05f32..0.05);
    }
}

/// Runs the interventional check (in parallel on `num_threads`, None: rayon's global pool; the
/// result does not depend on the thread count).
pub fn check(
    settings: &CheckSettings,
    num_threads: Option<usize>,
) -> Result<CheckResult, TableTopError> {
    if settings.samples == 0 {
        return Err(TableTopError::Invalid("samples must be >= 1".into()));
    }
    if !(settings.tolerance > 0.0 && settings.tolerance.is_finite()) {
        return Err(TableTopError::Invalid(format!(
            "tolerance must be a positive number, got {}",
            settings.tolerance
        )));
    }
    let pool = Pool::new(num_threads).map_err(|e| TableTopError::ThreadPool(e.to_string()))?;
    let (d, w) = (NUM_VARIABLES, NUM_VARIABLES + 1);
    const CHUNK: usize = 256;
    let chunks: Vec<(usize, std::sync::Mutex<Vec<u32>>)> = (0..settings.samples.div_ceil(CHUNK))
        .map(|c| (c, std::sync::Mutex::new(vec![0u32; d * w])))
        .collect();
    pool.for_each(chunks.iter().collect(), |(c, counts)| {
        let mut scene = Scene::new();
        let mut local = vec![0u32; d * w];
        let (mut base, mut next, mut other) = (
            [0f32; NUM_VARIABLES],
            [0f32; NUM_VARIABLES],
            [0f32; NUM_VARIABLES],
        );
        for k in c * CHUNK..((c + 1) * CHUNK).min(settings.samples) {
            let mut rng = stream(settings.seed.wrapping_add(k as u64), 1);
            if k % 2 == 0 {
                reset_state(&mut rng, 0.1, &mut base);
            } else {
                contact_state(&mut rng, &mut base);
            }
            let action: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
            let noise = draw_noise(&mut rng);
            next.copy_from_slice(&base);
            scene.step(&mut next, &action, &noise);
            for i in 0..w {
                other.copy_from_slice(&base);
                let mut act = action;
                perturb(&mut rng, i, &mut other, &mut act);
                scene.step(&mut other, &act, &noise);
                for j in 0..d {
                    if (other[j] - next[j]).abs() > settings.tolerance {
                        local[j * w + i] += 1;
                    }
                }
            }
        }
        *counts.lock().expect("no panics while counting") = local;
    });
    let mut seen = vec![0u32; d * w];
    for (_, counts) in &chunks {
        for (s, c) in seen.iter_mut().zip(counts.lock().expect("counted").iter()) {
            *s += c;
        }
    }
    Ok(CheckResult {
        samples: settings.samples,
        seen,
        structural: structural_graph(),
    })
}
