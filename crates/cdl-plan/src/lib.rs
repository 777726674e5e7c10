//! Batched cross-entropy method (CEM) over action sequences (Rubinstein 1997; the planner of
//! Wang et al., ICML 2022, Sec. 3.5 and App. D.4).
//!
//! `B` independent planning problems (one per environment of a vector env) are solved at once.
//! Each keeps a time-dependent belief over the action sequence `a_{t:t+L}`:
//!
//! * continuous actions: `a_t[k] ~ N(mu[t, k], sigma[t, k]^2)`, clipped to `[low[k], high[k]]`,
//!   starting from the unit normal (the paper) or a given mean and standard deviation;
//! * discrete actions: `a_t ~ Categorical(alpha[t, :])`, starting uniform.
//!
//! One planning step is `N` rounds of ask / tell: [`Cem::sample`] draws `J` candidate sequences
//! per problem, the caller scores them (a learned model, the true simulator), [`Cem::tell`]
//! keeps the top `K` candidates of each problem by return (ties to the lower candidate index)
//! and refits the belief to them: the elites' mean and standard deviation (population,
//! floored at `min_std`) per step and dimension, or the elites' action frequencies per step.
//! [`Cem::act_continuous`] / [`Cem::act_discrete`] then returns `mu[0]` (plus Gaussian
//! exploration noise, clipped) or `argmax alpha[0]` (ties to the lower action; with probability
//! `random_prob` a uniformly random action instead: the paper's exploration rules), and moves
//! every belief on to the next environment step: back to the initial belief (the paper), or
//! shifted by one step with the initial belief appended (`warm_start`).
//!
//! Every problem has its own SplitMix64 stream ([`random`]), seeded from `(seed, problem
//! index)`, and the work is split over problems on `cdl-parallel`'s spinning [`Team`] (in a
//! forked child, whose workers do not exist, on the calling thread), so results do not depend
//! on the thread count or on how problems are split into calls. The draws are made in bulk by
//! vectorised loops: Gaussian candidates by a Box-Muller transform ([`random`] says why),
//! categorical ones as a uniform pick among the belief's atoms (the `K` elites' actions).
//!
//! The planner knows nothing of causal graphs; planning in the abstract state of a learned
//! model keeps only the variables that `cdl-graph`'s abstraction keeps (graphs there are
//! `(d, d + 1)` matrices: row = effect, column = cause, last column = the action).
//!
//! # Example
//!
//! Eight problems with 4 discrete actions; the return of a candidate sequence counts its
//! actions equal to 2, so every planner should pick action 2:
//!
//! ```
//! use cdl_plan::{ActionSpace, Cem, CemConfig};
//!
//! let (b, n) = (8, 4);
//! let config = CemConfig::new(3, 64, 8); // horizon L, candidates J, elites K
//! let (l, j) = (config.horizon, config.candidates);
//! let mut cem = Cem::new(ActionSpace::Discrete { n }, config, b, 0, 0)?;
//! let mut returns = vec![0.0f32; b * j];
//! for _round in 0..5 {
//!     cem.sample();
//!     // Candidates are [B, J, L]: score each sequence (here without a model).
//!     let candidates = cem.discrete_candidates();
//!     for (r, seq) in returns.iter_mut().zip(candidates.chunks(l)) {
//!         *r = seq.iter().filter(|&&a| a == 2).count() as f32;
//!     }
//!     cem.tell(&returns)?;
//! }
//! let mut actions = vec![0i64; b];
//! cem.act_discrete(&mut actions)?;
//! assert_eq!(actions, vec![2; b]);
//! # Ok::<(), cdl_plan::PlanError>(())
//! ```
//!
//! `examples/true_simulator.rs` plans in the chemical environment with the simulator itself
//! as the model.

#![warn(missing_docs)]

pub mod random;

/// Registers the fork handler of the pool the planner runs on (see `cdl-parallel`): call it
/// early (e.g. at import of a binding) so that a fork before the first planning step is noticed.
pub use cdl_parallel::install_fork_guard;

use cdl_parallel::Team;
use rand::RngExt;
use random::SplitMix64;
use thiserror::Error;

