use cdl_chemical::{ChemicalEnv, Config, Cpt, Dag, Model};
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let graph = args.get(1).map(String::as_str).unwrap_or("full");
    let b: usize = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(4096);
    let threads: usize = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(1);
    let (n, c) = (10, 5);
    let model = Model::new(Dag::named(graph, n, 0).unwrap(), Cpt::random(n, c, 0)).unwrap();
    let mut env = ChemicalEnv::new(model, Config::default(), b, 0, Some(threads)).unwrap();
    let total: usize = args.get(4).map(|s| s.parse().unwrap()).unwrap_or(4_000_000);
    let steps = (total / b).max(10);
    let actions: Vec<i64> = (0..steps * b)
        .map(|i| ((i as u64 * 2654435761) % 50) as i64)
        .collect();
    let mut obs = vec![0.0; b * 30];
    let mut r = vec![0.0; b];
    let mut te = vec![false; b];
    let mut tr = vec![false; b];
    let start = Instant::now();
    for t in 0..steps {
        env.step(
            &actions[t * b..(t + 1) * b],
            &mut obs,
            &mut r,
            &mut te,
            &mut tr,
        )
        .unwrap();
    }
    let dt = start.elapsed().as_secs_f64();
    println!(
        "{graph} B={b} threads={threads}: {:.0} env-steps/s, {:.1} ns/env-step",
        (steps * b) as f64 / dt,
        dt / (steps * b) as f64 * 1e9
    );
}
