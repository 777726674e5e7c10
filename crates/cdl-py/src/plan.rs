//! Bindings for `cdl-plan`: the batched cross-entropy method as `CemCore` (Python face:
//! `cdl.plan.CEM`). Buffers are owned by Python and written in place with the GIL released.

use cdl_plan::{ActionSpace, Cem, CemConfig};
use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyReadwriteArray2, PyReadwriteArray3, PyReadwriteArray4, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::buffers::{contiguous, contiguous_mut};
use crate::errors::CoreError;

fn shape_error(name: &str, expected: &[usize], got: &[usize]) -> PyErr {
    PyValueError::new_err(format!("{name} must have shape {expected:?}, got {got:?}"))
}

fn check_shape(name: &str, expected: &[usize], got: &[usize]) -> PyResult<()> {
    if expected == got {
        Ok(())
    } else {
        Err(shape_error(name, expected, got))
    }
}

fn vector(name: &str, array: Option<PyReadonlyArray1<'_, f32>>) -> PyResult<Option<Vec<f32>>> {
    array
        .map(|a| contiguous(name, a.as_slice()).map(<[f32]>::to_vec))
        .transpose()
}

type Belief<'py> = Bound<'py, PyArray2<f32>>;

/// `B` CEM planning problems in Rust (see `cdl.plan.CEM` for the Python API).
#[pyclass(module = "cdl._core")]
pub struct CemCore {
    cem: Cem,
}

impl CemCore {
    fn dims(&self) -> (usize, usize, usize, usize) {
        let c = self.cem.config();
        (
            self.cem.num_problems(),
            c.candidates,
            c.horizon,
            self.cem.space().width(),
        )
    }
}