/// Errors of the planner; each message names the argument at fault.
#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum PlanError {
    /// A setting of [`CemConfig`] or [`ActionSpace`] is out of range.
    #[error("{name} must be {rule}, got {value}")]
    Config {
        /// The setting's name.
        name: &'static str,
        /// The rule it breaks.
        rule: &'static str,
        /// The value given.
        value: String,
    },
    /// A buffer has the wrong number of elements.
    #[error("{name} must have {expected} elements ({shape}), got {got}")]
    Size {
        /// The buffer's name.
        name: &'static str,
        /// Its shape, e.g. `[B, J]`, with the sizes filled in.
        shape: String,
        /// The elements it must have.
        expected: usize,
        /// The elements it has.
        got: usize,
    },
    /// A candidate's return is NaN or infinite.
    #[error("returns[{problem}, {candidate}] is not finite: {value}")]
    NotFinite {
        /// The problem (row).
        problem: usize,
        /// The candidate (column).
        candidate: usize,
        /// The value given.
        value: f32,
    },
    /// [`Cem::tell`] was called without a [`Cem::sample`] before it.
    #[error("tell() needs the candidates of a sample() call first")]
    NoSample,
    /// A buffer the sizes ask for cannot be allocated (or its size overflows).
    #[error(
        "not enough memory for the planner's {what}: {elements} elements of {element_bytes} bytes \
         (num_problems x candidates x horizon too large)"
    )]
    Memory {
        /// The buffer.
        what: &'static str,
        /// Its elements (`u128`: the product may overflow `usize`).
        elements: u128,
        /// Bytes per element.
        element_bytes: usize,
    },
}

/// A vector of `len` copies of `value` (`len` the product of `factors`), or
/// [`PlanError::Memory`] when the product overflows or the allocation fails: the sizes of the
/// planner's buffers come from the caller, so an allocation failure must not abort.
fn filled<T: Clone>(what: &'static str, factors: &[usize], value: T) -> Result<Vec<T>, PlanError> {
    let element_bytes = std::mem::size_of::<T>().max(1);
    let elements: u128 = factors.iter().map(|&f| f as u128).product();
    let error = || PlanError::Memory {
        what,
        elements,
        element_bytes,
    };
    let len = usize::try_from(elements).map_err(|_| error())?;
    len.checked_mul(element_bytes)
        .filter(|&b| b <= isize::MAX as usize)
        .ok_or_else(error)?;
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| error())?;
    v.resize(len, value);
    Ok(v)
}

/// The action space of the problems.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum ActionSpace {
    /// `n` discrete actions `0 .. n`.
    Discrete {
        /// The number of actions.
        n: usize,
    },
    /// Box actions of `low.len()` dimensions.
    Continuous {
        /// Lower bound of every dimension.
        low: Vec<f32>,
        /// Upper bound of every dimension.
        high: Vec<f32>,
    },
}

impl ActionSpace {
    /// Values per step of a sequence: 1 for discrete actions, the dimension otherwise.
    pub fn width(&self) -> usize {
        match self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::Continuous { low, .. } => low.len(),
        }
    }
}

/// Sizes and rules of the CEM (the paper's chemical settings by default: `L = 3`, `J = 64`,
/// `K = 32`, `N = 5` rounds chosen by the caller). Build one with [`CemConfig::new`] or
/// [`CemConfig::default`] and set the fields that differ; new settings may be added.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct CemConfig {
    /// Planning length `L`.
    pub horizon: usize,
    /// Candidates `J` per problem and round.
    pub candidates: usize,
    /// Elites `K` per problem and round.
    pub elites: usize,
    /// Initial mean of continuous beliefs, one per action dimension (`None`: 0, the paper).
    pub init_mean: Option<Vec<f32>>,
    /// Initial standard deviation of continuous beliefs (`None`: 1, the paper).
    pub init_std: Option<Vec<f32>>,
    /// Floor of a refitted standard deviation.
    pub min_std: f32,
    /// Standard deviation of the Gaussian noise added to a returned continuous action.
    pub noise_std: f32,
    /// Probability of a uniformly random discrete action instead of the planned one.
    pub random_prob: f32,
    /// Shift the belief by one step between environment steps instead of resetting it.
    pub warm_start: bool,
}

impl Default for CemConfig {
    fn default() -> Self {
        CemConfig {
            horizon: 3,
            candidates: 64,
            elites: 32,
            init_mean: None,
            init_std: None,
            min_std: 1e-6,
            noise_std: 0.0,
            random_prob: 0.0,
            warm_start: false,
        }
    }
}

