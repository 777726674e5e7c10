//! One whole training update of CDL's network, fused: the `H`-step rollout of every masked
//! variant, the loss and all parameter gradients in one pass.
//!
//! The network is [`PerInputLinear`] followed by a per-variable MLP `q_j` (ReLU between layers)
//! whose last layer gives the raw outputs of variable `j`'s distribution: the logits of a
//! Categorical, or a Normal's mean and scale. Inputs are one value per slot: a one-hot class of
//! a categorical variable or of the discrete action (one weight row), or a standardised
//! continuous value `x` (one row times `x`). So the feature of a slot is `b + x * W[row]` and
//! the pooled feature a max over at most `S` rows.
//!
//! Columns `n` of a step are `V` masked variants of a batch of `B` segments side by side
//! (`n = v * B + b`); every variant keeps its own rollout. Per step `t`, column `n`, output `j`:
//!
//! ```text
//! h_j      = max_{s : mask[n, j, s]} ( b[j, s] + x[n, s] * W[j, row(n, s)] )
//! o_j      = q_j(h_j)
//! nll[t,v] += -log p(s_j,t+1 | o_j) / B   (summed over j and the B columns of variant v)
//! ```
//!
//! * Categorical: `p = softmax(o_j[..classes])`; the next input is the one-hot
//!   `argmax(o_j + g[t, j])` (straight-through Gumbel-softmax, temperature 1), whose gradient
//!   reaches the logits through `softmax(o_j + g)`: `d o_c = p_c (dx_c - sum_c' p_c' dx_c')`.
//! * Continuous: `mean = target_loc + target_scale * o_0`, `log std = log_std_min +
//!   log_std_span * sigmoid(o_1)`; the next input is the mean, standardised as observed values
//!   are: `(mean - input_loc) / input_scale`.
//!
//! These are the gradients autograd gives for the tensor formulation (`cdl.models.cdl.CDL.loss`),
//! which the Python tests check.
//!
//! Work is split over outputs `j`: each output's rollout, MLP and gradients are one thread's, in
//! a fixed order; the input gradient of a step is summed over outputs in index order. So results
//! are identical for any number of threads. The small matrix products are [`crate::gemm`]'s.

use cdl_parallel::Team;

use crate::gemm::{gemm, gemm_new};
use crate::{NnError, PerInputLinear, RowInputs, RowOutputs, Source, check, pool_row};

/// One per-variable dense layer: `w` is `[J, outputs, inputs]`, `b` is `[J, outputs]`.
#[derive(Debug, Clone, Copy)]
pub struct Dense<'a> {
    pub w: &'a [f32],
    pub b: &'a [f32],
    pub inputs: usize,
    pub outputs: usize,
}

/// A state variable: how it enters as an input and how it is predicted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Variable {
    /// One-hot input over `classes` columns; a Categorical over the first `classes` outputs.
    Categorical { classes: usize },
    /// Input `(value - input_loc) / input_scale` (one column); a Normal with mean
    /// `target_loc + target_scale * o_0` and log std from `o_1`.
    Continuous {
        input_loc: f32,
        input_scale: f32,
        target_loc: f32,
        target_scale: f32,
    },
}

impl Variable {
    fn width(&self) -> usize {
        match *self {
            Variable::Categorical { classes } => classes,
            Variable::Continuous { .. } => 1,
        }
    }

    fn outputs(&self) -> usize {
        match *self {
            Variable::Categorical { classes } => classes,
            Variable::Continuous { .. } => 2,
        }
    }
}

/// CDL's network over `J = d` state variables and a discrete action (slot `S - 1` = `d`).
#[derive(Debug, Clone)]
pub struct FactoredNet<'a> {
    /// The feature extractors (`S = d + 1` slots).
    pub features: PerInputLinear<'a>,
    /// The layers of every `q_j`, first to last; the first reads `features.features` inputs.
    pub layers: Vec<Dense<'a>>,
    /// `[d]`: the slot of each state variable (where its value, and output `j`'s prediction of
    /// it, enters). The one slot not listed is the action's.
    pub state_slot: &'a [usize],
    /// `[d]`: the state variables (their slots' widths must match).
    pub variables: &'a [Variable],
    /// The Normal's `log std = log_std_min + log_std_span * sigmoid(o_1)`.
    pub log_std_min: f32,
    pub log_std_span: f32,
}

/// A batch of `B` segments of `H` transitions and the randomness of one update.
#[derive(Debug, Clone, Copy)]
pub struct Segments<'a> {
    pub batch: usize,
    pub horizon: usize,
    /// `V`: variants side by side; the step has `N = V * B` columns.
    pub variants: usize,
    /// `[B, H + 1, d]`: `s_0 .. s_H` of every segment (classes of categorical variables as
    /// whole numbers).
    pub states: &'a [f32],
    /// `[B, H]` discrete actions.
    pub actions: &'a [i32],
    /// `[N, J, S]`, true = the slot is used (the same mask at every step).
    pub mask: &'a [bool],
    /// `[H - 1, J, C, N]` Gumbel noise of the fed-back samples, `C` = the most classes (at
    /// least 1); entries beyond a variable's classes, and of continuous variables, are unused.
    pub gumbel: &'a [f32],
}

/// What [`FactoredNet::loss_and_gradients`] returns: the loss terms and the gradient of their
/// sum with respect to every parameter, in the parameters' layouts.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// `[H, V]`: the negative log-likelihood of step `t`, variant `v`, summed over variables and
    /// averaged over the batch.
    pub nll: Vec<f64>,
    /// `[J, K, F]`.
    pub features_w: Vec<f32>,
    /// `[J, S, F]`.
    pub features_b: Vec<f32>,
    /// Per layer: `([J, outputs, inputs], [J, outputs])`.
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
}

/// One slot's input in one column: the weight row it selects and the value it is scaled by.
#[derive(Debug, Clone, Copy, Default)]
struct Input {
    row: u32,
    value: f32,
}

/// The activations of one output at one step, kept for the backward pass.
struct Activations {
    /// `[N, F]` pooled features and `[N, F]` their arg-max slots.
    pooled: Vec<f32>,
    arg: Vec<i32>,
    /// Per layer `[N, width]`: after the ReLU for hidden layers, the raw outputs for the last.
    layers: Vec<Vec<f32>>,
    /// `[N, out]`: d loss / d raw outputs of this step's own loss term.
    dout: Vec<f32>,
    /// Categorical, fed back: `[N, classes]`, the relaxed sample `softmax(o + g)`.
    soft: Vec<f32>,
}

/// One output's rollout state and gradients (the gradients are this output's slices of the
/// [`StepResult`] buffers, so they need no copy at the end).
struct Output<'g> {
    j: usize,
    steps: Vec<Activations>,
    /// `[N]`: the input fed back for the next step.
    next: Vec<Input>,
    /// `[K, F]`: the feature of every one-hot input row (bias included); other rows unused.
    table: Vec<f32>,
    /// Per layer `[inputs, outputs]`: this output's weights, transposed.
    wt: Vec<Vec<f32>>,
    /// `[N, K]`: this output's share of d loss / d (inputs of the current step).
    dx: Vec<f32>,
    /// `[F, K + DX_LANES]`: this output's feature weights transposed, for the vector
    /// input-gradient loop (built at its first use in an update).
    wf: Vec<f32>,
    gw: &'g mut [f32],
    gb: &'g mut [f32],
    layers: Vec<(&'g mut [f32], &'g mut [f32])>,
    /// `[H, V]`.
    nll: Vec<f64>,
}

