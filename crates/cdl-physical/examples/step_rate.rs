//! Engine-only step rate (no Python): `cargo run --release -p cdl-physical --example step_rate`.
//! Arguments: `[num_envs] [threads] [seconds]` (defaults 4096, 2, 2).

use std::time::Instant;

use cdl_physical::{Board, PhysicalEnv, Policy, StepOutput};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("an integer"))
        .collect();
    let b = args.first().copied().unwrap_or(4096);
    let threads = args.get(1).copied().unwrap_or(2);
    let seconds = args.get(2).copied().unwrap_or(2) as f64;
    let board = Board::new(5, 5, 5, 0, None).expect("default board");
    let mut env = PhysicalEnv::new(board, b, 100, 30, 0, Some(threads)).expect("valid env");
    let mut actions = vec![0i64; 16 * b];
    for chunk in actions.chunks_mut(b) {
        env.policy_actions(Policy::Scripted, chunk)
            .expect("buffer of B actions");
    }
    let (mut obs, mut reward) = (vec![0f32; b * 10], vec![0f64; b]);
    let (mut terminated, mut truncated) = (vec![false; b], vec![false; b]);
    let (mut steps, start) = (0usize, Instant::now());
    while start.elapsed().as_secs_f64() < seconds {
        for a in actions.chunks(b) {
            let out = StepOutput {
                obs: &mut obs,
                reward: &mut reward,
                terminated: &mut terminated,
                truncated: &mut truncated,
            };
            env.step(a, out).expect("valid actions");
        }
        steps += 16 * b;
    }
    let rate = steps as f64 / start.elapsed().as_secs_f64();
    println!("B={b} threads={threads}: {rate:.0} env-steps/s");
}