impl CemConfig {
    /// Planning length `horizon`, `candidates` per round and `elites` kept of them; the other
    /// settings as in [`CemConfig::default`] (the paper's).
    pub fn new(horizon: usize, candidates: usize, elites: usize) -> CemConfig {
        CemConfig {
            horizon,
            candidates,
            elites,
            ..CemConfig::default()
        }
    }
}

fn config_error(name: &'static str, rule: &'static str, value: impl ToString) -> PlanError {
    PlanError::Config {
        name,
        rule,
        value: value.to_string(),
    }
}

fn check_len(
    name: &'static str,
    shape: String,
    expected: usize,
    got: usize,
) -> Result<(), PlanError> {
    if expected == got {
        Ok(())
    } else {
        Err(PlanError::Size {
            name,
            shape,
            expected,
            got,
        })
    }
}

/// The starting state of problem `index`'s stream: SplitMix64's output function of the seed,
/// then of that and the index. The function is a bijection, so problems of one seed never
/// start at the same state, and neighbouring seeds and indices give unrelated states.
fn stream_seed(seed: u64, index: u64) -> u64 {
    random::mix(random::mix(seed ^ 0xD1B5_4A32_D192_ED03) ^ index)
}

/// The least block of candidate values the continuous sampling pass works on (see
/// [`sample_gaussian`]): a few vectors' worth.
const TILE: usize = 64;

/// One problem's belief and stream.
#[derive(Debug, Clone)]
struct Problem {
    rng: SplitMix64,
    /// Continuous: `[L, dim]` means; discrete: `[L, n]` probabilities.
    first: Vec<f32>,
    /// Continuous: `[L, dim]` standard deviations; discrete: unused.
    second: Vec<f32>,
    /// Discrete: the belief as equally likely atoms, `[L, max(n, K)]` actions of which the
    /// first `atom_len[t]` count at step `t` (see [`sample_categorical`]).
    atoms: Vec<u32>,
    /// Discrete: the number of atoms of each step, `[L]`.
    atom_len: Vec<u32>,
    /// Discrete: the generator's outputs behind the draws of one sample.
    bits: Vec<u64>,
    /// Continuous: the exploration noise of one action.
    noise: Vec<f32>,
    /// The candidates' sort keys in [`Cem::tell`].
    keys: Vec<u64>,
    /// Continuous: the belief's means, then standard deviations, tiled (see [`sample_gaussian`]).
    tiled: Vec<f32>,
}

/// The batched CEM planner (see the crate documentation).
#[derive(Debug, Clone)]
pub struct Cem {
    space: ActionSpace,
    config: CemConfig,
    init_mean: Vec<f32>,
    init_std: Vec<f32>,
    problems: Vec<Problem>,
    /// Continuous candidates `[B, J, L, dim]`.
    cand_f32: Vec<f32>,
    /// Discrete candidates `[B, J, L]`.
    cand_i64: Vec<i64>,
    sampled: bool,
    /// Scratch: candidate order per problem `[B, J]`.
    order: Vec<u32>,
    /// Continuous: the bounds tiled to the sampling block, `(low, high)` (see
    /// [`sample_gaussian`]); empty for discrete actions.
    tiled_bounds: (Vec<f32>, Vec<f32>),
}

