//! The batched simulator: `B` independent copies of the chemical environment.
//!
//! State is stored as struct-of-arrays in fixed chunks of [`CHUNK`] envs (colors `u8`, goals
//! `u8`, positions `f32`, step counters, autoreset flags, one RNG per env, and per-chunk scratch),
//! so a step allocates nothing but the list of its chunks. Chunks run in parallel on a
//! fork-safe [`cdl_parallel::Pool`]; a batch of one chunk runs on the calling thread. Env `i` owns its own `Pcg64Mcg` stream, so results never depend on the
//! thread count or on how the batch is split.

use rand::{Rng, RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;

use cdl_parallel::Pool;

use crate::ChemicalError;
use crate::cpt::Cpt;
use crate::dag::Dag;

/// Envs per chunk (the unit of parallel work).
pub const CHUNK: usize = 64;

/// Scalar settings of the environment. Build one from [`Config::default`] (the paper's values)
/// and set the fields that differ; new settings may be added.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct Config {
    /// Standard deviation of the i.i.d. Gaussian positions (paper: 0.01).
    pub position_std: f32,
    /// If set, used instead of `position_std` (out-of-distribution evaluation).
    pub ood_position_std: Option<f32>,
    /// Steps per episode; the last step is `truncated`.
    pub episode_length: u32,
    /// Random interventions from the reset state that make the goal (paper: 10).
    pub goal_interventions: u32,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            position_std: 0.01,
            ood_position_std: None,
            episode_length: 50,
            goal_interventions: 10,
        }
    }
}

impl Config {
    /// Checks the ranges of all settings.
    pub fn validate(&self) -> Result<(), ChemicalError> {
        check_std("position_std", self.position_std)?;
        if let Some(std) = self.ood_position_std {
            check_std("ood_position_std", std)?;
        }
        if self.episode_length == 0 {
            return Err(ChemicalError::Argument(
                "episode_length must be >= 1, got 0".into(),
            ));
        }
        Ok(())
    }

    fn std(&self) -> f32 {
        self.ood_position_std.unwrap_or(self.position_std)
    }
}

fn check_std(name: &str, std: f32) -> Result<(), ChemicalError> {
    if !(std.is_finite() && std >= 0.0) {
        return Err(ChemicalError::Argument(format!(
            "{name} must be a finite number >= 0, got {std}"
        )));
    }
    Ok(())
}

/// The mechanism shared by all envs: the object DAG and the CPT MLPs.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    dag: Dag,
    cpt: Cpt,
}

impl Model {
    /// Pairs a DAG with CPTs over the same number of objects.
    pub fn new(dag: Dag, cpt: Cpt) -> Result<Self, ChemicalError> {
        if dag.len() != cpt.num_objects() {
            return Err(ChemicalError::Params(format!(
                "the DAG has {} objects but the CPTs have {}",
                dag.len(),
                cpt.num_objects()
            )));
        }
        if !(2..=256).contains(&cpt.num_colors()) {
            return Err(ChemicalError::Argument(format!(
                "num_colors must be in [2, 256], got {}",
                cpt.num_colors()
            )));
        }
        Ok(Model { dag, cpt })
    }

    /// The object DAG.
    pub fn dag(&self) -> &Dag {
        &self.dag
    }

    /// The CPT MLPs.
    pub fn cpt(&self) -> &Cpt {
        &self.cpt
    }

    fn n(&self) -> usize {
        self.dag.len()
    }

    fn c(&self) -> usize {
        self.cpt.num_colors()
    }

    /// Sets object `k` to `color` and resamples every descendant of `k` in topological order.
    #[inline]
    fn intervene<R: Rng>(
        &self,
        colors: &mut [u8],
        k: usize,
        color: u8,
        rng: &mut R,
        s: &mut Scratch,
    ) {
        colors[k] = color;
        for &m in self.dag.descendants(k) {
            let u = rng.random::<f32>();
            colors[m] = self.cpt.sample(
                m,
                self.dag.parents(m),
                colors,
                &mut s.lanes,
                &mut s.logits,
                u,
            );
        }
    }

