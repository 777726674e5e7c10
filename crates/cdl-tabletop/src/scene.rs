//! One table-top scene: its rapier world and the mechanism of one action step.
//!
//! The step is a pure function of the 23 state variables, the action and the step's noise
//! ([`Noise`]): every step starts with all bodies at rest at the state's positions, the solver
//! is not warm-started from the previous step, and nothing else carries over. That is what makes
//! `set_state` exact and the interventional check of the ground truth meaningful.

use nalgebra::{Vector2, Vector3};
use rapier3d::prelude::*;

use crate::layout::*;

/// The random draws of one step: `rand`'s and the markers' horizontal random-walk increments
/// (already scaled by their standard deviations).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Noise {
    /// `rand`'s step `(dx, dy)`.
    pub rand: [f32; 2],
    /// Each marker's step `(dx, dy)`.
    pub markers: [[f32; 2]; 3],
}

/// What happened in a step (for tests and statistics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StepInfo {
    /// `mov` moved rigidly with the gripper (the grasp rule held).
    pub held: bool,
    /// The step needed the contact solver (otherwise nothing could touch anything).
    pub contact: bool,
}

fn v(x: f32, y: f32, z: f32) -> Vector {
    Vector::new(x, y, z)
}

fn to_rapier(p: &Vector3<f32>) -> Vector {
    v(p.x, p.y, p.z)
}

fn from_rapier(p: Vector) -> Vector3<f32> {
    Vector3::new(p.x, p.y, p.z)
}

fn read3(state: &[f32], at: usize) -> Vector3<f32> {
    Vector3::new(state[at], state[at + 1], state[at + 2])
}

fn write3(state: &mut [f32], at: usize, p: &Vector3<f32>) {
    state[at..at + 3].copy_from_slice(p.as_slice());
}

/// Whether cube centre `c` lies between the fingers of a gripper at `eef` with half gap `gap`:
/// it overlaps the fingers' extent across (`x`) and along (`z`) and sits inside the gap (`y`).
fn between_fingers(eef: &Vector3<f32>, c: &Vector3<f32>, gap: f32) -> bool {
    let d = c - eef;
    d.x.abs() < FINGER_HALF[0] + CUBE_HALF
        && d.z.abs() < FINGER_HALF[2] + CUBE_HALF
        && d.y.abs() + CUBE_HALF <= gap + 1e-4
}

/// Axis-aligned box `centre +- half` overlaps box `other +- other_half` inflated by `margin`.
fn boxes_near(
    centre: &Vector3<f32>,
    half: &Vector3<f32>,
    other: &Vector3<f32>,
    other_half: &Vector3<f32>,
    margin: f32,
) -> bool {
    (0..3).all(|k| (centre[k] - other[k]).abs() < half[k] + other_half[k] + margin)
}

/// The positions one step moves between, and whether `mov` is held during it.
struct Motion {
    eef: Vector3<f32>,
    target: Vector3<f32>,
    mov: Vector3<f32>,
    unm: Vector3<f32>,
    rand_old: Vector3<f32>,
    rand_new: Vector3<f32>,
    held: bool,
}

/// Margin by which two shapes must stay apart over a step for it to skip the contact solver.
const FREE_MARGIN: f32 = 0.01;

/// The parts of a rapier world that change when it steps.
#[derive(Clone)]
struct Parts {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    ccd_solver: CCDSolver,
}

impl Parts {
    fn of(world: &PhysicsWorld) -> Self {
        Parts {
            bodies: world.bodies.clone(),
            colliders: world.colliders.clone(),
            islands: world.islands.clone(),
            broad_phase: world.broad_phase.clone(),
            narrow_phase: world.narrow_phase.clone(),
            ccd_solver: world.ccd_solver.clone(),
        }
    }

    fn copy_into(&self, world: &mut PhysicsWorld) {
        world.bodies.clone_from(&self.bodies);
        world.colliders.clone_from(&self.colliders);
        world.islands.clone_from(&self.islands);
        world.broad_phase.clone_from(&self.broad_phase);
        world.narrow_phase.clone_from(&self.narrow_phase);
        world.ccd_solver.clone_from(&self.ccd_solver);
    }
}