impl Cem {
    /// A planner for `num_problems` problems with global indices `first_index ..`, each
    /// problem's stream seeded from `(seed, global index)`: planners over consecutive index
    /// ranges draw exactly what one planner over all of them draws.
    pub fn new(
        space: ActionSpace,
        config: CemConfig,
        num_problems: usize,
        seed: u64,
        first_index: u64,
    ) -> Result<Cem, PlanError> {
        if config.horizon == 0 {
            return Err(config_error("horizon", ">= 1", config.horizon));
        }
        if config.candidates == 0 {
            return Err(config_error("candidates", ">= 1", config.candidates));
        }
        if config.elites == 0 || config.elites > config.candidates {
            return Err(PlanError::Config {
                name: "elites",
                rule: "in [1, candidates]",
                value: format!("{} with candidates = {}", config.elites, config.candidates),
            });
        }
        if num_problems == 0 {
            return Err(config_error("num_problems", ">= 1", num_problems));
        }
        if !(config.min_std.is_finite() && config.min_std >= 0.0) {
            return Err(config_error("min_std", "finite and >= 0", config.min_std));
        }
        if !(config.noise_std.is_finite() && config.noise_std >= 0.0) {
            return Err(config_error(
                "noise_std",
                "finite and >= 0",
                config.noise_std,
            ));
        }
        if !(0.0..=1.0).contains(&config.random_prob) {
            return Err(config_error("random_prob", "in [0, 1]", config.random_prob));
        }
        let (init_mean, init_std) = match &space {
            ActionSpace::Discrete { n } => {
                if *n == 0 {
                    return Err(config_error("n", ">= 1 discrete actions", n));
                }
                if config.init_mean.is_some() || config.init_std.is_some() {
                    return Err(config_error(
                        "init_mean",
                        "unset for discrete actions (their belief starts uniform)",
                        "a value",
                    ));
                }
                (Vec::new(), Vec::new())
            }
            ActionSpace::Continuous { low, high } => {
                let dim = low.len();
                if dim == 0 {
                    return Err(config_error("low", "non-empty", "[]"));
                }
                check_len("high", format!("[{dim}]"), dim, high.len())?;
                for (k, (&lo, &hi)) in low.iter().zip(high).enumerate() {
                    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                        return Err(PlanError::Config {
                            name: "low",
                            rule: "finite and <= high",
                            value: format!("low[{k}] = {lo}, high[{k}] = {hi}"),
                        });
                    }
                }
                let mean = config.init_mean.clone().unwrap_or_else(|| vec![0.0; dim]);
                let std = config.init_std.clone().unwrap_or_else(|| vec![1.0; dim]);
                check_len("init_mean", format!("[{dim}]"), dim, mean.len())?;
                check_len("init_std", format!("[{dim}]"), dim, std.len())?;
                if let Some(k) = mean.iter().position(|m| !m.is_finite()) {
                    return Err(config_error("init_mean", "finite", mean[k]));
                }
                if let Some(k) = std.iter().position(|s| !(s.is_finite() && *s >= 0.0)) {
                    return Err(config_error("init_std", "finite and >= 0", std[k]));
                }
                (mean, std)
            }
        };
        let width = space.width();
        let l = config.horizon;
        let (first_len, second_len) = match &space {
            ActionSpace::Discrete { n } => (l * n, 0),
            ActionSpace::Continuous { .. } => (l * width, l * width),
        };
        // Every buffer sized by the caller is allocated fallibly, the largest first.
        let (j, n_or_0) = (
            config.candidates,
            match &space {
                ActionSpace::Discrete { n } => *n,
                ActionSpace::Continuous { .. } => 0,
            },
        );
        let (cand_f32, cand_i64) = match &space {
            ActionSpace::Discrete { .. } => {
                (Vec::new(), filled("candidates", &[num_problems, j, l], 0)?)
            }
            ActionSpace::Continuous { .. } => (
                filled("candidates", &[num_problems, j, l, width], 0.0)?,
                Vec::new(),
            ),
        };
        let order = filled("candidate order", &[num_problems, j], 0)?;
        let atoms_per_step = if n_or_0 == 0 {
            0
        } else {
            n_or_0.max(config.elites)
        };
        let mut problems = Vec::new();
        problems
            .try_reserve_exact(num_problems)
            .map_err(|_| PlanError::Memory {
                what: "problems",
                elements: num_problems as u128,
                element_bytes: std::mem::size_of::<Problem>(),
            })?;
        for i in 0..num_problems {
            problems.push(Problem {
                rng: SplitMix64::new(stream_seed(seed, first_index + i as u64)),
                first: filled("beliefs", &[first_len], 0.0)?,
                second: filled("beliefs", &[second_len], 0.0)?,
                atoms: filled("beliefs", &[l, atoms_per_step], 0)?,
                atom_len: filled("beliefs", &[if n_or_0 == 0 { 0 } else { l }], 0)?,
                bits: Vec::new(),
                noise: vec![0.0; width],
                keys: Vec::new(),
                tiled: Vec::new(),
            });
        }
        // The bounds repeat every `L x dim` values of a problem's candidates: tiled once to a
        // block of at least `TILE` values, the sampling pass is a straight loop over blocks.
        let tiled_bounds = match &space {
            ActionSpace::Continuous { low, high } => {
                let tile = l * width * TILE.div_ceil(l * width);
                let tiled = |v: &[f32]| v.iter().cycle().take(tile).copied().collect();
                (tiled(low), tiled(high))
            }
            ActionSpace::Discrete { .. } => (Vec::new(), Vec::new()),
        };
        let mut cem = Cem {
            order,
            tiled_bounds,
            space,
            config,
            init_mean,
            init_std,
            problems,
            cand_f32,
            cand_i64,
            sampled: false,
        };
        cem.reset_all();
        Ok(cem)
    }

    /// The action space of every problem.
    pub fn space(&self) -> &ActionSpace {
        &self.space
    }

    /// The settings.
    pub fn config(&self) -> &CemConfig {
        &self.config
    }

    /// The number of problems `B`.
    pub fn num_problems(&self) -> usize {
        self.problems.len()
    }

    /// Reset the beliefs of the problems where `mask` is true (all when `None`) to the initial
    /// belief, e.g. after their environment's episode ended.
    pub fn reset(&mut self, mask: Option<&[bool]>) -> Result<(), PlanError> {
        if let Some(m) = mask {
            check_len(
                "mask",
                format!("[{}]", self.problems.len()),
                self.problems.len(),
                m.len(),
            )?;
        }
        let (space, config) = (&self.space, &self.config);
        let (mean, std) = (&self.init_mean, &self.init_std);
        for (i, p) in self.problems.iter_mut().enumerate() {
            if mask.is_none_or(|m| m[i]) {
                for t in 0..config.horizon {
                    init_step(space, mean, std, p, t);
                }
            }
        }
        self.sampled = false;
        Ok(())
    }

    fn reset_all(&mut self) {
        self.reset(None).expect("no mask to check");
    }

    /// Draw `J` candidate sequences per problem from the beliefs. Continuous candidates are
    /// [`Cem::continuous_candidates`] (`[B, J, L, dim]`), discrete ones
    /// [`Cem::discrete_candidates`] (`[B, J, L]`).
    pub fn sample(&mut self) {
        let (j, l, w) = (
            self.config.candidates,
            self.config.horizon,
            self.space.width(),
        );
        let per = j * l * w;
        match &self.space {
            ActionSpace::Continuous { .. } => {
                let (lo, hi) = &self.tiled_bounds;
                for_each_problem(
                    &mut self.problems,
                    &mut self.cand_f32,
                    per,
                    per,
                    |_, p, out| sample_gaussian(p, out, l * w, (lo, hi)),
                );
            }
            ActionSpace::Discrete { .. } => {
                for_each_problem(
                    &mut self.problems,
                    &mut self.cand_i64,
                    per,
                    per,
                    |_, p, out| sample_categorical(p, out, l),
                );
            }
        }
        self.sampled = true;
    }

    /// The candidates of the last [`Cem::sample`], `[B, J, L, dim]` (continuous actions).
    pub fn continuous_candidates(&self) -> &[f32] {
        &self.cand_f32
    }

    /// The candidates of the last [`Cem::sample`], `[B, J, L]` (discrete actions).
    pub fn discrete_candidates(&self) -> &[i64] {
        &self.cand_i64
    }

    /// Refit every belief to the top `K` of the last candidates by `returns` (`[B, J]`).
    pub fn tell(&mut self, returns: &[f32]) -> Result<(), PlanError> {
        if !self.sampled {
            return Err(PlanError::NoSample);
        }
        let (b, j) = (self.problems.len(), self.config.candidates);
        check_len("returns", format!("[{b}, {j}]"), b * j, returns.len())?;
        if let Some(pos) = returns.iter().position(|r| !r.is_finite()) {
            return Err(PlanError::NotFinite {
                problem: pos / j,
                candidate: pos % j,
                value: returns[pos],
            });
        }
        let (k, l, w) = (self.config.elites, self.config.horizon, self.space.width());
        let min_std = self.config.min_std;
        let space = &self.space;
        let (cand_f32, cand_i64) = (&self.cand_f32, &self.cand_i64);
        let per = j * l * w;
        for_each_problem(
            &mut self.problems,
            &mut self.order,
            j,
            per,
            |i, p, order| {
                top_k(&returns[i * j..(i + 1) * j], k, order, &mut p.keys);
                let elites = &order[..k];
                match space {
                    ActionSpace::Continuous { .. } => {
                        refit_gaussian(
                            &cand_f32[i * per..(i + 1) * per],
                            elites,
                            l * w,
                            min_std,
                            p,
                        );
                    }
                    ActionSpace::Discrete { n } => {
                        refit_categorical(&cand_i64[i * per..(i + 1) * per], elites, l, *n, p);
                    }
                }
            },
        );
        self.sampled = false;
        Ok(())
    }

    /// The action of every problem for the current environment step, written to `out`
    /// (`[B, dim]` for continuous, `[B]` for discrete actions, in `f32` or `i64` per space:
    /// [`Cem::act_continuous`] / [`Cem::act_discrete`]); then every belief moves on one step.
    pub fn act_continuous(&mut self, out: &mut [f32]) -> Result<(), PlanError> {
        let ActionSpace::Continuous { low, high } = &self.space else {
            return Err(config_error(
                "out",
                "an int64 array for discrete actions",
                "float32",
            ));
        };
        let (b, w) = (self.problems.len(), low.len());
        check_len("out", format!("[{b}, {w}]"), b * w, out.len())?;
        let noise = self.config.noise_std;
        // A few values per problem: on the calling thread.
        self.problems
            .iter_mut()
            .zip(out.chunks_mut(w))
            .for_each(|(p, a)| {
                if noise > 0.0 {
                    random::fill_standard_normal(&mut p.rng, &mut p.noise);
                }
                for d in 0..w {
                    let mut x = p.first[d];
                    if noise > 0.0 {
                        x += noise * p.noise[d];
                    }
                    a[d] = x.clamp(low[d], high[d]);
                }
            });
        self.advance();
        Ok(())
    }

    /// See [`Cem::act_continuous`]; discrete actions, `out` is `[B]`.
    pub fn act_discrete(&mut self, out: &mut [i64]) -> Result<(), PlanError> {
        let ActionSpace::Discrete { n } = &self.space else {
            return Err(config_error(
                "out",
                "a float32 array for continuous actions",
                "int64",
            ));
        };
        let (b, n) = (self.problems.len(), *n);
        check_len("out", format!("[{b}]"), b, out.len())?;
        let p_random = self.config.random_prob;
        self.problems
            .iter_mut()
            .zip(out.iter_mut())
            .for_each(|(p, a)| {
                let probs = &p.first[..n];
                let mut best = 0;
                for (c, &v) in probs.iter().enumerate() {
                    if v > probs[best] {
                        best = c;
                    }
                }
                *a = best as i64;
                if p_random > 0.0 && p.rng.random::<f32>() < p_random {
                    *a = p.rng.random_range(0..n) as i64;
                }
            });
        self.advance();
        Ok(())
    }

    /// Move every belief on to the next environment step (reset, or shift with `warm_start`).
    fn advance(&mut self) {
        if !self.config.warm_start {
            self.reset_all();
            return;
        }
        let (l, space) = (self.config.horizon, &self.space);
        let per = match space {
            ActionSpace::Discrete { n } => *n,
            ActionSpace::Continuous { low, .. } => low.len(),
        };
        let (mean, std) = (&self.init_mean, &self.init_std);
        for p in &mut self.problems {
            p.first.copy_within(per.., 0);
            if !p.second.is_empty() {
                p.second.copy_within(per.., 0);
            }
            if !p.atom_len.is_empty() {
                let cap = p.atoms.len() / l;
                p.atoms.copy_within(cap.., 0);
                p.atom_len.copy_within(1.., 0);
            }
            init_step(space, mean, std, p, l - 1);
        }
        self.sampled = false;
    }

    /// The belief of problem `i`: continuous `(mean, std)`, each `[L, dim]`; discrete
    /// `(probabilities [L, n], [])`.
    pub fn belief(&self, i: usize) -> (&[f32], &[f32]) {
        let p = &self.problems[i];
        (&p.first, &p.second)
    }
}

