//! Bindings for `cdl-nn`: the fused per-input linear features + masked max (CDL's network).

use cdl_nn::{
    Adam, AdamBuffers, Dense, FactoredNet, NnError, PerInputLinear, Segments, StepResult, Variable,
};
use numpy::ndarray::{Array2, Array3, Array4};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArray4, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyReadonlyArray3, PyReadonlyArray4, PyReadonlyArrayDyn, PyReadwriteArray3, PyReadwriteArrayDyn,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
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

/// The owned pieces of a [`FactoredNet`] parsed from Python arguments.
struct NetParts<'a> {
    starts: Vec<usize>,
    w: &'a [f32],
    b: &'a [f32],
    dims: (usize, usize),
    layers: Vec<Dense<'a>>,
    state_slot: Vec<usize>,
    variables: Vec<Variable>,
    log_std: (f32, f32),
}

impl NetParts<'_> {
    fn net(&self) -> FactoredNet<'_> {
        FactoredNet {
            features: PerInputLinear {
                w: self.w,
                b: self.b,
                slot_start: &self.starts,
                outputs: self.dims.0,
                features: self.dims.1,
            },
            layers: self.layers.clone(),
            state_slot: &self.state_slot,
            variables: &self.variables,
            log_std_min: self.log_std.0,
            log_std_span: self.log_std.1,
            isa: cdl_nn::Isa::detect(),
        }
    }
}

/// The network arguments shared by `factored_step` and `factored_cmi`.
#[allow(clippy::too_many_arguments)]
fn net_parts<'a>(
    w: &'a PyReadonlyArray3<'_, f32>,
    b: &'a PyReadonlyArray3<'_, f32>,
    slot_start: &PyReadonlyArray1<'_, i64>,
    layer_w: &'a [PyReadonlyArray3<'_, f32>],
    layer_b: &'a [PyReadonlyArray3<'_, f32>],
    state_slot: &PyReadonlyArray1<'_, i64>,
    classes: &PyReadonlyArray1<'_, i64>,
    norm: &PyReadonlyArray2<'_, f32>,
    log_std: (f32, f32),
) -> PyResult<NetParts<'a>> {
    let starts = slot_starts(slot_start)?;
    let (outputs, _, features) = w.as_array().dim();
    if layer_w.len() != layer_b.len() {
        return Err(PyValueError::new_err(format!(
            "layer_w and layer_b must list the same layers, got {} and {}",
            layer_w.len(),
            layer_b.len()
        )));
    }
    let mut layers = Vec::with_capacity(layer_w.len());
    for (l, (lw, lb)) in layer_w.iter().zip(layer_b).enumerate() {
        let (_, outputs, inputs) = lw.as_array().dim();
        if lb.shape()[1..] != [outputs, 1] {
            return Err(PyValueError::new_err(format!(
                "layer_b[{l}] must have shape [J, {outputs}, 1], got {:?}",
                lb.shape()
            )));
        }
        layers.push(Dense {
            w: slice("layer_w", lw)?,
            b: slice("layer_b", lb)?,
            inputs,
            outputs,
        });
    }
    let classes = indices("classes", classes)?;
    if norm.shape() != [classes.len(), 4] {
        return Err(PyValueError::new_err(format!(
            "norm must have shape [d={}, 4], got {:?}",
            classes.len(),
            norm.shape()
        )));
    }
    let variables = classes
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
        .collect();
    Ok(NetParts {
        starts,
        w: slice("w", w)?,
        b: slice("b", b)?,
        dims: (outputs, features),
        layers,
        state_slot: indices("state_slot", state_slot)?,
        variables,
        log_std,
    })
}

type LayerGrads<'py> = Vec<(Bound<'py, PyArray3<f32>>, Bound<'py, PyArray3<f32>>)>;
type StepOut<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<f32>>,
    LayerGrads<'py>,
);

