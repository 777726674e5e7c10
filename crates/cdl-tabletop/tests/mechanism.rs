//! The table-top mechanism on constructed states, determinism and errors.

use cdl_tabletop::layout::*;
use cdl_tabletop::truth::{CheckSettings, check, structural_graph};
use cdl_tabletop::{Noise, Scene, TableTopEnv, TableTopError};

/// A state with the gripper open at `eef`, the cubes at the given centres and the markers in a
/// corner.
fn state(eef: [f32; 3], mov: [f32; 2], unm: [f32; 2], rand: [f32; 2]) -> [f32; NUM_VARIABLES] {
    let mut s = [0.0; NUM_VARIABLES];
    s[EEF..EEF + 3].copy_from_slice(&eef);
    s[GRIPPER_L] = FINGER_OPEN;
    s[GRIPPER_R] = -FINGER_OPEN;
    for (at, xy) in [(MOV, mov), (UNM, unm), (RAND, rand)] {
        s[at..at + 3].copy_from_slice(&[xy[0], xy[1], CUBE_HALF]);
    }
    for (k, at) in MARKERS.into_iter().enumerate() {
        s[at..at + 3].copy_from_slice(&[0.3, 0.45 - 0.02 * k as f32, MARKER_Z]);
    }
    s
}

fn run(s: &mut [f32; NUM_VARIABLES], action: [f32; 4], steps: usize) {
    let mut scene = Scene::new();
    for _ in 0..steps {
        scene.step(s, &action, &Noise::default());
    }
}

#[test]
fn free_motion_reaches_the_target() {
    let mut s = state([0.0, 0.0, 0.1], [0.2, 0.2], [-0.2, 0.2], [0.2, -0.2]);
    run(&mut s, [1.0, -0.5, 0.0, -1.0], 1);
    assert!((s[EEF] - 0.05).abs() < 1e-6 && (s[EEF + 1] + 0.025).abs() < 1e-6);
    // Clipped to the target box.
    run(&mut s, [1.0, 0.0, 1.0, -1.0], 20);
    assert!((s[EEF] - EEF_HIGH.x).abs() < 1e-6 && (s[EEF + 2] - EEF_HIGH.z).abs() < 1e-6);
}

#[test]
fn the_solver_and_the_free_path_agree_in_free_space() {
    let start = state([0.0, 0.0, 0.1], [0.2, 0.2], [-0.2, 0.2], [0.2, -0.2]);
    let (mut fast, mut slow) = (start, start);
    let mut solver = Scene::new();
    solver.set_skip_free_steps(false);
    let mut scene = Scene::new();
    for k in 0..6 {
        let a = [0.3 * (k as f32).sin(), 0.5, -0.1, -1.0];
        assert!(!scene.step(&mut fast, &a, &Noise::default()).contact);
        solver.step(&mut slow, &a, &Noise::default());
    }
    for j in 0..NUM_VARIABLES {
        assert!(
            (fast[j] - slow[j]).abs() < 2e-4,
            "variable {j}: {} vs {}",
            fast[j],
            slow[j]
        );
    }
}

#[test]
fn the_gripper_cannot_pass_through_unm() {
    // Gripper low, left of unm, pushed right (+y) through it for 10 steps.
    let mut s = state([0.0, -0.15, 0.03], [0.25, 0.3], [0.0, 0.0], [-0.25, 0.3]);
    run(&mut s, [0.0, 1.0, 0.0, 1.0], 10);
    // The fingers' outer face stays on unm's near side.
    let reach = FINGER_GAP0 + FINGER_CLOSED + 2.0 * FINGER_HALF[1];
    assert!(
        s[EEF + 1] < -CUBE_HALF - reach + 0.01,
        "eef_y = {}",
        s[EEF + 1]
    );
    assert_eq!(&s[UNM..UNM + 3], &[0.0, 0.0, CUBE_HALF]);
}

#[test]
fn a_push_moves_mov_but_never_rand() {
    // Closed gripper low, behind mov (in -x), sweeping +x.
    let mut s = state([-0.1, 0.0, 0.03], [0.0, 0.0], [0.25, 0.35], [-0.25, 0.35]);
    run(&mut s, [1.0, 0.0, 0.0, 1.0], 4);
    assert!(s[MOV] > 0.04, "mov_x = {}", s[MOV]);
    assert!((s[MOV + 2] - CUBE_HALF).abs() < 2e-3);
    // The same push against rand: rand only follows its random walk (here: none).
    let mut s = state([-0.1, 0.0, 0.03], [0.25, 0.35], [-0.25, 0.35], [0.0, 0.0]);
    run(&mut s, [1.0, 0.0, 0.0, 1.0], 4);
    assert_eq!(&s[RAND..RAND + 3], &[0.0, 0.0, CUBE_HALF]);
    assert!(
        s[EEF] < 0.0,
        "the gripper is blocked by rand: eef_x = {}",
        s[EEF]
    );
}

