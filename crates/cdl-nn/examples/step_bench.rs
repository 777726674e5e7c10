//! Times one fused CDL update (`FactoredNet::loss_and_gradients`) at the paper's chemical
//! collider10 sizes: `cargo run --release -p cdl-nn --example step_bench`.

use std::time::Instant;

use cdl_nn::{Dense, FactoredNet, Isa, PerInputLinear, Segments, Variable};

#[cfg(all(target_os = "linux", target_env = "gnu"))]
unsafe extern "C" {
    fn mallopt(param: i32, value: i32) -> i32;
}

/// The allocator settings of a training process (`cdl._alloc.keep_freed_memory`): freed blocks
/// are reused instead of being unmapped and faulted in again.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only changes glibc's allocator parameters (M_MMAP_THRESHOLD = -3,
    // M_TRIM_THRESHOLD = -1), before any thread starts.
    unsafe {
        mallopt(-3, 32 * 1024 * 1024);
        mallopt(-1, i32::MAX);
    }
}

fn main() {
    keep_freed_memory();
    let (objects, colors, actions, f, b, h, v) = (10usize, 5usize, 50usize, 64usize, 32, 3, 2);
    let mut variables = Vec::new();
    for _ in 0..objects {
        variables.push(Variable::Categorical { classes: colors });
        for _ in 0..2 {
            variables.push(Variable::Continuous {
                input_loc: 0.0,
                input_scale: 0.01,
                target_loc: 0.0,
                target_scale: 0.01,
            });
        }
    }
    let d = variables.len();
    let mut slot_start = vec![0usize];
    for var in &variables {
        let w = match var {
            Variable::Categorical { classes } => *classes,
            Variable::Continuous { .. } => 1,
        };
        slot_start.push(slot_start.last().unwrap() + w);
    }
    slot_start.push(slot_start.last().unwrap() + actions);
    let (k, s, j) = (*slot_start.last().unwrap(), d + 1, d);
    let mut seed = 1u64;
    let mut uniform = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    let w: Vec<f32> = (0..j * k * f).map(|_| uniform()).collect();
    let bias: Vec<f32> = (0..j * s * f).map(|_| uniform() * 0.1).collect();
    let widths = [f, 64, 32, colors];
    let layer_params: Vec<(Vec<f32>, Vec<f32>)> = widths
        .windows(2)
        .map(|p| {
            (
                (0..j * p[0] * p[1]).map(|_| uniform() * 0.2).collect(),
                (0..j * p[1]).map(|_| uniform() * 0.1).collect(),
            )
        })
        .collect();
    let layers = widths
        .windows(2)
        .zip(&layer_params)
        .map(|(p, (lw, lb))| Dense {
            w: lw,
            b: lb,
            inputs: p[0],
            outputs: p[1],
        })
        .collect();
    let state_slot: Vec<usize> = (0..d).collect();
    let net = FactoredNet {
        features: PerInputLinear {
            w: &w,
            b: &bias,
            slot_start: &slot_start,
            outputs: j,
            features: f,
        },
        layers,
        state_slot: &state_slot,
        variables: &variables,
        log_std_min: (0.001f32).ln(),
        log_std_span: 10f32.ln(),
        isa: Isa::detect(),
    };
    let states: Vec<f32> = (0..b * (h + 1) * d)
        .map(|p| match variables[p % d] {
            Variable::Categorical { .. } => (p % colors) as f32,
            Variable::Continuous { .. } => uniform() * 0.02,
        })
        .collect();
    let acts: Vec<i32> = (0..b * h).map(|p| (p % actions) as i32).collect();
    let n = v * b;
    let mask: Vec<bool> = (0..n * j * s).map(|p| p % 17 != 3).collect();
    let gumbel: Vec<f32> = (0..(h - 1) * j * colors * n).map(|_| uniform()).collect();
    let seg = Segments {
        batch: b,
        horizon: h,
        variants: v,
        states: &states,
        actions: &acts,
        mask: &mask,
        gumbel: &gumbel,
    };
    for _ in 0..5 {
        net.loss_and_gradients(&seg).unwrap();
    }
    // A digest of every bit of the loss and the gradients, to compare builds exactly.
    let r = net.loss_and_gradients(&seg).unwrap();
    let mut digest = 0xcbf2_9ce4_8422_2325u64;
    let mut mix = |bits: u64| digest = (digest ^ bits).wrapping_mul(0x0100_0000_01b3);
    r.nll.iter().for_each(|v| mix(v.to_bits()));
    let grads = [&r.features_w, &r.features_b]
        .into_iter()
        .chain(r.layers.iter().flat_map(|(w, b)| [w, b]));
    grads.flatten().for_each(|v| mix(u64::from(v.to_bits())));
    println!("digest of the loss and gradients: {digest:016x}");
    // Rounds of 20 updates; the fastest and the median round (this machine's speed drifts).
    let mut rounds: Vec<f64> = (0..15)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..20 {
                std::hint::black_box(net.loss_and_gradients(&seg).unwrap());
            }
            start.elapsed().as_secs_f64() / 20.0 * 1e3
        })
        .collect();
    rounds.sort_by(f64::total_cmp);
    println!(
        "d = {d}, N = {n}, H = {h}: {:.3} ms per update (fastest round), {:.3} ms (median)",
        rounds[0], rounds[7]
    );
}