    /// Reset: roots uniform, the others from their MLPs in topological order; the goal from
    /// `goal_interventions` random interventions on a copy.
    ///
    /// The goal is only observed after the last intervention, so it is drawn in one topological
    /// pass: an object keeps its reset color if no intervention touched it, takes the color of
    /// the last intervention that set it, and is otherwise sampled once from its MLP given its
    /// parents' final colors. This is the distribution of applying the interventions one by one
    /// (when `j` was last resampled, a parent touched later would have touched `j` later too,
    /// so `j` read its parents' final colors), without the resamples that later ones overwrite.
    fn reset_colors<R: Rng>(
        &self,
        cfg: &Config,
        colors: &mut [u8],
        goals: &mut [u8],
        rng: &mut R,
        s: &mut Scratch,
    ) {
        let c = self.c();
        for &j in self.dag.order() {
            let parents = self.dag.parents(j);
            colors[j] = if parents.is_empty() {
                rng.random_range(0..c) as u8
            } else {
                let u = rng.random::<f32>();
                self.cpt
                    .sample(j, parents, colors, &mut s.lanes, &mut s.logits, u)
            };
        }
        goals.copy_from_slice(colors);
        let Scratch {
            lanes,
            logits,
            marks,
        } = s;
        marks.fill(UNTOUCHED);
        let num_actions = self.n() * c;
        for _ in 0..cfg.goal_interventions {
            let a = rng.random_range(0..num_actions);
            marks[a / c] = SET + (a % c) as u16;
            for &m in self.dag.descendants(a / c) {
                marks[m] = RESAMPLE;
            }
        }
        for &j in self.dag.order() {
            match marks[j] {
                UNTOUCHED => {}
                RESAMPLE => {
                    let u = rng.random::<f32>();
                    goals[j] = self
                        .cpt
                        .sample(j, self.dag.parents(j), goals, lanes, logits, u);
                }
                set => goals[j] = (set - SET) as u8,
            }
        }
    }
}

/// Marks of the goal pass (`SET + c`: set to color `c` by the last intervention touching it).
const UNTOUCHED: u16 = 0;
const RESAMPLE: u16 = 1;
const SET: u16 = 2;

#[derive(Debug, Clone)]
struct Scratch {
    /// Per object: how the goal pass treats it.
    marks: Vec<u16>,
    lanes: Vec<f32>,
    logits: Vec<f32>,
}

/// The state of up to [`CHUNK`] envs, struct-of-arrays.
#[derive(Debug, Clone)]
struct Chunk {
    colors: Vec<u8>,
    goals: Vec<u8>,
    pos: Vec<f32>,
    t: Vec<u32>,
    needs_reset: Vec<bool>,
    rngs: Vec<Pcg64Mcg>,
    scratch: Scratch,
}

impl Chunk {
    fn len(&self) -> usize {
        self.t.len()
    }

    #[inline]
    fn draw_positions(pos: &mut [f32], std: f32, rng: &mut Pcg64Mcg) {
        for p in pos {
            let z: f32 = rng.sample(StandardNormal);
            *p = std * z;
        }
    }

    fn reset_env(&mut self, e: usize, model: &Model, cfg: &Config) {
        let n = model.n();
        let rng = &mut self.rngs[e];
        model.reset_colors(
            cfg,
            &mut self.colors[e * n..(e + 1) * n],
            &mut self.goals[e * n..(e + 1) * n],
            rng,
            &mut self.scratch,
        );
        Self::draw_positions(&mut self.pos[2 * e * n..2 * (e + 1) * n], cfg.std(), rng);
        self.t[e] = 0;
        self.needs_reset[e] = false;
    }