/// One fused CDL training update (`cdl_nn::FactoredNet`): the `H`-step rollout of `variants`
/// masked copies of the batch, the negative log-likelihood `[H, V]` and the gradients of its sum
/// for the extractors `w [J, K, F]`, `b [J, S, F]` and every layer `layer_w[l] [J, out, in]`,
/// `layer_b[l] [J, out, 1]`, in those shapes.
///
/// State variable `i` is categorical with `classes[i]` classes, or continuous where
/// `classes[i] == 0`, with the standardisation `norm [d, 4]` = (input loc, input scale, target
/// loc, target scale). `states [B, H + 1, d]` (float32), `actions [B, H]` (int32),
/// `mask [V * B, J, S]`, `gumbel [H - 1, J, C, V * B]` (`C` = the most classes, at least 1);
/// `log_std = (min, span)` of the Normal heads.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn factored_step<'py>(
    py: Python<'py>,
    w: PyReadonlyArray3<'py, f32>,
    b: PyReadonlyArray3<'py, f32>,
    slot_start: PyReadonlyArray1<'py, i64>,
    layer_w: Vec<PyReadonlyArray3<'py, f32>>,
    layer_b: Vec<PyReadonlyArray3<'py, f32>>,
    state_slot: PyReadonlyArray1<'py, i64>,
    classes: PyReadonlyArray1<'py, i64>,
    norm: PyReadonlyArray2<'py, f32>,
    log_std: (f32, f32),
    states: PyReadonlyArray3<'py, f32>,
    actions: PyReadonlyArray2<'py, i32>,
    mask: PyReadonlyArray3<'py, bool>,
    gumbel: PyReadonlyArray4<'py, f32>,
    variants: usize,
) -> PyResult<StepOut<'py>> {
    let params = NetParams {
        w: &w,
        b: &b,
        layer_w: &layer_w,
        layer_b: &layer_b,
    };
    let batch = StepBatch {
        states: &states,
        actions: &actions,
        mask: &mask,
        gumbel: &gumbel,
        variants,
    };
    let shared = SharedArgs {
        slot_start: &slot_start,
        state_slot: &state_slot,
        classes: &classes,
        norm: &norm,
        log_std,
    };
    let result = step_pass(py, &params, &shared, &batch)?;
    let (j, k, f) = w.as_array().dim();
    let s = b.as_array().dim().1;
    let grads = result
        .layers
        .into_iter()
        .zip(&layer_w)
        .map(|((gw, gb), lw)| {
            let (_, outputs, inputs) = lw.as_array().dim();
            (
                array3(py, (j, outputs, inputs), gw),
                array3(py, (j, outputs, 1), gb),
            )
        })
        .collect();
    Ok((
        nll_array(py, result.nll, &states, variants),
        array3(py, (j, k, f), result.features_w),
        array3(py, (j, s, f), result.features_b),
        grads,
    ))
}

/// The parameters of a factored network, borrowed for reading.
struct NetParams<'a, 'py> {
    w: &'a PyReadonlyArray3<'py, f32>,
    b: &'a PyReadonlyArray3<'py, f32>,
    layer_w: &'a [PyReadonlyArray3<'py, f32>],
    layer_b: &'a [PyReadonlyArray3<'py, f32>],
}

/// The arguments of a factored network that are not parameters.
struct SharedArgs<'a, 'py> {
    slot_start: &'a PyReadonlyArray1<'py, i64>,
    state_slot: &'a PyReadonlyArray1<'py, i64>,
    classes: &'a PyReadonlyArray1<'py, i64>,
    norm: &'a PyReadonlyArray2<'py, f32>,
    log_std: (f32, f32),
}

/// One update's segments, masks and noise.
struct StepBatch<'a, 'py> {
    states: &'a PyReadonlyArray3<'py, f32>,
    actions: &'a PyReadonlyArray2<'py, i32>,
    mask: &'a PyReadonlyArray3<'py, bool>,
    gumbel: &'a PyReadonlyArray4<'py, f32>,
    variants: usize,
}

/// The fused pass shared by `factored_step` and `factored_update` (GIL released).
fn step_pass(
    py: Python<'_>,
    params: &NetParams<'_, '_>,
    shared: &SharedArgs<'_, '_>,
    batch: &StepBatch<'_, '_>,
) -> PyResult<StepResult> {
    let parts = net_parts(
        params.w,
        params.b,
        shared.slot_start,
        params.layer_w,
        params.layer_b,
        shared.state_slot,
        shared.classes,
        shared.norm,
        shared.log_std,
    )?;
    let (size, steps, _) = batch.states.as_array().dim();
    if steps < 2 {
        return Err(PyValueError::new_err(format!(
            "states must have shape [B, H + 1, d] with H >= 1, got {:?}",
            batch.states.shape()
        )));
    }
    let net = parts.net();
    let seg = Segments {
        batch: size,
        horizon: steps - 1,
        variants: batch.variants,
        states: slice("states", batch.states)?,
        actions: slice("actions", batch.actions)?,
        mask: slice("mask", batch.mask)?,
        gumbel: slice("gumbel", batch.gumbel)?,
    };
    Ok(py
        .detach(|| net.loss_and_gradients(&seg))
        .map_err(CoreError::from)?)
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

fn read<'py>(
    name: &str,
    array: &Bound<'py, PyArray3<f32>>,
) -> PyResult<PyReadonlyArray3<'py, f32>> {
    array
        .try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

fn write<'py>(
    name: &str,
    array: &Bound<'py, PyArray3<f32>>,
) -> PyResult<PyReadwriteArray3<'py, f32>> {
    array
        .try_readwrite()
        .map_err(|e| PyValueError::new_err(format!("{name} must be a writeable array: {e}")))
}