#[test]
fn rand_pushes_mov() {
    let mut s = state([0.0, -0.3, 0.15], [0.0, 0.041], [0.25, 0.35], [0.0, 0.0]);
    let mut scene = Scene::new();
    let noise = Noise {
        rand: [0.0, 0.01],
        markers: [[0.0; 2]; 3],
    };
    for _ in 0..3 {
        scene.step(&mut s, &[0.0, 0.0, 0.0, -1.0], &noise);
    }
    assert!((s[RAND + 1] - 0.03).abs() < 1e-6);
    assert!(s[MOV + 1] > 0.07 - 0.002, "mov_y = {}", s[MOV + 1]);
}

#[test]
fn grasp_and_lift_carry_mov() {
    let mut s = state([0.1, 0.1, 0.025], [0.1, 0.105], [-0.2, -0.2], [0.2, -0.3]);
    let mut scene = Scene::new();
    for _ in 0..3 {
        scene.step(&mut s, &[0.0, 0.0, 0.0, 1.0], &Noise::default());
    }
    assert!(
        (s[GRIPPER_L] - (CUBE_HALF - FINGER_GAP0)).abs() < 1e-6,
        "closed on the cube"
    );
    assert_eq!(s[MOV + 1], s[EEF + 1], "centred between the fingers");
    for _ in 0..4 {
        assert!(
            scene
                .step(&mut s, &[0.0, 0.0, 1.0, 1.0], &Noise::default())
                .held
        );
    }
    assert!(s[MOV + 2] > 0.15, "lifted: mov_z = {}", s[MOV + 2]);
    // Opening drops it back onto the table.
    for _ in 0..8 {
        scene.step(&mut s, &[0.0, 0.0, 0.0, -1.0], &Noise::default());
    }
    assert!(
        (s[MOV + 2] - CUBE_HALF).abs() < 2e-3,
        "dropped: mov_z = {}",
        s[MOV + 2]
    );
}

#[test]
fn markers_move_nothing_and_walk_inside_their_range() {
    let base = state([0.0, 0.0, 0.03], [0.05, 0.0], [0.25, 0.35], [-0.25, 0.35]);
    let mut other = base;
    for at in MARKERS {
        other[at] = 0.0;
        other[at + 1] = 0.0;
    }
    let (mut a, mut b) = (base, other);
    run(&mut a, [1.0, 0.2, -0.3, 1.0], 3);
    run(&mut b, [1.0, 0.2, -0.3, 1.0], 3);
    assert_eq!(&a[..MARKERS[0]], &b[..MARKERS[0]]);
    let mut s = base;
    let noise = Noise {
        rand: [1.0, 1.0],
        markers: [[1.0, -1.0]; 3],
    };
    Scene::new().step(&mut s, &[0.0; 4], &noise);
    assert_eq!(s[MARKERS[0]], MARKER_HIGH.x);
    assert_eq!(s[MARKERS[0] + 1], MARKER_LOW.y);
    assert_eq!(&s[RAND..RAND + 2], &[OBJECT_HIGH.x, OBJECT_HIGH.y]);
}

#[test]
fn a_marker_outside_its_range_walks_unclipped() {
    // An out-of-distribution start (x far outside, y inside): x takes the plain step and stays
    // outside, y is clipped as before.
    let mut s = state([0.0, 0.0, 0.03], [0.05, 0.0], [0.25, 0.35], [-0.25, 0.35]);
    s[MARKERS[1]] = 2.5;
    s[MARKERS[1] + 1] = 0.45;
    let noise = Noise {
        rand: [0.0, 0.0],
        markers: [[0.0, 0.0], [-0.25, 0.25], [0.0, 0.0]],
    };
    Scene::new().step(&mut s, &[0.0; 4], &noise);
    assert_eq!(s[MARKERS[1]], 2.25);
    assert_eq!(s[MARKERS[1] + 1], MARKER_HIGH.y);
}

