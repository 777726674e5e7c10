//! Bindings for `cdl-chemical`: the batched chemical environment as `ChemicalCore`.
//!
//! Buffers are owned by Python and written in place; batches of more than one chunk run with
//! the GIL released. `step` is the hot path (a single env steps in about a microsecond), so it
//! takes its buffers without numpy's dynamic borrow tracking, which would cost more than the
//! step: it checks flags and that the buffers are disjoint instead.

use cdl_chemical::{CHUNK, ChemicalEnv, Config, Cpt, Dag, Model};
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::npyffi::NPY_ARRAY_WRITEABLE;
use numpy::{
    IntoPyArray, PyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1,
    PyReadonlyArray2, PyReadonlyArray3, PyReadwriteArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::buffers::{contiguous, contiguous_mut};
use crate::errors::CoreError;

/// The data of a C-contiguous, writeable (if `write`) array as a byte range, for the overlap
/// check of [`ChemicalCore::step`].
fn checked_range<T: numpy::Element, D: numpy::ndarray::Dimension>(
    name: &str,
    array: &Bound<'_, PyArray<T, D>>,
    write: bool,
) -> PyResult<(usize, usize)> {
    if !array.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be a C-contiguous array"
        )));
    }
    // SAFETY: `as_array_ptr` points to the live array object we hold a reference to.
    let flags = unsafe { (*array.as_array_ptr()).fields.flags };
    if write && flags & NPY_ARRAY_WRITEABLE == 0 {
        return Err(PyValueError::new_err(format!("{name} must be writeable")));
    }
    let start = array.data() as usize;
    Ok((start, start + array.len() * std::mem::size_of::<T>()))
}

fn to_vec<T: Copy + numpy::Element, D: numpy::ndarray::Dimension>(
    array: &numpy::PyReadonlyArray<'_, T, D>,
) -> Vec<T> {
    array.as_array().iter().copied().collect()
}

fn shape_error(name: &str, expected: &[usize], got: &[usize]) -> PyErr {
    PyValueError::new_err(format!("{name} must have shape {expected:?}, got {got:?}"))
}

/// `B` chemical environments in Rust (see `cdl.envs.ChemicalEnv` for the Python API).
#[pyclass(module = "cdl._core")]
pub struct ChemicalCore {
    env: ChemicalEnv,
}

impl ChemicalCore {
    fn build(
        model: Model,
        num_envs: usize,
        seed: u64,
        cfg: Config,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        let env =
            ChemicalEnv::new(model, cfg, num_envs, seed, num_threads).map_err(CoreError::from)?;
        Ok(ChemicalCore { env })
    }
}

/// The engine's settings from the binding's arguments.
fn config(
    position_std: f32,
    ood_position_std: Option<f32>,
    episode_length: u32,
    goal_interventions: u32,
) -> Config {
    let mut cfg = Config::default();
    cfg.position_std = position_std;
    cfg.ood_position_std = ood_position_std;
    cfg.episode_length = episode_length;
    cfg.goal_interventions = goal_interventions;
    cfg
}

