//! The batched environment: `num_envs` independent boards stored as a struct of arrays.
//!
//! Every env has its own PCG stream for its dynamics (resets, goals, random objects) and another
//! one for the collection policies, both derived from the env's seed (env `i` of a batch built
//! with `seed` gets `seed + i`, as in gymnasium). Envs are stepped in parallel blocks with rayon;
//! since no env reads another's stream, results are independent of the thread count and of how a
//! batch is split. In a forked child the blocks run on the calling thread (see `cdl-parallel`).
//!
//! Episodes follow gymnasium's NEXT_STEP autoreset: the step that ends an episode returns the
//! final observation with `truncated = true`; the next `step` ignores that env's action, resets it
//! and returns the first observation of the new episode with reward 0 and no termination flags.

use std::sync::Arc;

use cdl_parallel::Pool;
use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use crate::PhysicalError;
use crate::policy::{self, Policy, Script};
use crate::rules::{Board, NUM_DIRECTIONS, Outcome, cell_x, cell_y, occupant, pack, write_obs};

/// Envs per parallel work item.
const BLOCK: usize = 256;

/// Counts of move outcomes, indexed by [`Outcome`] discriminant.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MoveCounts(pub [u64; 7]);

impl MoveCounts {
    #[inline(always)]
    fn record(&mut self, outcome: Outcome) {
        self.0[outcome as usize] += 1;
    }

    /// Number of moves with `outcome`.
    pub fn get(&self, outcome: Outcome) -> u64 {
        self.0[outcome as usize]
    }

    /// Successful pushes.
    pub fn pushes(&self) -> u64 {
        self.get(Outcome::Pushed)
    }

    /// Attempted moves that moved nothing (wall, heavier occupant, double push, push off grid).
    pub fn blocked(&self) -> u64 {
        Outcome::ALL
            .iter()
            .filter(|o| o.is_blocked())
            .map(|&o| self.get(o))
            .sum()
    }

    /// All recorded moves.
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }

    fn add(mut self, other: &MoveCounts) -> MoveCounts {
        for (a, b) in self.0.iter_mut().zip(other.0) {
            *a += b;
        }
        self
    }
}

pub use cdl_engine::StepOutput;

/// SplitMix64 finaliser: a bijective 64-bit mixer.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The PCG stream `stream` (0: dynamics, 1: policy, 2: ground-truth sampling) of `seed`.
pub(crate) fn stream_rng(seed: u64, stream: u64) -> Pcg64Mcg {
    let hi = splitmix64(seed);
    let lo = splitmix64(hi ^ splitmix64(stream));
    Pcg64Mcg::new(((hi as u128) << 64) | lo as u128)
}

/// Places every object of `board` uniformly at random in distinct cells (rejection sampling,
/// which is uniform over ordered placements).
pub(crate) fn random_placement(board: &Board, rng: &mut Pcg64Mcg, cells: &mut [u16]) {
    let (w, h) = (board.width() as u8, board.height() as u8);
    for k in 0..cells.len() {
        cells[k] = loop {
            let c = pack(rng.random_range(0..w), rng.random_range(0..h));
            if occupant(&cells[..k], c).is_none() {
                break c;
            }
        };
    }
}

/// Uniformly random direction of every random object, then one transition; returns the agent's
/// outcome and records the random objects' outcomes.
#[inline(always)]
fn random_step(
    board: &Board,
    rng: &mut Pcg64Mcg,
    cells: &mut [u16],
    action: usize,
    random_counts: Option<&mut MoveCounts>,
) -> Outcome {
    let n = board.num_objects();
    match random_counts {
        Some(counts) => {
            for r in n..board.total_objects() {
                let direction = rng.random_range(0..NUM_DIRECTIONS as u8);
                counts.record(board.try_move(cells, r, direction));
            }
        }
        None => {
            for r in n..board.total_objects() {
                let direction = rng.random_range(0..NUM_DIRECTIONS as u8);
                board.try_move(cells, r, direction);
            }
        }
    }
    board.apply_action(cells, action)
}

/// Mutable views of the per-env arrays of one block of envs.
struct Block<'a> {
    cells: &'a mut [u16],
    goals: &'a mut [u16],
    steps: &'a mut [u32],
    needs_reset: &'a mut [bool],
    success: &'a mut [bool],
    rngs: &'a mut [Pcg64Mcg],
    agent_counts: &'a mut [MoveCounts],
    random_counts: &'a mut [MoveCounts],
}

