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
//!
//! The pass runs in stages: [`crate::dims`] validates the shapes once per call,
//! [`crate::forward`] rolls every output out, [`crate::backward`] takes the gradients step by
//! step back, [`crate::update`] drives the two; [`crate::cmi`] estimates Eq. 2 on held-out
//! transitions with the same pieces.

use crate::PerInputLinear;
use crate::isa::Isa;

/// One per-variable dense layer: `w` is `[J, outputs, inputs]`, `b` is `[J, outputs]`.
#[derive(Debug, Clone, Copy)]
pub struct Dense<'a> {
    /// `[J, outputs, inputs]` weights.
    pub w: &'a [f32],
    /// `[J, outputs]` biases.
    pub b: &'a [f32],
    /// Inputs of the layer.
    pub inputs: usize,
    /// Outputs of the layer.
    pub outputs: usize,
}

/// A state variable: how it enters as an input and how it is predicted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Variable {
    /// One-hot input over `classes` columns; a Categorical over the first `classes` outputs.
    Categorical {
        /// The number of classes.
        classes: usize,
    },
    /// Input `(value - input_loc) / input_scale` (one column); a Normal with mean
    /// `target_loc + target_scale * o_0` and log std from `o_1`.
    Continuous {
        /// Subtracted from an observed value before it enters.
        input_loc: f32,
        /// Divides an observed value (after `input_loc`) before it enters.
        input_scale: f32,
        /// Offset of the predicted mean.
        target_loc: f32,
        /// Scale of the predicted mean.
        target_scale: f32,
    },
}

impl Variable {
    /// The input columns of the variable.
    pub(crate) fn width(&self) -> usize {
        match *self {
            Variable::Categorical { classes } => classes,
            Variable::Continuous { .. } => 1,
        }
    }

    /// The raw outputs its head reads.
    pub(crate) fn outputs(&self) -> usize {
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
    /// The Normal's `log std = log_std_min + log_std_span * sigmoid(o_1)`: its minimum.
    pub log_std_min: f32,
    /// The span of the Normal's `log std` above `log_std_min`.
    pub log_std_span: f32,
    /// The instruction set the passes run on ([`Isa::detect`]: the widest this CPU has; a
    /// wider one than the CPU has runs as the widest it has).
    pub isa: Isa,
}

/// A batch of `B` segments of `H` transitions and the randomness of one update.
#[derive(Debug, Clone, Copy)]
pub struct Segments<'a> {
    /// `B`: segments.
    pub batch: usize,
    /// `H`: transitions per segment.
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
pub(crate) struct Input {
    pub(crate) row: u32,
    pub(crate) value: f32,
}

#[cfg(test)]
#[path = "net_tests.rs"]
pub(crate) mod tests;
