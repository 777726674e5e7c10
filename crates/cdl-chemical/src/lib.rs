//! The chemical environment of Causal Dynamics Learning (Wang et al., ICML 2022, Sec. 4.1 and
//! App. C.1.1), as a batched simulator.
//!
//! `N` objects each have a color in `0..C` and a continuous position `(x, y)`. A causal DAG over
//! the objects ([`Dag`]) and one random MLP per object ([`Cpt`]) define the mechanism: the action
//! `a = k * C + c` sets object `k` to color `c`, then every descendant `m` of `k` is resampled, in
//! topological order, from `p(color_m | newest colors of pa(m)) = softmax(MLP_m(onehot(pa(m))))`.
//! Positions are redrawn i.i.d. from `N(0, position_std^2)` every step and depend on nothing.
//!
//! Because an intervention propagates within one step, the one-step graph a learner must find
//! differs from the DAG ([`Dag::one_step_color_graph`]): in a chain no cross edge exists, in
//! `full` the edge `i -> j` exists iff `i <= j - 2`, in a collider every DAG edge exists.
//!
//! [`ChemicalEnv`] simulates `B` copies in struct-of-arrays form with rayon across envs and one
//! `Pcg64Mcg` stream per env.

mod cpt;
mod dag;
mod env;

pub use cdl_parallel::install_fork_guard;
pub use cpt::{Cpt, INIT_BIAS, INIT_GAIN};
pub use dag::{Dag, NAMES};
pub use env::{CHUNK, ChemicalEnv, Config, Model};

use thiserror::Error;

/// Errors of the chemical engine; every message names the offending input (and env index).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ChemicalError {
    /// A graph name, mini-language string or adjacency matrix is invalid (says where).
    #[error("{0}")]
    Graph(String),
    /// CPT parameters have a wrong shape or a non-finite value.
    #[error("{0}")]
    Params(String),
    /// A constructor or setting argument is out of range.
    #[error("{0}")]
    Argument(String),
    /// A buffer has the wrong number of entries.
    #[error("{0}")]
    Shape(String),
    /// An action is outside `[0, N * C)`.
    #[error("action {action} of env {env} is out of range [0, {num_actions})")]
    Action {
        env: usize,
        action: i64,
        num_actions: i64,
    },
    /// A state or goal given for an env is invalid.
    #[error("env {env}: {msg}")]
    State { env: usize, msg: String },
}