/// Candidate values a work item of [`Cem::sample`] and [`Cem::tell`] holds at least (a few
/// microseconds of work): smaller items would cost more to hand out than they save.
const MIN_WORK: usize = 4_096;

/// `job(i, problem, data_i)` for every problem `i`, where `data_i` is problem `i`'s `stride`
/// values of `data`, on `cdl-parallel`'s [`Team`] (whose workers spin between the short regions
/// of a planning step instead of parking, and which runs everything on the calling thread in a
/// forked child). Problems are handed out in items of at least [`MIN_WORK`] values of work
/// (`work` per problem) and about four items per thread for balance. Every problem has its own
/// stream, so the split never changes a result.
fn for_each_problem<T: Send>(
    problems: &mut [Problem],
    data: &mut [T],
    stride: usize,
    work: usize,
    job: impl Fn(usize, &mut Problem, &mut [T]) + Sync,
) {
    let team = Team::current();
    let by_work = MIN_WORK.div_ceil(work.max(1));
    let by_balance = problems.len().div_ceil(4 * team.threads());
    let c = by_work.max(by_balance).max(1);
    let mut items: Vec<_> = problems
        .chunks_mut(c)
        .zip(data.chunks_mut(c * stride))
        .enumerate()
        .collect();
    team.for_each_mut(&mut items, |(item, (problems, data))| {
        for (q, (p, d)) in problems.iter_mut().zip(data.chunks_mut(stride)).enumerate() {
            job(*item * c + q, p, d);
        }
    });
}