/// The policy's views of one block of envs.
struct PolicyBlock<'a> {
    cells: &'a [u16],
    rngs: &'a mut [Pcg64Mcg],
    scripts: &'a mut [Script],
    out: &'a mut [i64],
}

/// Episode settings shared by all envs.
#[derive(Debug, Clone, Copy)]
struct Episode {
    max_steps: u32,
    goal_steps: u32,
}

/// Resets one env: random placement, goal after `goal_steps` random moves; returns success.
fn reset_env(
    board: &Board,
    episode: Episode,
    cells: &mut [u16],
    goal: &mut [u16],
    rng: &mut Pcg64Mcg,
) -> bool {
    random_placement(board, rng, cells);
    let mut scratch = [0u16; crate::rules::MAX_OBJECTS];
    let scratch = &mut scratch[..cells.len()];
    scratch.copy_from_slice(cells);
    for _ in 0..episode.goal_steps {
        let action = rng.random_range(0..board.num_actions());
        random_step(board, rng, scratch, action, None);
    }
    goal.copy_from_slice(&scratch[..goal.len()]);
    board.mean_distance(cells, goal) == 0.0
}

/// The reward of every total L1 distance `0 ..= num_objects * (width + height - 2)` to the goal:
/// `max_distance - total / num_objects`, computed once so that a step needs no division.
fn reward_table(board: &Board) -> Vec<f64> {
    let n = board.num_objects();
    let most = n * (board.width() + board.height() - 2);
    (0..=most)
        .map(|total| board.max_distance() - total as f64 / n as f64)
        .collect()
}

/// Writes one env's observation; returns its reward (from [`reward_table`]) and success, in one
/// pass over the objects.
#[inline(always)]
fn observe_env(rewards: &[f64], cells: &[u16], goal: &[u16], obs: &mut [f32]) -> (f64, bool) {
    let mut total = 0u32;
    for (k, (&c, xy)) in cells.iter().zip(obs.chunks_exact_mut(2)).enumerate() {
        let (x, y) = (cell_x(c), cell_y(c));
        xy[0] = x as f32;
        xy[1] = y as f32;
        if let Some(&g) = goal.get(k) {
            total += (x.abs_diff(cell_x(g)) + y.abs_diff(cell_y(g))) as u32;
        }
    }
    (rewards[total as usize], total == 0)
}

impl Block<'_> {
    fn len(&self) -> usize {
        self.steps.len()
    }

    /// Resets env `i` of the block.
    fn reset(&mut self, board: &Board, episode: Episode, i: usize) {
        let (m, n) = (board.total_objects(), board.num_objects());
        let cells = &mut self.cells[i * m..(i + 1) * m];
        let goal = &mut self.goals[i * n..(i + 1) * n];
        self.success[i] = reset_env(board, episode, cells, goal, &mut self.rngs[i]);
        self.steps[i] = 0;
        self.needs_reset[i] = false;
    }
}

/// `num_envs` physical environments stepped together.
#[derive(Debug)]
pub struct PhysicalEnv {
    board: Board,
    num_envs: usize,
    episode: Episode,
    pool: Pool,
    /// [`reward_table`] of the board.
    rewards: Arc<[f64]>,
    cells: Vec<u16>,
    goals: Vec<u16>,
    steps: Vec<u32>,
    needs_reset: Vec<bool>,
    success: Vec<bool>,
    rngs: Vec<Pcg64Mcg>,
    policy_rngs: Vec<Pcg64Mcg>,
    scripts: Vec<Script>,
    agent_counts: Vec<MoveCounts>,
    random_counts: Vec<MoveCounts>,
}

