//! Bindings for `cdl-tabletop`: the batched rapier table-top scene as `TableTopCore`, its
//! structural graph and the interventional check of it.
//!
//! Buffers are owned by Python and written in place; batches larger than one block and the
//! check run with the GIL released.

use cdl_tabletop::layout::NUM_VARIABLES;
use cdl_tabletop::truth::{CheckSettings, check, structural_graph};
use cdl_tabletop::{Snapshot, TableTopEnv};
use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyReadwriteArray2,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::buffers::{contiguous, contiguous_mut};
use crate::errors::CoreError;

/// Envs per call below which a step runs without releasing the GIL.
const INLINE_ENVS: usize = 16;

fn matrix<'py, T: numpy::Element>(
    py: Python<'py>,
    rows: usize,
    cols: usize,
    values: Vec<T>,
) -> Bound<'py, PyArray2<T>> {
    Array2::from_shape_vec((rows, cols), values)
        .expect("rows * cols entries")
        .into_pyarray(py)
}

/// `B` table-top scenes in Rust (see `cdl.envs.TableTopEnv` for the Python API).
#[pyclass(module = "cdl._core")]
pub struct TableTopCore {
    env: TableTopEnv,
}

#[pymethods]
impl TableTopCore {
    /// `num_envs` scenes, env `i` seeded with `seed + i`, episodes of `episode_length` steps.
    #[new]
    #[pyo3(signature = (num_envs, episode_length, min_separation, seed, num_threads))]
    fn new(
        num_envs: usize,
        episode_length: u32,
        min_separation: f32,
        seed: u64,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        let env = TableTopEnv::new(num_envs, episode_length, min_separation, seed, num_threads)
            .map_err(CoreError::from)?;
        Ok(TableTopCore { env })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    #[getter]
    fn episode_length(&self) -> u32 {
        self.env.episode_length()
    }

    #[getter]
    fn min_separation(&self) -> f32 {
        self.env.min_separation()
    }

    /// Resets the envs of `mask` (all if None), reseeding them from `seeds` if given, and
    /// writes the observations of all envs into `obs`.
    #[pyo3(signature = (obs, seeds, mask))]
    fn reset(
        &mut self,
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
        self.env.reset(seeds, mask).map_err(CoreError::from)?;
        Ok(self.env.observe(obs).map_err(CoreError::from)?)
    }

    /// One step of every env (`actions` float32 `[B, 4]`), written into the buffers; the reward
    /// and `terminated` are zeroed (rewards belong to tasks, computed in Python).
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArray2<'_, f32>,
        mut obs: PyReadwriteArray2<'_, f32>,
        mut reward: PyReadwriteArray1<'_, f64>,
        mut terminated: PyReadwriteArray1<'_, bool>,
        mut truncated: PyReadwriteArray1<'_, bool>,
    ) -> PyResult<()> {
        let actions = contiguous("actions", actions.as_slice())?;
        let obs = contiguous_mut("obs", obs.as_slice_mut())?;
        let truncated = contiguous_mut("truncated", truncated.as_slice_mut())?;
        contiguous_mut("reward", reward.as_slice_mut())?.fill(0.0);
        contiguous_mut("terminated", terminated.as_slice_mut())?.fill(false);
        let env = &mut self.env;
        let result = if env.num_envs() <= INLINE_ENVS {
            env.step(actions, obs, truncated)
        } else {
            py.detach(|| env.step(actions, obs, truncated))
        };
        Ok(result.map_err(CoreError::from)?)
    }

    /// Puts env `i` into state `obs[i]` and starts a fresh episode there.
    fn set_state(&mut self, obs: PyReadonlyArray2<'_, f32>) -> PyResult<()> {
        let obs = contiguous("obs", obs.as_slice())?;
        Ok(self.env.set_state(obs).map_err(CoreError::from)?)
    }