    #[inline]
    fn write_obs(&self, e: usize, n: usize, obs: &mut [f32]) {
        let colors = &self.colors[e * n..(e + 1) * n];
        let pos = &self.pos[2 * e * n..2 * (e + 1) * n];
        for ((o, &c), p) in obs.chunks_exact_mut(3).zip(colors).zip(pos.chunks_exact(2)) {
            o[0] = f32::from(c);
            o[1] = p[0];
            o[2] = p[1];
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        model: &Model,
        cfg: &Config,
        actions: &[i64],
        obs: &mut [f32],
        reward: &mut [f64],
        terminated: &mut [bool],
        truncated: &mut [bool],
    ) {
        let (n, c) = (model.n(), model.c());
        let d = 3 * n;
        let std = cfg.std();
        for e in 0..self.len() {
            let o = &mut obs[e * d..(e + 1) * d];
            terminated[e] = false;
            if self.needs_reset[e] {
                self.reset_env(e, model, cfg);
                self.write_obs(e, n, o);
                reward[e] = 0.0;
                truncated[e] = false;
                continue;
            }
            let a = actions[e] as usize;
            let rng = &mut self.rngs[e];
            let colors = &mut self.colors[e * n..(e + 1) * n];
            model.intervene(colors, a / c, (a % c) as u8, rng, &mut self.scratch);
            Self::draw_positions(&mut self.pos[2 * e * n..2 * (e + 1) * n], std, rng);
            let goals = &self.goals[e * n..(e + 1) * n];
            let matches = colors.iter().zip(goals).filter(|(x, g)| x == g).count();
            reward[e] = matches as f64 / n as f64;
            self.t[e] += 1;
            let done = self.t[e] >= cfg.episode_length;
            truncated[e] = done;
            self.needs_reset[e] = done;
            self.write_obs(e, n, o);
        }
    }
}

/// `B` chemical environments stepped together.
#[derive(Debug)]
pub struct ChemicalEnv {
    model: Model,
    cfg: Config,
    num_envs: usize,
    chunks: Vec<Chunk>,
    /// Runs the chunks: in parallel where it has threads in this process (rayon's threads are
    /// not copied by `fork()`: in a forked child, e.g. a `multiprocessing` worker, the envs
    /// step on the calling thread, with the same results, instead of waiting forever).
    pool: Pool,
}

impl ChemicalEnv {
    /// `num_envs` envs over `model`, env `i` seeded with `seed + i`, all reset. `num_threads`:
    /// a private rayon pool of that size, or the global pool (`RAYON_NUM_THREADS`) if None.
    pub fn new(
        model: Model,
        cfg: Config,
        num_envs: usize,
        seed: u64,
        num_threads: Option<usize>,
    ) -> Result<Self, ChemicalError> {
        cfg.validate()?;
        if num_envs == 0 {
            return Err(ChemicalError::Argument(
                "num_envs must be >= 1, got 0".into(),
            ));
        }
        if num_threads == Some(0) {
            return Err(ChemicalError::Argument(
                "num_threads must be >= 1 (or None for the global pool), got 0".into(),
            ));
        }
        let pool = Pool::new(num_threads).map_err(|e| {
            ChemicalError::Argument(format!("cannot start {num_threads:?} threads: {e}"))
        })?;
        let (n, lanes, c) = (model.n(), model.cpt.scratch_len(), model.c());
        let chunks = (0..num_envs)
            .step_by(CHUNK)
            .map(|start| {
                let len = CHUNK.min(num_envs - start);
                Chunk {
                    colors: vec![0; len * n],
                    goals: vec![0; len * n],
                    pos: vec![0.0; 2 * len * n],
                    t: vec![0; len],
                    needs_reset: vec![false; len],
                    rngs: (0..len)
                        .map(|e| Pcg64Mcg::seed_from_u64(seed.wrapping_add((start + e) as u64)))
                        .collect(),
                    scratch: Scratch {
                        marks: vec![UNTOUCHED; n],
                        lanes: vec![0.0; lanes],
                        logits: vec![0.0; c],
                    },
                }
            })
            .collect();
        let mut env = ChemicalEnv {
            model,
            cfg,
            num_envs,
            chunks,
            pool,
        };
        env.reset(None, None)?;
        Ok(env)
    }

    /// Number of envs `B`.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Observation width `d = 3N`.
    pub fn obs_dim(&self) -> usize {
        3 * self.model.n()
    }

    /// The mechanism.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The settings.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Sets (or clears) the out-of-distribution position std used from now on.
    pub fn set_ood_position_std(&mut self, std: Option<f32>) -> Result<(), ChemicalError> {
        if let Some(s) = std {
            check_std("ood_position_std", s)?;
        }
        self.cfg.ood_position_std = std;
        Ok(())
    }

    /// Checks that a flat buffer holds `shape` (one or two dimensions); formats only on error.
    #[inline]
    fn check_len(name: &str, got: usize, shape: &[usize]) -> Result<(), ChemicalError> {
        let expected: usize = shape.iter().product();
        if got != expected {
            let dims: Vec<String> = shape.iter().map(ToString::to_string).collect();
            let shape = match dims.as_slice() {
                [one] => format!("({one},)"),
                _ => format!("({})", dims.join(", ")),
            };
            return Err(ChemicalError::Shape(format!(
                "{name} must have shape {shape} ({expected} entries), got {got} entries"
            )));
        }
        Ok(())
    }