/// The dynamic state of `B` physical envs ([`PhysicalEnv::snapshot`]), env-major.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
#[non_exhaustive]
pub struct Snapshot {
    /// Packed cells (`y << 8 | x`) of every object `[B, M]`.
    pub cells: Vec<u16>,
    /// Packed goal cells of the controllable objects `[B, N]`.
    pub goals: Vec<u16>,
    /// Steps taken in the current episode `[B]`.
    pub elapsed: Vec<u32>,
    /// Whether the env's next step only resets it (NEXT_STEP autoreset) `[B]`.
    pub needs_reset: Vec<bool>,
    /// Whether every controllable object is on its goal `[B]`.
    pub success: Vec<bool>,
    /// The states of the dynamics' random streams `[B]`.
    pub rng_states: Vec<u128>,
    /// The states of the policies' random streams `[B]`.
    pub policy_rng_states: Vec<u128>,
    /// The scripted policy's state per env, as 7 words (kind, then its fields).
    pub scripts: Vec<[u16; 7]>,
    /// Per-env counts of the agent's move outcomes `[B, 7]`.
    pub agent_counts: Vec<[u64; 7]>,
    /// Per-env counts of the random objects' move outcomes `[B, 7]`.
    pub random_counts: Vec<[u64; 7]>,
}

fn check_len(
    argument: &'static str,
    len: usize,
    rows: usize,
    cols: usize,
) -> Result<(), PhysicalError> {
    if len != rows * cols {
        let expected = if cols == 1 {
            format!("({rows},)")
        } else {
            format!("({rows}, {cols})")
        };
        return Err(PhysicalError::Shape {
            argument,
            expected,
            got: len,
        });
    }
    Ok(())
}

impl PhysicalEnv {
    /// `num_envs` envs on `board`, env `i` seeded with `seed + i`, all reset. Episodes last
    /// `max_episode_steps`; goals are the state after `goal_steps` uniformly random actions from
    /// the reset state. `num_threads`: a private rayon pool of that size, or the global pool
    /// (`RAYON_NUM_THREADS`) if None; results never depend on it.
    pub fn new(
        board: Board,
        num_envs: usize,
        max_episode_steps: u32,
        goal_steps: u32,
        seed: u64,
        num_threads: Option<usize>,
    ) -> Result<PhysicalEnv, PhysicalError> {
        let config = |argument, message| Err(PhysicalError::Config { argument, message });
        if num_envs < 1 {
            return config("num_envs", format!("must be >= 1, got {num_envs}"));
        }
        if max_episode_steps < 1 {
            return config(
                "max_episode_steps",
                format!("must be >= 1, got {max_episode_steps}"),
            );
        }
        if num_threads == Some(0) {
            return config(
                "num_threads",
                "must be >= 1 (or None for the global pool), got 0".into(),
            );
        }
        let pool = Pool::new(num_threads).map_err(|e| PhysicalError::ThreadPool {
            threads: num_threads.unwrap_or(0),
            message: e.to_string(),
        })?;
        let (m, n) = (board.total_objects(), board.num_objects());
        let seeds: Vec<u64> = (0..num_envs as u64).map(|i| seed.wrapping_add(i)).collect();
        let mut env = PhysicalEnv {
            num_envs,
            episode: Episode {
                max_steps: max_episode_steps,
                goal_steps,
            },
            pool,
            rewards: reward_table(&board).into(),
            cells: vec![0; num_envs * m],
            goals: vec![0; num_envs * n],
            steps: vec![0; num_envs],
            needs_reset: vec![true; num_envs],
            success: vec![false; num_envs],
            rngs: seeds.iter().map(|&s| stream_rng(s, 0)).collect(),
            policy_rngs: seeds.iter().map(|&s| stream_rng(s, 1)).collect(),
            scripts: vec![Script::default(); num_envs],
            agent_counts: vec![MoveCounts::default(); num_envs],
            random_counts: vec![MoveCounts::default(); num_envs],
            board,
        };
        env.reset(None, None)?;
        Ok(env)
    }

    /// The board every env plays on.
    pub fn board(&self) -> &Board {
        &self.board
    }

    /// Number of envs `B`.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Steps per episode; the last one returns `truncated`.
    pub fn max_episode_steps(&self) -> u32 {
        self.episode.max_steps
    }

    /// Uniformly random actions from the reset state that make an episode's goal.
    pub fn goal_steps(&self) -> u32 {
        self.episode.goal_steps
    }

    /// Packed cells of all envs, `[num_envs, total_objects]`.
    pub fn cells(&self) -> &[u16] {
        &self.cells
    }

    /// Steps taken in the current episode of every env.
    pub fn elapsed_steps(&self) -> &[u32] {
        &self.steps
    }