/// Rapier's bodies and colliders of one scene.
///
/// Every solver step starts from a copy of the freshly built world (`template`), so that no
/// contact cache, pair order or broad-phase tree of an earlier step can change its result: the
/// rapier solver's outcome depends on the order in which it visits contacts, and that order
/// depends on a world's history.
pub struct Scene {
    world: PhysicsWorld,
    template: Parts,
    skip_free: bool,
    gripper: RigidBodyHandle,
    fingers: [ColliderHandle; 2],
    held: ColliderHandle,
    mov: RigidBodyHandle,
    mov_collider: ColliderHandle,
    unm: RigidBodyHandle,
    rand: RigidBodyHandle,
}

impl Default for Scene {
    fn default() -> Self {
        Self::new()
    }
}

impl Scene {
    /// Builds the world: the table (a fixed box whose top is `z = 0`), the gripper (a palm and
    /// two fingers on one velocity-driven body that gravity does not act on and that does not
    /// rotate), `mov` (a dynamic cube of density 500 that does not rotate), `unm` (fixed) and
    /// `rand` (kinematic). The markers have no colliders.
    pub fn new() -> Self {
        let mut world = PhysicsWorld {
            gravity: v(0.0, 0.0, -9.81),
            ..PhysicsWorld::default()
        };
        let p = &mut world.integration_parameters;
        p.dt = CONTROL_DT;
        p.length_unit = 0.1;
        // Contacts are predicted 2 cm ahead: the gripper moves at most 5 cm per step and the
        // solver's four sub-steps see the contact before the shapes overlap.
        p.normalized_prediction_distance = 0.2;
        p.num_solver_iterations = 4;
        // No warm start and no contact recycling: a step depends on the state only.
        p.warmstart_coefficient = 0.0;
        p.contact_recycling = false;
        world.insert_collider(
            ColliderBuilder::cuboid(0.4, 0.6, 0.05)
                .translation(v(0.0, 0.0, -0.05))
                .friction(0.5),
            None,
        );
        let (gripper, _) = world.insert(
            RigidBodyBuilder::dynamic()
                .gravity_scale(0.0)
                .locked_axes(LockedAxes::ROTATION_LOCKED)
                .additional_mass(1.0)
                .can_sleep(false),
            ColliderBuilder::cuboid(PALM_HALF[0], PALM_HALF[1], PALM_HALF[2])
                .translation(v(0.0, 0.0, PALM_OFFSET))
                .density(0.0),
        );
        let finger = |world: &mut PhysicsWorld| {
            world.insert_collider(
                ColliderBuilder::cuboid(FINGER_HALF[0], FINGER_HALF[1], FINGER_HALF[2])
                    .density(0.0)
                    .friction(1.0),
                Some(gripper),
            )
        };
        let fingers = [finger(&mut world), finger(&mut world)];
        let held = world.insert_collider(
            ColliderBuilder::cuboid(CUBE_HALF, CUBE_HALF, CUBE_HALF)
                .density(0.0)
                .enabled(false),
            Some(gripper),
        );
        let (mov, mov_collider) = world.insert(
            RigidBodyBuilder::dynamic()
                .locked_axes(LockedAxes::ROTATION_LOCKED)
                .can_sleep(false),
            ColliderBuilder::cuboid(CUBE_HALF, CUBE_HALF, CUBE_HALF)
                .density(500.0)
                .friction(0.5),
        );
        let cube = || ColliderBuilder::cuboid(CUBE_HALF, CUBE_HALF, CUBE_HALF).friction(0.5);
        let (unm, _) = world.insert(RigidBodyBuilder::fixed(), cube());
        let (rand, _) = world.insert(RigidBodyBuilder::kinematic_position_based(), cube());
        Scene {
            template: Parts::of(&world),
            skip_free: true,
            world,
            gripper,
            fingers,
            held,
            mov,
            mov_collider,
            unm,
            rand,
        }
    }

    /// Whether steps in which nothing can touch skip the solver (true by default; false runs
    /// the solver on every step, for checking that both agree).
    pub fn set_skip_free_steps(&mut self, skip: bool) {
        self.skip_free = skip;
    }

