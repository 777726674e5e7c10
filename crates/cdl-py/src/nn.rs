//! Bindings for `cdl-nn`: the per-input linear features + masked max kernels, CDL's fused
//! network as one stateful object over a fixed layout ([`FactoredNetwork`]), and Adam.

use cdl_nn::{
    Adam, AdamBuffers, Dense, FactoredNet, Isa, NnError, PerInputLinear, Segments, StepResult,
    Variable,
};
use numpy::ndarray::{Array2, Array3, Array4, ArrayD, IxDyn};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArray4, PyArrayDyn, PyArrayMethods, PyReadonlyArray1,
    PyReadonlyArray2, PyReadonlyArray3, PyReadonlyArray4, PyReadonlyArrayDyn, PyReadwriteArrayDyn,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyMemoryError, PyValueError};
use pyo3::prelude::*;

use crate::buffers::{contiguous, contiguous_mut};
use crate::errors::CoreError;

fn slice<'a, T: numpy::Element>(
    name: &str,
    array: &'a numpy::PyReadonlyArray<'_, T, impl numpy::ndarray::Dimension>,
) -> PyResult<&'a [T]> {
    array.as_slice().map_err(|_| {
        PyValueError::new_err(format!(
            "{name} must be a C-contiguous array, got strides {:?}",
            array.strides()
        ))
    })
}

fn slot_starts(slot_start: &PyReadonlyArray1<'_, i64>) -> PyResult<Vec<usize>> {
    slice("slot_start", slot_start)?
        .iter()
        .map(|&v| {
            usize::try_from(v).map_err(|_| {
                PyValueError::new_err(format!("slot_start must be non-negative, got {v}"))
            })
        })
        .collect()
}

/// The layer of the weights `w [J, K, F]` and biases `b [J, S, F]` over the slot columns `starts`.
fn per_input_linear<'a>(
    w: &'a PyReadonlyArray3<'_, f32>,
    b: &'a [f32],
    starts: &'a [usize],
) -> PyResult<PerInputLinear<'a>> {
    let (outputs, _, features) = w.as_array().dim();
    Ok(PerInputLinear {
        w: slice("w", w)?,
        b,
        slot_start: starts,
        outputs,
        features,
    })
}

/// A kernel output of `shape` as a numpy array (the kernels return exactly that many values).
fn array3<T: numpy::Element>(
    py: Python<'_>,
    shape: (usize, usize, usize),
    values: Vec<T>,
) -> Bound<'_, PyArray3<T>> {
    Array3::from_shape_vec(shape, values)
        .expect("the kernel returns one value per element of its output shape")
        .into_pyarray(py)
}

/// Shape `(J, N, F)` and slot count `S` of a forward kernel's call.
struct Dims {
    j: usize,
    n: usize,
    f: usize,
    s: usize,
}

/// Runs a forward `kernel(layer, x, N)` of the layer `w [J, K, F]`, `b [J, S, F]` over the slot
/// columns `slot_start` on `x [N, K]`, with the GIL released.
fn run_forward<'py, R: Send>(
    py: Python<'py>,
    x: &PyReadonlyArray2<'py, f32>,
    w: &PyReadonlyArray3<'py, f32>,
    b: &PyReadonlyArray3<'py, f32>,
    slot_start: &PyReadonlyArray1<'py, i64>,
    kernel: impl FnOnce(&PerInputLinear<'_>, &[f32], usize) -> Result<R, NnError> + Send,
) -> PyResult<(R, Dims)> {
    let starts = slot_starts(slot_start)?;
    let layer = per_input_linear(w, slice("b", b)?, &starts)?;
    let xs = slice("x", x)?;
    let dims = Dims {
        j: layer.outputs,
        n: x.shape()[0],
        f: layer.features,
        s: starts.len().saturating_sub(1),
    };
    let n = dims.n;
    let out = py
        .detach(|| kernel(&layer, xs, n))
        .map_err(CoreError::from)?;
    Ok((out, dims))
}

type Forward<'py> = (Bound<'py, PyArray3<f32>>, Bound<'py, PyArray3<i32>>);

