//! Bindings for `cdl-physical`: the batched block-pushing env as `PhysicalCore` and its
//! ground-truth graph as `physical_ground_truth`.
//!
//! Buffers are owned by Python and written in place; batches larger than one block and the
//! ground-truth computation run with the GIL released.

use std::path::PathBuf;

use cdl_physical::{
    Board, DEFAULT_SAMPLES, EXACT_LIMIT, Outcome, PhysicalEnv, Policy, StepOutput, TruthMethod,
    cached_ground_truth, ground_truth,
};
use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyReadwriteArray2,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::buffers::{contiguous, contiguous_mut};
use crate::errors::CoreError;

/// Envs per call below which a step runs without releasing the GIL (cheaper than detaching).
const INLINE_ENVS: usize = 256;

fn graph_array<'py>(py: Python<'py>, d: usize, graph: Vec<bool>) -> Bound<'py, PyArray2<bool>> {
    Array2::from_shape_vec((d, d + 1), graph)
        .expect("d * (d + 1) entries")
        .into_pyarray(py)
}

/// `B` physical environments in Rust (see `cdl.envs.PhysicalEnv` for the Python API).
#[pyclass(module = "cdl._core")]
pub struct PhysicalCore {
    env: PhysicalEnv,
}

#[pymethods]
impl PhysicalCore {
    /// Envs on a `width x height` grid; `weights` are the weight ranks of the controllable
    /// objects (None: object `k` has rank `k`); env `i` is seeded with `seed + i`.
    #[new]
    #[pyo3(signature = (num_envs, width, height, num_objects, num_random_objects, weights, seed,
        episode_length, goal_steps, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        num_envs: usize,
        width: usize,
        height: usize,
        num_objects: usize,
        num_random_objects: usize,
        weights: Option<Vec<usize>>,
        seed: u64,
        episode_length: u32,
        goal_steps: u32,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        let board = Board::new(
            width,
            height,
            num_objects,
            num_random_objects,
            weights.as_deref(),
        )
        .map_err(CoreError::from)?;
        let env = PhysicalEnv::new(
            board,
            num_envs,
            episode_length,
            goal_steps,
            seed,
            num_threads,
        )
        .map_err(CoreError::from)?;
        Ok(PhysicalCore { env })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    #[getter]
    fn width(&self) -> usize {
        self.env.board().width()
    }

    #[getter]
    fn height(&self) -> usize {
        self.env.board().height()
    }

    #[getter]
    fn num_objects(&self) -> usize {
        self.env.board().num_objects()
    }

    #[getter]
    fn num_random_objects(&self) -> usize {
        self.env.board().num_random()
    }

    /// Weight ranks of all objects (controllable, then random; higher is heavier).
    #[getter]
    fn weights(&self) -> Vec<usize> {
        self.env
            .board()
            .weights()
            .iter()
            .map(|&w| w as usize)
            .collect()
    }

    #[getter]
    fn episode_length(&self) -> u32 {
        self.env.max_episode_steps()
    }

    #[getter]
    fn goal_steps(&self) -> u32 {
        self.env.goal_steps()
    }

    /// Resets the envs of `mask` (all if None), reseeding them from `seeds` if given, and
    /// writes the observations of all envs into `obs`.
    #[pyo3(signature = (obs, seeds, mask))]
    fn reset(
        &mut self,
        py: Python<'_>,
        mut obs: PyReadwriteArray2<'_, f32>,
        seeds: Option<PyReadonlyArray1<'_, u64>>,
        mask: Option<PyReadonlyArray1<'_, bool>>,
    ) -> PyResult<()> {
        let seeds = seeds
            .as_ref()
            .map(|s| contiguous("seeds", s.as_slice()))
            .transpose()?;
        let mask = mask
            .as_ref()
            .map(|m| contiguous("mask", m.as_slice()))
            .transpose()?;
        let obs = contiguous_mut("obs", obs.as_slice_mut())?;
        let (b, d) = (self.env.num_envs(), self.env.board().num_variables());
        if obs.len() != b * d {
            return Err(PyValueError::new_err(format!(
                "obs must have shape ({b}, {d}), got {} values",
                obs.len()
            )));
        }
        let env = &mut self.env;
        py.detach(|| -> Result<(), CoreError> {
            env.reset(seeds, mask)?;
            Ok(env.observe(obs)?)
        })?;
        Ok(())
    }

