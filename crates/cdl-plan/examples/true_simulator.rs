//! CEM planning with the true simulator as the model, in the chemical environment's Match task:
//! `cargo run --release -p cdl-plan --example true_simulator -- [GRAPH] [B] [EPISODES]`
//! (defaults: collider 16 2).
//!
//! `B` envs of 5 objects and 5 colors must bring every object to its goal color (reward: the
//! fraction of objects matching). Each environment step plans with the paper's chemical
//! settings (horizon 3, 64 candidates, 32 elites, 5 rounds): the candidates of all `B` problems
//! are scored at once by a second batch of `B * 64` simulators put into the envs' current
//! states and goals, one rollout per candidate. The planner's episode reward is printed beside
//! that of uniformly random actions in the same envs (same seeds). `cargo test` runs it with the
//! default arguments.

use cdl_chemical::{ChemicalEnv, ChemicalError, Config, Cpt, Dag, Model};
use cdl_plan::{ActionSpace, Cem, CemConfig};

/// The planner's settings: the paper's for the chemical environment.
const ROUNDS: usize = 5;

/// Mean episode reward (summed over an episode, averaged over envs) of `policy` in `env`.
fn run_episodes(
    env: &mut ChemicalEnv,
    episodes: usize,
    mut policy: impl FnMut(&ChemicalEnv, &[f32], &mut [i64]) -> Result<(), Box<dyn std::error::Error>>,
) -> Result<f64, Box<dyn std::error::Error>> {
    let (b, d) = (env.num_envs(), env.obs_dim());
    let steps = episodes * env.config().episode_length as usize;
    let mut obs = vec![0.0f32; b * d];
    env.observe(&mut obs)?;
    let (mut reward, mut terminated, mut truncated) =
        (vec![0.0f64; b], vec![false; b], vec![false; b]);
    let mut actions = vec![0i64; b];
    let mut total = 0.0;
    for _ in 0..steps {
        policy(env, &obs, &mut actions)?;
        env.step(
            &actions,
            &mut obs,
            &mut reward,
            &mut terminated,
            &mut truncated,
        )?;
        total += reward.iter().sum::<f64>();
    }
    Ok(total / (b * episodes) as f64)
}

/// Scores every candidate of `cem` by one rollout in `sim`, from the states `obs` of the real
/// envs and with their goals; returns the candidates' summed rewards `[B, J]`.
fn score(
    cem: &Cem,
    sim: &mut ChemicalEnv,
    obs: &[f32],
    goals: &[i64],
) -> Result<Vec<f32>, ChemicalError> {
    let (b, j, l) = (
        cem.num_problems(),
        cem.config().candidates,
        cem.config().horizon,
    );
    let (d, n) = (obs.len() / b, goals.len() / b);
    // Simulator e * J + c starts from env e's state with env e's goal.
    let repeat = |rows: &[f32], width: usize| -> Vec<f32> {
        rows.chunks(width)
            .flat_map(|row| std::iter::repeat_n(row, j).flatten().copied())
            .collect()
    };
    sim.set_state(&repeat(obs, d))?;
    let sim_goals: Vec<i64> = goals
        .chunks(n)
        .flat_map(|row| std::iter::repeat_n(row, j).flatten().copied())
        .collect();
    sim.set_goals(&sim_goals)?;
    let candidates = cem.discrete_candidates(); // [B, J, L]
    let bj = b * j;
    let mut returns = vec![0.0f32; bj];
    let (mut next, mut reward) = (vec![0.0f32; bj * d], vec![0.0f64; bj]);
    let (mut terminated, mut truncated) = (vec![false; bj], vec![false; bj]);
    for t in 0..l {
        let actions: Vec<i64> = (0..bj).map(|i| candidates[i * l + t]).collect();
        sim.step(
            &actions,
            &mut next,
            &mut reward,
            &mut terminated,
            &mut truncated,
        )?;
        for (r, &x) in returns.iter_mut().zip(&reward) {
            *r += x as f32;
        }
    }
    Ok(returns)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let graph = args.get(1).map_or("collider", String::as_str);
    let number = |i: usize, default: usize| args.get(i).map_or(Ok(default), |s| s.parse());
    run(graph, number(2, 16)?, number(3, 2)?)
}

/// Plans in `b` envs over the DAG `graph` for `episodes` episodes, and with random actions.
fn run(graph: &str, b: usize, episodes: usize) -> Result<(), Box<dyn std::error::Error>> {
    let (n, c) = (5, 5);
    let model = Model::new(Dag::named(graph, n, 0)?, Cpt::random(n, c, 0))?;
    let config = CemConfig::new(3, 64, 32);
    let j = config.candidates;

    // Uniformly random actions, as the baseline.
    let mut env = ChemicalEnv::new(model.clone(), Config::default(), b, 0, None)?;
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let random = run_episodes(&mut env, episodes, |_, _, actions| {
        for a in actions.iter_mut() {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            *a = ((state >> 33) % (n * c) as u64) as i64;
        }
        Ok(())
    })?;

    // The CEM with the true simulator; the same envs and seeds.
    let mut env = ChemicalEnv::new(model.clone(), Config::default(), b, 0, None)?;
    let mut sim = ChemicalEnv::new(model, Config::default(), b * j, 1 << 32, None)?;
    let mut cem = Cem::new(ActionSpace::Discrete { n: n * c }, config, b, 0, 0)?;
    let planned = run_episodes(&mut env, episodes, |env, obs, actions| {
        let goals = env.goals();
        for _ in 0..ROUNDS {
            cem.sample();
            let returns = score(&cem, &mut sim, obs, &goals)?;
            cem.tell(&returns)?;
        }
        cem.act_discrete(actions)?;
        Ok(())
    })?;

    let length = Config::default().episode_length;
    println!(
        "{graph}{n}, {b} envs, {episodes} episode(s) of {length} steps: mean episode reward \
         {planned:.2} with the CEM over the true simulator, {random:.2} with random actions \
         (at most {length})"
    );
    assert!(
        planned > random,
        "planning with the true simulator beats random actions"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_example_runs_with_its_defaults() {
        super::run("collider", 16, 2).unwrap();
    }
}
