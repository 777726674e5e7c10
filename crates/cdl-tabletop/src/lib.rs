//! A batched, continuous table-top manipulation scene on [rapier3d]: the causal structure of the
//! CDL paper's robosuite scene (Sec. 4.1, App. C.1.2) at a small fraction of its cost.
//!
//! The scene: a table; a floating two-finger gripper (a velocity-driven body with a palm and two
//! finger colliders); `mov`, a 4 cm cube the gripper can push, grasp and lift; `unm`, a cube fixed
//! to the table; `rand`, a cube on a random walk that pushes `mov` and blocks the gripper but that
//! nothing moves; three markers on random walks that touch nothing. The state is the robosuite
//! scene's 23 variables in its table frame ([`layout::VARIABLE_NAMES`]): end-effector position,
//! the two finger joints, and the positions of `mov`, `unm`, `rand` and the markers. The action is
//! 4-d in `[-1, 1]`: the end-effector displacement in units of 5 cm (the target is clipped to the
//! box [`layout::EEF_LOW`] .. [`layout::EEF_HIGH`]) and the gripper command (-1 open, +1
//! closed). One action is 0.1 s.
//!
//! Where the mechanism ([`Scene::step`]) differs from robosuite, and why:
//!
//! * **Grasp by rule.** Fingers closing on `mov` stop at its faces, centre it and hold it: a held
//!   `mov` moves rigidly with the gripper (it becomes part of the gripper's body for the contact
//!   solver, so that it still blocks the gripper against the table, `unm` and `rand`). A friction
//!   grasp would need many solver sub-steps per action and finger geometry tuned against slip;
//!   the rule gives the same causal structure (gripper, end-effector and `mov` decide a grasp) at
//!   one solver step per action, deterministically.
//! * **Quasi-static.** Every action step starts with all bodies at rest at the state's positions
//!   and without solver warm start, so the 23 variables are the whole state (robosuite keeps
//!   velocities and controller state that the 23 variables do not show). `mov` cannot rotate
//!   (its orientation is not a variable).
//! * **Free steps skip the solver.** When no two shapes can come within 1 cm of each other during
//!   a step (checked on swept bounding boxes), the gripper reaches its target and nothing else
//!   moves but the random walks; the solver would give the same (tested).
//!
//! The structural ground-truth graph and an interventional check of it are in [`truth`].
//!
//! # Example
//!
//! ```
//! use cdl_tabletop::{TableTopEnv, layout};
//!
//! // Two scenes; move both end-effectors down with open grippers for 5 steps.
//! let mut env = TableTopEnv::new(2, 250, 0.1, 7, None).expect("valid settings");
//! let mut obs = vec![0.0; 2 * layout::NUM_VARIABLES];
//! let mut truncated = vec![false; 2];
//! let start = env.states()[layout::EEF + 2];
//! for _ in 0..5 {
//!     env.step(&[0.0, 0.0, -1.0, -1.0, 0.0, 0.0, -1.0, -1.0], &mut obs, &mut truncated)
//!         .expect("finite actions of the right shape");
//! }
//! assert!(obs[layout::EEF + 2] < start - 0.1);
//!
//! // The structural graph has the robosuite scene's 24 x 23 shape and no edge into a marker
//! // from anything but itself.
//! let g = cdl_tabletop::truth::structural_graph();
//! let (d, m) = (layout::NUM_VARIABLES, layout::MARKERS[0]);
//! assert!((0..=d).all(|i| g[m * (d + 1) + i] == (i == m)));
//! ```
//!
//! [rapier3d]: https://rapier.rs

#![warn(missing_docs)]

mod env;
pub mod layout;
mod scene;
pub mod truth;

pub use env::{Snapshot, TableTopEnv, draw_noise, reset_state};
pub use scene::{Noise, Scene, StepInfo};

/// Errors of the table-top engine; each names the offending argument.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum TableTopError {
    /// A buffer has the wrong number of elements.
    #[error("{name} must have {expected} elements, got {got}")]
    Shape {
        /// The argument.
        name: &'static str,
        /// Elements expected.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// An invalid setting or value.
    #[error("{0}")]
    Invalid(String),
    /// The thread pool could not be built.
    #[error("could not build the thread pool: {0}")]
    ThreadPool(String),
}