    /// One step of every env, written into the buffers (NEXT_STEP autoreset).
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArray1<'_, i64>,
        mut obs: PyReadwriteArray2<'_, f32>,
        mut reward: PyReadwriteArray1<'_, f64>,
        mut terminated: PyReadwriteArray1<'_, bool>,
        mut truncated: PyReadwriteArray1<'_, bool>,
    ) -> PyResult<()> {
        let actions = contiguous("actions", actions.as_slice())?;
        let out = StepOutput {
            obs: contiguous_mut("obs", obs.as_slice_mut())?,
            reward: contiguous_mut("reward", reward.as_slice_mut())?,
            terminated: contiguous_mut("terminated", terminated.as_slice_mut())?,
            truncated: contiguous_mut("truncated", truncated.as_slice_mut())?,
        };
        let env = &mut self.env;
        let result = if env.num_envs() <= INLINE_ENVS {
            env.step(actions, out)
        } else {
            py.detach(|| env.step(actions, out))
        };
        Ok(result.map_err(CoreError::from)?)
    }

    /// Puts env `i` into state `obs[i]` and starts a fresh episode there (goal unchanged).
    fn set_state(&mut self, obs: PyReadonlyArray2<'_, f32>) -> PyResult<()> {
        let obs = contiguous("obs", obs.as_slice())?;
        Ok(self.env.set_state(obs).map_err(CoreError::from)?)
    }

    /// The current observations `[B, d]`.
    fn observe<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        let (b, d) = (self.env.num_envs(), self.env.board().num_variables());
        let mut obs = vec![0.0; b * d];
        self.env
            .observe(&mut obs)
            .expect("buffer has the right size");
        Array2::from_shape_vec((b, d), obs)
            .expect("b * d entries")
            .into_pyarray(py)
    }

    /// Writes whether each env's controllable objects are all on their goal cells into `out`.
    fn success(&self, mut out: PyReadwriteArray1<'_, bool>) -> PyResult<()> {
        let out = contiguous_mut("success", out.as_slice_mut())?;
        if out.len() != self.env.num_envs() {
            return Err(PyValueError::new_err(format!(
                "success must have shape ({},), got {} entries",
                self.env.num_envs(),
                out.len()
            )));
        }
        out.copy_from_slice(self.env.success());
        Ok(())
    }

    /// Goal cells `[B, 2N]` (`x, y` of every controllable object).
    fn goals<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let (b, n) = (self.env.num_envs(), self.env.board().num_objects());
        Array2::from_shape_vec((b, 2 * n), self.env.goals())
            .expect("b * 2n entries")
            .into_pyarray(py)
    }

    /// Replaces the goal cells `[B, 2N]`.
    fn set_goals(&mut self, goals: PyReadonlyArray2<'_, i64>) -> PyResult<()> {
        let goals = contiguous("goal", goals.as_slice())?;
        Ok(self.env.set_goals(goals).map_err(CoreError::from)?)
    }

    /// Steps taken in the current episode of each env `[B]`.
    fn elapsed_steps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let steps: Vec<i64> = self.env.elapsed_steps().iter().map(|&s| s as i64).collect();
        steps.into_pyarray(py)
    }

    /// The dynamic state `(cells [B, M], goals [B, N], elapsed [B], needs_reset [B],
    /// success [B], rng_states [B, 2], policy_rng_states [B, 2], scripts [B, 7],
    /// agent_counts [B, 7], random_counts [B, 7])`; random streams as (high, low) words.
    /// [`Self::restore`] of it gives envs that step and act exactly as these do from here on.
    fn snapshot<'py>(&self, py: Python<'py>) -> Bound<'py, pyo3::types::PyTuple> {
        let s = self.env.snapshot();
        let b = self.env.num_envs();
        let words = |v: &[u128]| -> Bound<'py, PyArray2<u64>> {
            let flat: Vec<u64> = v
                .iter()
                .flat_map(|&r| [(r >> 64) as u64, r as u64])
                .collect();
            Array2::from_shape_vec((b, 2), flat)
                .expect("b * 2")
                .into_pyarray(py)
        };
        let rows = |v: Vec<u16>| -> Bound<'py, PyArray2<u16>> {
            let cols = v.len() / b;
            Array2::from_shape_vec((b, cols), v)
                .expect("b rows")
                .into_pyarray(py)
        };
        let table = |v: &[[u64; 7]]| -> Bound<'py, PyArray2<u64>> {
            let flat: Vec<u64> = v.iter().flatten().copied().collect();
            Array2::from_shape_vec((b, 7), flat)
                .expect("b * 7")
                .into_pyarray(py)
        };
        let scripts: Vec<u16> = s.scripts.iter().flatten().copied().collect();
        let elapsed: Vec<i64> = s.elapsed.iter().map(|&t| i64::from(t)).collect();
        let items: Vec<Bound<'py, PyAny>> = vec![
            rows(s.cells).into_any(),
            rows(s.goals).into_any(),
            elapsed.into_pyarray(py).into_any(),
            s.needs_reset.into_pyarray(py).into_any(),
            s.success.into_pyarray(py).into_any(),
            words(&s.rng_states).into_any(),
            words(&s.policy_rng_states).into_any(),
            rows(scripts).into_any(),
            table(&s.agent_counts).into_any(),
            table(&s.random_counts).into_any(),
        ];
        pyo3::types::PyTuple::new(py, items).expect("a tuple of arrays")
    }

    /// Puts every env into a state that [`Self::snapshot`] returned (checked first).
    #[allow(clippy::too_many_arguments)]
    fn restore(
        &mut self,
        cells: PyReadonlyArray2<'_, u16>,
        goals: PyReadonlyArray2<'_, u16>,
        elapsed: PyReadonlyArray1<'_, i64>,
        needs_reset: PyReadonlyArray1<'_, bool>,
        success: PyReadonlyArray1<'_, bool>,
        rng_states: PyReadonlyArray2<'_, u64>,
        policy_rng_states: PyReadonlyArray2<'_, u64>,
        scripts: PyReadonlyArray2<'_, u16>,
        agent_counts: PyReadonlyArray2<'_, u64>,
        random_counts: PyReadonlyArray2<'_, u64>,
    ) -> PyResult<()> {
        fn rows<T: Copy + numpy::Element, const K: usize>(
            name: &str,
            a: &PyReadonlyArray2<'_, T>,
        ) -> PyResult<Vec<[T; K]>> {
            let a = a.as_array();
            if a.ncols() != K {
                return Err(PyValueError::new_err(format!(
                    "{name} must have {K} columns, got shape {:?}",
                    a.shape()
                )));
            }
            Ok(a.rows()
                .into_iter()
                .map(|r| std::array::from_fn(|k| r[k]))
                .collect())
        }
        let states = |name: &str, a: &PyReadonlyArray2<'_, u64>| -> PyResult<Vec<u128>> {
            Ok(rows::<u64, 2>(name, a)?
                .into_iter()
                .map(|[hi, lo]| (u128::from(hi) << 64) | u128::from(lo))
                .collect())
        };
        let flat = |a: &PyReadonlyArray2<'_, u16>| a.as_array().iter().copied().collect();
        let mut s = cdl_physical::Snapshot::default();
        s.cells = flat(&cells);
        s.goals = flat(&goals);
        s.elapsed = elapsed
            .as_array()
            .iter()
            .map(|&t| u32::try_from(t))
            .collect::<Result<_, _>>()
            .map_err(|_| PyValueError::new_err("elapsed must be in [0, 2**32)"))?;
        s.needs_reset = needs_reset.as_array().iter().copied().collect();
        s.success = success.as_array().iter().copied().collect();
        s.rng_states = states("rng_states", &rng_states)?;
        s.policy_rng_states = states("policy_rng_states", &policy_rng_states)?;
        s.scripts = rows::<u16, 7>("scripts", &scripts)?;
        s.agent_counts = rows::<u64, 7>("agent_counts", &agent_counts)?;
        s.random_counts = rows::<u64, 7>("random_counts", &random_counts)?;
        Ok(self.env.restore(&s).map_err(CoreError::from)?)
    }

    /// Move outcomes `[2, 7]` (row 0: agent moves, row 1: random objects' moves; columns in the
    /// order of `PHYSICAL_OUTCOMES`) since construction or `clear_counts`.
    fn move_counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<u64>> {
        let (agent, random) = self.env.move_counts();
        let data: Vec<u64> = agent.0.iter().chain(&random.0).copied().collect();
        Array2::from_shape_vec((2, Outcome::ALL.len()), data)
            .expect("2 * 7 entries")
            .into_pyarray(py)
    }

    fn clear_counts(&mut self) {
        self.env.clear_counts();
    }

    /// Writes the actions of `policy` (`"scripted"` or `"uniform"`) for the current states.
    fn policy_actions(
        &mut self,
        py: Python<'_>,
        policy: &str,
        mut out: PyReadwriteArray1<'_, i64>,
    ) -> PyResult<()> {
        let policy = match policy {
            "scripted" => Policy::Scripted,
            "uniform" => Policy::Uniform,
            other => {
                return Err(PyValueError::new_err(format!(
                    "policy must be 'scripted' or 'uniform', got {other:?}"
                )));
            }
        };
        let out = contiguous_mut("out", out.as_slice_mut())?;
        let env = &mut self.env;
        let result = if env.num_envs() <= INLINE_ENVS {
            env.policy_actions(policy, out)
        } else {
            py.detach(|| env.policy_actions(policy, out))
        };
        Ok(result.map_err(CoreError::from)?)
    }

    /// The one-step graph `(d, d + 1)` (computed once per board and process; see
    /// `physical_ground_truth` for the disk cache and how exact it is).
    fn ground_truth_graph<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let board = self.env.board();
        let truth = py.detach(|| cached_ground_truth(board, None));
        graph_array(py, truth.num_variables, truth.graph.clone())
    }
}