/// Shapes of one update, validated.
struct Dims {
    j: usize,
    s: usize,
    k: usize,
    f: usize,
    b: usize,
    h: usize,
    v: usize,
    n: usize,
    c: usize,
    action_slot: usize,
    /// `[S]`: whether the slot's input is one-hot (a categorical variable or the action).
    one_hot: Vec<bool>,
    /// `[S]`: the slot's input-gradient width (its columns for a state slot, 0 for the action
    /// slot), where every state slot has at most [`DX_LANES`] columns; else empty, and the
    /// input gradients take the scalar loop.
    dx_width: Vec<usize>,
    /// Whether the pooled gradient is routed to the feature weights by [`route_avx512`] (and
    /// the input gradients, where `dx_width` is set, take [`dx_columns_avx512`]): the CPU has
    /// AVX-512F and VL, every slot fits one 32-entry permute table (`S <= 32`), and `K * F`
    /// is indexable by `i32`.
    route512: bool,
    /// `[S]` with `route512`: [`Self::dx_width`] as mask-register bits (the slot's first
    /// `width` bits set), for [`dx_columns_avx512`]; else empty.
    dx_lane_masks: Vec<u8>,
}

/// Slots of one [`RouteTables`] column: the most [`route_avx512`] handles.
const ROUTE_SLOTS: usize = 32;

/// Per column of one step's inputs `[N, S]`: each slot's weight row times `F` and its value,
/// padded to [`ROUTE_SLOTS`] entries (the tables [`route_avx512`] permutes from).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct RouteTables {
    /// `[N, ROUTE_SLOTS]`, each a multiple of `F` below `limit`.
    rows: Vec<i32>,
    /// `K * F`: the length of the weight gradient these rows index.
    limit: usize,
    /// `F`.
    features: usize,
    /// `[N, ROUTE_SLOTS]`.
    values: Vec<f32>,
}

impl RouteTables {
    /// The tables of `inputs` (`[N, S]`, `S <= ROUTE_SLOTS`) for `K` weight rows of `F`
    /// features (`K * F` indexable by `i32`).
    fn new(inputs: &[Input], s: usize, k: usize, f: usize) -> Self {
        assert!(s <= ROUTE_SLOTS && inputs.len().is_multiple_of(s.max(1)));
        assert!(k.checked_mul(f).is_some_and(|x| x <= i32::MAX as usize));
        let n = inputs.len() / s.max(1);
        let mut rows = vec![0i32; n * ROUTE_SLOTS];
        let mut values = vec![0.0f32; n * ROUTE_SLOTS];
        for (col, col_inputs) in inputs.chunks_exact(s).enumerate() {
            for (slot, &Input { row, value }) in col_inputs.iter().enumerate() {
                // A row outside the weights would route outside the gradient buffer.
                assert!((row as usize) < k);
                rows[col * ROUTE_SLOTS + slot] = (row as usize * f) as i32;
                values[col * ROUTE_SLOTS + slot] = value;
            }
        }
        Self {
            rows,
            values,
            limit: k * f,
            features: f,
        }
    }
}

/// Lanes of the vector input-gradient loop: a state slot's columns, padded.
const DX_LANES: usize = 8;

const HALF_LOG_TWO_PI: f32 = 0.918_938_5;

/// Buffers of `outputs * size` zeros for each of `sizes`, output `j`'s piece of every buffer
/// zeroed by one task on `team` (so both cores share the pass, and a piece is likely in the
/// cache of a thread that goes on to write it).
fn zeroed_per_output(team: &Team, outputs: usize, sizes: &[usize]) -> Vec<Vec<f32>> {
    let mut buffers: Vec<Vec<f32>> = sizes
        .iter()
        .map(|&size| Vec::with_capacity(outputs * size))
        .collect();
    let mut pieces: Vec<Vec<&mut [std::mem::MaybeUninit<f32>]>> = (0..outputs)
        .map(|_| Vec::with_capacity(sizes.len()))
        .collect();
    for (buffer, &size) in buffers.iter_mut().zip(sizes) {
        let spare = &mut buffer.spare_capacity_mut()[..outputs * size];
        for (list, piece) in pieces.iter_mut().zip(spare.chunks_mut(size.max(1))) {
            list.push(piece);
        }
    }
    team.for_each_mut(&mut pieces, |list| {
        for piece in list.iter_mut() {
            piece.fill(std::mem::MaybeUninit::new(0.0));
        }
    });
    drop(pieces);
    for (buffer, &size) in buffers.iter_mut().zip(sizes) {
        // SAFETY: the first `outputs * size` elements were all written just above.
        unsafe { buffer.set_len(outputs * size) };
    }
    buffers
}

/// `[cols, rows]`: the transpose of the row-major `[rows, cols]` matrix `m`.
fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; rows * cols];
    for (r, row) in m.chunks_exact(cols).take(rows).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            t[c * rows + r] = v;
        }
    }
    t
}

/// The pooled features `[N, F]` of one output: max, arg-max and with `TOP2` the second
/// largest over the used slots of each column.
struct Pooled {
    max: Vec<f32>,
    arg: Vec<i32>,
    /// `[N, F]` with `TOP2`, else empty.
    second: Vec<f32>,
}