/// Pooled features `[J, N, F]` and arg-max slots `[J, N, F]` of the per-input linear extractors
/// `w [J, K, F]`, `b [J, S, F]` on inputs `x [N, K]` with slot columns `slot_start [S + 1]` and
/// the per-sample mask `mask [N, J, S]` (true = use the slot).
#[pyfunction]
fn max_features_forward<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f32>,
    w: PyReadonlyArray3<'py, f32>,
    b: PyReadonlyArray3<'py, f32>,
    slot_start: PyReadonlyArray1<'py, i64>,
    mask: PyReadonlyArray3<'py, bool>,
) -> PyResult<Forward<'py>> {
    let ms = slice("mask", &mask)?;
    let ((out, arg), d) =
        run_forward(py, &x, &w, &b, &slot_start, |l, xs, n| l.forward(xs, n, ms))?;
    let shape = (d.j, d.n, d.f);
    Ok((array3(py, shape, out), array3(py, shape, arg)))
}

type Top2<'py> = (
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<i32>>,
    Bound<'py, PyArray3<f32>>,
);

/// Like `max_features_forward`, plus the second largest feature `[J, N, F]` (the max without
/// the arg-max slot), from which every "all inputs but one" pooled feature follows.
#[pyfunction]
fn max_features_top2<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f32>,
    w: PyReadonlyArray3<'py, f32>,
    b: PyReadonlyArray3<'py, f32>,
    slot_start: PyReadonlyArray1<'py, i64>,
    mask: PyReadonlyArray3<'py, bool>,
) -> PyResult<Top2<'py>> {
    let ms = slice("mask", &mask)?;
    let ((top, arg, second), d) = run_forward(py, &x, &w, &b, &slot_start, |l, xs, n| {
        l.forward_top2(xs, n, ms)
    })?;
    let shape = (d.j, d.n, d.f);
    Ok((
        array3(py, shape, top),
        array3(py, shape, arg),
        array3(py, shape, second),
    ))
}

/// The pooled features `[J, S + 1, N, F]` with nothing dropped (block 0) and with each slot
/// `s` dropped in turn (block `1 + s`), every slot allowed otherwise: CMI's inputs in one pass.
#[pyfunction]
fn max_features_dropped<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f32>,
    w: PyReadonlyArray3<'py, f32>,
    b: PyReadonlyArray3<'py, f32>,
    slot_start: PyReadonlyArray1<'py, i64>,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let (out, d) = run_forward(py, &x, &w, &b, &slot_start, |l, xs, n| {
        l.forward_dropped(xs, n)
    })?;
    Ok(Array4::from_shape_vec((d.j, d.s + 1, d.n, d.f), out)
        .expect("the kernel returns J * (S + 1) * N * F values")
        .into_pyarray(py))
}

type Backward<'py> = (
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<f32>>,
);

/// Gradients `(grad_w [J, K, F], grad_b [J, S, F], grad_x [N, K])` of `sum(grad * pooled)`;
/// `input_grad [S]` selects the slots whose input gradient is computed (others are zero).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn max_features_backward<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f32>,
    w: PyReadonlyArray3<'py, f32>,
    slot_start: PyReadonlyArray1<'py, i64>,
    arg: PyReadonlyArray3<'py, i32>,
    grad: PyReadonlyArray3<'py, f32>,
    input_grad: PyReadonlyArray1<'py, bool>,
) -> PyResult<Backward<'py>> {
    let starts = slot_starts(&slot_start)?;
    let (n, k) = (x.shape()[0], x.shape()[1]);
    let (j, _, f) = w.as_array().dim();
    let s = starts.len().saturating_sub(1);
    let zeros_b = vec![0.0f32; j * s * f];
    let layer = per_input_linear(&w, &zeros_b, &starts)?;
    let (xs, args, grads, flags) = (
        slice("x", &x)?,
        slice("arg", &arg)?,
        slice("grad", &grad)?,
        slice("input_grad", &input_grad)?,
    );
    let g = py
        .detach(|| layer.backward(xs, n, args, grads, flags))
        .map_err(CoreError::from)?;
    Ok((
        array3(py, (j, k, f), g.w),
        array3(py, (j, s, f), g.b),
        Array2::from_shape_vec((n, k), g.x)
            .expect("N * K input gradients")
            .into_pyarray(py),
    ))
}

