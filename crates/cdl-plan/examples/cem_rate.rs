//! Planning steps per second of the CEM alone at the paper's sizes (returns given), one thread
//! and the default pool: `cargo run --release -p cdl-plan --example cem_rate`.

use std::time::Instant;

use cdl_plan::{ActionSpace, Cem, CemConfig};

fn time_steps(space: ActionSpace, config: CemConfig, b: usize, rounds: usize) -> f64 {
    let mut cem = Cem::new(space.clone(), config.clone(), b, 0, 0).unwrap();
    let returns: Vec<f32> = (0..b * config.candidates)
        .map(|i| ((i * 7919) % 1000) as f32)
        .collect();
    let w = space.width();
    let mut cont = vec![0.0; b * w];
    let mut disc = vec![0; b];
    let mut step = |cem: &mut Cem| {
        for _ in 0..rounds {
            cem.sample();
            cem.tell(&returns).unwrap();
        }
        if let ActionSpace::Discrete { .. } = space {
            cem.act_discrete(&mut disc).unwrap()
        } else {
            cem.act_continuous(&mut cont).unwrap()
        }
    };
    step(&mut cem);
    let reps = 20;
    let start = Instant::now();
    for _ in 0..reps {
        step(&mut cem);
    }
    start.elapsed().as_secs_f64() / reps as f64
}

fn sample_only(space: ActionSpace, config: CemConfig, b: usize) -> f64 {
    let mut cem = Cem::new(space, config, b, 0, 0).unwrap();
    cem.sample();
    let reps = 200;
    let start = Instant::now();
    for _ in 0..reps {
        cem.sample();
    }
    start.elapsed().as_secs_f64() / reps as f64
}

fn raw_normals() -> f64 {
    use rand::RngExt;
    use rand::SeedableRng;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
    let mut out = vec![0f32; 1 << 16];
    let start = Instant::now();
    for _ in 0..50 {
        for x in out.iter_mut() {
            *x = rng.sample(rand_distr::StandardNormal);
        }
    }
    std::hint::black_box(&out);
    start.elapsed().as_secs_f64() / (50.0 * 65536.0)
}

fn raw_uniforms() -> f64 {
    use rand::RngExt;
    use rand::SeedableRng;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
    let mut out = vec![0f32; 1 << 16];
    let start = Instant::now();
    for _ in 0..50 {
        for x in out.iter_mut() {
            *x = rng.random();
        }
    }
    std::hint::black_box(&out);
    start.elapsed().as_secs_f64() / (50.0 * 65536.0)
}

fn bulk_normals() -> f64 {
    let mut rng = cdl_plan::random::SplitMix64::new(1);
    let mut out = vec![0f32; 1 << 16];
    let start = Instant::now();
    for _ in 0..50 {
        cdl_plan::random::fill_standard_normal(&mut rng, &mut out);
    }
    std::hint::black_box(&out);
    start.elapsed().as_secs_f64() / (50.0 * 65536.0)
}

fn main() {
    println!(
        "raw Pcg64Mcg + StandardNormal: {:.1} ns a value",
        1e9 * raw_normals()
    );
    println!(
        "raw Pcg64Mcg uniform f32: {:.1} ns a value",
        1e9 * raw_uniforms()
    );
    println!(
        "the planner's bulk normals (cdl_plan::random, SplitMix64 + Box-Muller): {:.1} ns a value",
        1e9 * bulk_normals()
    );
    let chem = CemConfig::new(3, 64, 32);
    let manip = CemConfig::new(1, 128, 32);
    let boxed = ActionSpace::Continuous {
        low: vec![-1.0; 4],
        high: vec![1.0; 4],
    };
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let s = one.install(|| sample_only(boxed.clone(), manip.clone(), 64));
    let d = one.install(|| sample_only(ActionSpace::Discrete { n: 50 }, chem.clone(), 64));
    println!(
        "one sample() at B 64, 1 thread: manipulation {:.1} us ({:.1} ns a value), chemical {:.1} us ({:.1} ns a draw)",
        1e6 * s,
        1e9 * s / (64.0 * 128.0 * 4.0),
        1e6 * d,
        1e9 * d / (64.0 * 64.0 * 3.0)
    );
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for b in [1, 64, 1024] {
            let c =
                pool.install(|| time_steps(ActionSpace::Discrete { n: 50 }, chem.clone(), b, 5));
            let m = pool.install(|| time_steps(boxed.clone(), manip.clone(), b, 10));
            println!(
                "threads {threads} B {b:>5}: chemical {:.3} ms, manipulation {:.3} ms",
                1e3 * c,
                1e3 * m
            );
        }
    }
}