    /// Resets the envs selected by `mask` (all if None), reseeding env `i` with `seeds[i]` first
    /// if given (only the reset envs).
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
    ) -> Result<(), ChemicalError> {
        let b = self.num_envs;
        if let Some(s) = seeds {
            Self::check_len("seeds", s.len(), &[b])?;
        }
        if let Some(m) = mask {
            Self::check_len("reset_mask", m.len(), &[b])?;
        }
        let (model, cfg) = (&self.model, &self.cfg);
        let work = |(ci, chunk): (usize, &mut Chunk)| {
            for e in 0..chunk.len() {
                let i = ci * CHUNK + e;
                if mask.is_some_and(|m| !m[i]) {
                    continue;
                }
                if let Some(s) = seeds {
                    chunk.rngs[e] = Pcg64Mcg::seed_from_u64(s[i]);
                }
                chunk.reset_env(e, model, cfg);
            }
        };
        let chunks: Vec<(usize, &mut Chunk)> = self.chunks.iter_mut().enumerate().collect();
        self.pool.for_each(chunks, work);
        Ok(())
    }

    /// Writes the current observations `[B, 3N]` (per object: color, x, y) into `obs`.
    pub fn observe(&self, obs: &mut [f32]) -> Result<(), ChemicalError> {
        let (b, d, n) = (self.num_envs, self.obs_dim(), self.model.n());
        Self::check_len("obs", obs.len(), &[b, d])?;
        for (chunk, o) in self.chunks.iter().zip(obs.chunks_mut(CHUNK * d)) {
            for e in 0..chunk.len() {
                chunk.write_obs(e, n, &mut o[e * d..(e + 1) * d]);
            }
        }
        Ok(())
    }

    /// One step of every env (NEXT_STEP autoreset: an env that returned `truncated` last step
    /// ignores its action now, resets and returns reward 0). Action `a` sets object `a / C` to
    /// color `a % C`. All actions are checked before any env moves.
    pub fn step(
        &mut self,
        actions: &[i64],
        obs: &mut [f32],
        reward: &mut [f64],
        terminated: &mut [bool],
        truncated: &mut [bool],
    ) -> Result<(), ChemicalError> {
        let (b, d) = (self.num_envs, self.obs_dim());
        Self::check_len("actions", actions.len(), &[b])?;
        Self::check_len("obs", obs.len(), &[b, d])?;
        Self::check_len("reward", reward.len(), &[b])?;
        Self::check_len("terminated", terminated.len(), &[b])?;
        Self::check_len("truncated", truncated.len(), &[b])?;
        let num_actions = (self.model.n() * self.model.c()) as i64;
        if let Some(env) = actions.iter().position(|&a| !(0..num_actions).contains(&a)) {
            return Err(ChemicalError::Action {
                env,
                action: actions[env],
                num_actions,
            });
        }
        let (model, cfg) = (&self.model, &self.cfg);
        let chunks: Vec<_> = self
            .chunks
            .iter_mut()
            .zip(actions.chunks(CHUNK))
            .zip(obs.chunks_mut(CHUNK * d))
            .zip(reward.chunks_mut(CHUNK))
            .zip(terminated.chunks_mut(CHUNK))
            .zip(truncated.chunks_mut(CHUNK))
            .collect();
        self.pool
            .for_each(chunks, |(((((chunk, a), o), r), te), tr)| {
                chunk.step(model, cfg, a, o, r, te, tr)
            });
        Ok(())
    }

