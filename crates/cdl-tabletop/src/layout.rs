//! The scene's dimensions, ranges and the 23-variable state layout (table frame, metres).
//!
//! The numbers are those of the robosuite scene (`cdl.envs.manipulation.scene`), so that a model
//! or a task written for one runs on the other.

use nalgebra::{Vector2, Vector3};

/// Number of state variables.
pub const NUM_VARIABLES: usize = 23;
/// Action width: end-effector displacement `(dx, dy, dz)` and the gripper command.
pub const ACTION_DIM: usize = 4;

/// Index of `eef_x` (then `eef_y`, `eef_z`).
pub const EEF: usize = 0;
/// Index of `gripper_l`, the left finger's joint value; `gripper_r = -gripper_l` follows it.
pub const GRIPPER_L: usize = 3;
/// Index of `gripper_r`.
pub const GRIPPER_R: usize = 4;
/// Index of `mov_x` (then `mov_y`, `mov_z`).
pub const MOV: usize = 5;
/// Index of `unm_x`.
pub const UNM: usize = 8;
/// Index of `rand_x`.
pub const RAND: usize = 11;
/// Indices of `mkr1_x`, `mkr2_x`, `mkr3_x`.
pub const MARKERS: [usize; 3] = [14, 17, 20];

/// Names of the 23 variables, in state order.
pub const VARIABLE_NAMES: [&str; NUM_VARIABLES] = [
    "eef_x",
    "eef_y",
    "eef_z",
    "gripper_l",
    "gripper_r",
    "mov_x",
    "mov_y",
    "mov_z",
    "unm_x",
    "unm_y",
    "unm_z",
    "rand_x",
    "rand_y",
    "rand_z",
    "mkr1_x",
    "mkr1_y",
    "mkr1_z",
    "mkr2_x",
    "mkr2_y",
    "mkr2_z",
    "mkr3_x",
    "mkr3_y",
    "mkr3_z",
];

/// Half the edge of the three cubes.
pub const CUBE_HALF: f32 = 0.02;
/// Height of a marker's centre (a flat disc on the table).
pub const MARKER_Z: f32 = 0.001;
/// Metres of end-effector displacement per unit of action.
pub const MAX_DISPLACEMENT: f32 = 0.05;
/// Seconds per action (10 Hz control, as in the robosuite scene).
pub const CONTROL_DT: f32 = 0.1;

/// Lower corner of the cubes' reset range (`x`, `y`) and of `rand`'s random walk.
pub const OBJECT_LOW: Vector2<f32> = Vector2::new(-0.3, -0.4);
/// Upper corner of the cubes' reset range and of `rand`'s random walk.
pub const OBJECT_HIGH: Vector2<f32> = Vector2::new(0.3, 0.4);
/// Lower corner of the markers' reset range and random walk.
pub const MARKER_LOW: Vector2<f32> = Vector2::new(-0.35, -0.5);
/// Upper corner of the markers' reset range and random walk.
pub const MARKER_HIGH: Vector2<f32> = Vector2::new(0.35, 0.5);
/// Lower corner of the box the end-effector's target is clipped to.
pub const EEF_LOW: Vector3<f32> = Vector3::new(-0.3, -0.4, 0.0);
/// Upper corner of the end-effector's target box.
pub const EEF_HIGH: Vector3<f32> = Vector3::new(0.3, 0.4, 0.2);

/// Standard deviation of `rand`'s step per horizontal axis (variance `4e-6`).
pub const RAND_STEP_STD: f32 = 0.002;
/// Standard deviation of a marker's step per horizontal axis (variance `1e-4`).
pub const MARKER_STEP_STD: f32 = 0.01;

/// Finger joint value of the open gripper (robosuite's Rethink gripper: `gripper_l` open).
pub const FINGER_OPEN: f32 = 0.020833;
/// Finger joint value of the closed, empty gripper.
pub const FINGER_CLOSED: f32 = -0.0115;
/// Largest change of the finger joint per action (the fingers close in about two actions).
pub const FINGER_SPEED: f32 = 0.016;
/// Half the gap between the fingers' inner faces at finger joint 0: the half gap is
/// `FINGER_GAP0 + gripper_l`, so fingers closed on a cube stop at `gripper_l = 0.004`, where the
/// task predicates of `cdl.envs.manipulation.tasks` read the cube as grasped.
pub const FINGER_GAP0: f32 = 0.016;
/// Half extents of a finger (`x` across, `y` its thickness, `z` its length).
pub const FINGER_HALF: [f32; 3] = [0.01, 0.005, 0.015];
/// Lowest end-effector target: the fingertips on the table top (robosuite's target box reaches
/// `z = 0`, where its fingers press into the table and the arm stalls).
pub const EEF_FLOOR: f32 = FINGER_HALF[2];
/// Half extents of the palm above the fingers, and its centre above the end-effector point.
pub const PALM_HALF: [f32; 3] = [0.012, 0.045, 0.01];
/// Height of the palm's centre above the end-effector point.
pub const PALM_OFFSET: f32 = 0.025;

/// Reset distribution of the end-effector: uniform in `EEF_RESET_LOW .. EEF_RESET_HIGH`, the
/// box with the mean and standard deviation of the robosuite scene's reset (UR5e home pose with
/// robosuite's joint noise, measured over 60 resets: mean `(-0.164, -0.025, 0.218)`, standard
/// deviation `(0.010, 0.007, 0.010)`). Like there, the reset height lies above the target box.
pub const EEF_RESET_LOW: Vector3<f32> = Vector3::new(-0.18, -0.037, 0.2);
/// Upper corner of the end-effector's reset box.
pub const EEF_RESET_HIGH: Vector3<f32> = Vector3::new(-0.145, -0.013, 0.236);

/// Half the finger gap for joint value `q`.
#[inline]
pub fn finger_gap(q: f32) -> f32 {
    FINGER_GAP0 + q
}