impl FactoredNet<'_> {
    fn dims(&self, seg: &Segments<'_>) -> Result<Dims, NnError> {
        let feat = &self.features;
        feat.validate()?;
        let (k, s, j, f) = (feat.width(), feat.slots(), feat.outputs, feat.features);
        let bad = |message: String| Err(NnError::Network { message });
        if self.state_slot.len() != j || self.variables.len() != j || s != j + 1 {
            return bad(format!(
                "{j} outputs need {j} state slots, {j} variables and {} slots, got {}, {} and {s}",
                j + 1,
                self.state_slot.len(),
                self.variables.len()
            ));
        }
        let mut taken = vec![false; s];
        for (i, (&slot, var)) in self.state_slot.iter().zip(self.variables).enumerate() {
            if slot >= s || taken[slot] {
                return bad(format!(
                    "state_slot must list distinct slots < {s}, got {:?}",
                    self.state_slot
                ));
            }
            taken[slot] = true;
            let width = feat.slot_start[slot + 1] - feat.slot_start[slot];
            if width != var.width() || width == 0 {
                return bad(format!(
                    "variable {i} needs {} input columns, its slot {slot} has {width}",
                    var.width()
                ));
            }
            if let Variable::Continuous { input_scale, .. } = *var
                && (input_scale == 0.0 || !input_scale.is_finite())
            {
                return bad(format!(
                    "variable {i}: input_scale must be finite and non-zero"
                ));
            }
        }
        let action_slot = taken.iter().position(|&t| !t).unwrap_or(0);
        if feat.slot_start[action_slot + 1] == feat.slot_start[action_slot] {
            return bad("the action slot has no columns".into());
        }
        let mut width = f;
        for (l, layer) in self.layers.iter().enumerate() {
            if layer.inputs != width {
                return bad(format!(
                    "layer {l} reads {} inputs, the previous gives {width}",
                    layer.inputs
                ));
            }
            let (o, i) = (layer.outputs, layer.inputs);
            check(
                "layer weight",
                format!("[J={j}, {o}, {i}]"),
                j * o * i,
                layer.w.len(),
            )?;
            check("layer bias", format!("[J={j}, {o}]"), j * o, layer.b.len())?;
            width = o;
        }
        let needed = self
            .variables
            .iter()
            .map(Variable::outputs)
            .max()
            .unwrap_or(0);
        if self.layers.is_empty() || width < needed {
            return bad(format!(
                "the last layer must give at least {needed} outputs, got {}",
                if self.layers.is_empty() { 0 } else { width }
            ));
        }
        let c = self
            .variables
            .iter()
            .map(|v| match *v {
                Variable::Categorical { classes } => classes,
                Variable::Continuous { .. } => 1,
            })
            .max()
            .unwrap_or(1);
        let (b, h, v) = (seg.batch, seg.horizon, seg.variants);
        let n = v * b;
        if h == 0 || b == 0 || v == 0 {
            return bad(format!(
                "batch, horizon and variants must be >= 1, got {b}, {h}, {v}"
            ));
        }
        check(
            "states",
            format!("[B={b}, H+1={}, d={j}]", h + 1),
            b * (h + 1) * j,
            seg.states.len(),
        )?;
        check(
            "actions",
            format!("[B={b}, H={h}]"),
            b * h,
            seg.actions.len(),
        )?;
        check(
            "mask",
            format!("[N={n}, J={j}, S={s}]"),
            n * j * s,
            seg.mask.len(),
        )?;
        check(
            "gumbel",
            format!("[H-1={}, J={j}, C={c}, N={n}]", h - 1),
            (h - 1) * j * c * n,
            seg.gumbel.len(),
        )?;
        for (position, &value) in seg.states.iter().enumerate() {
            let ok = match self.variables[position % j] {
                Variable::Categorical { classes } => {
                    value >= 0.0 && value.fract() == 0.0 && (value as usize) < classes
                }
                Variable::Continuous { .. } => value.is_finite(),
            };
            if !ok {
                return Err(NnError::BadValue {
                    name: "states",
                    position,
                    value,
                });
            }
        }
        let actions = feat.slot_start[action_slot + 1] - feat.slot_start[action_slot];
        for (position, &value) in seg.actions.iter().enumerate() {
            if value < 0 || value as usize >= actions {
                return Err(NnError::OutOfRange {
                    name: "actions",
                    position,
                    value: value as i64,
                    limit: actions,
                });
            }
        }
        for (row, used) in seg.mask.chunks(s).enumerate() {
            if !used.iter().any(|&u| u) {
                return Err(NnError::NoActiveInput {
                    sample: row / j,
                    output: row % j,
                });
            }
        }
        let mut dx_width: Vec<usize> = (0..s)
            .map(|slot| feat.slot_start[slot + 1] - feat.slot_start[slot])
            .collect();
        dx_width[action_slot] = 0;
        if dx_width.iter().any(|&w| w > DX_LANES) {
            dx_width.clear();
        }
        #[cfg(target_arch = "x86_64")]
        let avx512 =
            std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl");
        #[cfg(not(target_arch = "x86_64"))]
        let avx512 = false;
        #[cfg(test)]
        let avx512 = avx512 && !tests::PORTABLE_ROUTING.with(|p| p.get());
        // Every slot has a column, so `K >= S` and `K * F` bounds the bias indices too.
        let route512 =
            avx512 && s <= ROUTE_SLOTS && k.checked_mul(f).is_some_and(|x| x <= i32::MAX as usize);
        let dx_lane_masks = match route512 {
            true => dx_width.iter().map(|&w| ((1u16 << w) - 1) as u8).collect(),
            false => Vec::new(),
        };
        Ok(Dims {
            dx_width,
            route512,
            dx_lane_masks,
            j,
            s,
            k,
            f,
            b,
            h,
            v,
            n,
            c,
            action_slot,
            one_hot: (0..s)
                .map(
                    |slot| match self.state_slot.iter().position(|&x| x == slot) {
                        Some(i) => matches!(self.variables[i], Variable::Categorical { .. }),
                        None => true,
                    },
                )
                .collect(),
        })
    }

    /// The input of state variable `i` observed as `value`.
    fn observed(&self, i: usize, value: f32) -> Input {
        let start = self.features.slot_start[self.state_slot[i]] as u32;
        match self.variables[i] {
            Variable::Categorical { .. } => Input {
                row: start + value as u32,
                value: 1.0,
            },
            Variable::Continuous {
                input_loc,
                input_scale,
                ..
            } => Input {
                row: start,
                value: (value - input_loc) / input_scale,
            },
        }
    }

    /// `[N, S]`: the inputs of the segments' first states (action slots unset).
    fn initial_inputs(&self, seg: &Segments<'_>, d: &Dims) -> Vec<Input> {
        let mut inputs = vec![Input::default(); d.n * d.s];
        for n in 0..d.n {
            let row = (n % d.b) * (d.h + 1) * d.j;
            for (i, &value) in seg.states[row..row + d.j].iter().enumerate() {
                inputs[n * d.s + self.state_slot[i]] = self.observed(i, value);
            }
        }
        inputs
    }

    /// Sets the action slot of every column of `inputs` to the action of step `t`.
    fn set_actions(&self, inputs: &mut [Input], seg: &Segments<'_>, d: &Dims, t: usize) {
        let action_start = self.features.slot_start[d.action_slot] as u32;
        for n in 0..d.n {
            inputs[n * d.s + d.action_slot] = Input {
                row: action_start + seg.actions[(n % d.b) * d.h + t] as u32,
                value: 1.0,
            };
        }
    }

    /// CMI estimates on one batch of `B` transitions, `states [B, 2, d]` (`s`, `s'`) and
    /// `actions [B]`: `[J, S]` in slot order, the batch mean of
    /// `log p(s_j' | all inputs) - log p(s_j' | all inputs but slot s)` (paper Eq. 2).
    ///
    /// The max over all slots but `s` is the largest feature unless slot `s` holds it, then
    /// the second largest, so one top-2 pass pools all `S + 1` variants.
    pub fn cmi(&self, states: &[f32], actions: &[i32], batch: usize) -> Result<Vec<f64>, NnError> {
        let (j, s) = (self.features.outputs, self.features.slots());
        let mask = vec![true; batch * j * s];
        let seg = Segments {
            batch,
            horizon: 1,
            variants: 1,
            states,
            actions,
            mask: &mask,
            gumbel: &[],
        };
        let d = self.dims(&seg)?;
        let mut inputs = self.initial_inputs(&seg, &d);
        self.set_actions(&mut inputs, &seg, &d, 0);
        let mut rows: Vec<(usize, Vec<f64>)> = (0..d.j).map(|j| (j, Vec::new())).collect();
        Team::current().for_each_mut(&mut rows, |(j, row)| {
            *row = self.cmi_output(*j, &inputs, &seg, &d)
        });
        Ok(rows.into_iter().flat_map(|(_, row)| row).collect())
    }

    /// [`Self::cmi_impl`], compiled for AVX2 + FMA where the CPU has them.
    fn cmi_output(&self, j: usize, inputs: &[Input], seg: &Segments<'_>, d: &Dims) -> Vec<f64> {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { self.cmi_avx2(j, inputs, seg, d) };
        }
        self.cmi_impl::<false>(j, inputs, seg, d)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn cmi_avx2(
        &self,
        j: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) -> Vec<f64> {
        self.cmi_impl::<true>(j, inputs, seg, d)
    }

    /// Output `j`'s row `[S]` of [`Self::cmi`].
    #[inline(always)]
    fn cmi_impl<const AVX2: bool>(
        &self,
        j: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) -> Vec<f64> {
        let (s, f, b) = (d.s, d.f, d.b);
        let table = self.one_hot_table(j, d);
        let all = vec![true; s];
        let top2 = self.pool::<AVX2, true>(j, &table, inputs, d, b, |_| &all);
        // The first layer is linear in the pooled features, and dropping a slot changes only
        // the features whose max it holds (to their second largest). So a dropped variant's
        // pre-activation is the full one's plus those changes times their weight columns: all
        // S + 1 variants of the first layer cost about two passes, and a slot that holds no
        // max gives the full model itself (its term is exactly 0) and needs no pass at all.
        let first = &self.layers[0];
        let o1 = first.outputs;
        let b1 = &first.b[j * o1..(j + 1) * o1];
        // Per layer `[inputs, outputs]`; the first layer's `[F, o1]` has its weight columns
        // contiguous.
        let wt = self.transposed_layers(j);
        let w1t = &wt[0];
        // Rows 0 .. B: the full variant; then one row per (column, slot holding a max).
        let mut z = vec![0.0f32; b * o1];
        gemm(b, f, o1, &top2.max, (f, 1), w1t, o1, 0.0, &mut z);
        for row in z.chunks_mut(o1) {
            for (v, &bias) in row.iter_mut().zip(b1) {
                *v += bias;
            }
        }
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        let mut row_of_slot = vec![usize::MAX; s];
        for col in 0..b {
            row_of_slot.fill(usize::MAX);
            let features = col * f..(col + 1) * f;
            let (arg, top, second) = (
                &top2.arg[features.clone()],
                &top2.max[features.clone()],
                &top2.second[features],
            );
            for e in 0..f {
                let slot = arg[e] as usize;
                if row_of_slot[slot] == usize::MAX {
                    row_of_slot[slot] = b + pairs.len();
                    pairs.push((col, slot));
                    z.extend_from_within(col * o1..(col + 1) * o1);
                }
                let row = row_of_slot[slot];
                let delta = second[e] - top[e];
                for (v, &w) in z[row * o1..(row + 1) * o1]
                    .iter_mut()
                    .zip(&w1t[e * o1..(e + 1) * o1])
                {
                    *v += delta * w;
                }
            }
        }
        let rows = b + pairs.len();
        let last = self.layers.len() - 1;
        if last > 0 {
            for v in z.iter_mut() {
                *v = v.max(0.0);
            }
        }
        let raw = match last {
            0 => z,
            _ => self
                .mlp_layers(j, 1, &wt, &z, rows)
                .pop()
                .expect("validated: at least one layer"),
        };
        let out_dim = raw.len() / rows;
        let lp: Vec<f32> = (0..rows)
            .map(|row| {
                let col = if row < b { row } else { pairs[row - b].0 };
                let target = seg.states[(col * 2 + 1) * d.j + j];
                self.head_log_prob(j, &raw[row * out_dim..(row + 1) * out_dim], target, None)
            })
            .collect();
        let mut total = vec![0.0f64; s];
        for (&(col, slot), &rest) in pairs.iter().zip(&lp[b..]) {
            total[slot] += f64::from(lp[col]) - f64::from(rest);
        }
        total.into_iter().map(|t| t / b as f64).collect()
    }

    /// The loss terms of one update and the gradient of their sum (see the module docs).
    pub fn loss_and_gradients(&self, seg: &Segments<'_>) -> Result<StepResult, NnError> {
        let d = self.dims(seg)?;
        let team = Team::current();
        let mut sizes = vec![d.k * d.f, d.s * d.f];
        for l in &self.layers {
            sizes.extend([l.outputs * l.inputs, l.outputs]);
        }
        let mut buffers = zeroed_per_output(team, d.j, &sizes).into_iter();
        let mut next = || buffers.next().expect("one buffer per size");
        let (features_w, features_b) = (next(), next());
        let layers = self.layers.iter().map(|_| (next(), next())).collect();
        let mut result = StepResult {
            nll: Vec::new(), // summed over the outputs at the end
            features_w,
            features_b,
            layers,
        };
        let mut layer_chunks: Vec<_> = result
            .layers
            .iter_mut()
            .zip(&self.layers)
            .map(|((w, b), l)| (w.chunks_mut(l.outputs * l.inputs), b.chunks_mut(l.outputs)))
            .collect();
        let mut outputs: Vec<Output> = result
            .features_w
            .chunks_mut(d.k * d.f)
            .zip(result.features_b.chunks_mut(d.s * d.f))
            .enumerate()
            .map(|(j, (gw, gb))| Output {
                j,
                steps: Vec::with_capacity(d.h),
                next: vec![Input::default(); d.n],
                table: Vec::new(),
                wt: Vec::new(),
                dx: Vec::new(),
                wf: Vec::new(),
                gw,
                gb,
                layers: layer_chunks
                    .iter_mut()
                    .map(|(w, b)| {
                        (
                            w.next().expect("one chunk per output"),
                            b.next().expect("one chunk per output"),
                        )
                    })
                    .collect(),
                nll: vec![0.0; d.h * d.v],
            })
            .collect();
        // `[N, S]`: every slot's input, per step (the action's slot from the segments).
        let mut inputs = self.initial_inputs(seg, &d);
        let mut steps: Vec<Vec<Input>> = Vec::with_capacity(d.h);
        let mut routes: Vec<Option<RouteTables>> = Vec::with_capacity(d.h);
        for t in 0..d.h {
            self.set_actions(&mut inputs, seg, &d, t);
            team.for_each_mut(&mut outputs, |out| {
                self.forward_step(out, t, &inputs, seg, &d)
            });
            steps.push(inputs.clone());
            routes.push(d.route512.then(|| RouteTables::new(&inputs, d.s, d.k, d.f)));
            if t + 1 < d.h {
                for out in &outputs {
                    let slot = self.state_slot[out.j];
                    for (n, &next) in out.next.iter().enumerate() {
                        inputs[n * d.s + slot] = next;
                    }
                }
            }
        }
        let mut dx_next: Option<Vec<f32>> = None;
        for t in (0..d.h).rev() {
            let needs_dx = t > 0;
            team.for_each_mut(&mut outputs, |out| {
                let route = routes[t].as_ref();
                self.backward_step(out, t, &steps[t], route, dx_next.as_deref(), needs_dx, &d)
            });
            // The sum over outputs, of the state slots' columns only: nothing reads the
            // action's (they stay 0).
            let action = &self.features.slot_start[d.action_slot..d.action_slot + 2];
            let state_columns = [0..action[0], action[1]..d.k];
            dx_next = needs_dx.then(|| {
                let mut dx = vec![0.0f32; d.n * d.k];
                team.for_each_chunk_mut(&mut dx, d.k, |n, row| {
                    for out in &outputs {
                        let share = &out.dx[n * d.k..(n + 1) * d.k];
                        for columns in state_columns.clone() {
                            for (a, &g) in row[columns.clone()].iter_mut().zip(&share[columns]) {
                                *a += g;
                            }
                        }
                    }
                });
                dx
            });
        }
        let nll: Vec<f64> = (0..d.h * d.v)
            .map(|i| outputs.iter().map(|out| out.nll[i]).sum())
            .collect();
        drop(outputs);
        result.nll = nll;
        Ok(result)
    }

    /// Output `j`'s weights of every layer, transposed: per layer `[inputs, outputs]`.
    fn transposed_layers(&self, j: usize) -> Vec<Vec<f32>> {
        self.layers
            .iter()
            .map(|l| {
                let (o, i) = (l.outputs, l.inputs);
                transpose(&l.w[j * o * i..(j + 1) * o * i], o, i)
            })
            .collect()
    }

    /// `[K, F]`: the feature `b[j, slot(row)] + W[j, row]` of every one-hot input row of output
    /// `j` (rows of continuous slots are left 0).
    fn one_hot_table(&self, j: usize, d: &Dims) -> Vec<f32> {
        let (s, f, k) = (d.s, d.f, d.k);
        let (w, bias) = (self.features.w, self.features.b);
        let mut table = vec![0.0; k * f];
        for slot in (0..s).filter(|&slot| d.one_hot[slot]) {
            let br = &bias[(j * s + slot) * f..(j * s + slot + 1) * f];
            let rows = self.features.slot_start[slot]..self.features.slot_start[slot + 1];
            for row in rows {
                let wr = &w[(j * k + row) * f..(j * k + row + 1) * f];
                for ((v, &b), &w) in table[row * f..(row + 1) * f].iter_mut().zip(br).zip(wr) {
                    *v = b + w;
                }
            }
        }
        table
    }

    /// Pooled features of output `j` over the `n` columns of `inputs` (`[n, S]`), column `col`
    /// using the slots `used(col)` (`[S]`); one-hot rows come from `table`, continuous ones are
    /// computed in the pooling loop (the kernel of [`PerInputLinear::forward`], explicit AVX2
    /// where `AVX2`).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn pool<'m, const AVX2: bool, const TOP2: bool>(
        &self,
        j: usize,
        table: &[f32],
        inputs: &[Input],
        d: &Dims,
        n: usize,
        used: impl Fn(usize) -> &'m [bool],
    ) -> Pooled {
        let (s, f, k) = (d.s, d.f, d.k);
        let mut max = vec![f32::NEG_INFINITY; n * f];
        let mut arg = vec![0i32; n * f];
        let mut second = vec![f32::NEG_INFINITY; if TOP2 { n * f } else { 0 }];
        let mut active: Vec<(i32, Source)> = vec![(0, Source::Row(0)); s];
        for col in 0..n {
            // Every slot's entry is written, and the count advances only past used ones (no
            // branch on the mask).
            let mut len = 0;
            let col_inputs = &inputs[col * s..(col + 1) * s];
            for (slot, ((&used, &Input { row, value }), &one_hot)) in
                used(col).iter().zip(col_inputs).zip(&d.one_hot).enumerate()
            {
                let row = row as usize;
                active[len] = (
                    slot as i32,
                    if one_hot {
                        Source::Row(row * f)
                    } else {
                        Source::Affine {
                            bias: (j * s + slot) * f,
                            weight: (j * k + row) * f,
                            value,
                        }
                    },
                );
                len += usize::from(used);
            }
            let row_inputs = RowInputs {
                buf: table,
                layer: &self.features,
                active: &active[..len],
            };
            let rows = col * f..(col + 1) * f;
            let mut out = RowOutputs {
                max: &mut max[rows.clone()],
                arg: &mut arg[rows.clone()],
                second: if TOP2 { &mut second[rows] } else { &mut [] },
            };
            pool_row::<AVX2, TOP2>(&row_inputs, f, &mut out);
        }
        Pooled { max, arg, second }
    }

    /// The activations of output `j`'s MLP on pooled features `[n, F]`: per layer `[n, width]`,
    /// after the ReLU for hidden layers, the raw outputs for the last.
    #[inline(always)]
    fn mlp_forward(&self, j: usize, wt: &[Vec<f32>], pooled: &[f32], n: usize) -> Vec<Vec<f32>> {
        self.mlp_layers(j, 0, wt, pooled, n)
    }

    /// [`Self::mlp_forward`] from layer `start` on, `input` (`[n, width]`) being what that
    /// layer reads; per layer `start ..` its `[n, width]` activations. `wt` holds output `j`'s
    /// weights transposed ([`Self::transposed_layers`]).
    #[inline(always)]
    fn mlp_layers(
        &self,
        j: usize,
        start: usize,
        wt: &[Vec<f32>],
        input: &[f32],
        n: usize,
    ) -> Vec<Vec<f32>> {
        let last = self.layers.len() - 1;
        let mut layers: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len() - start);
        for (l, layer) in self.layers.iter().enumerate().skip(start) {
            let (o, i) = (layer.outputs, layer.inputs);
            let input = if l == start {
                input
            } else {
                &layers[l - start - 1]
            };
            // z [n, o] = input [n, i] . W_j^T (W_j is [o, i], so W_j^T is `wt[l]`).
            let mut z = gemm_new(n, i, o, input, (i, 1), &wt[l], o);
            let bj = &layer.b[j * o..(j + 1) * o];
            for row in z.chunks_mut(o) {
                for (v, &b) in row.iter_mut().zip(bj) {
                    *v += b;
                    if l < last && *v < 0.0 {
                        *v = 0.0;
                    }
                }
            }
            layers.push(z);
        }
        layers
    }

    /// `log p(target | o)` of output `j` from its raw outputs `o` (`[out]`); with `grad =
    /// (g, scale)` also writes `scale * d(-log p) / d o` into `g` (`[out]`, rows not used left).
    #[inline(always)]
    fn head_log_prob(
        &self,
        j: usize,
        o: &[f32],
        target: f32,
        grad: Option<(&mut [f32], f32)>,
    ) -> f32 {
        match self.variables[j] {
            Variable::Categorical { classes } => {
                let o = &o[..classes];
                let target = target as usize;
                let max = o.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let sum: f32 = o.iter().map(|&v| (v - max).exp()).sum();
                let lse = max + sum.ln();
                if let Some((g, scale)) = grad {
                    for (c, (g, &v)) in g.iter_mut().zip(o).enumerate() {
                        let hit = if c == target { 1.0 } else { 0.0 };
                        *g = ((v - lse).exp() - hit) * scale;
                    }
                }
                o[target] - lse
            }
            Variable::Continuous {
                target_loc,
                target_scale,
                ..
            } => {
                let mean = target_loc + target_scale * o[0];
                let sig = 1.0 / (1.0 + (-o[1]).exp());
                let log_std = self.log_std_min + self.log_std_span * sig;
                let inv_std = (-log_std).exp();
                let z = (target - mean) * inv_std;
                if let Some((g, scale)) = grad {
                    // d(-lp)/d mean = -z / std; d(-lp)/d log std = 1 - z^2.
                    g[0] = -z * inv_std * target_scale * scale;
                    g[1] = (1.0 - z * z) * self.log_std_span * sig * (1.0 - sig) * scale;
                }
                -0.5 * z * z - log_std - HALF_LOG_TWO_PI
            }
        }
    }

    /// [`Self::forward_impl`], compiled for AVX2 + FMA where the CPU has them.
    fn forward_step(
        &self,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { self.forward_avx2(out, t, inputs, seg, d) };
        }
        self.forward_impl::<false>(out, t, inputs, seg, d)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(
        &self,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) {
        self.forward_impl::<true>(out, t, inputs, seg, d)
    }

    /// [`Self::backward_impl`], compiled for AVX2 + FMA where the CPU has them.
    #[allow(clippy::too_many_arguments)]
    fn backward_step(
        &self,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        route: Option<&RouteTables>,
        dx_next: Option<&[f32]>,
        needs_dx: bool,
        d: &Dims,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { self.backward_avx2(out, t, inputs, route, dx_next, needs_dx, d) };
        }
        self.backward_impl::<false>(out, t, inputs, route, dx_next, needs_dx, d)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn backward_avx2(
        &self,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        route: Option<&RouteTables>,
        dx_next: Option<&[f32]>,
        needs_dx: bool,
        d: &Dims,
    ) {
        self.backward_impl::<true>(out, t, inputs, route, dx_next, needs_dx, d)
    }

    /// Step `t` of output `out`: pooled features, the MLP, the loss term and its gradient with
    /// respect to the raw outputs, and the input fed back for step `t + 1`.
    #[inline(always)]
    fn forward_impl<const AVX2: bool>(
        &self,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) {
        let (j, s, n) = (out.j, d.s, d.n);
        if t == 0 {
            out.table = self.one_hot_table(j, d);
            out.wt = self.transposed_layers(j);
        }
        let mask = &seg.mask;
        let Pooled {
            max: pooled, arg, ..
        } = self.pool::<AVX2, false>(j, &out.table, inputs, d, n, |col| {
            &mask[(col * d.j + j) * s..(col * d.j + j + 1) * s]
        });
        let layers = self.mlp_forward(j, &out.wt, &pooled, n);
        let last = self.layers.len() - 1;
        let out_dim = self.layers[last].outputs;
        let raw = &layers[last];
        let mut dout = vec![0.0f32; n * out_dim];
        let feeds_back = t + 1 < d.h;
        let var = self.variables[j];
        let mut soft = Vec::new();
        let inv_b = 1.0 / d.b as f32;
        let start = self.features.slot_start[self.state_slot[j]] as u32;
        let target_of = |col: usize| seg.states[((col % d.b) * (d.h + 1) + t + 1) * d.j + j];
        match var {
            Variable::Categorical { classes } => {
                if feeds_back {
                    soft = vec![0.0f32; n * classes];
                }
                for col in 0..n {
                    let o = &raw[col * out_dim..(col + 1) * out_dim];
                    let g = &mut dout[col * out_dim..(col + 1) * out_dim];
                    let lp = self.head_log_prob(j, o, target_of(col), Some((g, inv_b)));
                    out.nll[t * d.v + col / d.b] -= f64::from(lp) / d.b as f64;
                    let o = &o[..classes];
                    if feeds_back {
                        let noise = |c: usize| seg.gumbel[((t * d.j + j) * d.c + c) * n + col];
                        let p = &mut soft[col * classes..(col + 1) * classes];
                        let mut top = f32::NEG_INFINITY;
                        for (c, (p, &v)) in p.iter_mut().zip(o).enumerate() {
                            *p = v + noise(c);
                            top = top.max(*p);
                        }
                        let mut total = 0.0f32;
                        for p in p.iter_mut() {
                            *p = (*p - top).exp();
                            total += *p;
                        }
                        let mut best = 0;
                        for c in 0..classes {
                            p[c] /= total;
                            if p[c] > p[best] {
                                best = c;
                            }
                        }
                        out.next[col] = Input {
                            row: start + best as u32,
                            value: 1.0,
                        };
                    }
                }
            }
            Variable::Continuous {
                input_loc,
                input_scale,
                target_loc,
                target_scale,
            } => {
                for col in 0..n {
                    let o = &raw[col * out_dim..(col + 1) * out_dim];
                    let g = &mut dout[col * out_dim..(col + 1) * out_dim];
                    let lp = self.head_log_prob(j, o, target_of(col), Some((g, inv_b)));
                    out.nll[t * d.v + col / d.b] -= f64::from(lp) / d.b as f64;
                    let mean = target_loc + target_scale * o[0];
                    if feeds_back {
                        out.next[col] = Input {
                            row: start,
                            value: (mean - input_loc) / input_scale,
                        };
                    }
                }
            }
        }
        out.steps.push(Activations {
            pooled,
            arg,
            layers,
            dout,
            soft,
        });
    }

    /// The gradients of step `t` of output `out` (given the next step's input gradient), and
    /// with `needs_dx` this output's share of the gradient of step `t`'s inputs. `route` is
    /// step `t`'s [`RouteTables`] where `d.route512`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn backward_impl<const AVX2: bool>(
        &self,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        route: Option<&RouteTables>,
        dx_next: Option<&[f32]>,
        needs_dx: bool,
        d: &Dims,
    ) {
        let (j, s, f, n, k) = (out.j, d.s, d.f, d.n, d.k);
        let acts = &out.steps[t];
        let last = self.layers.len() - 1;
        let out_dim = self.layers[last].outputs;
        let mut g = acts.dout.clone();
        if let Some(dx) = dx_next {
            // The gradient of the fed-back input, into this step's raw outputs.
            let start = self.features.slot_start[self.state_slot[j]];
            match self.variables[j] {
                Variable::Categorical { classes } => {
                    for col in 0..n {
                        let p = &acts.soft[col * classes..(col + 1) * classes];
                        let dxc = &dx[col * k + start..col * k + start + classes];
                        let dot: f32 = p.iter().zip(dxc).map(|(p, x)| p * x).sum();
                        for c in 0..classes {
                            g[col * out_dim + c] += p[c] * (dxc[c] - dot);
                        }
                    }
                }
                Variable::Continuous {
                    input_scale,
                    target_scale,
                    ..
                } => {
                    for col in 0..n {
                        g[col * out_dim] += dx[col * k + start] * target_scale / input_scale;
                    }
                }
            }
        }
        for l in (0..=last).rev() {
            let layer = &self.layers[l];
            let (o, i) = (layer.outputs, layer.inputs);
            if l < last {
                for (g, &a) in g.iter_mut().zip(&acts.layers[l]) {
                    if a <= 0.0 {
                        *g = 0.0;
                    }
                }
            }
            let input = if l == 0 {
                &acts.pooled
            } else {
                &acts.layers[l - 1]
            };
            let (gw, gb) = &mut out.layers[l];
            // dW [o, i] += g^T [o, N] . input [N, i].
            gemm(o, n, i, &g, (1, o), input, i, 1.0, gw);
            for row in g.chunks(o) {
                for (b, &v) in gb.iter_mut().zip(row) {
                    *b += v;
                }
            }
            let wj = &layer.w[j * o * i..(j + 1) * o * i];
            // d input [N, i] = g [N, o] . W_j [o, i].
            g = gemm_new(n, o, i, &g, (o, 1), wj, i);
        }
        // `g` is d loss / d pooled [N, F]: route it to the arg-max slot's bias and weight row,
        // and (for fed-back steps) to the slot's input through its weight rows.
        let w = self.features.w;
        let vector_dx = cfg!(target_arch = "x86_64") && AVX2 && !d.dx_width.is_empty();
        if needs_dx {
            // The vector loop stores every state column of every row (the action's columns
            // are never read), so only the scalar loop, which adds, needs zeros.
            if !vector_dx {
                out.dx.clear();
            }
            out.dx.resize(n * k, 0.0);
            if vector_dx && out.wf.is_empty() {
                out.wf = self.transposed_state_rows(j, d);
            }
        }
        let (gw, gb, dx_all, wf) = (&mut out.gw, &mut out.gb, &mut out.dx, &out.wf);
        let mut lanes = vec![0.0f32; if vector_dx { s * DX_LANES } else { 0 }];
        #[cfg(target_arch = "x86_64")]
        let masks = if vector_dx {
            dx_masks(&d.dx_width)
        } else {
            Vec::new()
        };
        #[cfg(target_arch = "x86_64")]
        let routed = match route {
            // SAFETY: `route` is only built where `d.route512`, which needs AVX-512F.
            Some(tables) => unsafe {
                route_avx512(&g, &acts.arg, tables, s, f, gw, gb);
                true
            },
            None => false,
        };
        #[cfg(not(target_arch = "x86_64"))]
        let routed = {
            let _ = route;
            false
        };
        #[cfg(target_arch = "x86_64")]
        let dx_done = needs_dx && vector_dx && d.route512 && {
            let starts = &self.features.slot_start[..s];
            // SAFETY: `d.route512` means the CPU has AVX-512F and VL; the shapes are those
            // `dx_columns_avx512` documents.
            unsafe {
                dx_columns_avx512(
                    &g,
                    &acts.arg,
                    f,
                    wf,
                    starts,
                    &d.dx_lane_masks,
                    &mut lanes,
                    dx_all,
                )
            };
            true
        };
        #[cfg(not(target_arch = "x86_64"))]
        let dx_done = false;
        if routed && (dx_done || !needs_dx) {
            return;
        }
        for col in 0..n {
            let (gr, ar) = (
                &g[col * f..(col + 1) * f],
                &acts.arg[col * f..(col + 1) * f],
            );
            let col_inputs = &inputs[col * s..(col + 1) * s];
            if !routed {
                for e in 0..f {
                    let slot = ar[e] as usize;
                    let Input { row, value } = col_inputs[slot];
                    let (bi, wi) = (slot * f + e, row as usize * f + e);
                    assert!(bi < gb.len() && wi < gw.len());
                    // SAFETY: both indices were checked by the assert just above.
                    unsafe {
                        *gb.get_unchecked_mut(bi) += gr[e];
                        *gw.get_unchecked_mut(wi) += gr[e] * value;
                    }
                }
            }
            if !needs_dx || dx_done {
                continue;
            }
            let dx = &mut dx_all[col * k..(col + 1) * k];
            #[cfg(target_arch = "x86_64")]
            if vector_dx {
                let starts = &self.features.slot_start[..s];
                // SAFETY: `vector_dx` implies that the CPU has AVX2 and FMA (`AVX2` is only set
                // on such CPUs); the shapes are those `dx_column_avx2` documents.
                unsafe { dx_column_avx2(gr, ar, wf, starts, &masks, &mut lanes, dx) };
                continue;
            }
            let wj = &w[j * k * f..(j + 1) * k * f];
            for e in 0..f {
                let slot = ar[e] as usize;
                if slot == d.action_slot {
                    continue;
                }
                let (c0, c1) = (
                    self.features.slot_start[slot],
                    self.features.slot_start[slot + 1],
                );
                for (c, dxc) in dx[c0..c1].iter_mut().enumerate() {
                    *dxc += gr[e] * wj[(c0 + c) * f + e];
                }
            }
        }
    }

    /// `[F, K + DX_LANES]`: the transpose of output `j`'s feature weights (`[K, F]`), the rows
    /// of state slots only (the action's columns and the padding left 0).
    fn transposed_state_rows(&self, j: usize, d: &Dims) -> Vec<f32> {
        let (f, k) = (d.f, d.k);
        let kp = k + DX_LANES;
        let wj = &self.features.w[j * k * f..(j + 1) * k * f];
        let starts = self.features.slot_start;
        let mut t = vec![0.0f32; f * kp];
        for slot in (0..d.s).filter(|&slot| slot != d.action_slot) {
            for row in starts[slot]..starts[slot + 1] {
                for (e, &v) in wj[row * f..(row + 1) * f].iter().enumerate() {
                    t[e * kp + row] = v;
                }
            }
        }
        t
    }
}