#[pymethods]
impl CemCore {
    /// Discrete actions with `num_actions`, or continuous ones in the box `[low, high]`.
    #[new]
    #[pyo3(signature = (
        num_actions, low, high, horizon, candidates, elites, num_problems, seed, first_index,
        init_mean, init_std, min_std, noise_std, random_prob, warm_start
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        num_actions: Option<usize>,
        low: Option<PyReadonlyArray1<'_, f32>>,
        high: Option<PyReadonlyArray1<'_, f32>>,
        horizon: usize,
        candidates: usize,
        elites: usize,
        num_problems: usize,
        seed: u64,
        first_index: u64,
        init_mean: Option<PyReadonlyArray1<'_, f32>>,
        init_std: Option<PyReadonlyArray1<'_, f32>>,
        min_std: f32,
        noise_std: f32,
        random_prob: f32,
        warm_start: bool,
    ) -> PyResult<Self> {
        let space = match (num_actions, vector("low", low)?, vector("high", high)?) {
            (Some(n), None, None) => ActionSpace::Discrete { n },
            (None, Some(low), Some(high)) => ActionSpace::Continuous { low, high },
            _ => {
                return Err(PyValueError::new_err(
                    "give num_actions (discrete actions) or low and high (continuous), not both",
                ));
            }
        };
        let mut config = CemConfig::new(horizon, candidates, elites);
        config.init_mean = vector("init_mean", init_mean)?;
        config.init_std = vector("init_std", init_std)?;
        config.min_std = min_std;
        config.noise_std = noise_std;
        config.random_prob = random_prob;
        config.warm_start = warm_start;
        let cem =
            Cem::new(space, config, num_problems, seed, first_index).map_err(CoreError::from)?;
        Ok(CemCore { cem })
    }

    #[getter]
    fn num_problems(&self) -> usize {
        self.cem.num_problems()
    }

    #[getter]
    fn discrete(&self) -> bool {
        matches!(self.cem.space(), ActionSpace::Discrete { .. })
    }

    /// Draw the candidates into `out`: int64 `[B, J, L]` (discrete).
    fn sample_discrete(
        &mut self,
        py: Python<'_>,
        mut out: PyReadwriteArray3<'_, i64>,
    ) -> PyResult<()> {
        let (b, j, l, _) = self.dims();
        check_shape("out", &[b, j, l], out.shape())?;
        let out = contiguous_mut("out", out.as_slice_mut())?;
        if !self.discrete() {
            return Err(PyValueError::new_err(
                "continuous actions: use sample_continuous",
            ));
        }
        py.detach(|| {
            self.cem.sample();
            out.copy_from_slice(self.cem.discrete_candidates());
        });
        Ok(())
    }

    /// Draw the candidates into `out`: float32 `[B, J, L, dim]` (continuous).
    fn sample_continuous(
        &mut self,
        py: Python<'_>,
        mut out: PyReadwriteArray4<'_, f32>,
    ) -> PyResult<()> {
        let (b, j, l, w) = self.dims();
        check_shape("out", &[b, j, l, w], out.shape())?;
        let out = contiguous_mut("out", out.as_slice_mut())?;
        if self.discrete() {
            return Err(PyValueError::new_err(
                "discrete actions: use sample_discrete",
            ));
        }
        py.detach(|| {
            self.cem.sample();
            out.copy_from_slice(self.cem.continuous_candidates());
        });
        Ok(())
    }

    /// Refit the beliefs to the top-K candidates by `returns`, float32 `[B, J]`.
    fn tell(&mut self, py: Python<'_>, returns: PyReadonlyArray2<'_, f32>) -> PyResult<()> {
        let (b, j, _, _) = self.dims();
        check_shape("returns", &[b, j], returns.shape())?;
        let r = contiguous("returns", returns.as_slice())?;
        py.detach(|| self.cem.tell(r)).map_err(CoreError::from)?;
        Ok(())
    }

    /// The planned actions into `out`, int64 `[B]`; the beliefs move on one step.
    fn act_discrete(
        &mut self,
        py: Python<'_>,
        mut out: PyReadwriteArray1<'_, i64>,
    ) -> PyResult<()> {
        let out = contiguous_mut("out", out.as_slice_mut())?;
        py.detach(|| self.cem.act_discrete(out))
            .map_err(CoreError::from)?;
        Ok(())
    }

    /// The planned actions into `out`, float32 `[B, dim]`; the beliefs move on one step.
    fn act_continuous(
        &mut self,
        py: Python<'_>,
        mut out: PyReadwriteArray2<'_, f32>,
    ) -> PyResult<()> {
        let (b, _, _, w) = self.dims();
        check_shape("out", &[b, w], out.shape())?;
        let out = contiguous_mut("out", out.as_slice_mut())?;
        py.detach(|| self.cem.act_continuous(out))
            .map_err(CoreError::from)?;
        Ok(())
    }

    /// Reset the beliefs of the problems where `mask` (bool `[B]`) is true; all with `None`.
    #[pyo3(signature = (mask=None))]
    fn reset(&mut self, mask: Option<PyReadonlyArray1<'_, bool>>) -> PyResult<()> {
        let mask = mask
            .as_ref()
            .map(|m| contiguous("mask", m.as_slice()))
            .transpose()?;
        self.cem.reset(mask).map_err(CoreError::from)?;
        Ok(())
    }

    /// The belief of problem `index`: continuous `(mean, std)`, each float32 `[L, dim]`;
    /// discrete `(probabilities [L, n], empty [L, 0])`.
    fn belief<'py>(&self, py: Python<'py>, index: usize) -> PyResult<(Belief<'py>, Belief<'py>)> {
        if index >= self.cem.num_problems() {
            return Err(PyValueError::new_err(format!(
                "index must be < num_problems = {}, got {index}",
                self.cem.num_problems()
            )));
        }
        let l = self.cem.config().horizon;
        let (first, second) = self.cem.belief(index);
        let to_py = |v: &[f32]| {
            Array2::from_shape_vec((l, v.len() / l), v.to_vec())
                .expect("a belief has L rows")
                .into_pyarray(py)
        };
        Ok((to_py(first), to_py(second)))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // At import, so that planners used in a forked child avoid the (threadless) global pool.
    cdl_plan::install_fork_guard();
    m.add_class::<CemCore>()?;
    Ok(())
}