    /// Whether every controllable object of env `i` is on its goal cell.
    pub fn success(&self) -> &[bool] {
        &self.success
    }

    /// The thread pool and the per-env arrays split into blocks.
    fn blocks(&mut self) -> (&Pool, Vec<Block<'_>>) {
        let (m, n) = (self.board.total_objects(), self.board.num_objects());
        let blocks = self
            .cells
            .chunks_mut(BLOCK * m)
            .zip(self.goals.chunks_mut(BLOCK * n))
            .zip(self.steps.chunks_mut(BLOCK))
            .zip(self.needs_reset.chunks_mut(BLOCK))
            .zip(self.success.chunks_mut(BLOCK))
            .zip(self.rngs.chunks_mut(BLOCK))
            .zip(self.agent_counts.chunks_mut(BLOCK))
            .zip(self.random_counts.chunks_mut(BLOCK))
            .map(
                |(((((((cells, goals), steps), needs_reset), success), rngs), agent), random)| {
                    Block {
                        cells,
                        goals,
                        steps,
                        needs_reset,
                        success,
                        rngs,
                        agent_counts: agent,
                        random_counts: random,
                    }
                },
            )
            .collect();
        (&self.pool, blocks)
    }

    /// Resets the envs selected by `mask` (all if None), re-seeding env `i`'s dynamics and policy
    /// streams from `seeds[i]` first if given (only the reset envs). Nothing changes when an
    /// argument is invalid.
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
    ) -> Result<(), PhysicalError> {
        let b = self.num_envs;
        if let Some(s) = seeds {
            check_len("seeds", s.len(), b, 1)?;
        }
        if let Some(m) = mask {
            check_len("reset_mask", m.len(), b, 1)?;
        }
        for i in (0..b).filter(|&i| mask.is_none_or(|m| m[i])) {
            if let Some(s) = seeds {
                self.rngs[i] = stream_rng(s[i], 0);
                self.policy_rngs[i] = stream_rng(s[i], 1);
            }
            self.scripts[i] = Script::default();
        }
        let (board, episode) = (self.board.clone(), self.episode);
        let work = |(start, mut block): (usize, Block<'_>)| {
            for i in (0..block.len()).filter(|&i| mask.is_none_or(|m| m[start + i])) {
                block.reset(&board, episode, i);
            }
        };
        let (pool, blocks) = self.blocks();
        let items: Vec<_> = blocks
            .into_iter()
            .enumerate()
            .map(|(k, b)| (k * BLOCK, b))
            .collect();
        pool.for_each(items, work);
        Ok(())
    }

    /// Writes the current observations (`[num_envs, num_variables]`) to `obs`.
    pub fn observe(&self, obs: &mut [f32]) -> Result<(), PhysicalError> {
        check_len("obs", obs.len(), self.num_envs, self.board.num_variables())?;
        write_obs(&self.cells, obs);
        Ok(())
    }

    /// Steps every env with `actions` (`[num_envs]`, each in `0 .. 5 * num_objects`); an env whose
    /// episode ended at the previous step ignores its action, resets and returns reward 0
    /// (gymnasium's NEXT_STEP autoreset). Nothing changes when an argument is invalid.
    pub fn step(&mut self, actions: &[i64], out: StepOutput<'_>) -> Result<(), PhysicalError> {
        let (b, d) = (self.num_envs, self.board.num_variables());
        check_len("actions", actions.len(), b, 1)?;
        check_len("obs", out.obs.len(), b, d)?;
        check_len("reward", out.reward.len(), b, 1)?;
        check_len("terminated", out.terminated.len(), b, 1)?;
        check_len("truncated", out.truncated.len(), b, 1)?;
        let num_actions = self.board.num_actions();
        if let Some(env) = actions
            .iter()
            .position(|&a| a < 0 || a as usize >= num_actions)
        {
            return Err(PhysicalError::Action {
                env,
                action: actions[env],
                num_actions,
            });
        }
        let (board, episode) = (self.board.clone(), self.episode);
        let m = board.total_objects();
        let n = board.num_objects();
        let rewards = Arc::clone(&self.rewards);
        let rewards = &rewards[..];
        let work = |(block, actions, out): (Block<'_>, &[i64], StepOutput<'_>)| {
            let envs = block
                .cells
                .chunks_exact_mut(m)
                .zip(block.goals.chunks_exact_mut(n))
                .zip(block.steps.iter_mut().zip(block.needs_reset.iter_mut()))
                .zip(block.success.iter_mut().zip(block.rngs.iter_mut()))
                .zip(
                    block
                        .agent_counts
                        .iter_mut()
                        .zip(block.random_counts.iter_mut()),
                );
            let outs = out
                .obs
                .chunks_exact_mut(d)
                .zip(out.reward.iter_mut())
                .zip(out.terminated.iter_mut().zip(out.truncated.iter_mut()));
            for ((env, &action), out) in envs.zip(actions).zip(outs) {
                let ((((cells, goal), (steps, needs_reset)), (success, rng)), (agent, random)) =
                    env;
                let ((obs, reward), (terminated, truncated)) = out;
                *terminated = false;
                if *needs_reset {
                    *success = reset_env(&board, episode, cells, goal, rng);
                    *steps = 0;
                    *needs_reset = false;
                    observe_env(rewards, cells, goal, obs);
                    *reward = 0.0;
                    *truncated = false;
                    continue;
                }
                agent.record(random_step(
                    &board,
                    rng,
                    cells,
                    action as usize,
                    Some(random),
                ));
                *steps += 1;
                (*reward, *success) = observe_env(rewards, cells, goal, obs);
                *truncated = *steps >= episode.max_steps;
                *needs_reset = *truncated;
            }
        };
        let outputs = actions
            .chunks(BLOCK)
            .zip(out.obs.chunks_mut(BLOCK * d))
            .zip(out.reward.chunks_mut(BLOCK))
            .zip(out.terminated.chunks_mut(BLOCK))
            .zip(out.truncated.chunks_mut(BLOCK))
            .map(|((((actions, obs), reward), terminated), truncated)| {
                (
                    actions,
                    StepOutput {
                        obs,
                        reward,
                        terminated,
                        truncated,
                    },
                )
            });
        let (pool, blocks) = self.blocks();
        let items: Vec<_> = blocks
            .into_iter()
            .zip(outputs)
            .map(|(b, (a, o))| (b, a, o))
            .collect();
        pool.for_each(items, work);
        Ok(())
    }

    /// Puts env `i` into the state `obs[i]` (`[num_envs, num_variables]`) and starts a fresh
    /// episode there (step counter 0, goal unchanged, no pending autoreset). The whole batch is
    /// checked before any env changes.
    pub fn set_state(&mut self, obs: &[f32]) -> Result<(), PhysicalError> {
        let (m, d) = (self.board.total_objects(), self.board.num_variables());
        check_len("obs", obs.len(), self.num_envs, d)?;
        let mut cells = vec![0u16; self.num_envs * m];
        for (env, (row, c)) in obs
            .chunks_exact(d)
            .zip(cells.chunks_exact_mut(m))
            .enumerate()
        {
            self.board.pack_state(env, row, c)?;
        }
        self.cells = cells;
        self.steps.fill(0);
        self.needs_reset.fill(false);
        self.update_success();
        Ok(())
    }

    fn update_success(&mut self) {
        let (m, n) = (self.board.total_objects(), self.board.num_objects());
        for (i, s) in self.success.iter_mut().enumerate() {
            let cells = &self.cells[i * m..(i + 1) * m];
            *s = self
                .board
                .mean_distance(cells, &self.goals[i * n..(i + 1) * n])
                == 0.0;
        }
    }

    /// Goal cells of the controllable objects, `[num_envs, 2 * num_objects]` (`x, y` per object).
    pub fn goals(&self) -> Vec<i64> {
        self.goals
            .iter()
            .flat_map(|&c| [cell_x(c) as i64, cell_y(c) as i64])
            .collect()
    }

    /// Replaces the goals (`[num_envs, 2 * num_objects]`, distinct cells of every env). The whole
    /// batch is checked before any goal changes.
    pub fn set_goals(&mut self, goal: &[i64]) -> Result<(), PhysicalError> {
        let n = self.board.num_objects();
        check_len("goal", goal.len(), self.num_envs, 2 * n)?;
        let mut goals = vec![0u16; self.num_envs * n];
        let mut row = vec![0f32; 2 * n];
        for (env, (values, g)) in goal
            .chunks_exact(2 * n)
            .zip(goals.chunks_exact_mut(n))
            .enumerate()
        {
            for (r, &v) in row.iter_mut().zip(values) {
                *r = if (0..=crate::rules::MAX_SIDE as i64).contains(&v) {
                    v as f32
                } else {
                    -1.0
                };
            }
            self.board.pack_state(env, &row, g).map_err(|e| match e {
                PhysicalError::StateValue {
                    env,
                    variable,
                    num_classes,
                    ..
                } => PhysicalError::GoalValue {
                    env,
                    index: variable,
                    value: values[variable],
                    num_classes,
                },
                PhysicalError::Overlap {
                    argument: _,
                    env,
                    first,
                    second,
                    x,
                    y,
                } => PhysicalError::Overlap {
                    argument: "goal",
                    env,
                    first,
                    second,
                    x,
                    y,
                },
                other => other,
            })?;
        }
        self.goals = goals;
        self.update_success();
        Ok(())
    }

    /// Everything that, with the board and the settings, determines the envs' future (the
    /// scripted policy's state included): envs restored from it ([`Self::restore`]) step and
    /// act exactly as these do from here on.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            cells: self.cells.clone(),
            goals: self.goals.clone(),
            elapsed: self.steps.clone(),
            needs_reset: self.needs_reset.clone(),
            success: self.success.clone(),
            rng_states: self.rngs.iter().map(Pcg64Mcg::state).collect(),
            policy_rng_states: self.policy_rngs.iter().map(Pcg64Mcg::state).collect(),
            scripts: self.scripts.iter().map(|s| s.to_words()).collect(),
            agent_counts: self.agent_counts.iter().map(|c| c.0).collect(),
            random_counts: self.random_counts.iter().map(|c| c.0).collect(),
        }
    }

    /// Puts every env into the state of `snapshot` (taken from envs of the same board and batch
    /// size); the whole snapshot is checked before any env changes.
    pub fn restore(&mut self, snapshot: &Snapshot) -> Result<(), PhysicalError> {
        let (b, m, n) = (
            self.num_envs,
            self.board.total_objects(),
            self.board.num_objects(),
        );
        let s = snapshot;
        check_len("cells", s.cells.len(), b, m)?;
        check_len("goals", s.goals.len(), b, n)?;
        for (name, len) in [
            ("elapsed", s.elapsed.len()),
            ("needs_reset", s.needs_reset.len()),
            ("success", s.success.len()),
            ("rng_states", s.rng_states.len()),
            ("policy_rng_states", s.policy_rng_states.len()),
            ("scripts", s.scripts.len()),
            ("agent_counts", s.agent_counts.len()),
            ("random_counts", s.random_counts.len()),
        ] {
            check_len(name, len, b, 1)?;
        }
        let bad = |message: String| PhysicalError::Config {
            argument: "snapshot",
            message,
        };
        let (w, h) = (self.board.width(), self.board.height());
        for (name, values, per) in [("cells", &s.cells, m), ("goals", &s.goals, n)] {
            for (env, row) in values.chunks_exact(per).enumerate() {
                for (k, &c) in row.iter().enumerate() {
                    if usize::from(cell_x(c)) >= w || usize::from(cell_y(c)) >= h {
                        return Err(bad(format!(
                            "{name} of env {env}: cell {c} is off the board"
                        )));
                    }
                    if row[..k].contains(&c) {
                        return Err(bad(format!("{name} of env {env}: two objects on cell {c}")));
                    }
                }
            }
        }
        if let Some(env) = s.elapsed.iter().position(|&t| t > self.episode.max_steps) {
            return Err(bad(format!(
                "elapsed of env {env} exceeds the episode length"
            )));
        }
        let odd = |v: &[u128]| v.iter().position(|&r| r & 1 == 0);
        if let Some(env) = odd(&s.rng_states).or(odd(&s.policy_rng_states)) {
            return Err(bad(format!(
                "random stream of env {env}: not a state (even)"
            )));
        }
        let scripts = s
            .scripts
            .iter()
            .enumerate()
            .map(|(env, &words)| {
                Script::from_words(words, &self.board)
                    .ok_or_else(|| bad(format!("script of env {env}: {words:?} is not a script")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        self.cells.copy_from_slice(&s.cells);
        self.goals.copy_from_slice(&s.goals);
        self.steps.copy_from_slice(&s.elapsed);
        self.needs_reset.copy_from_slice(&s.needs_reset);
        self.success.copy_from_slice(&s.success);
        for (rng, &state) in self.rngs.iter_mut().zip(&s.rng_states) {
            *rng = Pcg64Mcg::new(state);
        }
        for (rng, &state) in self.policy_rngs.iter_mut().zip(&s.policy_rng_states) {
            *rng = Pcg64Mcg::new(state);
        }
        self.scripts = scripts;
        for (c, &v) in self.agent_counts.iter_mut().zip(&s.agent_counts) {
            *c = MoveCounts(v);
        }
        for (c, &v) in self.random_counts.iter_mut().zip(&s.random_counts) {
            *c = MoveCounts(v);
        }
        Ok(())
    }

    /// Move outcomes counted since construction or the last [`clear_counts`](Self::clear_counts):
    /// `(agent moves, random objects' moves)`, summed over envs.
    pub fn move_counts(&self) -> (MoveCounts, MoveCounts) {
        let sum = |v: &[MoveCounts]| v.iter().fold(MoveCounts::default(), |acc, c| acc.add(c));
        (sum(&self.agent_counts), sum(&self.random_counts))
    }

    /// Sets the counts of [`move_counts`](Self::move_counts) back to zero.
    pub fn clear_counts(&mut self) {
        self.agent_counts.fill(MoveCounts::default());
        self.random_counts.fill(MoveCounts::default());
    }

    /// Actions of a collection `policy` for the current states, written to `out` (`[num_envs]`).
    /// The policies draw from their own streams, so they never perturb the dynamics' randomness.
    pub fn policy_actions(&mut self, policy: Policy, out: &mut [i64]) -> Result<(), PhysicalError> {
        check_len("actions", out.len(), self.num_envs, 1)?;
        let board = &self.board;
        let m = board.total_objects();
        let items: Vec<_> = self
            .cells
            .chunks(BLOCK * m)
            .zip(self.policy_rngs.chunks_mut(BLOCK))
            .zip(self.scripts.chunks_mut(BLOCK))
            .zip(out.chunks_mut(BLOCK))
            .map(|(((cells, rngs), scripts), out)| PolicyBlock {
                cells,
                rngs,
                scripts,
                out,
            })
            .collect();
        let work = |block: PolicyBlock<'_>| {
            for (i, a) in block.out.iter_mut().enumerate() {
                let (cells, rng) = (&block.cells[i * m..(i + 1) * m], &mut block.rngs[i]);
                *a = match policy {
                    Policy::Uniform => rng.random_range(0..board.num_actions()),
                    Policy::Scripted => {
                        policy::scripted_action(board, cells, &mut block.scripts[i], rng)
                    }
                } as i64;
            }
        };
        self.pool.for_each(items, work);
        Ok(())
    }
}

impl cdl_engine::BatchedEngine for PhysicalEnv {
    type Error = PhysicalError;

    fn num_envs(&self) -> usize {
        self.num_envs
    }

    fn num_variables(&self) -> usize {
        self.board.num_variables()
    }

    fn goal_size(&self) -> usize {
        2 * self.board.num_objects()
    }

    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> Result<(), PhysicalError> {
        PhysicalEnv::reset(self, seeds, mask)
    }

    fn observe(&self, obs: &mut [f32]) -> Result<(), PhysicalError> {
        PhysicalEnv::observe(self, obs)
    }

    fn step(&mut self, actions: &[i64], out: StepOutput<'_>) -> Result<(), PhysicalError> {
        PhysicalEnv::step(self, actions, out)
    }

    fn set_state(&mut self, obs: &[f32]) -> Result<(), PhysicalError> {
        PhysicalEnv::set_state(self, obs)
    }

    fn goals(&self) -> Vec<i64> {
        PhysicalEnv::goals(self)
    }

    fn set_goals(&mut self, goals: &[i64]) -> Result<(), PhysicalError> {
        PhysicalEnv::set_goals(self, goals)
    }

    fn elapsed_steps(&self) -> Vec<u32> {
        PhysicalEnv::elapsed_steps(self).to_vec()
    }
}