/// Routes the pooled gradient `g` (`[N, F]`) of every column to its arg-max slots (`arg`,
/// `[N, F]`): `gb[slot, e] += g[n, e]` and `gw[row, e] += g[n, e] * value` for the slot's input
/// `(row, value)` in column `n` of `tables`, columns in order, as the scalar loop does (so
/// the sums are the same to the bit). The features `e` of one column go to distinct entries,
/// so 16 of them are one gather, add and scatter; the slot's row and value come from the
/// column's 32-entry tables by a register permute.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn route_avx512(
    g: &[f32],
    arg: &[i32],
    tables: &RouteTables,
    s: usize,
    f: usize,
    gw: &mut [f32],
    gb: &mut [f32],
) {
    use std::arch::x86_64::*;
    let n = tables.rows.len() / ROUTE_SLOTS;
    assert!(g.len() == n * f && arg.len() == n * f && tables.values.len() == n * ROUTE_SLOTS);
    assert!(s <= ROUTE_SLOTS && gb.len() == s * f && gw.len().is_multiple_of(f.max(1)));
    // `RouteTables::new` checked every row (a multiple of `F`) to be below `limit`.
    assert!(gw.len() == tables.limit && tables.features == f);
    // SAFETY (all blocks): loads and stores of `g`, `arg` and the tables stay in the rows
    // asserted above (the tail's are masked); a lane's slot is checked `< s` before use, so its
    // bias entry `slot * F + e < S * F` and its weight entry `row * F + e < K * F`.
    unsafe {
        let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let (fv, sv) = (_mm512_set1_epi32(f as i32), _mm512_set1_epi32(s as i32));
        for col in 0..n {
            let rows = tables.rows.as_ptr().add(col * ROUTE_SLOTS);
            let values = tables.values.as_ptr().add(col * ROUTE_SLOTS);
            let (rows_lo, rows_hi) = (
                _mm512_loadu_si512(rows.cast()),
                _mm512_loadu_si512(rows.add(16).cast()),
            );
            let (values_lo, values_hi) = (_mm512_loadu_ps(values), _mm512_loadu_ps(values.add(16)));
            for e in (0..f).step_by(16) {
                let lanes: __mmask16 = if f - e >= 16 {
                    0xffff
                } else {
                    (1u16 << (f - e)) - 1
                };
                let gr = _mm512_maskz_loadu_ps(lanes, g.as_ptr().add(col * f + e));
                let slot = _mm512_maskz_loadu_epi32(lanes, arg.as_ptr().add(col * f + e));
                assert!(
                    _mm512_mask_cmpge_epu32_mask(lanes, slot, sv) == 0,
                    "arg-max slot out of range"
                );
                let feature = _mm512_add_epi32(iota, _mm512_set1_epi32(e as i32));
                let bias_at = _mm512_add_epi32(_mm512_mullo_epi32(slot, fv), feature);
                let bias =
                    _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), lanes, bias_at, gb.as_ptr());
                _mm512_mask_i32scatter_ps::<4>(
                    gb.as_mut_ptr(),
                    lanes,
                    bias_at,
                    _mm512_add_ps(bias, gr),
                );
                let row = _mm512_permutex2var_epi32(rows_lo, slot, rows_hi);
                let value = _mm512_permutex2var_ps(values_lo, slot, values_hi);
                let weight_at = _mm512_add_epi32(row, feature);
                let weight = _mm512_mask_i32gather_ps::<4>(
                    _mm512_setzero_ps(),
                    lanes,
                    weight_at,
                    gw.as_ptr(),
                );
                let sum = _mm512_add_ps(weight, _mm512_mul_ps(gr, value));
                _mm512_mask_i32scatter_ps::<4>(gw.as_mut_ptr(), lanes, weight_at, sum);
            }
        }
    }
}