fn indices(name: &str, values: &PyReadonlyArray1<'_, i64>) -> PyResult<Vec<usize>> {
    slice(name, values)?
        .iter()
        .map(|&v| {
            usize::try_from(v)
                .map_err(|_| PyValueError::new_err(format!("{name} must be non-negative, got {v}")))
        })
        .collect()
}

/// Zeros in the shape of `params[index]`, allocated fallibly: the layout's sizes come from the
/// caller, so one too large for memory is a MemoryError, not an abort.
fn zeros(index: usize, shape: &[usize]) -> PyResult<Vec<f32>> {
    let error = || {
        PyMemoryError::new_err(format!(
            "not enough memory for the network's params[{index}] of shape {shape:?} (the layout \
             is too large)"
        ))
    };
    let len = shape
        .iter()
        .try_fold(1usize, |acc, &x| acc.checked_mul(x))
        .filter(|&len| len <= isize::MAX as usize / std::mem::size_of::<f32>())
        .ok_or_else(error)?;
    let mut values = Vec::new();
    values.try_reserve_exact(len).map_err(|_| error())?;
    values.resize(len, 0.0);
    Ok(values)
}

/// CDL's network (`cdl_nn::FactoredNet`) over one fixed layout, built once: the slots' input
/// columns, each state variable's slot and classes, the layers' widths, the Normal heads'
/// `log std` range and the instruction set. Its methods take the parameters (`params`: `w [J,
/// K, F]`, `b [J, S, F]`, then each layer's `[J, out, in]` weight and `[J, out, 1]` bias, all
/// float32 and C-contiguous; numpy views of torch tensors serve), the standardisation `norm
/// [d, 4]` and the batch; every shape is checked against the layout.
#[pyclass(module = "cdl._core", frozen)]
pub struct FactoredNetwork {
    starts: Vec<usize>,
    state_slot: Vec<usize>,
    /// Per state variable: its classes, 0 for a continuous one.
    classes: Vec<usize>,
    /// `J` and `F`.
    outputs: usize,
    features: usize,
    /// Per layer `(outputs, inputs)`.
    layers: Vec<(usize, usize)>,
    log_std: (f32, f32),
    isa: Isa,
}

impl FactoredNetwork {
    /// The shape of every parameter, in the order of `params`.
    fn shapes(&self) -> Vec<Vec<usize>> {
        let (j, f) = (self.outputs, self.features);
        let (k, s) = (self.starts[self.starts.len() - 1], self.starts.len() - 1);
        let mut shapes = vec![vec![j, k, f], vec![j, s, f]];
        for &(o, i) in &self.layers {
            shapes.extend([vec![j, o, i], vec![j, o, 1]]);
        }
        shapes
    }