/// One problem's Gaussian candidates `out` (`[J, L, dim]`): unit normals in bulk, then scaled,
/// shifted and clipped to `bounds` block by block. The belief (period `L x dim`) is tiled to
/// the block length of `bounds` (tiled in [`Cem::new`]), so the pass is a straight loop that
/// the compiler vectorises.
fn sample_gaussian(p: &mut Problem, out: &mut [f32], period: usize, bounds: (&[f32], &[f32])) {
    let (lo, hi) = bounds;
    let tile = lo.len();
    random::fill_standard_normal(&mut p.rng, out);
    p.tiled.resize(2 * tile, 0.0);
    let (mean, std) = p.tiled.split_at_mut(tile);
    for (m, s) in mean
        .chunks_exact_mut(period)
        .zip(std.chunks_exact_mut(period))
    {
        m.copy_from_slice(&p.first);
        s.copy_from_slice(&p.second);
    }
    for block in out.chunks_mut(tile) {
        let k = block.len();
        let belief = mean[..k].iter().zip(&std[..k]);
        for (x, ((m, s), (a, b))) in block.iter_mut().zip(belief.zip(lo.iter().zip(hi))) {
            *x = (m + s * *x).max(*a).min(*b);
        }
    }
}

/// One problem's categorical candidates `out` (`[J, L]`). Every belief of this planner is
/// uniform over a list of atoms: all `n` actions at first, the `K` elites' actions after a
/// refit (so their frequencies are the refitted probabilities), and a draw picks an atom by one
/// multiply of a random word (the words in bulk, a vectorised loop).
fn sample_categorical(p: &mut Problem, out: &mut [i64], l: usize) {
    p.bits.resize(out.len(), 0);
    p.rng.fill_u64(&mut p.bits);
    let cap = p.atoms.len() / l;
    for (cand, words) in out.chunks_mut(l).zip(p.bits.chunks(l)) {
        for (t, (a, &w)) in cand.iter_mut().zip(words).enumerate() {
            let pick = ((w >> 32) * u64::from(p.atom_len[t])) >> 32;
            *a = i64::from(p.atoms[t * cap + pick as usize]);
        }
    }
}

