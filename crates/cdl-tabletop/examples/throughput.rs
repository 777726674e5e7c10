//! Env-steps per second of a batch under uniformly random actions, and the share of steps that
//! needed the contact solver. `cargo run --release -p cdl-tabletop --example throughput [B] [steps]`

use std::time::Instant;

use cdl_tabletop::{Scene, TableTopEnv, draw_noise, layout, reset_state};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("a number"))
        .collect();
    let (b, steps) = (
        args.first().copied().unwrap_or(4096),
        args.get(1).copied().unwrap_or(50),
    );
    let mut env = TableTopEnv::new(b, 250, 0.1, 0, None).expect("valid settings");
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let actions: Vec<Vec<f32>> = (0..steps)
        .map(|_| {
            (0..b * layout::ACTION_DIM)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect()
        })
        .collect();
    let mut obs = vec![0.0; b * layout::NUM_VARIABLES];
    let mut truncated = vec![false; b];
    let start = Instant::now();
    for a in &actions {
        env.step(a, &mut obs, &mut truncated).expect("valid");
    }
    let rate = (b * steps) as f64 / start.elapsed().as_secs_f64();
    println!("B = {b}: {rate:.0} env-steps/s");
    // Contact share on one scene.
    let mut scene = Scene::new();
    let mut state = [0f32; layout::NUM_VARIABLES];
    reset_state(&mut rng, 0.1, &mut state);
    let (mut contact, n) = (0, 20_000);
    let t = Instant::now();
    for k in 0..n {
        if k % 250 == 0 {
            reset_state(&mut rng, 0.1, &mut state);
        }
        let a: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
        let noise = draw_noise(&mut rng);
        contact += scene.step(&mut state, &a, &noise).contact as usize;
    }
    println!(
        "one scene: {:.2} us per step, {:.1}% contact steps",
        t.elapsed().as_secs_f64() * 1e6 / n as f64,
        100.0 * contact as f64 / n as f64
    );
}
