//! The chemical environment of Causal Dynamics Learning (Wang et al., ICML 2022, Sec. 4.1 and
//! App. C.1.1), as a batched simulator with its exact one-step ground-truth graph.
//!
//! `N` objects each have a color in `0..C` and a continuous position `(x, y)`. A causal DAG over
//! the objects ([`Dag`]) and one random MLP per object ([`Cpt`]) define the mechanism
//! ([`Model`]): the action `a = k * C + c` sets object `k` to color `c`, then every descendant
//! `m` of `k` is resampled, in topological order, from
//! `p(color_m | newest colors of pa(m)) = softmax(MLP_m(onehot(pa(m))))`. Positions are redrawn
//! i.i.d. from `N(0, position_std^2)` every step and depend on nothing. The reward is the
//! fraction of objects whose color matches the episode's goal ([`ChemicalEnv::goals`]).
//!
//! [`ChemicalEnv`] simulates `B` copies in struct-of-arrays form with rayon across envs and one
//! `Pcg64Mcg` stream per env (results do not depend on the thread count), and implements
//! [`cdl_engine::BatchedEngine`]. The state has `d = 3N` variables: per object its color (a
//! float class index), `x` and `y`.
//!
//! # The graph convention and the ground truth
//!
//! A causal graph over the `d` state variables is a row-major boolean `(d, d + 1)` matrix:
//! `G[j, i]` means `s_i(t) -> s_j(t+1)` for `i < d`, `G[j, d]` means `a(t) -> s_j(t+1)`.
//! **Row = effect, column = cause, last column = the action.** [`Dag::ground_truth_graph`]
//! gives this graph exactly. Because an intervention propagates within one step, the one-step
//! graph a learner must find differs from the DAG ([`Dag::one_step_color_graph`]): in a chain no
//! cross edge exists, in `full` the edge `i -> j` exists iff `i <= j - 2`, in a collider every
//! DAG edge exists.
//!
//! # Example
//!
//! A batch of 8 envs over a 4-object collider with 3 colors, stepped with one action each, and
//! the exact ground truth:
//!
//! ```
//! use cdl_chemical::{ChemicalEnv, Config, Cpt, Dag, Model};
//!
//! let (n, c, b) = (4, 3, 8);
//! let dag = Dag::named("collider", n, 0)?; // 0, 1, 2 -> 3
//! let model = Model::new(dag.clone(), Cpt::random(n, c, 0))?;
//! let mut env = ChemicalEnv::new(model, Config::default(), b, 0, Some(1))?;
//! let d = env.obs_dim(); // 3 * n: color, x, y per object
//!
//! // Env i sets object i % n to color 0 (action k * C + color).
//! let actions: Vec<i64> = (0..b).map(|i| ((i % n) * c) as i64).collect();
//! let (mut obs, mut reward) = (vec![0.0f32; b * d], vec![0.0f64; b]);
//! let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
//! env.step(&actions, &mut obs, &mut reward, &mut terminated, &mut truncated)?;
//! for i in 0..b {
//!     assert_eq!(obs[i * d + 3 * (i % n)], 0.0, "the intervened object has color 0");
//!     assert!((0.0..=1.0).contains(&reward[i]), "the fraction of goal colors matched");
//! }
//!
//! // The (d, d + 1) ground truth: every color depends on the action and, in a collider, the
//! // child's color on each parent's; positions only on themselves.
//! let g = dag.ground_truth_graph();
//! let edge = |effect: usize, cause: usize| g[effect * (d + 1) + cause];
//! assert!((0..n).all(|k| edge(3 * k, d)));
//! assert!(edge(3 * 3, 3 * 0) && !edge(3 * 0, 3 * 3));
//! assert!((0..d).filter(|v| v % 3 != 0).all(|v| (0..=d).all(|i| edge(v, i) == (i == v))));
//! # Ok::<(), cdl_chemical::ChemicalError>(())
//! ```

#![warn(missing_docs)]

mod cpt;
mod dag;
mod env;

pub use cdl_parallel::install_fork_guard;
pub use cpt::{Cpt, INIT_BIAS, INIT_GAIN};
pub use dag::{Dag, NAMES};
pub use env::{CHUNK, ChemicalEnv, Config, Model, Snapshot};

use thiserror::Error;

/// Errors of the chemical engine; every message names the offending input (and env index).
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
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
        /// The env whose action it is.
        env: usize,
        /// The action given.
        action: i64,
        /// The number of actions, `N * C`.
        num_actions: i64,
    },
    /// A state or goal given for an env is invalid.
    #[error("env {env}: {msg}")]
    State {
        /// The env (row).
        env: usize,
        /// What is wrong, with the value given.
        msg: String,
    },
}