/// `factored_step` followed by an Adam step (`adam_step`) of every parameter with its
/// gradient, in one call: the parameters `w`, `b`, `layer_w`, `layer_b` are updated in place,
/// and so are their moving averages `exp_avgs` and `exp_avg_sqs`, listed in the order `w`,
/// `b`, `layer_w[0]`, `layer_b[0]`, `layer_w[1]`, ... Returns the loss terms `[H, V]`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn factored_update<'py>(
    py: Python<'py>,
    w: Bound<'py, PyArray3<f32>>,
    b: Bound<'py, PyArray3<f32>>,
    slot_start: PyReadonlyArray1<'py, i64>,
    layer_w: Vec<Bound<'py, PyArray3<f32>>>,
    layer_b: Vec<Bound<'py, PyArray3<f32>>>,
    state_slot: PyReadonlyArray1<'py, i64>,
    classes: PyReadonlyArray1<'py, i64>,
    norm: PyReadonlyArray2<'py, f32>,
    log_std: (f32, f32),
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
    let count = 2 + layer_w.len() + layer_b.len();
    if exp_avgs.len() != count || exp_avg_sqs.len() != count {
        return Err(PyValueError::new_err(format!(
            "exp_avgs and exp_avg_sqs must list one array per parameter (w, b, then each \
             layer's weight and bias: {count}), got {} and {}",
            exp_avgs.len(),
            exp_avg_sqs.len()
        )));
    }
    let result = {
        let (w_r, b_r) = (read("w", &w)?, read("b", &b)?);
        let lw = layer_w
            .iter()
            .map(|a| read("layer_w", a))
            .collect::<PyResult<Vec<_>>>()?;
        let lb = layer_b
            .iter()
            .map(|a| read("layer_b", a))
            .collect::<PyResult<Vec<_>>>()?;
        let params = NetParams {
            w: &w_r,
            b: &b_r,
            layer_w: &lw,
            layer_b: &lb,
        };
        let shared = SharedArgs {
            slot_start: &slot_start,
            state_slot: &state_slot,
            classes: &classes,
            norm: &norm,
            log_std,
        };
        let batch = StepBatch {
            states: &states,
            actions: &actions,
            mask: &mask,
            gumbel: &gumbel,
            variants,
        };
        step_pass(py, &params, &shared, &batch)?
    };
    let mut params = vec![write("w", &w)?, write("b", &b)?];
    let mut grads: Vec<&[f32]> = vec![&result.features_w, &result.features_b];
    for (i, (lw, lb)) in layer_w.iter().zip(&layer_b).enumerate() {
        params.push(write("layer_w", lw)?);
        params.push(write("layer_b", lb)?);
        grads.push(&result.layers[i].0);
        grads.push(&result.layers[i].1);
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

/// CMI estimates `[J, S]` (slot order) of the network of `factored_step` on one batch of
/// transitions `states [B, 2, d]` (`s`, `s'`), `actions [B]` (int32): the batch mean of
/// `log p(s_j' | all) - log p(s_j' | all but slot s)`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn factored_cmi<'py>(
    py: Python<'py>,
    w: PyReadonlyArray3<'py, f32>,
    b: PyReadonlyArray3<'py, f32>,
    slot_start: PyReadonlyArray1<'py, i64>,
    layer_w: Vec<PyReadonlyArray3<'py, f32>>,
    layer_b: Vec<PyReadonlyArray3<'py, f32>>,
    state_slot: PyReadonlyArray1<'py, i64>,
    classes: PyReadonlyArray1<'py, i64>,
    norm: PyReadonlyArray2<'py, f32>,
    log_std: (f32, f32),
    states: PyReadonlyArray3<'py, f32>,
    actions: PyReadonlyArray1<'py, i32>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let parts = net_parts(
        &w,
        &b,
        &slot_start,
        &layer_w,
        &layer_b,
        &state_slot,
        &classes,
        &norm,
        log_std,
    )?;
    let (batch, steps, _) = states.as_array().dim();
    if steps != 2 {
        return Err(PyValueError::new_err(format!(
            "states must have shape [B, 2, d] (s and s'), got {:?}",
            states.shape()
        )));
    }
    let net = parts.net();
    let (states, actions) = (slice("states", &states)?, slice("actions", &actions)?);
    let cmi = py
        .detach(|| net.cmi(states, actions, batch))
        .map_err(CoreError::from)?;
    let (j, s) = (parts.dims.0, parts.starts.len() - 1);
    Ok(Array2::from_shape_vec((j, s), cmi)
        .expect("J * S estimates")
        .into_pyarray(py))
}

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
    m.add_function(wrap_pyfunction!(factored_step, m)?)?;
    m.add_function(wrap_pyfunction!(factored_update, m)?)?;
    m.add_function(wrap_pyfunction!(factored_cmi, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_forward, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_top2, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_dropped, m)?)?;
    m.add_function(wrap_pyfunction!(max_features_backward, m)?)?;
    Ok(())
}
