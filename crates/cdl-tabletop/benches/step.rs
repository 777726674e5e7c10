//! Step of a batch of table-top scenes under random actions.

use cdl_tabletop::{TableTopEnv, layout};

fn main() {
    divan::main();
}

#[divan::bench(args = [1, 256])]
fn step(bencher: divan::Bencher, envs: usize) {
    let mut env = TableTopEnv::new(envs, 250, 0.1, 0, Some(1)).expect("valid settings");
    let mut obs = vec![0.0; envs * layout::NUM_VARIABLES];
    let mut truncated = vec![false; envs];
    let actions: Vec<f32> = (0..envs * layout::ACTION_DIM)
        .map(|k| ((k * 7919) % 200) as f32 / 100.0 - 1.0)
        .collect();
    bencher.bench_local(|| env.step(&actions, &mut obs, &mut truncated).expect("valid"));
}