/// [`dx_column_avx2`] over every column, with AVX-512VL mask registers: `g` and `arg` are
/// `[N, F]`, `wf` is `[F, K + DX_LANES]`, `dx` is `[N, K]`, and `masks[slot]` has the slot's
/// first `width` bits set. The weights are read unmasked (each row of `wf` has `DX_LANES`
/// floats of padding), so the lanes past a slot's width add up values that are never stored.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl")]
#[allow(clippy::too_many_arguments)]
unsafe fn dx_columns_avx512(
    g: &[f32],
    arg: &[i32],
    f: usize,
    wf: &[f32],
    starts: &[usize],
    masks: &[u8],
    lanes: &mut [f32],
    dx: &mut [f32],
) {
    use std::arch::x86_64::*;
    let s = masks.len();
    assert!(f > 0 && g.len().is_multiple_of(f) && arg.len() == g.len());
    let cols = g.len() / f;
    assert!(cols > 0 && dx.len().is_multiple_of(cols));
    let k = dx.len() / cols;
    let kp = k + DX_LANES;
    assert!(lanes.len() == s * DX_LANES && starts.len() == s && wf.len() == f * kp);
    let width = |m: u8| m.count_ones() as usize;
    assert!(
        masks
            .iter()
            .zip(starts)
            .all(|(&m, &start)| start + width(m) <= k)
    );
    // SAFETY (all blocks): accumulators lie within `lanes` (`slot < s` is asserted); a weight
    // load reads `DX_LANES` floats from column `starts[slot] <= K` of a row of `K + DX_LANES`;
    // a masked store writes only the slot's own `width` columns of its row of `dx` (asserted
    // above).
    unsafe {
        let zero = _mm256_setzero_ps();
        for col in 0..cols {
            for slot in 0..s {
                _mm256_storeu_ps(lanes.as_mut_ptr().add(slot * DX_LANES), zero);
            }
            let (gr, ar) = (&g[col * f..(col + 1) * f], &arg[col * f..(col + 1) * f]);
            for (e, (&g, &slot)) in gr.iter().zip(ar).enumerate() {
                let slot = slot as usize;
                assert!(slot < s);
                let acc = lanes.as_mut_ptr().add(slot * DX_LANES);
                let w = _mm256_loadu_ps(wf.as_ptr().add(e * kp + *starts.get_unchecked(slot)));
                let sum = _mm256_add_ps(_mm256_loadu_ps(acc), _mm256_mul_ps(_mm256_set1_ps(g), w));
                _mm256_storeu_ps(acc, sum);
            }
            let row = dx.as_mut_ptr().add(col * k);
            for (slot, (&start, &mask)) in starts.iter().zip(masks).enumerate() {
                let acc = _mm256_loadu_ps(lanes.as_ptr().add(slot * DX_LANES));
                _mm256_mask_storeu_ps(row.add(start), mask, acc);
            }
        }
    }
}

