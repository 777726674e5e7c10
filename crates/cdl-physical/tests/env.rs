//! The batched environment: seeding, thread-count independence, autoreset, errors, policies.

use cdl_physical::{
    Board, MoveCounts, NUM_DIRECTIONS, Outcome, PhysicalEnv, PhysicalError, Policy, StepOutput,
};

struct Buffers {
    obs: Vec<f32>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

impl Buffers {
    fn new(env: &PhysicalEnv) -> Buffers {
        let b = env.num_envs();
        Buffers {
            obs: vec![0.0; b * env.board().num_variables()],
            reward: vec![0.0; b],
            terminated: vec![false; b],
            truncated: vec![false; b],
        }
    }

    fn out(&mut self) -> StepOutput<'_> {
        StepOutput {
            obs: &mut self.obs,
            reward: &mut self.reward,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
        }
    }
}

fn make(b: usize, random: usize, seed: u64, threads: Option<usize>) -> PhysicalEnv {
    PhysicalEnv::new(
        Board::new(5, 5, 5, random, None).unwrap(),
        b,
        100,
        30,
        seed,
        threads,
    )
    .unwrap()
}

fn env(b: usize, random: usize) -> PhysicalEnv {
    make(b, random, 0, None)
}

/// Observations and rewards of `steps` scripted steps (the policy acts on the current states).
fn trajectory(env: &mut PhysicalEnv, steps: usize) -> (Vec<f32>, Vec<f64>, Vec<i64>) {
    let mut buf = Buffers::new(env);
    env.observe(&mut buf.obs).unwrap();
    let (mut obs, mut rewards, mut actions) = (buf.obs.clone(), vec![], vec![]);
    let mut a = vec![0i64; env.num_envs()];
    for _ in 0..steps {
        env.policy_actions(Policy::Scripted, &mut a).unwrap();
        env.step(&a, buf.out()).unwrap();
        obs.extend_from_slice(&buf.obs);
        rewards.extend_from_slice(&buf.reward);
        actions.extend_from_slice(&a);
    }
    (obs, rewards, actions)
}

#[test]
fn results_do_not_depend_on_threads_or_batch_size() {
    let one = trajectory(&mut make(600, 1, 3, Some(1)), 250);
    let two = trajectory(&mut make(600, 1, 3, Some(2)), 250);
    assert_eq!(one, two);
    // Env b of a batch built with seed s is seeded with s + b: its trajectory does not depend on
    // the batch it is in.
    let small = trajectory(&mut make(7, 1, 3, None), 250);
    let single = trajectory(&mut make(1, 1, 3 + 5, None), 250);
    let d = 12;
    for t in 0..=250 {
        assert_eq!(
            &small.0[t * 7 * d..(t + 1) * 7 * d],
            &one.0[t * 600 * d..t * 600 * d + 7 * d]
        );
        assert_eq!(
            &single.0[t * d..(t + 1) * d],
            &small.0[(t * 7 + 5) * d..(t * 7 + 6) * d]
        );
    }
    assert_ne!(
        trajectory(&mut make(7, 1, 4, None), 5).0,
        trajectory(&mut make(7, 1, 3, None), 5).0
    );
}

#[test]
fn reset_reseeds_and_masks() {
    let mut e = env(4, 1);
    let mut buf = Buffers::new(&e);
    let first = trajectory(&mut e, 30);
    e.reset(Some(&[0, 1, 2, 3]), None).unwrap();
    assert_eq!(
        trajectory(&mut e, 30),
        first,
        "reseeding with seed + i repeats the run"
    );
    e.observe(&mut buf.obs).unwrap();
    let before = buf.obs.clone();
    e.reset(None, Some(&[false, true, false, false])).unwrap();
    e.observe(&mut buf.obs).unwrap();
    assert_eq!(buf.obs[..12], before[..12]);
    assert_ne!(buf.obs[12..24], before[12..24]);
    assert_eq!(buf.obs[24..], before[24..]);
    assert!(matches!(
        e.reset(Some(&[1]), None),
        Err(PhysicalError::Shape {
            argument: "seeds",
            ..
        })
    ));
}

