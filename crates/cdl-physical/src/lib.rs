//! The physical environment of the CDL paper (Wang et al., ICML 2022, App. C.1.3; proposed by
//! Ke et al., 2021): weighted block pushing on a grid, batched, with exact causal ground truth.
//!
//! # Rules
//!
//! A `width x height` grid holds `num_objects` controllable objects and `num_random_objects`
//! distractors, all in distinct cells, all with distinct weights (distractors are heavier than
//! every controllable object). The state is `2 * (num_objects + num_random_objects)` categorical
//! variables: `x, y` of every object in order (controllable first). The action
//! `object * 5 + direction`, `direction` in `{stay, -x, +y, +x, -y}`, moves one controllable
//! object by one cell:
//!
//! * into an empty in-grid cell: the object moves;
//! * into an occupied cell: the occupant is pushed one cell further iff the mover is heavier and
//!   the occupant's target cell is inside the grid and empty;
//! * otherwise nothing moves. Moves are atomic: there is no partial push and never a double push.
//!
//! Every distractor first takes a uniformly random direction (stay included) under the same rules,
//! in index order; then the agent's move is applied. See [`rules`].
//!
//! # Modules
//!
//! * [`rules`]: the board, packed cells, one atomic move, one transition.
//! * [`env`]: the batched environment (struct of arrays, one PCG stream per env, rayon).
//! * [`policy`]: the scripted collection policy and the uniform policy.
//! * [`truth`]: the ground-truth causal graph by exhaustive enumeration (or sampling).

pub mod env;
pub mod policy;
pub mod rules;
pub mod truth;

pub use cdl_parallel::install_fork_guard;
pub use env::{MoveCounts, PhysicalEnv, StepOutput};
pub use policy::Policy;
pub use rules::{Board, Outcome};
pub use truth::{GroundTruth, TruthMethod};

use thiserror::Error;

/// Errors of the physical engine. Every variant names the offending argument (and env index).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PhysicalError {
    /// A constructor argument is out of range.
    #[error("{argument} {message}")]
    Config {
        argument: &'static str,
        message: String,
    },
    /// A buffer has the wrong length.
    #[error("{argument} must have shape {expected}, got {got} values")]
    Shape {
        argument: &'static str,
        expected: String,
        got: usize,
    },
    /// An action is outside `0 .. num_actions`.
    #[error("actions[{env}] = {action} is out of range: expected 0 <= action < {num_actions}")]
    Action {
        env: usize,
        action: i64,
        num_actions: usize,
    },
    /// A state value is not an integer class index of its variable.
    #[error(
        "obs[{env}, {variable}] = {value} is not a valid class of variable {variable} \
         (an integer in 0 .. {num_classes})"
    )]
    StateValue {
        env: usize,
        variable: usize,
        value: f32,
        num_classes: usize,
    },
    /// A goal value is not an integer class index of its coordinate.
    #[error(
        "goal[{env}, {index}] = {value} is not a valid class of coordinate {index} \
         (an integer in 0 .. {num_classes})"
    )]
    GoalValue {
        env: usize,
        index: usize,
        value: i64,
        num_classes: usize,
    },
    /// Two objects of a state (or two goal cells) share a cell.
    #[error("{argument}[{env}]: objects {first} and {second} share the cell (x={x}, y={y})")]
    Overlap {
        argument: &'static str,
        env: usize,
        first: usize,
        second: usize,
        x: u8,
        y: u8,
    },
    /// The private thread pool could not be started.
    #[error("cannot start a pool of {threads} threads: {message}")]
    ThreadPool { threads: usize, message: String },
}