    /// Puts env `i` into the state `obs[i]` (`[B, 3N]`) and starts a fresh episode there (step
    /// counter 0, goal unchanged). Colors must be integers in `[0, C)`, positions finite; the
    /// whole batch is checked before any env changes.
    pub fn set_state(&mut self, obs: &[f32]) -> Result<(), ChemicalError> {
        let (b, d, n, c) = (
            self.num_envs,
            self.obs_dim(),
            self.model.n(),
            self.model.c(),
        );
        Self::check_len("obs", obs.len(), &[b, d])?;
        for (i, row) in obs.chunks_exact(d).enumerate() {
            for (j, o) in row.chunks_exact(3).enumerate() {
                let color = o[0];
                if !(color.is_finite() && color >= 0.0 && color < c as f32 && color.fract() == 0.0)
                {
                    return Err(ChemicalError::State {
                        env: i,
                        msg: format!("obj{j}.color must be a class index in [0, {c}), got {color}"),
                    });
                }
                for (axis, &p) in ["x", "y"].iter().zip(&o[1..]) {
                    if !p.is_finite() {
                        return Err(ChemicalError::State {
                            env: i,
                            msg: format!("obj{j}.{axis} must be finite, got {p}"),
                        });
                    }
                }
            }
        }
        for (chunk, rows) in self.chunks.iter_mut().zip(obs.chunks(CHUNK * d)) {
            for (e, row) in rows.chunks_exact(d).enumerate() {
                for (j, o) in row.chunks_exact(3).enumerate() {
                    chunk.colors[e * n + j] = o[0] as u8;
                    chunk.pos[2 * (e * n + j)] = o[1];
                    chunk.pos[2 * (e * n + j) + 1] = o[2];
                }
                chunk.t[e] = 0;
                chunk.needs_reset[e] = false;
            }
        }
        Ok(())
    }

    /// The goal colors `[B, N]`, as [`Self::set_goals`] takes them (and as the physical
    /// engine's `goals` gives its goal cells).
    pub fn goals(&self) -> Vec<i64> {
        self.chunks
            .iter()
            .flat_map(|c| c.goals.iter().map(|&g| i64::from(g)))
            .collect()
    }

    /// Replaces the goal colors (`[B, N]`, each in `[0, C)`).
    pub fn set_goals(&mut self, goals: &[i64]) -> Result<(), ChemicalError> {
        let (b, n, c) = (self.num_envs, self.model.n(), self.model.c());
        Self::check_len("goal", goals.len(), &[b, n])?;
        if let Some(at) = goals.iter().position(|&g| !(0..c as i64).contains(&g)) {
            return Err(ChemicalError::State {
                env: at / n,
                msg: format!(
                    "goal of obj{} must be in [0, {c}), got {}",
                    at % n,
                    goals[at]
                ),
            });
        }
        for (chunk, g) in self.chunks.iter_mut().zip(goals.chunks(CHUNK * n)) {
            for (dst, &src) in chunk.goals.iter_mut().zip(g) {
                *dst = src as u8;
            }
        }
        Ok(())
    }

    /// Steps taken in the current episode of each env.
    pub fn elapsed_steps(&self) -> Vec<u32> {
        self.chunks
            .iter()
            .flat_map(|c| c.t.iter().copied())
            .collect()
    }

    /// Everything that, with the mechanism and the settings, determines the envs' future: an
    /// env restored from it ([`Self::restore`]) steps exactly as this one does from here on.
    pub fn snapshot(&self) -> Snapshot {
        let mut s = Snapshot::default();
        for c in &self.chunks {
            s.colors.extend_from_slice(&c.colors);
            s.goals.extend_from_slice(&c.goals);
            s.positions.extend_from_slice(&c.pos);
            s.elapsed.extend_from_slice(&c.t);
            s.needs_reset.extend_from_slice(&c.needs_reset);
            s.rng_states.extend(c.rngs.iter().map(Pcg64Mcg::state));
        }
        s
    }

