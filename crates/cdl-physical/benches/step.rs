//! The physical engine from Rust: `cargo bench -p cdl-physical`.
//!
//! One batched step of the default board (5 x 5, 5 objects), autoreset every 100 steps
//! included, with scripted-policy actions computed outside the timing (the counter is
//! env-steps); and the exact ground truth of the default board with pruning (159,390,000
//! placement-action pairs).

use cdl_physical::{Board, PhysicalEnv, Policy, StepOutput, TruthMethod, ground_truth};
use divan::{Bencher, counter::ItemsCount};

fn main() {
    divan::main();
}

const SIZES: [usize; 3] = [1, 256, 4096];

fn bench_step(bencher: Bencher, b: usize, threads: usize) {
    let board = Board::new(5, 5, 5, 0, None).unwrap();
    let mut env = PhysicalEnv::new(board, b, 100, 30, 0, Some(threads)).unwrap();
    let rounds = 16;
    let mut actions = vec![0i64; rounds * b];
    for chunk in actions.chunks_mut(b) {
        env.policy_actions(Policy::Scripted, chunk).unwrap();
    }
    let (mut obs, mut reward) = (vec![0f32; b * 10], vec![0f64; b]);
    let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
    let mut t = 0;
    bencher.counter(ItemsCount::new(b)).bench_local(|| {
        let a = &actions[(t % rounds) * b..(t % rounds + 1) * b];
        t += 1;
        let out = StepOutput {
            obs: &mut obs,
            reward: &mut reward,
            terminated: &mut terminated,
            truncated: &mut truncated,
        };
        env.step(a, out).unwrap();
    });
}

/// Steps on one thread.
#[divan::bench(args = SIZES)]
fn step_1_thread(bencher: Bencher, b: usize) {
    bench_step(bencher, b, 1);
}

/// Steps on two threads.
#[divan::bench(args = SIZES)]
fn step_2_threads(bencher: Bencher, b: usize) {
    bench_step(bencher, b, 2);
}

/// The exact ground truth of the default board, with pruning (rayon's global pool).
#[divan::bench(sample_count = 10)]
fn exact_ground_truth(bencher: Bencher) {
    let board = Board::new(5, 5, 5, 0, None).unwrap();
    bencher.bench_local(|| ground_truth(&board, TruthMethod::Exact, true));
}