    /// One action step from `state` (23 values, written in place with the successor state).
    ///
    /// The mechanism, in order:
    /// 1. `rand` and the markers take their random-walk steps, clipped to their ranges (a
    ///    coordinate already outside its range walks unclipped).
    /// 2. The fingers move towards the commanded opening (`action[3]`: -1 open, +1 closed) by at
    ///    most [`FINGER_SPEED`]. Closing fingers stop at `unm` or `rand` between them; they push
    ///    `mov` between them towards the middle, and a gripper closed on it *holds* it.
    /// 3. The end-effector's target `eef + MAX_DISPLACEMENT * action[..3]` is clipped to the
    ///    target box, and the gripper is driven towards it for [`CONTROL_DT`] seconds by the
    ///    contact solver: the table, `unm` and `rand` block it (and `rand` pushes it), it pushes
    ///    `mov`, and a held `mov` moves with it and blocks it like part of it.
    /// 4. `mov` falls under gravity when it is neither supported nor held.
    ///
    /// Steps in which no two shapes can come within 1 cm of each other (and `mov`
    /// rests on the table) skip the solver: the gripper reaches its target, and nothing else
    /// moves but the random walks. The action must be finite (the caller checks).
    pub fn step(&mut self, state: &mut [f32], action: &[f32], noise: &Noise) -> StepInfo {
        debug_assert_eq!(state.len(), NUM_VARIABLES);
        let a: [f32; 4] = std::array::from_fn(|k| action[k].clamp(-1.0, 1.0));
        let eef = read3(state, EEF);
        let mut mov = read3(state, MOV);
        let unm = read3(state, UNM);
        let rand_old = read3(state, RAND);
        let q = 0.5 * (state[GRIPPER_L] - state[GRIPPER_R]);

        // 1. Random walks. A coordinate outside its range (an out-of-distribution start
        // state) walks unclipped, so that it stays out of distribution.
        let axis = |x: f32, d: f32, lo: f32, hi: f32| {
            if (lo..=hi).contains(&x) {
                (x + d).clamp(lo, hi)
            } else {
                x + d
            }
        };
        let walk = |p: Vector2<f32>, d: [f32; 2], lo: Vector2<f32>, hi: Vector2<f32>| {
            Vector2::new(axis(p.x, d[0], lo.x, hi.x), axis(p.y, d[1], lo.y, hi.y))
        };
        let r = walk(rand_old.xy(), noise.rand, OBJECT_LOW, OBJECT_HIGH);
        let rand_new = Vector3::new(r.x, r.y, rand_old.z);
        for (k, &at) in MARKERS.iter().enumerate() {
            let p = Vector2::new(state[at], state[at + 1]);
            let m = walk(p, noise.markers[k], MARKER_LOW, MARKER_HIGH);
            state[at] = m.x;
            state[at + 1] = m.y;
        }

        // 2. Fingers.
        let command = FINGER_OPEN + 0.5 * (a[3] + 1.0) * (FINGER_CLOSED - FINGER_OPEN);
        let mut q_new = q + (command - q).clamp(-FINGER_SPEED, FINGER_SPEED);
        let mut held = false;
        if q_new < q {
            let gap = finger_gap(q);
            for (k, c) in [mov, unm, rand_old].iter().enumerate() {
                if !between_fingers(&eef, c, gap) {
                    continue;
                }
                let dy = c.y - eef.y;
                if k == 0 {
                    // Closing fingers push mov towards the middle and stop on it there.
                    let stop = CUBE_HALF - FINGER_GAP0;
                    if q_new <= stop {
                        q_new = stop;
                        held = true;
                    }
                    let reach = finger_gap(q_new) - CUBE_HALF;
                    mov.y = eef.y + dy.clamp(-reach, reach);
                } else {
                    // On an immovable cube the nearer finger stops.
                    q_new = q_new.max(CUBE_HALF + dy.abs() - FINGER_GAP0);
                }
            }
        } else if (q_new - q).abs() < 1e-7 {
            // A gripper that stays closed on mov keeps holding it.
            held = between_fingers(&eef, &mov, finger_gap(q) + 1e-4)
                && (finger_gap(q) - CUBE_HALF).abs() < 1e-4;
        }

        // 3. and 4. The gripper's motion and mov.
        let mut target = (eef + Vector3::new(a[0], a[1], a[2]) * MAX_DISPLACEMENT)
            .sup(&EEF_LOW)
            .inf(&EEF_HIGH);
        // The fingertips stop on the table.
        target.z = target.z.max(EEF_FLOOR);
        let offset = mov - eef;
        let m = Motion {
            eef,
            target,
            mov,
            unm,
            rand_old,
            rand_new,
            held,
        };
        let contact = !self.skip_free || !Self::free(&m);
        let (eef_new, mov_new) = if contact {
            self.solve(&m, q_new)
        } else if held {
            (target, target + offset)
        } else {
            (target, mov)
        };
        write3(state, EEF, &eef_new);
        state[GRIPPER_L] = q_new;
        state[GRIPPER_R] = -q_new;
        write3(state, MOV, &mov_new);
        write3(state, RAND, &rand_new);
        StepInfo { held, contact }
    }