#[test]
fn next_step_autoreset() {
    let mut e = PhysicalEnv::new(Board::new(5, 5, 3, 0, None).unwrap(), 3, 4, 30, 0, None).unwrap();
    let mut buf = Buffers::new(&e);
    for t in 1..=4 {
        e.step(&[0, 0, 0], buf.out()).unwrap();
        assert_eq!(buf.truncated, vec![t == 4; 3]);
        assert_eq!(buf.terminated, vec![false; 3]);
    }
    let final_obs = buf.obs.clone();
    // The next step ignores the actions, resets and reports reward 0.
    e.step(&[1, 2, 3], buf.out()).unwrap();
    assert_eq!(buf.reward, vec![0.0; 3]);
    assert_eq!(buf.truncated, vec![false; 3]);
    assert_ne!(buf.obs, final_obs);
    assert_eq!(e.elapsed_steps(), &[0, 0, 0]);
    assert_eq!(e.move_counts().0.total(), 12, "reset steps are not moves");
}

#[test]
fn reward_and_success_follow_the_goal() {
    let mut e =
        PhysicalEnv::new(Board::new(5, 5, 2, 0, None).unwrap(), 1, 100, 30, 1, None).unwrap();
    let mut buf = Buffers::new(&e);
    e.set_goals(&[0, 0, 4, 4]).unwrap();
    e.set_state(&[0.0, 1.0, 2.0, 4.0]).unwrap();
    e.step(&[4], buf.out()).unwrap(); // object 0 moves -y onto its goal
    assert_eq!(buf.obs, vec![0.0, 0.0, 2.0, 4.0]);
    assert_eq!(buf.reward, vec![8.0 - 1.0]);
    assert_eq!(e.success(), &[false]);
    e.step(&[5 + 3], buf.out()).unwrap();
    e.step(&[5 + 3], buf.out()).unwrap();
    assert_eq!(buf.reward, vec![8.0]);
    assert_eq!(e.success(), &[true]);
    assert_eq!(
        buf.terminated,
        vec![false],
        "success does not end the episode"
    );
}

#[test]
fn goals_are_reachable_in_thirty_moves() {
    let e = env(500, 0);
    let mut buf = Buffers::new(&e);
    e.observe(&mut buf.obs).unwrap();
    let goal = e.goals();
    let mut moved = 0;
    for (s, g) in buf.obs.chunks(10).zip(goal.chunks(10)) {
        let l1: f32 = s.iter().zip(g).map(|(&a, &b)| (a - b as f32).abs()).sum();
        assert!(l1 <= 60.0, "30 moves shift cells by at most 60 in total");
        moved += (l1 > 0.0) as usize;
    }
    assert!(moved > 450);
}

#[test]
fn invalid_arguments_change_nothing() {
    let mut e = env(2, 0);
    let mut buf = Buffers::new(&e);
    e.observe(&mut buf.obs).unwrap();
    let (cells, steps) = (e.cells().to_vec(), e.elapsed_steps().to_vec());
    let err = e.step(&[0, 25], buf.out()).unwrap_err();
    assert_eq!(
        err,
        PhysicalError::Action {
            env: 1,
            action: 25,
            num_actions: 25
        }
    );
    assert!(err.to_string().contains("actions[1] = 25"));
    assert!(matches!(
        e.step(&[0], buf.out()),
        Err(PhysicalError::Shape {
            argument: "actions",
            ..
        })
    ));
    let mut bad = buf.obs.clone();
    bad[10 + 2] = bad[10];
    bad[10 + 3] = bad[10 + 1];
    let err = e.set_state(&bad).unwrap_err();
    assert!(
        matches!(
            err,
            PhysicalError::Overlap {
                env: 1,
                first: 0,
                second: 1,
                ..
            }
        ),
        "{err}"
    );
    let err = e
        .set_goals(&[0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 0, 0, 1, 1, 2, 2, 3, 3, 4, 5])
        .unwrap_err();
    assert!(err.to_string().contains("goal[1, 9] = 5"), "{err}");
    let err = e
        .set_goals(&[0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 0, 0, 1, 1, 2, 2, 3, 3, 1, 1])
        .unwrap_err();
    assert!(
        err.to_string()
            .starts_with("goal[1]: objects 1 and 4 share"),
        "{err}"
    );
    assert_eq!(e.cells(), cells);
    assert_eq!(e.elapsed_steps(), steps);
    assert!(PhysicalEnv::new(Board::new(5, 5, 5, 0, None).unwrap(), 0, 100, 30, 0, None).is_err());
    assert!(
        PhysicalEnv::new(
            Board::new(5, 5, 5, 0, None).unwrap(),
            1,
            100,
            30,
            0,
            Some(0)
        )
        .is_err()
    );
}

/// Counts of 100K transitions of `policy` on the default board.
fn counts(policy: Policy) -> MoveCounts {
    let mut e = env(1000, 0);
    let mut buf = Buffers::new(&e);
    let mut a = vec![0i64; 1000];
    for _ in 0..100 {
        e.policy_actions(policy, &mut a).unwrap();
        e.step(&a, buf.out()).unwrap();
    }
    e.move_counts().0
}