    /// The parameters' data, each checked against its shape in the layout.
    fn params<'a>(&self, params: &'a [PyReadonlyArrayDyn<'_, f32>]) -> PyResult<Vec<&'a [f32]>> {
        let want = self.shapes();
        let shapes: Vec<&[usize]> = params.iter().map(|p| p.shape()).collect();
        if shapes.len() != want.len() {
            return Err(PyValueError::new_err(format!(
                "params must list {} arrays (w, b, then each layer's weight and bias), got {}",
                want.len(),
                shapes.len()
            )));
        }
        for (i, (got, want)) in shapes.iter().zip(&want).enumerate() {
            if got != want {
                return Err(PyValueError::new_err(format!(
                    "params[{i}] must have shape {want:?}, got {got:?}"
                )));
            }
        }
        params
            .iter()
            .map(|p| contiguous("params", p.as_slice()))
            .collect()
    }

    /// The state variables with the standardisation `norm [d, 4]` = (input loc, input scale,
    /// target loc, target scale).
    fn variables(&self, norm: &PyReadonlyArray2<'_, f32>) -> PyResult<Vec<Variable>> {
        if norm.shape() != [self.classes.len(), 4] {
            return Err(PyValueError::new_err(format!(
                "norm must have shape [d={}, 4], got {:?}",
                self.classes.len(),
                norm.shape()
            )));
        }
        Ok(self
            .classes
            .iter()
            .zip(slice("norm", norm)?.chunks(4))
            .map(|(&classes, p)| match classes {
                0 => Variable::Continuous {
                    input_loc: p[0],
                    input_scale: p[1],
                    target_loc: p[2],
                    target_scale: p[3],
                },
                classes => Variable::Categorical { classes },
            })
            .collect())
    }

    /// The network of `params` (checked by [`Self::params`]) and `variables`.
    fn net<'a>(&'a self, params: &[&'a [f32]], variables: &'a [Variable]) -> FactoredNet<'a> {
        FactoredNet {
            features: PerInputLinear {
                w: params[0],
                b: params[1],
                slot_start: &self.starts,
                outputs: self.outputs,
                features: self.features,
            },
            layers: self
                .layers
                .iter()
                .zip(params[2..].chunks(2))
                .map(|(&(outputs, inputs), p)| Dense {
                    w: p[0],
                    b: p[1],
                    inputs,
                    outputs,
                })
                .collect(),
            state_slot: &self.state_slot,
            variables,
            log_std_min: self.log_std.0,
            log_std_span: self.log_std.1,
            isa: self.isa,
        }
    }

    /// The loss terms and gradients of one fused pass (GIL released).
    #[allow(clippy::too_many_arguments)]
    fn pass(
        &self,
        py: Python<'_>,
        params: &[&[f32]],
        norm: &PyReadonlyArray2<'_, f32>,
        states: &PyReadonlyArray3<'_, f32>,
        actions: &PyReadonlyArray2<'_, i32>,
        mask: &PyReadonlyArray3<'_, bool>,
        gumbel: &PyReadonlyArray4<'_, f32>,
        variants: usize,
    ) -> PyResult<StepResult> {
        let (size, steps, _) = states.as_array().dim();
        if steps < 2 {
            return Err(PyValueError::new_err(format!(
                "states must have shape [B, H + 1, d] with H >= 1, got {:?}",
                states.shape()
            )));
        }
        let variables = self.variables(norm)?;
        let net = self.net(params, &variables);
        let seg = Segments {
            batch: size,
            horizon: steps - 1,
            variants,
            states: slice("states", states)?,
            actions: slice("actions", actions)?,
            mask: slice("mask", mask)?,
            gumbel: slice("gumbel", gumbel)?,
        };
        Ok(py
            .detach(|| net.loss_and_gradients(&seg))
            .map_err(CoreError::from)?)
    }
}

/// The loss terms `[H, V]` of a pass over `states [B, H + 1, d]`.
fn nll_array<'py>(
    py: Python<'py>,
    nll: Vec<f64>,
    states: &PyReadonlyArray3<'py, f32>,
    variants: usize,
) -> Bound<'py, PyArray2<f64>> {
    let horizon = states.shape()[1] - 1;
    Array2::from_shape_vec((horizon, variants), nll)
        .expect("H * V loss terms")
        .into_pyarray(py)
}