    /// Whether nothing can touch anything during the step: the gripper's swept box (palm,
    /// fingers and a held cube) stays [`FREE_MARGIN`] away from the table and the cubes, `rand`'s
    /// swept box from `mov`, and `mov` rests on the table (or is held).
    fn free(m: &Motion) -> bool {
        let Motion {
            eef,
            target,
            mov,
            unm,
            rand_old,
            rand_new,
            held,
        } = m;
        let held = *held;
        let cube = Vector3::repeat(CUBE_HALF);
        // The gripper's bounding box at the end-effector point, over the whole sweep.
        let top = PALM_OFFSET + PALM_HALF[2];
        let reach_y = PALM_HALF[1].max(FINGER_GAP0 + FINGER_OPEN + 2.0 * FINGER_HALF[1]);
        let mut lo = Vector3::new(-PALM_HALF[0].max(FINGER_HALF[0]), -reach_y, -FINGER_HALF[2]);
        let mut hi = Vector3::new(-lo.x, reach_y, top);
        if held {
            let off = mov - eef;
            lo = lo.inf(&(off - cube));
            hi = hi.sup(&(off + cube));
        }
        let sweep_lo = eef.inf(target) + lo;
        let sweep_hi = eef.sup(target) + hi;
        let centre = 0.5 * (sweep_lo + sweep_hi);
        let half = 0.5 * (sweep_hi - sweep_lo);
        // Targets never take the fingertips below the table top; a held cube can reach it.
        if sweep_lo.z < -1e-6 || (held && sweep_lo.z < FREE_MARGIN) {
            return false;
        }
        let rand_centre = 0.5 * (rand_old + rand_new);
        let rand_half = cube + 0.5 * (rand_new - rand_old).abs();
        let mut obstacles = vec![(*unm, cube), (rand_centre, rand_half)];
        if !held {
            // mov must rest on the table and be clear of rand.
            if (mov.z - CUBE_HALF).abs() > 1e-3
                || boxes_near(mov, &cube, &rand_centre, &rand_half, FREE_MARGIN)
                || boxes_near(mov, &cube, unm, &cube, FREE_MARGIN)
            {
                return false;
            }
            obstacles.push((*mov, cube));
        }
        !obstacles
            .iter()
            .any(|(c, h)| boxes_near(&centre, &half, c, h, FREE_MARGIN))
    }

    /// The contact solver's step: places every body at rest, drives the gripper towards
    /// `target` and returns the end-effector's and `mov`'s new positions.
    fn solve(&mut self, m: &Motion, q: f32) -> (Vector3<f32>, Vector3<f32>) {
        let Motion {
            eef,
            target,
            mov,
            unm,
            rand_old,
            rand_new,
            held,
        } = m;
        let held = *held;
        self.template.copy_into(&mut self.world);
        let w = &mut self.world;
        let offset = mov - eef;
        let finger_y = finger_gap(q) + FINGER_HALF[1];
        for (k, &handle) in self.fingers.iter().enumerate() {
            let side = if k == 0 { 1.0 } else { -1.0 };
            w.colliders[handle].set_translation_wrt_parent(v(0.0, side * finger_y, 0.0));
        }
        w.colliders[self.held].set_enabled(held);
        if held {
            w.colliders[self.held].set_translation_wrt_parent(to_rapier(&offset));
        }
        w.colliders[self.mov_collider].set_enabled(!held);
        {
            let g = &mut w.bodies[self.gripper];
            g.set_translation(to_rapier(eef), true);
            g.set_linvel(to_rapier(&((target - eef) / CONTROL_DT)), true);
        }
        {
            let m = &mut w.bodies[self.mov];
            m.set_enabled(!held);
            m.set_translation(to_rapier(mov), true);
            m.set_linvel(Vector::ZERO, true);
        }
        w.bodies[self.unm].set_translation(to_rapier(unm), false);
        {
            let r = &mut w.bodies[self.rand];
            r.set_translation(to_rapier(rand_old), true);
            r.set_next_kinematic_translation(to_rapier(rand_new));
        }
        w.step();
        let eef_new = from_rapier(w.bodies[self.gripper].translation());
        let mov_new = if held {
            eef_new + offset
        } else {
            from_rapier(w.bodies[self.mov].translation())
        };
        (eef_new, mov_new)
    }
}