#[pymethods]
impl ChemicalCore {
    /// Envs with the DAG `graph` (a name or mini-language string) or `adjacency` (`(N, N)`,
    /// row = child) and CPTs initialised from `seed`; env `i` is seeded with `seed + i`.
    #[new]
    #[pyo3(signature = (num_envs, num_objects, num_colors, graph, adjacency, seed, position_std,
        ood_position_std, episode_length, goal_interventions, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        num_envs: usize,
        num_objects: usize,
        num_colors: usize,
        graph: Option<&str>,
        adjacency: Option<PyReadonlyArray2<'_, bool>>,
        seed: u64,
        position_std: f32,
        ood_position_std: Option<f32>,
        episode_length: u32,
        goal_interventions: u32,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        if num_objects == 0 {
            return Err(PyValueError::new_err("num_objects must be >= 1, got 0"));
        }
        if !(2..=256).contains(&num_colors) {
            return Err(PyValueError::new_err(format!(
                "num_colors must be in [2, 256], got {num_colors}"
            )));
        }
        let dag = match (graph, adjacency) {
            (Some(text), None) => Dag::named(text, num_objects, seed),
            (None, Some(adj)) => {
                let shape = adj.shape().to_vec();
                if shape != [num_objects, num_objects] {
                    return Err(shape_error("graph", &[num_objects, num_objects], &shape));
                }
                Dag::from_adjacency(num_objects, &to_vec(&adj))
            }
            _ => {
                return Err(PyValueError::new_err(
                    "give exactly one of graph and adjacency",
                ));
            }
        }
        .map_err(CoreError::from)?;
        let model =
            Model::new(dag, Cpt::random(num_objects, num_colors, seed)).map_err(CoreError::from)?;
        let cfg = config(
            position_std,
            ood_position_std,
            episode_length,
            goal_interventions,
        );
        Self::build(model, num_envs, seed, cfg, num_threads)
    }

    /// Envs from explicit CPT parameters (torch layout) and DAG.
    #[staticmethod]
    #[pyo3(signature = (w1, b1, w2, b2, dag, num_envs, seed, position_std, ood_position_std,
        episode_length, goal_interventions, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn from_params(
        w1: PyReadonlyArray3<'_, f32>,
        b1: PyReadonlyArray2<'_, f32>,
        w2: PyReadonlyArray3<'_, f32>,
        b2: PyReadonlyArray2<'_, f32>,
        dag: PyReadonlyArray2<'_, bool>,
        num_envs: usize,
        seed: u64,
        position_std: f32,
        ood_position_std: Option<f32>,
        episode_length: u32,
        goal_interventions: u32,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        let shape = dag.shape().to_vec();
        if shape.len() != 2 || shape[0] != shape[1] || shape[0] == 0 {
            return Err(PyValueError::new_err(format!(
                "dag must have shape (N, N) with N >= 1, got {shape:?}"
            )));
        }
        let n = shape[0];
        let c = b2.shape()[1];
        let h = 4 * n;
        for (name, got, expected) in [
            ("w1", w1.shape().to_vec(), vec![n, h, n * c]),
            ("b1", b1.shape().to_vec(), vec![n, h]),
            ("w2", w2.shape().to_vec(), vec![n, c, h]),
            ("b2", b2.shape().to_vec(), vec![n, c]),
        ] {
            if got != expected {
                return Err(shape_error(name, &expected, &got));
            }
        }
        let dag = Dag::from_adjacency(n, &to_vec(&dag)).map_err(CoreError::from)?;
        let cpt = Cpt::from_parts(n, c, to_vec(&w1), to_vec(&b1), to_vec(&w2), to_vec(&b2))
            .map_err(CoreError::from)?;
        let model = Model::new(dag, cpt).map_err(CoreError::from)?;
        let cfg = config(
            position_std,
            ood_position_std,
            episode_length,
            goal_interventions,
        );
        Self::build(model, num_envs, seed, cfg, num_threads)
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    #[getter]
    fn num_objects(&self) -> usize {
        self.env.model().dag().len()
    }

    #[getter]
    fn num_colors(&self) -> usize {
        self.env.model().cpt().num_colors()
    }

    #[getter]
    fn position_std(&self) -> f32 {
        self.env.config().position_std
    }

    #[getter]
    fn episode_length(&self) -> u32 {
        self.env.config().episode_length
    }

    #[getter]
    fn goal_interventions(&self) -> u32 {
        self.env.config().goal_interventions
    }

    #[getter]
    fn get_ood_position_std(&self) -> Option<f32> {
        self.env.config().ood_position_std
    }

    #[setter]
    fn set_ood_position_std(&mut self, std: Option<f32>) -> PyResult<()> {
        Ok(self
            .env
            .set_ood_position_std(std)
            .map_err(CoreError::from)?)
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
        actions: &Bound<'_, PyArray1<i64>>,
        obs: &Bound<'_, PyArray2<f32>>,
        reward: &Bound<'_, PyArray1<f64>>,
        terminated: &Bound<'_, PyArray1<bool>>,
        truncated: &Bound<'_, PyArray1<bool>>,
    ) -> PyResult<()> {
        let ranges = [
            checked_range("actions", actions, false)?,
            checked_range("obs", obs, true)?,
            checked_range("reward", reward, true)?,
            checked_range("terminated", terminated, true)?,
            checked_range("truncated", truncated, true)?,
        ];
        for (a, &(s1, e1)) in ranges.iter().enumerate() {
            if ranges[a + 1..].iter().any(|&(s2, e2)| s1 < e2 && s2 < e1) {
                return Err(PyValueError::new_err("step buffers must not overlap"));
            }
        }
        // SAFETY: each array is C-contiguous (and writeable where written), the five memory
        // ranges are disjoint, and the arrays live for this call; so the slices neither alias
        // each other nor outlive their data.
        let (actions, obs, reward, terminated, truncated) = unsafe {
            (
                actions.as_slice().expect("checked contiguous"),
                obs.as_slice_mut().expect("checked contiguous"),
                reward.as_slice_mut().expect("checked contiguous"),
                terminated.as_slice_mut().expect("checked contiguous"),
                truncated.as_slice_mut().expect("checked contiguous"),
            )
        };
        let env = &mut self.env;
        let result = if env.num_envs() <= CHUNK {
            env.step(actions, obs, reward, terminated, truncated)
        } else {
            py.detach(|| env.step(actions, obs, reward, terminated, truncated))
        };
        Ok(result.map_err(CoreError::from)?)
    }

    /// Puts env `i` into state `obs[i]` and starts a fresh episode there.
    fn set_state(&mut self, obs: PyReadonlyArray2<'_, f32>) -> PyResult<()> {
        let obs = contiguous("obs", obs.as_slice())?;
        Ok(self.env.set_state(obs).map_err(CoreError::from)?)
    }

    /// The current observations `[B, 3N]`.
    fn observe<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        let (b, d) = (self.env.num_envs(), self.env.obs_dim());
        let mut obs = vec![0.0; b * d];
        self.env
            .observe(&mut obs)
            .expect("buffer has the right size");
        Array2::from_shape_vec((b, d), obs)
            .expect("b * d entries")
            .into_pyarray(py)
    }

    /// The exact one-step graph `(3N, 3N + 1)`.
    fn ground_truth_graph<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let d = self.env.obs_dim();
        Array2::from_shape_vec((d, d + 1), self.env.model().dag().ground_truth_graph())
            .expect("d * (d + 1) entries")
            .into_pyarray(py)
    }

    /// The object DAG `(N, N)`, row = child, column = parent.
    fn dag<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let dag = self.env.model().dag();
        Array2::from_shape_vec((dag.len(), dag.len()), dag.adjacency())
            .expect("n * n entries")
            .into_pyarray(py)
    }

    /// The goal colors `[B, N]`.
    fn goals<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let (b, n) = (self.env.num_envs(), self.num_objects());
        Array2::from_shape_vec((b, n), self.env.goals())
            .expect("b * n entries")
            .into_pyarray(py)
    }

    /// Replaces the goal colors `[B, N]`.
    fn set_goals(&mut self, goals: PyReadonlyArray2<'_, i64>) -> PyResult<()> {
        let goals = contiguous("goal", goals.as_slice())?;
        Ok(self.env.set_goals(goals).map_err(CoreError::from)?)
    }

    /// Steps taken in the current episode of each env `[B]`.
    fn elapsed_steps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let steps: Vec<i64> = self
            .env
            .elapsed_steps()
            .into_iter()
            .map(i64::from)
            .collect();
        Array1::from(steps).into_pyarray(py)
    }

    /// The dynamic state `(colors [B, N], goals [B, N], positions [B, 2N], elapsed [B],
    /// needs_reset [B], rng_states [B, 2])`: the random streams' 128-bit states as (high, low)
    /// words. [`Self::restore`] of it gives envs that step exactly as these do from here on.
    #[allow(clippy::type_complexity)]
    fn snapshot<'py>(
        &self,
        py: Python<'py>,
    ) -> (
        Bound<'py, PyArray2<u8>>,
        Bound<'py, PyArray2<u8>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray2<u64>>,
    ) {
        let s = self.env.snapshot();
        let (b, n) = (self.env.num_envs(), self.num_objects());
        let words: Vec<u64> = s
            .rng_states
            .iter()
            .flat_map(|&r| [(r >> 64) as u64, r as u64])
            .collect();
        (
            Array2::from_shape_vec((b, n), s.colors)
                .expect("b * n")
                .into_pyarray(py),
            Array2::from_shape_vec((b, n), s.goals)
                .expect("b * n")
                .into_pyarray(py),
            Array2::from_shape_vec((b, 2 * n), s.positions)
                .expect("b * 2n")
                .into_pyarray(py),
            Array1::from(s.elapsed.into_iter().map(i64::from).collect::<Vec<_>>()).into_pyarray(py),
            Array1::from(s.needs_reset).into_pyarray(py),
            Array2::from_shape_vec((b, 2), words)
                .expect("b * 2")
                .into_pyarray(py),
        )
    }

    /// Puts every env into a state that [`Self::snapshot`] returned (checked first).
    fn restore(
        &mut self,
        colors: PyReadonlyArray2<'_, u8>,
        goals: PyReadonlyArray2<'_, u8>,
        positions: PyReadonlyArray2<'_, f32>,
        elapsed: PyReadonlyArray1<'_, i64>,
        needs_reset: PyReadonlyArray1<'_, bool>,
        rng_states: PyReadonlyArray2<'_, u64>,
    ) -> PyResult<()> {
        let mut s = cdl_chemical::Snapshot::default();
        s.colors = to_vec(&colors);
        s.goals = to_vec(&goals);
        s.positions = to_vec(&positions);
        s.elapsed = elapsed
            .as_array()
            .iter()
            .map(|&t| u32::try_from(t))
            .collect::<Result<_, _>>()
            .map_err(|_| PyValueError::new_err("elapsed must be in [0, 2**32)"))?;
        s.needs_reset = to_vec(&needs_reset);
        let words = rng_states.as_array();
        if words.ncols() != 2 {
            return Err(shape_error(
                "rng_states",
                &[words.nrows(), 2],
                words.shape(),
            ));
        }
        s.rng_states = words
            .rows()
            .into_iter()
            .map(|w| (u128::from(w[0]) << 64) | u128::from(w[1]))
            .collect();
        Ok(self.env.restore(&s).map_err(CoreError::from)?)
    }

    /// `(w1, b1, w2, b2, dag)`: CPT parameters in torch layout and the DAG.
    #[allow(clippy::type_complexity)]
    fn export_params<'py>(
        &self,
        py: Python<'py>,
    ) -> (
        Bound<'py, PyArray3<f32>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray3<f32>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray2<bool>>,
    ) {
        let cpt = self.env.model().cpt();
        let (n, c, h) = (cpt.num_objects(), cpt.num_colors(), cpt.hidden());
        let (w1, b1, w2, b2) = cpt.parts();
        (
            Array3::from_shape_vec((n, h, n * c), w1.to_vec())
                .expect("w1 shape")
                .into_pyarray(py),
            Array2::from_shape_vec((n, h), b1.to_vec())
                .expect("b1 shape")
                .into_pyarray(py),
            Array3::from_shape_vec((n, c, h), w2.to_vec())
                .expect("w2 shape")
                .into_pyarray(py),
            Array2::from_shape_vec((n, c), b2.to_vec())
                .expect("b2 shape")
                .into_pyarray(py),
            self.dag(py),
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // At import, so that envs built in a forked child also avoid the (threadless) global pool.
    cdl_chemical::install_fork_guard();
    m.add_class::<ChemicalCore>()?;
    Ok(())
}
