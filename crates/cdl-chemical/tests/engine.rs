//! Both batched engines through the one `BatchedEngine` trait: the same contract for state,
//! goals, steps and errors.

use cdl_chemical::{ChemicalEnv, Config, Cpt, Dag, Model};
use cdl_engine::{BatchedEngine, StepOutput};
use cdl_physical::{Board, PhysicalEnv};

fn contract<E: BatchedEngine>(env: &mut E, actions: &[i64]) {
    let (b, d, g) = (env.num_envs(), env.num_variables(), env.goal_size());
    let mut obs = vec![0.0; b * d];
    env.observe(&mut obs).unwrap();
    // set_state puts every env into the given state and starts a fresh episode there.
    let mut other = obs.clone();
    other.rotate_left(d); // env i takes env i + 1's state
    env.set_state(&other).unwrap();
    let mut seen = vec![0.0; b * d];
    env.observe(&mut seen).unwrap();
    assert_eq!(seen, other);
    assert_eq!(env.elapsed_steps(), vec![0; b]);
    // Goals round-trip.
    let goals = env.goals();
    assert_eq!(goals.len(), b * g);
    let mut swapped = goals.clone();
    swapped.rotate_left(g);
    env.set_goals(&swapped).unwrap();
    assert_eq!(env.goals(), swapped);
    // A step advances every episode; wrong sizes are errors that name the buffer.
    let (mut reward, mut terminated, mut truncated) =
        (vec![0.0; b], vec![false; b], vec![false; b]);
    let out = StepOutput {
        obs: &mut seen,
        reward: &mut reward,
        terminated: &mut terminated,
        truncated: &mut truncated,
    };
    env.step(actions, out).unwrap();
    assert_eq!(env.elapsed_steps(), vec![1; b]);
    let short = StepOutput {
        obs: &mut obs[..d],
        reward: &mut reward,
        terminated: &mut terminated,
        truncated: &mut truncated,
    };
    assert!(
        env.step(actions, short)
            .unwrap_err()
            .to_string()
            .contains("obs")
    );
    assert!(
        env.set_goals(&goals[1..])
            .unwrap_err()
            .to_string()
            .contains("goal")
    );
    // A seeded reset of all envs is reproducible.
    let seeds: Vec<u64> = (0..b as u64).collect();
    env.reset(Some(&seeds), None).unwrap();
    env.observe(&mut obs).unwrap();
    env.reset(Some(&seeds), None).unwrap();
    env.observe(&mut seen).unwrap();
    assert_eq!(obs, seen);
}

#[test]
fn both_engines_keep_the_batched_engine_contract() {
    let model = Model::new(Dag::named("collider", 4, 0).unwrap(), Cpt::random(4, 3, 0)).unwrap();
    let mut chemical = ChemicalEnv::new(model, Config::default(), 5, 0, Some(1)).unwrap();
    contract(&mut chemical, &[0, 1, 2, 3, 4]);
    let board = Board::new(5, 5, 3, 0, None).unwrap();
    let mut physical = PhysicalEnv::new(board, 5, 20, 5, 0, Some(1)).unwrap();
    contract(&mut physical, &[0, 1, 2, 3, 4]);
}