    /// The current observations `[B, 23]`.
    fn observe<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        matrix(
            py,
            self.env.num_envs(),
            NUM_VARIABLES,
            self.env.states().to_vec(),
        )
    }

    /// Steps taken in the current episode of each env `[B]`.
    fn elapsed_steps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let steps: Vec<i64> = self.env.elapsed_steps().iter().map(|&s| s as i64).collect();
        steps.into_pyarray(py)
    }

    /// The ground-truth graph `(23, 24)`: the structural graph (see `cdl_tabletop::truth`).
    fn ground_truth_graph<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        tabletop_structural_graph(py)
    }

    /// The dynamic state `(states [B, 23], elapsed [B], needs_reset [B], rng_states [B, 2])`;
    /// random streams as (high, low) words. [`Self::restore`] of it continues exactly.
    fn snapshot<'py>(&self, py: Python<'py>) -> Bound<'py, pyo3::types::PyTuple> {
        let s = self.env.snapshot();
        let b = self.env.num_envs();
        let words: Vec<u64> = s
            .rng_states
            .iter()
            .flat_map(|&r| [(r >> 64) as u64, r as u64])
            .collect();
        let steps: Vec<i64> = s.steps.iter().map(|&v| v as i64).collect();
        pyo3::types::PyTuple::new(
            py,
            [
                matrix(py, b, NUM_VARIABLES, s.states).into_any(),
                steps.into_pyarray(py).into_any(),
                s.needs_reset.into_pyarray(py).into_any(),
                matrix(py, b, 2, words).into_any(),
            ],
        )
        .expect("a tuple of arrays")
    }

    /// Restores a [`Self::snapshot`] of an env with the same number of envs.
    fn restore(
        &mut self,
        states: PyReadonlyArray2<'_, f32>,
        elapsed: PyReadonlyArray1<'_, i64>,
        needs_reset: PyReadonlyArray1<'_, bool>,
        rng_states: PyReadonlyArray2<'_, u64>,
    ) -> PyResult<()> {
        let words = contiguous("rng_states", rng_states.as_slice())?;
        if words.len() % 2 != 0 {
            return Err(PyValueError::new_err("rng_states must have shape (B, 2)"));
        }
        let elapsed = contiguous("elapsed", elapsed.as_slice())?;
        let steps = elapsed
            .iter()
            .map(|&v| u32::try_from(v))
            .collect::<Result<Vec<u32>, _>>()
            .map_err(|_| PyValueError::new_err("elapsed must be in [0, 2^32)"))?;
        let snapshot = Snapshot {
            states: contiguous("states", states.as_slice())?.to_vec(),
            steps,
            needs_reset: contiguous("needs_reset", needs_reset.as_slice())?.to_vec(),
            rng_states: words
                .chunks(2)
                .map(|w| ((w[0] as u128) << 64) | w[1] as u128)
                .collect(),
        };
        Ok(self.env.restore(&snapshot).map_err(CoreError::from)?)
    }
}

/// The table-top scene's structural graph `(23, 24)`.
#[pyfunction]
pub fn tabletop_structural_graph(py: Python<'_>) -> Bound<'_, PyArray2<bool>> {
    matrix(py, NUM_VARIABLES, NUM_VARIABLES + 1, structural_graph())
}

/// The interventional check's counts and the structural graph.
type CheckArrays<'py> = (Bound<'py, PyArray2<u32>>, Bound<'py, PyArray2<bool>>);

/// Interventional check of the structural graph: `(seen [23, 24] uint32, structural [23, 24])`,
/// the number of the `samples` base states in which perturbing column `i` changed `s_j(t+1)`.
#[pyfunction]
#[pyo3(signature = (samples, seed, tolerance, num_threads))]
pub fn tabletop_check_graph<'py>(
    py: Python<'py>,
    samples: usize,
    seed: u64,
    tolerance: f32,
    num_threads: Option<usize>,
) -> PyResult<CheckArrays<'py>> {
    let settings = CheckSettings {
        samples,
        seed,
        tolerance,
    };
    let result = py
        .detach(|| check(&settings, num_threads))
        .map_err(CoreError::from)?;
    let w = NUM_VARIABLES + 1;
    Ok((
        matrix(py, NUM_VARIABLES, w, result.seen),
        matrix(py, NUM_VARIABLES, w, result.structural),
    ))
}

/// Registers the table-top classes and functions.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<TableTopCore>()?;
    m.add_function(wrap_pyfunction!(tabletop_structural_graph, m)?)?;
    m.add_function(wrap_pyfunction!(tabletop_check_graph, m)?)?;
    Ok(())
}
