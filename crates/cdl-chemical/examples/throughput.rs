//! Engine-only step rate, without Python: `B` envs of 10 objects and 5 colors, autoreset
//! included, uniform-ish fixed actions.
//!
//! `cargo run --release -p cdl-chemical --example throughput -- [GRAPH] [B] [THREADS] [STEPS]`
//! (defaults: full 4096 1 4000000; STEPS counts env steps).

use std::time::Instant;

use cdl_chemical::{ChemicalEnv, Config, Cpt, Dag, Model};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, default: usize| {
        args.get(i)
            .map_or(default, |s| s.parse().expect("a number"))
    };
    let graph = args.get(1).map_or("full", String::as_str);
    let (b, threads, total) = (arg(2, 4096), arg(3, 1), arg(4, 4_000_000));
    let (n, c) = (10, 5);
    let model = Model::new(Dag::named(graph, n, 0).unwrap(), Cpt::random(n, c, 0)).unwrap();
    let mut env = ChemicalEnv::new(model, Config::default(), b, 0, Some(threads)).unwrap();
    let steps = (total / b).max(10);
    let actions: Vec<i64> = (0..steps * b)
        .map(|i| ((i as u64).wrapping_mul(2_654_435_761) % (n * c) as u64) as i64)
        .collect();
    let (mut obs, mut reward) = (vec![0.0; b * 3 * n], vec![0.0; b]);
    let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
    let start = Instant::now();
    for t in 0..steps {
        let a = &actions[t * b..(t + 1) * b];
        env.step(a, &mut obs, &mut reward, &mut terminated, &mut truncated)
            .unwrap();
    }
    let seconds = start.elapsed().as_secs_f64();
    let env_steps = (steps * b) as f64;
    println!(
        "{graph} B={b} threads={threads}: {:.0} env-steps/s, {:.1} ns per env step",
        env_steps / seconds,
        1e9 * seconds / env_steps
    );
}