#[pymethods]
impl FactoredNetwork {
    /// The layout: `slot_start [S + 1]` (slot `s` owns input columns `slot_start[s] ..
    /// slot_start[s + 1]`), `state_slot [d]` (each state variable's slot; the remaining slot
    /// is the action's), `classes [d]` (0 = continuous), `features` (`F`), `layers` (each
    /// layer's `(outputs, inputs)`, first to last), `log_std = (min, span)` of the Normal heads
    /// and `isa` (`"scalar"`, `"avx2"`, `"avx512"`; None or a set the CPU lacks: the widest
    /// it has). An inconsistent layout raises ValueError naming the part at fault.
    #[new]
    #[pyo3(signature = (slot_start, state_slot, classes, features, layers, log_std, isa=None))]
    fn new(
        slot_start: PyReadonlyArray1<'_, i64>,
        state_slot: PyReadonlyArray1<'_, i64>,
        classes: PyReadonlyArray1<'_, i64>,
        features: usize,
        layers: Vec<(usize, usize)>,
        log_std: (f32, f32),
        isa: Option<&str>,
    ) -> PyResult<Self> {
        let starts = slot_starts(&slot_start)?;
        if starts.len() < 2 {
            return Err(PyValueError::new_err(format!(
                "slot_start must list at least 2 column offsets, got {starts:?}"
            )));
        }
        let wanted = match isa {
            None => Isa::detect(),
            Some("scalar") => Isa::Scalar,
            Some("avx2") => Isa::Avx2,
            Some("avx512") => Isa::Avx512,
            Some(other) => {
                return Err(PyValueError::new_err(format!(
                    "isa must be 'scalar', 'avx2', 'avx512' or None, got {other:?}"
                )));
            }
        };
        let classes = indices("classes", &classes)?;
        let network = FactoredNetwork {
            starts,
            state_slot: indices("state_slot", &state_slot)?,
            outputs: classes.len(),
            classes,
            features,
            layers,
            log_std,
            isa: wanted.min(Isa::detect()),
        };
        let zeros: Vec<Vec<f32>> = network
            .shapes()
            .iter()
            .enumerate()
            .map(|(i, shape)| zeros(i, shape))
            .collect::<PyResult<_>>()?;
        let params: Vec<&[f32]> = zeros.iter().map(Vec::as_slice).collect();
        let unit: Vec<Variable> = network
            .classes
            .iter()
            .map(|&classes| match classes {
                0 => Variable::Continuous {
                    input_loc: 0.0,
                    input_scale: 1.0,
                    target_loc: 0.0,
                    target_scale: 1.0,
                },
                classes => Variable::Categorical { classes },
            })
            .collect();
        network
            .net(&params, &unit)
            .check_layout()
            .map_err(CoreError::from)?;
        Ok(network)
    }