/// The lane masks of the vector input-gradient loop: per slot, its first `width` lanes.
#[cfg(target_arch = "x86_64")]
fn dx_masks(widths: &[usize]) -> Vec<[i32; DX_LANES]> {
    widths
        .iter()
        .map(|&w| std::array::from_fn(|l| if l < w { -1 } else { 0 }))
        .collect()
}

/// One column's input gradient: `dx[c] = sum_e gr[e] * wf[e, c]` over the features `e` whose
/// arg-max slot `ar[e]` holds column `c`, summed in feature order (as the scalar loop does, so
/// the result is the same to the bit). Each slot's sum runs in its own `DX_LANES`-wide
/// accumulator in `lanes` (`[S * DX_LANES]`), whose loads read the lanes `masks[slot]` sets
/// ([`dx_masks`]) from column `starts[slot]` (`wf` is `[F, K + DX_LANES]`, `dx` is `[K]`; the
/// action slot's mask is empty). A fixed-width masked step per feature replaces the scalar
/// loop's inner loop of 1 to 5 columns, whose length the branch predictor cannot know.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dx_column_avx2(
    gr: &[f32],
    ar: &[i32],
    wf: &[f32],
    starts: &[usize],
    masks: &[[i32; DX_LANES]],
    lanes: &mut [f32],
    dx: &mut [f32],
) {
    use std::arch::x86_64::*;
    let s = masks.len();
    let k = dx.len();
    let kp = k + DX_LANES;
    assert!(lanes.len() == s * DX_LANES && starts.len() == s && ar.len() == gr.len());
    assert!(wf.len() == gr.len() * kp && starts.iter().all(|&start| start <= k));
    // SAFETY (all blocks): accumulators lie within `lanes` (`slot < s` is asserted); a masked
    // load or store touches only the slot's own columns, `starts[slot] .. starts[slot] +
    // width` with `width <= DX_LANES` columns within the slot (and `wf`'s rows have
    // `DX_LANES` floats of padding).
    unsafe {
        let zero = _mm256_setzero_ps();
        for slot in 0..s {
            _mm256_storeu_ps(lanes.as_mut_ptr().add(slot * DX_LANES), zero);
        }
        for (e, (&g, &slot)) in gr.iter().zip(ar).enumerate() {
            let slot = slot as usize;
            assert!(slot < s);
            let acc = lanes.as_mut_ptr().add(slot * DX_LANES);
            let mask = _mm256_loadu_si256(masks[slot].as_ptr().cast());
            let w = _mm256_maskload_ps(wf.as_ptr().add(e * kp + starts[slot]), mask);
            let sum = _mm256_add_ps(_mm256_loadu_ps(acc), _mm256_mul_ps(_mm256_set1_ps(g), w));
            _mm256_storeu_ps(acc, sum);
        }
        for (slot, (&start, mask)) in starts.iter().zip(masks).enumerate() {
            let mask = _mm256_loadu_si256(mask.as_ptr().cast());
            let acc = _mm256_loadu_ps(lanes.as_ptr().add(slot * DX_LANES));
            _mm256_maskstore_ps(dx.as_mut_ptr().add(start), mask, acc);
        }
    }
}

#[cfg(test)]
#[path = "update_tests.rs"]
mod tests;
