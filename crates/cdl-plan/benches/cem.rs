//! One CEM planning step from Rust, returns given (no model): `cargo bench -p cdl-plan`.
//!
//! The paper's sizes: chemical (50 discrete actions, horizon 3, 64 candidates, 32 elites,
//! 5 rounds) and manipulation (4-dimensional box actions, horizon 1, 128 candidates, 32 elites,
//! 10 rounds). One step is the rounds of `sample` + `tell` and one `act`, for `B` problems at
//! once on rayon's global pool (`RAYON_NUM_THREADS`). The counter is problems.

use cdl_plan::{ActionSpace, Cem, CemConfig};
use divan::{Bencher, counter::ItemsCount};

fn main() {
    divan::main();
}

const SIZES: [usize; 3] = [1, 64, 1024];

fn bench_step(bencher: Bencher, space: ActionSpace, config: CemConfig, b: usize, rounds: usize) {
    let j = config.candidates;
    let mut cem = Cem::new(space.clone(), config, b, 0, 0).unwrap();
    let returns: Vec<f32> = (0..b * j).map(|i| ((i * 7919) % 1000) as f32).collect();
    let discrete = matches!(space, ActionSpace::Discrete { .. });
    let (mut cont, mut disc) = (vec![0.0; b * space.width()], vec![0; b]);
    bencher.counter(ItemsCount::new(b)).bench_local(|| {
        for _ in 0..rounds {
            cem.sample();
            cem.tell(&returns).unwrap();
        }
        if discrete {
            cem.act_discrete(&mut disc).unwrap();
        } else {
            cem.act_continuous(&mut cont).unwrap();
        }
    });
}

/// Chemical sizes: categorical beliefs over 50 actions.
#[divan::bench(args = SIZES)]
fn chemical(bencher: Bencher, b: usize) {
    let space = ActionSpace::Discrete { n: 50 };
    bench_step(bencher, space, CemConfig::new(3, 64, 32), b, 5);
}

/// Manipulation sizes: Gaussian beliefs over 4-dimensional box actions.
#[divan::bench(args = SIZES)]
fn manipulation(bencher: Bencher, b: usize) {
    let space = ActionSpace::Continuous {
        low: vec![-1.0; 4],
        high: vec![1.0; 4],
    };
    bench_step(bencher, space, CemConfig::new(1, 128, 32), b, 10);
}