    /// The instruction set the passes run on.
    #[getter]
    fn isa(&self) -> &'static str {
        self.isa.name()
    }

    /// One fused training pass (`cdl.models.CDL.loss_backward`): the `H`-step rollout of
    /// `variants` masked copies of the batch `states [B, H + 1, d]` (float32), `actions [B, H]`
    /// (int32) under `mask [V * B, J, S]` (true = use the slot) with the Gumbel noise `gumbel
    /// [H - 1, J, C, V * B]` (`C` = the most classes, at least 1). Returns the negative
    /// log-likelihood `[H, V]` and the gradient of its sum for every parameter, in the order
    /// and shapes of `params`.
    #[allow(clippy::too_many_arguments)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        params: Vec<PyReadonlyArrayDyn<'py, f32>>,
        norm: PyReadonlyArray2<'py, f32>,
        states: PyReadonlyArray3<'py, f32>,
        actions: PyReadonlyArray2<'py, i32>,
        mask: PyReadonlyArray3<'py, bool>,
        gumbel: PyReadonlyArray4<'py, f32>,
        variants: usize,
    ) -> PyResult<StepOut<'py>> {
        let params = self.params(&params)?;
        let result = self.pass(
            py, &params, &norm, &states, &actions, &mask, &gumbel, variants,
        )?;
        let mut grads = vec![result.features_w, result.features_b];
        for (w, b) in result.layers {
            grads.extend([w, b]);
        }
        let grads = grads
            .into_iter()
            .zip(self.shapes())
            .map(|(g, shape)| {
                ArrayD::from_shape_vec(IxDyn(&shape), g)
                    .expect("one gradient per element of its parameter")
                    .into_pyarray(py)
            })
            .collect();
        Ok((nll_array(py, result.nll, &states, variants), grads))
    }

    /// :meth:`step` followed by an Adam step (`adam_step`) of every parameter with its gradient,
    /// in one call (`cdl.models.CDL.update`; the same values bit for bit): `params` (writeable)
    /// are updated in place, and so are their moving averages `exp_avgs` and `exp_avg_sqs` (in
    /// the order of `params`). Returns the negative log-likelihood `[H, V]`. Invalid arguments
    /// raise ValueError before anything is changed.
    #[allow(clippy::too_many_arguments)]
    fn update<'py>(
        &self,
        py: Python<'py>,
        params: Vec<Bound<'py, PyArrayDyn<f32>>>,
        norm: PyReadonlyArray2<'py, f32>,
        states: PyReadonlyArray3<'py, f32>,
        actions: PyReadonlyArray2<'py, i32>,
        mask: PyReadonlyArray3<'py, bool>,
        gumbel: PyReadonlyArray4<'py, f32>,
        variants: usize,
        mut exp_avgs: Vec<PyReadwriteArrayDyn<'py, f32>>,
        mut exp_avg_sqs: Vec<PyReadwriteArrayDyn<'py, f32>>,
        step: u64,
        lr: f64,
        beta1: f64,
        beta2: f64,
        eps: f64,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let count = params.len();
        if exp_avgs.len() != count || exp_avg_sqs.len() != count {
            return Err(PyValueError::new_err(format!(
                "exp_avgs and exp_avg_sqs must list one array per parameter ({count}), got {} \
                 and {}",
                exp_avgs.len(),
                exp_avg_sqs.len()
            )));
        }
        let result = {
            let read = params
                .iter()
                .map(|p| {
                    p.try_readonly()
                        .map_err(|e| PyValueError::new_err(format!("params: {e}")))
                })
                .collect::<PyResult<Vec<_>>>()?;
            let params = self.params(&read)?;
            self.pass(
                py, &params, &norm, &states, &actions, &mask, &gumbel, variants,
            )?
        };
        let mut params = params
            .iter()
            .map(|p| {
                p.try_readwrite().map_err(|e| {
                    PyValueError::new_err(format!("params must be writeable arrays: {e}"))
                })
            })
            .collect::<PyResult<Vec<_>>>()?;
        let mut grads: Vec<&[f32]> = vec![&result.features_w, &result.features_b];
        for (w, b) in &result.layers {
            grads.extend([w.as_slice(), b.as_slice()]);
        }
        let mut buffers = Vec::with_capacity(count);
        for (i, ((p, g), (m, v))) in params
            .iter_mut()
            .zip(grads)
            .zip(exp_avgs.iter_mut().zip(exp_avg_sqs.iter_mut()))
            .enumerate()
        {
            if m.shape() != p.shape() || v.shape() != p.shape() {
                return Err(PyValueError::new_err(format!(
                    "exp_avgs[{i}] {:?} and exp_avg_sqs[{i}] {:?} must have their parameter's \
                     shape {:?}",
                    m.shape(),
                    v.shape(),
                    p.shape()
                )));
            }
            buffers.push(AdamBuffers {
                param: contiguous_mut("params", p.as_slice_mut())?,
                grad: g,
                exp_avg: contiguous_mut("exp_avgs", m.as_slice_mut())?,
                exp_avg_sq: contiguous_mut("exp_avg_sqs", v.as_slice_mut())?,
            });
        }
        adam_run(py, buffers, step, (lr, beta1, beta2, eps))?;
        Ok(nll_array(py, result.nll, &states, variants))
    }

    /// CMI estimates `[J, S]` (slot order) on one batch of transitions `states [B, 2, d]`
    /// (`s`, `s'`), `actions [B]` (int32): the batch mean of `log p(s_j' | all) - log p(s_j' |
    /// all but slot s)` (paper Eq. 2).
    fn cmi<'py>(
        &self,
        py: Python<'py>,
        params: Vec<PyReadonlyArrayDyn<'py, f32>>,
        norm: PyReadonlyArray2<'py, f32>,
        states: PyReadonlyArray3<'py, f32>,
        actions: PyReadonlyArray1<'py, i32>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let params = self.params(&params)?;
        let (batch, steps, _) = states.as_array().dim();
        if steps != 2 {
            return Err(PyValueError::new_err(format!(
                "states must have shape [B, 2, d] (s and s'), got {:?}",
                states.shape()
            )));
        }
        let variables = self.variables(&norm)?;
        let net = self.net(&params, &variables);
        let (states, actions) = (slice("states", &states)?, slice("actions", &actions)?);
        let cmi = py
            .detach(|| net.cmi(states, actions, batch))
            .map_err(CoreError::from)?;
        let (j, s) = (self.outputs, self.starts.len() - 1);
        Ok(Array2::from_shape_vec((j, s), cmi)
            .expect("J * S estimates")
            .into_pyarray(py))
    }
}