fn init_step(space: &ActionSpace, mean: &[f32], std: &[f32], p: &mut Problem, t: usize) {
    match space {
        ActionSpace::Discrete { n } => {
            p.first[t * n..(t + 1) * n].fill(1.0 / *n as f32);
            let cap = p.atoms.len() / p.atom_len.len();
            for (a, i) in p.atoms[t * cap..t * cap + n].iter_mut().zip(0..) {
                *a = i;
            }
            p.atom_len[t] = *n as u32;
        }
        ActionSpace::Continuous { low, .. } => {
            let w = low.len();
            p.first[t * w..(t + 1) * w].copy_from_slice(mean);
            p.second[t * w..(t + 1) * w].copy_from_slice(std);
        }
    }
}

/// The indices of the `k` largest `returns` (ties to the lower index) in `order[..k]`, sorted
/// by index. Each candidate is one integer key, its return's bits in `f32::total_cmp` order
/// above its inverted index, so the keys are distinct and compare as plain integers: a
/// selection finds the `k`-th largest key, and one pass in index order collects the keys at or
/// above it (already sorted). `keys` is scratch (`2 J`).
fn top_k(returns: &[f32], k: usize, order: &mut [u32], keys: &mut Vec<u64>) {
    let j = returns.len();
    keys.clear();
    keys.extend(returns.iter().enumerate().map(|(c, r)| {
        let b = r.to_bits() as i32;
        let ordered = (b ^ (((b >> 31) as u32) >> 1) as i32) as u32 ^ 0x8000_0000;
        (u64::from(ordered) << 32) | u64::from(u32::MAX - c as u32)
    }));
    keys.extend_from_within(..j);
    let (by_index, selected) = keys.split_at_mut(j);
    let threshold = *selected.select_nth_unstable_by(k - 1, |a, b| b.cmp(a)).1;
    let mut m = 0;
    for (c, &key) in by_index.iter().enumerate() {
        order[m] = c as u32;
        m += (key >= threshold) as usize;
    }
    debug_assert_eq!(m, k);
}