#[test]
fn scripted_policy_covers_interactions_better_than_uniform() {
    let scripted = counts(Policy::Scripted);
    let uniform = counts(Policy::Uniform);
    assert_eq!(scripted.total(), 100_000);
    for outcome in Outcome::ALL {
        assert!(scripted.get(outcome) > 500, "{outcome:?}: {scripted:?}");
    }
    assert!(
        scripted.pushes() > 2 * uniform.pushes(),
        "{scripted:?} vs {uniform:?}"
    );
    let interactions = |c: &MoveCounts| {
        c.pushes()
            + c.get(Outcome::BlockedHeavier)
            + c.get(Outcome::BlockedDouble)
            + c.get(Outcome::BlockedEdge)
    };
    assert!(interactions(&scripted) > 3 * interactions(&uniform));
}

/// Pearson chi-square statistic of `observed` counts against equal expected counts.
fn chi_square(observed: &[u64]) -> f64 {
    let total: u64 = observed.iter().sum();
    let expected = total as f64 / observed.len() as f64;
    observed
        .iter()
        .map(|&o| (o as f64 - expected).powi(2) / expected)
        .sum()
}

#[test]
fn uniform_actions_and_random_directions_are_uniform() {
    let mut e = make(2000, 1, 5, None);
    let mut buf = Buffers::new(&e);
    e.observe(&mut buf.obs).unwrap();
    let mut a = vec![0i64; 2000];
    let mut histogram = [0u64; 25];
    for _ in 0..10 {
        e.policy_actions(Policy::Uniform, &mut a).unwrap();
        a.iter().for_each(|&x| histogram[x as usize] += 1);
    }
    // 24 degrees of freedom: P(chi2 > 51.2) = 0.001.
    assert!(chi_square(&histogram) < 51.2, "{histogram:?}");
    // The random object picks each of the 5 directions equally often: check on free cells, where
    // a direction is told apart by the resulting displacement.
    let mut by_direction = [0u64; NUM_DIRECTIONS];
    for _ in 0..50 {
        let before = buf.obs.clone();
        e.step(&vec![0; 2000], buf.out()).unwrap();
        for (s, t) in before.chunks(12).zip(buf.obs.chunks(12)) {
            let (x, y) = (s[10], s[11]);
            let free = |cx: f32, cy: f32| (0..5).all(|k| (s[2 * k], s[2 * k + 1]) != (cx, cy));
            let all_free = x > 0.0
                && x < 4.0
                && y > 0.0
                && y < 4.0
                && [(x - 1.0, y), (x, y + 1.0), (x + 1.0, y), (x, y - 1.0)]
                    .iter()
                    .all(|&(cx, cy)| free(cx, cy));
            // The agent's action 0 keeps object 0 in place: only the random object moves.
            if !all_free {
                continue;
            }
            let (dx, dy) = (t[10] - x, t[11] - y);
            let direction = match (dx as i32, dy as i32) {
                (0, 0) => 0,
                (-1, 0) => 1,
                (0, 1) => 2,
                (1, 0) => 3,
                (0, -1) => 4,
                other => panic!("random object jumped by {other:?}"),
            };
            by_direction[direction] += 1;
        }
    }
    assert!(by_direction.iter().sum::<u64>() > 5000);
    // 4 degrees of freedom: P(chi2 > 18.47) = 0.001.
    assert!(chi_square(&by_direction) < 18.47, "{by_direction:?}");
}

#[test]
fn a_restored_snapshot_continues_exactly() {
    // Mid-episode, scripts running, move counts taken, with a random object.
    let mut a = make(300, 1, 4, Some(2));
    trajectory(&mut a, 137);
    let snapshot = a.snapshot();
    let mut b = make(300, 1, 77, Some(1));
    b.restore(&snapshot).unwrap();
    assert_eq!(b.snapshot(), snapshot);
    assert_eq!(trajectory(&mut a, 120), trajectory(&mut b, 120));
    assert_eq!(a.move_counts(), b.move_counts());
    let mut wrong = snapshot.clone();
    wrong.scripts[5] = [7, 0, 0, 0, 0, 0, 0];
    let err = b.restore(&wrong).unwrap_err().to_string();
    assert!(err.contains("script of env 5"), "{err}");
    wrong = snapshot.clone();
    wrong.cells[0] = 0x0909; // (9, 9) is off the 5 x 5 board
    assert!(
        b.restore(&wrong)
            .unwrap_err()
            .to_string()
            .contains("off the board")
    );
}