fn rollout(threads: usize, envs: usize, seed: u64) -> Vec<f32> {
    let mut env = TableTopEnv::new(envs, 40, 0.1, seed, Some(threads)).expect("valid");
    let mut obs = vec![0.0; envs * NUM_VARIABLES];
    let mut truncated = vec![false; envs];
    let mut out = Vec::new();
    for t in 0..100 {
        let actions: Vec<f32> = (0..envs * ACTION_DIM)
            .map(|k| (((k + 3 * t) * 2654435761) % 2000) as f32 / 1000.0 - 1.0)
            .collect();
        env.step(&actions, &mut obs, &mut truncated).expect("valid");
        out.extend_from_slice(&obs);
    }
    out
}

#[test]
fn results_do_not_depend_on_threads_or_batch_split() {
    let one = rollout(1, 130, 5);
    assert_eq!(one, rollout(2, 130, 5));
    assert_eq!(one, rollout(3, 130, 5));
    // Env i of a batch starts like env 0 of a batch seeded with seed + i.
    let d = NUM_VARIABLES;
    let env = TableTopEnv::new(130, 40, 0.1, 5, Some(1)).expect("valid");
    let alone = TableTopEnv::new(1, 40, 0.1, 5 + 77, Some(1)).expect("valid");
    assert_eq!(&env.states()[77 * d..78 * d], alone.states());
}

#[test]
fn set_state_and_snapshots_are_exact() {
    let mut env = TableTopEnv::new(3, 50, 0.1, 1, Some(2)).expect("valid");
    let mut obs = vec![0.0; 3 * NUM_VARIABLES];
    let mut truncated = vec![false; 3];
    let act = |t: usize| -> Vec<f32> {
        (0..3 * ACTION_DIM)
            .map(|k| (((k + t) * 7919) % 200) as f32 / 100.0 - 1.0)
            .collect()
    };
    for t in 0..30 {
        env.step(&act(t), &mut obs, &mut truncated).expect("valid");
    }
    let snap = env.snapshot();
    let mut later = Vec::new();
    for t in 30..90 {
        env.step(&act(t), &mut obs, &mut truncated).expect("valid");
        later.extend_from_slice(&obs);
    }
    let mut copy = TableTopEnv::new(3, 50, 0.1, 99, Some(1)).expect("valid");
    copy.restore(&snap).expect("same batch size");
    let mut again = Vec::new();
    for t in 30..90 {
        copy.step(&act(t), &mut obs, &mut truncated).expect("valid");
        again.extend_from_slice(&obs);
    }
    assert_eq!(later, again);
    // set_state round trip: observe returns the state that was set.
    let states: Vec<f32> = (0..3 * NUM_VARIABLES).map(|k| k as f32 * 1e-3).collect();
    copy.set_state(&states).expect("finite");
    copy.observe(&mut obs).expect("right size");
    assert_eq!(obs, states);
}

#[test]
fn bad_input_is_an_error_and_changes_nothing() {
    let mut env = TableTopEnv::new(2, 50, 0.1, 1, Some(1)).expect("valid");
    let before = env.states().to_vec();
    let mut obs = vec![0.0; 2 * NUM_VARIABLES];
    let mut truncated = vec![false; 2];
    let mut actions = vec![0.0; 8];
    actions[5] = f32::NAN;
    let err = env.step(&actions, &mut obs, &mut truncated).unwrap_err();
    assert!(err.to_string().contains("env 1"), "{err}");
    let err = env.step(&[0.0; 7], &mut obs, &mut truncated).unwrap_err();
    assert_eq!(
        err,
        TableTopError::Shape {
            name: "actions",
            expected: 8,
            got: 7
        }
    );
    let mut bad = before.clone();
    bad[NUM_VARIABLES + MOV] = f32::INFINITY;
    let err = env.set_state(&bad).unwrap_err();
    assert!(err.to_string().contains("mov_x"), "{err}");
    assert_eq!(env.states(), &before[..]);
    assert!(TableTopEnv::new(0, 50, 0.1, 0, None).is_err());
    assert!(TableTopEnv::new(1, 50, 0.9, 0, None).is_err());
    assert!(
        check(
            &CheckSettings {
                samples: 0,
                ..CheckSettings::default()
            },
            None
        )
        .is_err()
    );
}

#[test]
fn the_check_sees_nothing_outside_the_structural_graph() {
    let settings = CheckSettings {
        samples: 600,
        seed: 3,
        tolerance: 1e-5,
    };
    let result = check(&settings, Some(2)).expect("valid");
    assert_eq!(result.seen_outside(), vec![]);
    assert_eq!(
        result,
        check(&settings, Some(1)).expect("valid"),
        "thread count"
    );
    // The action and the end-effector drive the interacting group in most samples.
    let w = NUM_VARIABLES + 1;
    assert!(result.seen[EEF * w + NUM_VARIABLES] > 500);
    assert_eq!(result.structural, structural_graph());
}