/// `(graph, exact, transitions)` of a board: `method` is `"auto"`, `"exact"` or `"sample"`
/// (`samples` draws from `seed`). `"auto"` with `prune` is cached per process and, with
/// `cache_dir`, on disk.
#[pyfunction]
#[pyo3(signature = (width, height, num_objects, num_random_objects, weights, method, samples,
    seed, prune, cache_dir))]
#[allow(clippy::too_many_arguments)]
fn physical_ground_truth<'py>(
    py: Python<'py>,
    width: usize,
    height: usize,
    num_objects: usize,
    num_random_objects: usize,
    weights: Option<Vec<usize>>,
    method: &str,
    samples: u64,
    seed: u64,
    prune: bool,
    cache_dir: Option<PathBuf>,
) -> PyResult<(Bound<'py, PyArray2<bool>>, bool, u64)> {
    let board = Board::new(
        width,
        height,
        num_objects,
        num_random_objects,
        weights.as_deref(),
    )
    .map_err(CoreError::from)?;
    let method = match method {
        "auto" => TruthMethod::Auto,
        "exact" => TruthMethod::Exact,
        "sample" if samples >= 1 => TruthMethod::Sample { samples, seed },
        "sample" => return Err(PyValueError::new_err("samples must be >= 1")),
        other => {
            return Err(PyValueError::new_err(format!(
                "method must be 'auto', 'exact' or 'sample', got {other:?}"
            )));
        }
    };
    let truth = py.detach(|| {
        if method == TruthMethod::Auto && prune {
            cached_ground_truth(&board, cache_dir.as_deref())
                .as_ref()
                .clone()
        } else {
            ground_truth(&board, method, prune)
        }
    });
    let graph = graph_array(py, truth.num_variables, truth.graph);
    Ok((graph, truth.exact, truth.transitions))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // At import, so that envs stepped in a forked child avoid the (threadless) rayon pool.
    cdl_physical::install_fork_guard();
    m.add_class::<PhysicalCore>()?;
    m.add_function(wrap_pyfunction!(physical_ground_truth, m)?)?;
    let names = Outcome::ALL.iter().map(|o| o.name());
    m.add(
        "PHYSICAL_OUTCOMES",
        pyo3::types::PyTuple::new(m.py(), names)?,
    )?;
    m.add("PHYSICAL_EXACT_LIMIT", EXACT_LIMIT)?;
    m.add("PHYSICAL_DEFAULT_SAMPLES", DEFAULT_SAMPLES)?;
    Ok(())
}