    /// Puts every env into the state of `snapshot` (taken from envs of the same mechanism and
    /// batch size); the whole snapshot is checked before any env changes.
    pub fn restore(&mut self, snapshot: &Snapshot) -> Result<(), ChemicalError> {
        let (b, n, c) = (self.num_envs, self.model.n(), self.model.c());
        let s = snapshot;
        Self::check_len("colors", s.colors.len(), &[b, n])?;
        Self::check_len("goals", s.goals.len(), &[b, n])?;
        Self::check_len("positions", s.positions.len(), &[b, 2 * n])?;
        Self::check_len("elapsed", s.elapsed.len(), &[b])?;
        Self::check_len("needs_reset", s.needs_reset.len(), &[b])?;
        Self::check_len("rng_states", s.rng_states.len(), &[b])?;
        let bad = |what: &str, i: usize, msg: String| ChemicalError::State {
            env: i,
            msg: format!("snapshot {what}: {msg}"),
        };
        for (i, row) in s
            .colors
            .chunks_exact(n)
            .zip(s.goals.chunks_exact(n))
            .enumerate()
        {
            if let Some(&v) = row.0.iter().chain(row.1).find(|&&v| usize::from(v) >= c) {
                return Err(bad(
                    "colors",
                    i,
                    format!("{v} is not a class index in [0, {c})"),
                ));
            }
        }
        if let Some(k) = s.positions.iter().position(|p| !p.is_finite()) {
            return Err(bad("positions", k / (2 * n), "not finite".into()));
        }
        let length = self.cfg.episode_length;
        if let Some(i) = s.elapsed.iter().position(|&t| t > length) {
            return Err(bad(
                "elapsed",
                i,
                format!("{} > episode length {length}", s.elapsed[i]),
            ));
        }
        if let Some(i) = s.rng_states.iter().position(|&r| r & 1 == 0) {
            return Err(bad(
                "rng_states",
                i,
                "not a state of the stream (even)".into(),
            ));
        }
        for (ci, chunk) in self.chunks.iter_mut().enumerate() {
            let (start, len) = (ci * CHUNK, chunk.len());
            let rows = start..start + len;
            chunk
                .colors
                .copy_from_slice(&s.colors[start * n..(start + len) * n]);
            chunk
                .goals
                .copy_from_slice(&s.goals[start * n..(start + len) * n]);
            chunk
                .pos
                .copy_from_slice(&s.positions[2 * start * n..2 * (start + len) * n]);
            chunk.t.copy_from_slice(&s.elapsed[rows.clone()]);
            chunk
                .needs_reset
                .copy_from_slice(&s.needs_reset[rows.clone()]);
            for (rng, &state) in chunk.rngs.iter_mut().zip(&s.rng_states[rows]) {
                *rng = Pcg64Mcg::new(state);
            }
        }
        Ok(())
    }
}

/// The dynamic state of `B` chemical envs ([`ChemicalEnv::snapshot`]), env-major.
#[derive(Debug, Clone, Default, PartialEq)]
#[non_exhaustive]
pub struct Snapshot {
    /// Colors `[B, N]`.
    pub colors: Vec<u8>,
    /// Goal colors `[B, N]`.
    pub goals: Vec<u8>,
    /// Positions `[B, N, 2]`.
    pub positions: Vec<f32>,
    /// Steps taken in the current episode `[B]`.
    pub elapsed: Vec<u32>,
    /// Whether the env's next step only resets it (NEXT_STEP autoreset) `[B]`.
    pub needs_reset: Vec<bool>,
    /// The state of each env's `Pcg64Mcg` stream `[B]`.
    pub rng_states: Vec<u128>,
}

impl cdl_engine::BatchedEngine for ChemicalEnv {
    type Error = ChemicalError;

    fn num_envs(&self) -> usize {
        self.num_envs
    }

    fn num_variables(&self) -> usize {
        self.obs_dim()
    }

    fn goal_size(&self) -> usize {
        self.model.n()
    }

    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> Result<(), ChemicalError> {
        ChemicalEnv::reset(self, seeds, mask)
    }

    fn observe(&self, obs: &mut [f32]) -> Result<(), ChemicalError> {
        ChemicalEnv::observe(self, obs)
    }

    fn step(
        &mut self,
        actions: &[i64],
        out: cdl_engine::StepOutput<'_>,
    ) -> Result<(), ChemicalError> {
        ChemicalEnv::step(
            self,
            actions,
            out.obs,
            out.reward,
            out.terminated,
            out.truncated,
        )
    }

    fn set_state(&mut self, obs: &[f32]) -> Result<(), ChemicalError> {
        ChemicalEnv::set_state(self, obs)
    }

    fn goals(&self) -> Vec<i64> {
        ChemicalEnv::goals(self)
    }

    fn set_goals(&mut self, goals: &[i64]) -> Result<(), ChemicalError> {
        ChemicalEnv::set_goals(self, goals)
    }

