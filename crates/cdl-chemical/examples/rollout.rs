//! A batched chemical rollout checked against the exact ground truth:
//! `cargo run --release -p cdl-chemical --example rollout -- [GRAPH] [B] [STEPS]` (defaults:
//! chain 256 200).
//!
//! Steps `B` envs of 5 objects and 5 colors with uniformly random interventions, then prints
//! the exact one-step ground-truth graph (row = effect, column = cause, last column = the
//! action) and its partition by `cdl-graph`, and compares the rollout with the mechanism: an
//! intervention on object `k` may change the colors of `k` and its DAG descendants and of no
//! other object, so every color change seen is checked against the DAG, and the share of
//! transitions in which each object changes is printed per intervened object. `cargo test` runs
//! it with the default arguments.

use cdl_chemical::{ChemicalEnv, Config, Cpt, Dag, Model};
use cdl_graph::CausalGraph;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let graph = args.get(1).map_or("chain", String::as_str);
    let number = |i: usize, default: usize| args.get(i).map_or(Ok(default), |s| s.parse());
    run(graph, number(2, 256)?, number(3, 200)?)
}

/// Rolls out `b` envs over the DAG `graph` for `steps` steps and checks them (see above).
fn run(graph: &str, b: usize, steps: usize) -> Result<(), Box<dyn std::error::Error>> {
    let (n, c) = (5, 5);
    let dag = Dag::named(graph, n, 0)?;
    let model = Model::new(dag.clone(), Cpt::random(n, c, 0))?;
    let mut env = ChemicalEnv::new(model, Config::default(), b, 0, None)?;
    let d = env.obs_dim();

    // The exact ground truth, (d, d + 1), and what cdl-graph makes of it.
    let truth = CausalGraph::from_dense(d, d + 1, &dag.ground_truth_graph())?;
    println!("{graph}{n}: one-step color graph (row = effect color, column = cause color, a)");
    for j in 0..n {
        let row: String = (0..n)
            .map(|i| truth.has_edge(3 * j, 3 * i))
            .chain([truth.has_edge(3 * j, d)])
            .map(|e| if e { " x" } else { " ." })
            .collect();
        println!("  color {j}:{row}");
    }
    let p = truth.partition();
    println!(
        "partition of the {d} variables: {} controllable (the colors), {} action-relevant, {} \
         action-irrelevant (the positions)",
        p.controllable.len(),
        p.action_relevant.len(),
        p.action_irrelevant.len()
    );

    // Roll out with uniformly random interventions; count color changes per intervened object.
    let mut obs = vec![0.0f32; b * d];
    env.observe(&mut obs)?;
    let (mut next, mut reward) = (vec![0.0f32; b * d], vec![0.0f64; b]);
    let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
    let (mut changed, mut interventions) = (vec![0u64; n * n], vec![0u64; n]);
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut actions = vec![0i64; b];
    for _ in 0..steps {
        for a in actions.iter_mut() {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            *a = ((state >> 33) % (n * c) as u64) as i64;
        }
        let resets = truncated.clone(); // these envs reset now and ignore their action
        env.step(
            &actions,
            &mut next,
            &mut reward,
            &mut terminated,
            &mut truncated,
        )?;
        for e in (0..b).filter(|&e| !resets[e]) {
            let k = actions[e] as usize / c;
            interventions[k] += 1;
            for j in 0..n {
                if obs[e * d + 3 * j] != next[e * d + 3 * j] {
                    let reachable = j == k || dag.descendants(k).contains(&j);
                    assert!(reachable, "color {j} changed under an intervention on {k}");
                    changed[k * n + j] += 1;
                }
            }
        }
        std::mem::swap(&mut obs, &mut next);
    }
    println!("\nshare of transitions in which color j changed, by intervened object k:");
    for k in 0..n {
        let row: String = (0..n)
            .map(|j| {
                format!(
                    " {:5.3}",
                    changed[k * n + j] as f64 / interventions[k] as f64
                )
            })
            .collect();
        println!("  k = {k}:{row}   (descendants {:?})", dag.descendants(k));
    }
    let total: u64 = interventions.iter().sum();
    println!("\n{total} transitions of {b} envs: every color change is explained by the DAG");
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_example_runs_with_its_defaults() {
        super::run("chain", 256, 200).unwrap();
    }
}