type StepOut<'py> = (Bound<'py, PyArray2<f64>>, Vec<Bound<'py, PyArrayDyn<f32>>>);

/// One Adam step (`cdl_nn::Adam`, the update of `torch.optim.Adam` without weight decay,
/// AMSGrad or maximisation) of every `params[i]` in place, with its gradient `grads[i]` and the
/// moving averages `exp_avgs[i]`, `exp_avg_sqs[i]` (updated in place, all float32,
/// C-contiguous, the same shape). `step` is the step number counted from 1.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn adam_step(
    py: Python<'_>,
    mut params: Vec<PyReadwriteArrayDyn<'_, f32>>,
    grads: Vec<PyReadonlyArrayDyn<'_, f32>>,
    mut exp_avgs: Vec<PyReadwriteArrayDyn<'_, f32>>,
    mut exp_avg_sqs: Vec<PyReadwriteArrayDyn<'_, f32>>,
    step: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
) -> PyResult<()> {
    let n = params.len();
    if grads.len() != n || exp_avgs.len() != n || exp_avg_sqs.len() != n {
        return Err(PyValueError::new_err(format!(
            "params, grads, exp_avgs and exp_avg_sqs must list the same number of arrays, got \
             {n}, {}, {} and {}",
            grads.len(),
            exp_avgs.len(),
            exp_avg_sqs.len()
        )));
    }
    for (i, ((p, g), (m, v))) in params
        .iter()
        .zip(&grads)
        .zip(exp_avgs.iter().zip(&exp_avg_sqs))
        .enumerate()
    {
        if g.shape() != p.shape() || m.shape() != p.shape() || v.shape() != p.shape() {
            return Err(PyValueError::new_err(format!(
                "params[{i}] {:?}: its grad {:?}, exp_avg {:?} and exp_avg_sq {:?} must have \
                 its shape",
                p.shape(),
                g.shape(),
                m.shape(),
                v.shape()
            )));
        }
    }
    let mut buffers = Vec::with_capacity(n);
    for ((p, g), (m, v)) in params
        .iter_mut()
        .zip(&grads)
        .zip(exp_avgs.iter_mut().zip(exp_avg_sqs.iter_mut()))
    {
        buffers.push(AdamBuffers {
            param: contiguous_mut("params", p.as_slice_mut())?,
            grad: contiguous("grads", g.as_slice())?,
            exp_avg: contiguous_mut("exp_avgs", m.as_slice_mut())?,
            exp_avg_sq: contiguous_mut("exp_avg_sqs", v.as_slice_mut())?,
        });
    }
    adam_run(py, buffers, step, (lr, beta1, beta2, eps))
}

/// One Adam step (`lr, beta1, beta2, eps`) of `buffers`, with the GIL released.
fn adam_run(
    py: Python<'_>,
    buffers: Vec<AdamBuffers<'_>>,
    step: u64,
    (lr, beta1, beta2, eps): (f64, f64, f64, f64),
) -> PyResult<()> {
    let adam = Adam {
        lr,
        beta1,
        beta2,
        eps,
    };
    py.detach(|| adam.step(step, buffers))
        .map_err(CoreError::from)?;
    Ok(())
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(adam_step, m)?)?;
    m.add_class::<FactoredNetwork>()?;
    m.add_function(wrap_pyfunction!(max_features_forward, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_top2, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_dropped, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_backward, m)?)?;
    Ok(())
}
