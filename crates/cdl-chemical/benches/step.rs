//! One batched step of the chemical engine, from Rust: `cargo bench -p cdl-chemical`.
//!
//! 10 objects, 5 colors, the `full` graph (the slowest family) and the collider; `B` envs per
//! step, autoreset every 50 steps included (with its reset and 10-intervention goal). Actions
//! are fixed pseudo-random interventions drawn outside the timing. The counter is env-steps.

use cdl_chemical::{ChemicalEnv, Config, Cpt, Dag, Model};
use divan::{Bencher, counter::ItemsCount};

fn main() {
    divan::main();
}

const SIZES: [usize; 3] = [1, 256, 4096];

fn bench_step(bencher: Bencher, graph: &str, b: usize, threads: usize) {
    let (n, c) = (10, 5);
    let model = Model::new(Dag::named(graph, n, 0).unwrap(), Cpt::random(n, c, 0)).unwrap();
    let mut env = ChemicalEnv::new(model, Config::default(), b, 0, Some(threads)).unwrap();
    let rounds = 16;
    let actions: Vec<i64> = (0..rounds * b)
        .map(|i| ((i as u64).wrapping_mul(2_654_435_761) % (n * c) as u64) as i64)
        .collect();
    let (mut obs, mut reward) = (vec![0.0; b * 3 * n], vec![0.0; b]);
    let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
    let mut t = 0;
    bencher.counter(ItemsCount::new(b)).bench_local(|| {
        let a = &actions[(t % rounds) * b..(t % rounds + 1) * b];
        t += 1;
        env.step(a, &mut obs, &mut reward, &mut terminated, &mut truncated)
            .unwrap();
    });
}

/// full10 on one thread.
#[divan::bench(args = SIZES)]
fn full10_1_thread(bencher: Bencher, b: usize) {
    bench_step(bencher, "full", b, 1);
}

/// full10 on two threads.
#[divan::bench(args = SIZES)]
fn full10_2_threads(bencher: Bencher, b: usize) {
    bench_step(bencher, "full", b, 2);
}

/// collider10 on two threads.
#[divan::bench(args = SIZES)]
fn collider10_2_threads(bencher: Bencher, b: usize) {
    bench_step(bencher, "collider", b, 2);
}