fn refit_gaussian(cand: &[f32], elites: &[u32], len: usize, min_std: f32, p: &mut Problem) {
    let k = elites.len() as f32;
    p.first.fill(0.0);
    for &e in elites {
        let seq = &cand[e as usize * len..(e as usize + 1) * len];
        for (m, &x) in p.first.iter_mut().zip(seq) {
            *m += x;
        }
    }
    p.first.iter_mut().for_each(|m| *m /= k);
    p.second.fill(0.0);
    for &e in elites {
        let seq = &cand[e as usize * len..(e as usize + 1) * len];
        for ((v, &m), &x) in p.second.iter_mut().zip(&p.first).zip(seq) {
            *v += (x - m) * (x - m);
        }
    }
    p.second
        .iter_mut()
        .for_each(|v| *v = (*v / k).sqrt().max(min_std));
}

/// The elites' action frequencies per step, and the elites' actions as the atoms of the belief.
fn refit_categorical(cand: &[i64], elites: &[u32], l: usize, n: usize, p: &mut Problem) {
    p.first.fill(0.0);
    let cap = p.atoms.len() / l;
    for (i, &e) in elites.iter().enumerate() {
        let seq = &cand[e as usize * l..(e as usize + 1) * l];
        for (t, &a) in seq.iter().enumerate() {
            p.first[t * n + a as usize] += 1.0;
            p.atoms[t * cap + i] = a as u32;
        }
    }
    p.atom_len.fill(elites.len() as u32);
    let k = elites.len() as f32;
    p.first.iter_mut().for_each(|c| *c /= k);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_beyond_memory_are_an_error_not_an_abort() {
        let space = ActionSpace::Continuous {
            low: vec![-1.0; 4],
            high: vec![1.0; 4],
        };
        // The element count overflows usize; then one that fits usize but no address space.
        for problems in [usize::MAX / 2, 1 << 40] {
            let err =
                Cem::new(space.clone(), CemConfig::new(10, 1000, 10), problems, 0, 0).unwrap_err();
            assert!(
                matches!(
                    err,
                    PlanError::Memory {
                        what: "candidates",
                        ..
                    }
                ),
                "{err}"
            );
            assert!(err.to_string().contains("not enough memory"), "{err}");
        }
        assert!(filled("x", &[3, 4], 1u8).unwrap() == vec![1; 12]);
    }

    #[test]
    fn top_k_breaks_ties_to_the_lower_index() {
        let (mut order, mut keys) = (vec![0; 6], Vec::new());
        top_k(&[1.0, 3.0, 3.0, 0.0, 3.0, 2.0], 3, &mut order, &mut keys);
        assert_eq!(&order[..3], &[1, 2, 4]);
        top_k(&[1.0, 3.0, 3.0, 0.0, 3.0, 2.0], 2, &mut order, &mut keys);
        assert_eq!(&order[..2], &[1, 2]);
        top_k(&[5.0, 1.0], 2, &mut order[..2], &mut keys);
        assert_eq!(&order[..2], &[0, 1]);
        // Negative returns, infinities and signed zeros in `total_cmp` order.
        let r = [-1.0, f32::NEG_INFINITY, -0.0, 0.0, -3.5, f32::INFINITY];
        top_k(&r, 3, &mut order, &mut keys);
        assert_eq!(&order[..3], &[2, 3, 5]);
        top_k(&r, 4, &mut order, &mut keys);
        assert_eq!(&order[..4], &[0, 2, 3, 5]);
    }

    #[test]
    fn stream_seeds_differ_for_neighbours() {
        let mut seen = std::collections::HashSet::new();
        for seed in [0u64, 1, u64::MAX] {
            for i in 0..100 {
                assert!(seen.insert(stream_seed(seed, i)));
            }
        }
    }
}