    fn elapsed_steps(&self) -> Vec<u32> {
        ChemicalEnv::elapsed_steps(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(
        graph: &str,
        n: usize,
        c: usize,
        b: usize,
        seed: u64,
        threads: Option<usize>,
    ) -> ChemicalEnv {
        let model =
            Model::new(Dag::named(graph, n, seed).unwrap(), Cpt::random(n, c, seed)).unwrap();
        ChemicalEnv::new(model, Config::default(), b, seed, threads).unwrap()
    }

    struct Out {
        obs: Vec<f32>,
        reward: Vec<f64>,
        terminated: Vec<bool>,
        truncated: Vec<bool>,
    }

    fn rollout(env: &mut ChemicalEnv, steps: usize, offset: usize) -> Vec<f32> {
        let (b, d) = (env.num_envs(), env.obs_dim());
        let num_actions = (env.model().n() * env.model().c()) as u64;
        let mut out = Out {
            obs: vec![0.0; b * d],
            reward: vec![0.0; b],
            terminated: vec![false; b],
            truncated: vec![false; b],
        };
        let mut trace = Vec::new();
        for t in 0..steps {
            let actions: Vec<i64> = (0..b)
                .map(|i| (((i + offset) as u64 * 7919 + t as u64 * 104729) % num_actions) as i64)
                .collect();
            env.step(
                &actions,
                &mut out.obs,
                &mut out.reward,
                &mut out.terminated,
                &mut out.truncated,
            )
            .unwrap();
            trace.extend(&out.obs);
            trace.extend(out.reward.iter().map(|&r| r as f32));
            trace.extend(out.truncated.iter().map(|&x| f32::from(u8::from(x))));
        }
        trace
    }

    #[test]
    fn deterministic_across_threads_and_splits() {
        let mut one = env("full", 6, 4, 300, 3, Some(1));
        let mut two = env("full", 6, 4, 300, 3, Some(2));
        assert_eq!(rollout(&mut one, 120, 0), rollout(&mut two, 120, 0));
        // Env i of a big batch equals env i - 100 of a batch seeded with seed + 100.
        let mut big = env("full", 6, 4, 300, 3, None);
        let mut part = {
            let model =
                Model::new(Dag::named("full", 6, 3).unwrap(), Cpt::random(6, 4, 3)).unwrap();
            ChemicalEnv::new(model, Config::default(), 70, 103, Some(2)).unwrap()
        };
        let big_trace = rollout(&mut big, 60, 0);
        let part_trace = rollout(&mut part, 60, 100);
        let d = 18;
        let per_step_big = 300 * d + 600;
        let per_step_part = 70 * d + 140;
        for t in 0..60 {
            let b = &big_trace[t * per_step_big..];
            let p = &part_trace[t * per_step_part..];
            assert_eq!(&b[100 * d..170 * d], &p[..70 * d], "obs at step {t}");
            assert_eq!(
                &b[300 * d + 100..300 * d + 170],
                &p[70 * d..70 * d + 70],
                "reward at step {t}"
            );
        }
    }

    #[test]
    fn goal_pass_matches_sequential_interventions() {
        // Joint distribution of (reset colors, goal) from the one-pass goal vs from applying the
        // interventions one by one: a two-sample chi-square test over all cells.
        for (graph, n, interventions) in [("full", 3, 10), ("0->1->3,0->2,2->3", 4, 2)] {
            let c = 2;
            let model =
                Model::new(Dag::named(graph, n, 0).unwrap(), Cpt::random(n, c, 11)).unwrap();
            let cfg = Config {
                goal_interventions: interventions,
                ..Config::default()
            };
            let mut s = Scratch {
                marks: vec![0; n],
                lanes: vec![0.0; model.cpt.scratch_len()],
                logits: vec![0.0; c],
            };
            let cells = 1 << (2 * n);
            let (mut fast, mut slow) = (vec![0.0f64; cells], vec![0.0f64; cells]);
            let cell = |colors: &[u8], goals: &[u8]| {
                colors
                    .iter()
                    .chain(goals)
                    .fold(0, |acc, &x| 2 * acc + x as usize)
            };
            let mut rng = Pcg64Mcg::seed_from_u64(5);
            let (mut colors, mut goals) = (vec![0u8; n], vec![0u8; n]);
            let samples = 200_000;
            for _ in 0..samples {
                model.reset_colors(&cfg, &mut colors, &mut goals, &mut rng, &mut s);
                fast[cell(&colors, &goals)] += 1.0;
                let no_goal = Config {
                    goal_interventions: 0,
                    ..cfg.clone()
                };
                model.reset_colors(&no_goal, &mut colors, &mut goals, &mut rng, &mut s);
                for _ in 0..interventions {
                    let a = rng.random_range(0..n * c);
                    model.intervene(&mut goals, a / c, (a % c) as u8, &mut rng, &mut s);
                }
                slow[cell(&colors, &goals)] += 1.0;
            }
            let used: Vec<(f64, f64)> = fast
                .iter()
                .zip(&slow)
                .filter(|(a, b)| **a + **b > 0.0)
                .map(|(a, b)| (*a, *b))
                .collect();
            let chi2: f64 = used.iter().map(|(a, b)| (a - b).powi(2) / (a + b)).sum();
            let df = (used.len() - 1) as f64;
            // Far beyond the 1e-6 quantile (about df + 5.5 sqrt(2 df) + 10).
            let bound = df + 6.0 * (2.0 * df).sqrt() + 20.0;
            assert!(chi2 < bound, "{graph}: chi2 {chi2:.1} over {df} dof");
            assert!(
                used.len() > cells / 4,
                "{graph}: only {} cells seen",
                used.len()
            );
        }
    }

    #[test]
    fn episodes_truncate_and_autoreset() {
        let mut e = env("chain", 4, 3, 2, 0, None);
        let (mut obs, mut r, mut te, mut tr) =
            (vec![0.0; 24], vec![0.0; 2], vec![false; 2], vec![false; 2]);
        for t in 1..=50 {
            e.step(&[0, 5], &mut obs, &mut r, &mut te, &mut tr).unwrap();
            assert_eq!(tr, vec![t == 50; 2]);
            assert_eq!(te, vec![false; 2]);
        }
        e.step(&[0, 5], &mut obs, &mut r, &mut te, &mut tr).unwrap();
        assert_eq!((r.clone(), tr.clone()), (vec![0.0; 2], vec![false; 2]));
        assert_eq!(e.elapsed_steps(), vec![0, 0]);
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut e = env("chain", 3, 2, 3, 0, None);
        let (mut obs, mut r, mut te, mut tr) =
            (vec![0.0; 27], vec![0.0; 3], vec![false; 3], vec![false; 3]);
        let err = e
            .step(&[0, 6, 1], &mut obs, &mut r, &mut te, &mut tr)
            .unwrap_err()
            .to_string();
        assert_eq!(err, "action 6 of env 1 is out of range [0, 6)");
        let err = e
            .step(&[0, 1], &mut obs, &mut r, &mut te, &mut tr)
            .unwrap_err()
            .to_string();
        assert!(err.contains("actions must have shape (3,)"), "{err}");
        let mut state = vec![0.0; 27];
        state[9 + 3] = 2.0;
        let err = e.set_state(&state).unwrap_err().to_string();
        assert!(err.contains("env 1") && err.contains("obj1.color"), "{err}");
        state[9 + 3] = 0.0;
        state[18 + 2] = f32::NAN;
        let err = e.set_state(&state).unwrap_err().to_string();
        assert!(err.contains("env 2") && err.contains("obj0.y"), "{err}");
        assert!(e.set_ood_position_std(Some(f32::INFINITY)).is_err());
    }

    #[test]
    fn a_restored_snapshot_continues_exactly() {
        // More envs than one chunk, mid-episode, some with an autoreset pending.
        let mut a = env("collider", 4, 3, CHUNK + 5, 2, None);
        rollout(&mut a, 53, 0);
        let snapshot = a.snapshot();
        let mut b = env("collider", 4, 3, CHUNK + 5, 2, Some(1)); // the same mechanism, fresh
        b.restore(&snapshot).unwrap();
        assert_eq!(b.snapshot(), snapshot);
        assert_eq!(rollout(&mut a, 30, 1), rollout(&mut b, 30, 1));
        let mut wrong = snapshot.clone();
        wrong.rng_states[3] &= !1;
        let err = b.restore(&wrong).unwrap_err().to_string();
        assert!(
            err.contains("env 3") && err.contains("not a state"),
            "{err}"
        );
        wrong = snapshot.clone();
        wrong.colors.pop();
        assert!(
            b.restore(&wrong)
                .unwrap_err()
                .to_string()
                .contains("colors")
        );
        assert_eq!(b.snapshot().colors.len(), snapshot.colors.len()); // nothing changed
    }
}
