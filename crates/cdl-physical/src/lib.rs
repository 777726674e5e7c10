//! The physical environment of the CDL paper (Wang et al., ICML 2022, App. C.1.3; proposed by
//! Ke et al., 2021): weighted block pushing on a grid, batched, with exact causal ground truth.
//!
//! # Rules
//!
//! A `width x height` grid ([`Board`]) holds `num_objects` controllable objects and
//! `num_random_objects` distractors, all in distinct cells, all with distinct weights
//! (distractors are heavier than every controllable object). The state is
//! `2 * (num_objects + num_random_objects)` categorical variables: `x, y` of every object in
//! order (controllable first). The action `object * 5 + direction`, `direction` in
//! `{stay, -x, +y, +x, -y}` ([`STAY`], [`MINUS_X`], [`PLUS_Y`], [`PLUS_X`], [`MINUS_Y`]), moves
//! one controllable object by one cell:
//!
//! * into an empty in-grid cell: the object moves;
//! * into an occupied cell: the occupant is pushed one cell further iff the mover is heavier and
//!   the occupant's target cell is inside the grid and empty;
//! * otherwise nothing moves. Moves are atomic: there is no partial push and never a double push.
//!
//! Every distractor first takes a uniformly random direction (stay included) under the same rules,
//! in index order; then the agent's move is applied ([`Board::transition`]); [`Outcome`] names
//! what a move did. [`PhysicalEnv`] steps `B` boards at once (struct of arrays, one `Pcg64Mcg`
//! stream per env, rayon), implements [`cdl_engine::BatchedEngine`], and collects data with the
//! paper's scripted policy or uniformly random actions ([`Policy`]). The reward is
//! `width + height - 2` minus the mean L1 distance of the controllable objects to their goal
//! cells ([`PhysicalEnv::goals`]).
//!
//! # The graph convention
//!
//! A causal graph over the `d` state variables is a row-major boolean `(d, d + 1)` matrix:
//! `G[j, i]` means `s_i(t) -> s_j(t+1)` for `i < d`, `G[j, d]` means `a(t) -> s_j(t+1)`.
//! **Row = effect, column = cause, last column = the action.** [`ground_truth`] computes this
//! graph exactly, by enumerating every placement, distractor move and action of small boards
//! (by sampling larger ones, which finds a subgraph of the truth); [`cached_ground_truth`] does
//! it once per board and process, optionally backed by a file.
//!
//! # Example
//!
//! Four boards of 3 x 3 cells with two objects, stepped by the scripted policy, and the exact
//! ground-truth graph of that board:
//!
//! ```
//! use cdl_physical::{Board, PhysicalEnv, Policy, StepOutput, TruthMethod, ground_truth};
//!
//! let board = Board::new(3, 3, 2, 0, None)?; // object 1 is heavier than object 0
//! let (b, d) = (4, board.num_variables()); // d = 4: x0, y0, x1, y1
//! let mut env = PhysicalEnv::new(board.clone(), b, 50, 10, 0, Some(1))?;
//! let (mut obs, mut reward) = (vec![0.0f32; b * d], vec![0.0f64; b]);
//! let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
//! let mut actions = vec![0i64; b];
//! for _ in 0..20 {
//!     env.policy_actions(Policy::Scripted, &mut actions)?;
//!     let out = StepOutput {
//!         obs: &mut obs,
//!         reward: &mut reward,
//!         terminated: &mut terminated,
//!         truncated: &mut truncated,
//!     };
//!     env.step(&actions, out)?;
//! }
//! // Every coordinate is a class index of its axis; the reward is at most width + height - 2.
//! assert!(obs.iter().all(|&v| v == v.trunc() && (0.0..3.0).contains(&v)));
//! assert!(reward.iter().all(|&r| r <= board.max_distance()));
//!
//! // 72 placements x 10 actions: small enough to enumerate.
//! let truth = ground_truth(&board, TruthMethod::Auto, true);
//! assert!(truth.exact);
//! let edge = |effect: usize, cause: usize| truth.graph[effect * (d + 1) + cause];
//! assert!((0..d).all(|j| edge(j, d)), "the action moves every coordinate");
//! assert!(edge(0, 2), "object 1's x decides whether object 0 can move along x");
//! # Ok::<(), cdl_physical::PhysicalError>(())
//! ```

#![warn(missing_docs)]

mod env;
mod policy;
mod rules;
mod truth;

pub use cdl_parallel::install_fork_guard;
pub use env::{MoveCounts, PhysicalEnv, Snapshot, StepOutput};
pub use policy::{LIGHTER_TARGET_PROB, Policy, RANDOM_ACTION_PROB, WALL_PROB};
pub use rules::{
    Board, MAX_OBJECTS, MAX_SIDE, MINUS_X, MINUS_Y, NUM_DIRECTIONS, Outcome, PLUS_X, PLUS_Y, STAY,
    cell_x, cell_y, pack,
};
pub use truth::{
    DEFAULT_SAMPLES, EXACT_LIMIT, GroundTruth, TruthMethod, cache_file_name, cached_ground_truth,
    exhaustive_size, ground_truth,
};

use thiserror::Error;

/// Errors of the physical engine. Every variant names the offending argument (and env index).
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum PhysicalError {
    /// A constructor argument is out of range.
    #[error("{argument} {message}")]
    Config {
        /// The argument's name.
        argument: &'static str,
        /// What is wrong with it, with the value given.
        message: String,
    },
    /// A buffer has the wrong length.
    #[error("{argument} must have shape {expected}, got {got} values")]
    Shape {
        /// The buffer's name.
        argument: &'static str,
        /// The shape it must have, as `(rows, cols)` or `(rows,)`.
        expected: String,
        /// The number of values it has.
        got: usize,
    },
    /// An action is outside `0 .. num_actions`.
    #[error("actions[{env}] = {action} is out of range: expected 0 <= action < {num_actions}")]
    Action {
        /// The env whose action it is.
        env: usize,
        /// The action given.
        action: i64,
        /// The number of actions, `5 * num_objects`.
        num_actions: usize,
    },
    /// A state value is not an integer class index of its variable.
    #[error(
        "obs[{env}, {variable}] = {value} is not a valid class of variable {variable} \
         (an integer in 0 .. {num_classes})"
    )]
    StateValue {
        /// The env (row) of the state.
        env: usize,
        /// The state variable (column).
        variable: usize,
        /// The value given.
        value: f32,
        /// The number of classes of that variable (the grid's width or height).
        num_classes: usize,
    },
    /// A goal value is not an integer class index of its coordinate.
    #[error(
        "goal[{env}, {index}] = {value} is not a valid class of coordinate {index} \
         (an integer in 0 .. {num_classes})"
    )]
    GoalValue {
        /// The env (row) of the goal.
        env: usize,
        /// The goal coordinate (column).
        index: usize,
        /// The value given.
        value: i64,
        /// The number of classes of that coordinate.
        num_classes: usize,
    },
    /// Two objects of a state (or two goal cells) share a cell.
    #[error("{argument}[{env}]: objects {first} and {second} share the cell (x={x}, y={y})")]
    Overlap {
        /// `"obs"` or `"goal"`.
        argument: &'static str,
        /// The env (row).
        env: usize,
        /// The lower object index.
        first: usize,
        /// The higher object index.
        second: usize,
        /// The shared cell's `x`.
        x: u8,
        /// The shared cell's `y`.
        y: u8,
    },
    /// The private thread pool could not be started.
    #[error("cannot start a pool of {threads} threads: {message}")]
    ThreadPool {
        /// The number of threads asked for.
        threads: usize,
        /// rayon's message.
        message: String,
    },
}
