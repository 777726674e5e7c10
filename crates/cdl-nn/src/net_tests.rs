use std::cell::Cell;
use std::process::Command;

use super::*;
use crate::backward::{DX_LANES, RouteTables, dx_masks};
use crate::isa::{Check, Simd, check_every_set};
use crate::{NnError, PerInputLinear};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// Owned parameters and inputs of one update; `net()` / `segments()` borrow them.
struct Problem {
    variables: Vec<Variable>,
    slot_start: Vec<usize>,
    state_slot: Vec<usize>,
    w: Vec<f32>,
    b: Vec<f32>,
    layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    states: Vec<f32>,
    actions: Vec<i32>,
    mask: Vec<bool>,
    gumbel: Vec<f32>,
    batch: usize,
    horizon: usize,
    variants: usize,
    f: usize,
}

/// A random problem over `variables`, the action slot placed at `action_at`, `widths` of the
/// MLP after the `f` features.
fn problem(seed: u64, variables: Vec<Variable>, action_at: usize, horizon: usize) -> Problem {
    problem_sized(seed, variables, action_at, horizon, 6, 5)
}

/// [`problem`] with `f` features and `batch` segments.
fn problem_sized(
    seed: u64,
    variables: Vec<Variable>,
    action_at: usize,
    horizon: usize,
    f: usize,
    batch: usize,
) -> Problem {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let (d, actions, variants) = (variables.len(), 4usize, 2usize);
    let s = d + 1;
    // Slot order: the variables in order with the action inserted at `action_at`.
    let mut state_slot = Vec::with_capacity(d);
    let mut widths = Vec::with_capacity(s);
    for (i, var) in variables.iter().enumerate() {
        if i == action_at {
            widths.push(actions);
        }
        state_slot.push(widths.len());
        widths.push(var.width());
    }
    if action_at >= d {
        widths.push(actions);
    }
    let mut slot_start = vec![0];
    for w in &widths {
        slot_start.push(slot_start.last().unwrap() + w);
    }
    let k = *slot_start.last().unwrap();
    let mut uniform = |scale: f32, n: usize| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-scale..scale)).collect()
    };
    let w = uniform(1.0, d * k * f);
    let b = uniform(0.5, d * s * f);
    let out = variables.iter().map(Variable::outputs).max().unwrap();
    let dims = [f, 7, out];
    let layers = dims
        .windows(2)
        .map(|p| {
            (
                uniform(0.6, d * p[1] * p[0]),
                uniform(0.3, d * p[1]),
                p[0],
                p[1],
            )
        })
        .collect();
    let classes = variables
        .iter()
        .map(|v| match v {
            Variable::Categorical { classes } => *classes,
            Variable::Continuous { .. } => 1,
        })
        .max()
        .unwrap();
    let gumbel = uniform(1.0, (horizon - 1) * d * classes * variants * batch);
    let mut rng = Pcg64Mcg::seed_from_u64(seed + 1);
    let states = (0..batch * (horizon + 1) * d)
        .map(|p| match variables[p % d] {
            Variable::Categorical { classes } => rng.random_range(0..classes) as f32,
            Variable::Continuous { input_loc, .. } => input_loc + rng.random_range(-1.0..1.0),
        })
        .collect();
    let actions_v = (0..batch * horizon)
        .map(|_| rng.random_range(0..actions as i32))
        .collect();
    let mut mask: Vec<bool> = (0..variants * batch * d * s)
        .map(|_| rng.random_bool(0.75))
        .collect();
    for row in mask.chunks_mut(s) {
        row[rng.random_range(0..s)] = true;
    }
    Problem {
        variables,
        slot_start,
        state_slot,
        w,
        b,
        layers,
        states,
        actions: actions_v,
        mask,
        gumbel,
        batch,
        horizon,
        variants,
        f,
    }
}

impl Problem {
    fn net(&self) -> FactoredNet<'_> {
        FactoredNet {
            features: PerInputLinear {
                w: &self.w,
                b: &self.b,
                slot_start: &self.slot_start,
                outputs: self.variables.len(),
                features: self.f,
            },
            layers: self
                .layers
                .iter()
                .map(|(w, b, inputs, outputs)| Dense {
                    w,
                    b,
                    inputs: *inputs,
                    outputs: *outputs,
                })
                .collect(),
            state_slot: &self.state_slot,
            variables: &self.variables,
            log_std_min: -1.0,
            log_std_span: 1.5,
            isa: Isa::detect(),
        }
    }

    fn segments(&self) -> Segments<'_> {
        Segments {
            batch: self.batch,
            horizon: self.horizon,
            variants: self.variants,
            states: &self.states,
            actions: &self.actions,
            mask: &self.mask,
            gumbel: &self.gumbel,
        }
    }

    fn loss(&self) -> f64 {
        let r = self.net().loss_and_gradients(&self.segments()).unwrap();
        r.nll.iter().sum()
    }
}

fn continuous(loc: f32, scale: f32) -> Variable {
    Variable::Continuous {
        input_loc: loc,
        input_scale: scale,
        target_loc: loc + 0.5,
        target_scale: 0.7 * scale,
    }
}

/// Central finite differences of the loss against the analytic gradient, on `picks` random
/// entries of every parameter array. The loss must be smooth in the parameters near the point
/// (no Gumbel sample fed back), which holds for categorical variables at `H = 1` and for
/// continuous ones at any `H`.
fn check_gradients(mut p: Problem, seed: u64) {
    let grads = p.net().loss_and_gradients(&p.segments()).unwrap();
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let eps = 2e-3f32;
    let mut checked = 0;
    let mut differences = |p: &mut Problem, which: usize, grad: &[f32]| {
        for _ in 0..12 {
            let at = rng.random_range(0..grad.len());
            fn param(p: &mut Problem, which: usize, at: usize) -> &mut f32 {
                match which {
                    0 => &mut p.w[at],
                    1 => &mut p.b[at],
                    l => {
                        let layer = &mut p.layers[(l - 2) / 2];
                        if l % 2 == 0 {
                            &mut layer.0[at]
                        } else {
                            &mut layer.1[at]
                        }
                    }
                }
            }
            let v = *param(p, which, at);
            *param(p, which, at) = v + eps;
            let up = p.loss();
            *param(p, which, at) = v - eps;
            let down = p.loss();
            *param(p, which, at) = v;
            let numeric = (up - down) / (2.0 * f64::from(eps));
            let analytic = f64::from(grad[at]);
            assert!(
                (numeric - analytic).abs() <= 2e-3 + 2e-2 * analytic.abs(),
                "parameter array {which}, entry {at}: numeric {numeric}, analytic {analytic}"
            );
            checked += 1;
        }
    };
    differences(&mut p, 0, &grads.features_w);
    differences(&mut p, 1, &grads.features_b);
    for (l, (gw, gb)) in grads.layers.iter().enumerate() {
        differences(&mut p, 2 + 2 * l, gw);
        differences(&mut p, 3 + 2 * l, gb);
    }
    assert_eq!(checked, 12 * (2 + 2 * grads.layers.len()));
}

#[test]
fn gradients_match_finite_differences_one_step() {
    let vars = vec![
        Variable::Categorical { classes: 3 },
        continuous(2.0, 0.5),
        Variable::Categorical { classes: 4 },
        continuous(-1.0, 2.0),
    ];
    check_gradients(problem(1, vars, 1, 1), 10);
}

#[test]
fn gradients_match_finite_differences_through_fed_back_means() {
    // Continuous predictions are fed back as their (standardised) means: the rollout is smooth,
    // so the input gradient path through three steps is checked too.
    let vars = vec![
        continuous(2.0, 0.5),
        continuous(-1.0, 2.0),
        continuous(0.0, 1.0),
    ];
    check_gradients(problem(2, vars, 3, 3), 20);
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let vars = vec![
        Variable::Categorical { classes: 3 },
        continuous(2.0, 0.5),
        Variable::Categorical { classes: 5 },
    ];
    let p = problem(3, vars, 0, 3);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| p.net().loss_and_gradients(&p.segments()).unwrap())
    };
    assert_eq!(run(1), run(3));
}

thread_local! {
    /// Set by a test to make [`FactoredNet::loss_and_gradients`] on this thread take the
    /// routing and input-gradient loops of CPUs without AVX-512.
    pub(crate) static PORTABLE_ROUTING: Cell<bool> = const { Cell::new(false) };
}

#[test]
fn avx512_routing_gives_the_portable_results_bitwise() {
    if Isa::detect() < Isa::Avx512 {
        return;
    }
    let vars = vec![
        Variable::Categorical { classes: 3 },
        continuous(2.0, 0.5),
        Variable::Categorical { classes: 5 },
        continuous(-1.0, 2.0),
    ];
    let p = problem(5, vars, 2, 3);
    let run = |portable: bool| {
        PORTABLE_ROUTING.with(|flag| flag.set(portable));
        let result = p.net().loss_and_gradients(&p.segments()).unwrap();
        PORTABLE_ROUTING.with(|flag| flag.set(false));
        result
    };
    let bits = |r: &StepResult| {
        let mut all: Vec<u64> = r.nll.iter().map(|v| v.to_bits()).collect();
        let grads = [&r.features_w, &r.features_b]
            .into_iter()
            .chain(r.layers.iter().flat_map(|(w, b)| [w, b]));
        all.extend(grads.flatten().map(|v| u64::from(v.to_bits())));
        all
    };
    let (fast, portable) = (run(false), run(true));
    assert!(fast.features_w.iter().any(|&g| g != 0.0));
    assert_eq!(bits(&fast), bits(&portable));
}

#[test]
fn fed_back_samples_follow_the_gumbel_noise() {
    // With overwhelming noise on one class, every fed-back sample is that class, so the loss
    // of step 2 does not depend on the step-1 logits' own preference: changing the noise on the
    // other classes only (still dominated) leaves every result equal.
    let vars = vec![Variable::Categorical { classes: 3 }, continuous(0.0, 1.0)];
    let mut p = problem(4, vars, 2, 2);
    let (d, c, n) = (2, 3, p.variants * p.batch);
    for (i, g) in p.gumbel.iter_mut().enumerate() {
        let class = (i / n) % c;
        let j = (i / (n * c)) % d;
        *g = if j == 0 && class == 1 { 1e4 } else { 0.0 };
    }
    let a = p.net().loss_and_gradients(&p.segments()).unwrap();
    for (i, g) in p.gumbel.iter_mut().enumerate() {
        if (i / n) % c != 1 {
            *g = 0.5;
        }
    }
    let b = p.net().loss_and_gradients(&p.segments()).unwrap();
    assert_eq!(a.nll, b.nll);
}

#[test]
fn bad_inputs_are_reported() {
    let vars = vec![Variable::Categorical { classes: 3 }, continuous(0.0, 1.0)];
    let mut p = problem(5, vars, 2, 2);
    p.states[0] = 3.0;
    let err = p.net().loss_and_gradients(&p.segments()).unwrap_err();
    assert!(
        matches!(
            err,
            NnError::BadValue {
                name: "states",
                position: 0,
                ..
            }
        ),
        "{err}"
    );
    p.states[0] = 1.0;
    p.actions[2] = 4;
    let err = p.net().loss_and_gradients(&p.segments()).unwrap_err();
    assert!(
        matches!(
            err,
            NnError::OutOfRange {
                name: "actions",
                position: 2,
                ..
            }
        ),
        "{err}"
    );
    p.actions[2] = 0;
    let s = 3;
    for slot in 0..s {
        p.mask[s + slot] = false; // sample 0, output 1
    }
    let err = p.net().loss_and_gradients(&p.segments()).unwrap_err();
    assert_eq!(
        err,
        NnError::NoActiveInput {
            sample: 0,
            output: 1
        }
    );
    p.mask[s] = true;
    p.gumbel.pop();
    let err = p.net().loss_and_gradients(&p.segments()).unwrap_err();
    assert!(matches!(err, NnError::Size { name: "gumbel", .. }), "{err}");
    p.gumbel.push(0.0);
    p.net().loss_and_gradients(&p.segments()).unwrap();
    // Variants whose products with the batch overflow: refused before any size is computed.
    let seg = Segments {
        variants: usize::MAX / 2,
        ..p.segments()
    };
    let err = p.net().loss_and_gradients(&seg).unwrap_err();
    assert!(err.to_string().contains("too large"), "{err}");
    let mut net = p.net();
    net.layers.remove(0);
    let err = net.loss_and_gradients(&p.segments()).unwrap_err();
    assert!(matches!(err, NnError::Network { .. }), "{err}");
}

#[test]
fn cmi_equals_the_loss_with_each_slot_masked() {
    // sum_j CMI[j, s] = nll(all but slot s) - nll(all), both from one-step, one-variant updates.
    let vars = vec![
        Variable::Categorical { classes: 3 },
        continuous(2.0, 0.5),
        Variable::Categorical { classes: 4 },
    ];
    let mut p = problem(6, vars, 1, 1);
    p.variants = 1;
    let (d, s, b) = (3, 4, p.batch);
    p.gumbel.clear();
    let states: Vec<f32> = p.states.clone();
    let actions: Vec<i32> = p.actions.clone();
    let cmi = p.net().cmi(&states, &actions, b).unwrap();
    assert_eq!(cmi.len(), d * s);
    let nll_with = |p: &mut Problem, dropped: Option<usize>| {
        p.mask = (0..b * d * s).map(|i| Some(i % s) != dropped).collect();
        p.net().loss_and_gradients(&p.segments()).unwrap().nll[0]
    };
    let full = nll_with(&mut p, None);
    let mut informative = 0;
    for slot in 0..s {
        let want = nll_with(&mut p, Some(slot)) - full;
        let got: f64 = (0..d).map(|j| cmi[j * s + slot]).sum();
        assert!(
            (got - want).abs() < 1e-5 * (1.0 + want.abs()),
            "slot {slot}: {got} vs {want}"
        );
        informative += usize::from(want.abs() > 1e-3);
    }
    assert!(
        informative >= 2,
        "the masked losses should differ from the full one"
    );
}

struct InputGradient;

impl Check for InputGradient {
    fn check<I: Simd>(&self, isa: I) {
        vector_input_gradient(isa)
    }
}

#[test]
fn vector_input_gradient_equals_the_scalar_loop_bitwise() {
    check_every_set(InputGradient);
}

fn vector_input_gradient<I: Simd>(isa: I) {
    if !I::VECTOR {
        return;
    }
    let mut rng = Pcg64Mcg::seed_from_u64(11);
    // Slot widths 1 to 8 and the action (width 0 for the input gradient) at slot 3.
    let widths = [5usize, 1, 8, 0, 1, 3, 5, 2];
    let columns = [5usize, 1, 8, 6, 1, 3, 5, 2];
    let mut starts = vec![0usize];
    for c in columns {
        starts.push(starts.last().unwrap() + c);
    }
    let (s, k, f) = (widths.len(), *starts.last().unwrap(), 48usize);
    let wj: Vec<f32> = (0..k * f).map(|_| rng.random::<f32>() - 0.5).collect();
    let mut wf = vec![0.0f32; f * (k + DX_LANES)];
    for slot in (0..s).filter(|&slot| widths[slot] > 0) {
        for row in starts[slot]..starts[slot + 1] {
            for e in 0..f {
                wf[e * (k + DX_LANES) + row] = wj[row * f + e];
            }
        }
    }
    let masks = dx_masks(&widths);
    let mut lanes = vec![0.0f32; s * DX_LANES];
    let (mut all_g, mut all_arg, mut all_expected) = (Vec::new(), Vec::new(), Vec::new());
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let action = starts[3]..starts[4];
    let state = |v: &[f32]| [&v[..action.start], &v[action.end..]].concat();
    for _ in 0..20 {
        let gr: Vec<f32> = (0..f).map(|_| rng.random::<f32>() - 0.5).collect();
        let ar: Vec<i32> = (0..f).map(|_| rng.random_range(0..s) as i32).collect();
        let mut expected = vec![0.0f32; k];
        for e in 0..f {
            let slot = ar[e] as usize;
            for c in starts[slot]..starts[slot] + widths[slot] {
                expected[c] += gr[e] * wj[c * f + e];
            }
        }
        // Stale values everywhere (the pass reuses the buffer between steps unzeroed): every
        // state column must be stored, the action's left alone.
        let mut dx = vec![f32::NAN; k];
        assert!(isa.dx_column(&gr, &ar, &wf, &starts[..s], &masks, &mut lanes, &mut dx));
        assert_eq!(bits(&state(&dx)), bits(&state(&expected)));
        assert!(dx[action.clone()].iter().all(|v| v.is_nan()));
        all_g.extend(&gr);
        all_arg.extend(&ar);
        all_expected.extend(expected);
    }
    // The AVX-512 loop over all 20 columns at once gives the same bits.
    let lane_masks: Vec<u8> = widths.iter().map(|&w| ((1u16 << w) - 1) as u8).collect();
    let mut dx = vec![f32::NAN; 20 * k];
    let starts = &starts[..s];
    if !isa.dx_columns(
        &all_g,
        &all_arg,
        f,
        &wf,
        starts,
        &lane_masks,
        &mut lanes,
        &mut dx,
    ) {
        return;
    }
    for (got, want) in dx.chunks(k).zip(all_expected.chunks(k)) {
        assert_eq!(bits(&state(got)), bits(&state(want)));
        assert!(got[action.clone()].iter().all(|v| v.is_nan()));
    }
}

struct Routing;

impl Check for Routing {
    fn check<I: Simd>(&self, isa: I) {
        vector_routing(isa)
    }
}

#[test]
fn vector_weight_routing_equals_the_scalar_loop_bitwise() {
    check_every_set(Routing);
}

fn vector_routing<I: Simd>(isa: I) {
    let mut rng = Pcg64Mcg::seed_from_u64(12);
    // 7 slots over 20 rows; 40 features (two full registers and a masked tail of 8).
    let starts = [0usize, 5, 6, 9, 10, 15, 16, 20];
    let (s, k, f, n) = (starts.len() - 1, 20usize, 40usize, 12usize);
    let mut inputs = Vec::new();
    for _ in 0..n {
        for slot in 0..s {
            let (lo, hi) = (starts[slot], starts[slot + 1]);
            inputs.push(if hi - lo == 1 {
                Input {
                    row: lo as u32,
                    value: rng.random::<f32>() * 4.0 - 2.0,
                }
            } else {
                Input {
                    row: rng.random_range(lo..hi) as u32,
                    value: 1.0,
                }
            });
        }
    }
    // Three slots (one of them continuous), so columns often add into the same entries.
    let g: Vec<f32> = (0..n * f).map(|_| rng.random::<f32>() - 0.5).collect();
    let arg: Vec<i32> = (0..n * f).map(|_| rng.random_range(0..3)).collect();
    let gw0: Vec<f32> = (0..k * f).map(|_| rng.random::<f32>()).collect();
    let gb0: Vec<f32> = (0..s * f).map(|_| rng.random::<f32>()).collect();
    let (mut gw, mut gb) = (gw0.clone(), gb0.clone());
    for col in 0..n {
        for e in 0..f {
            let slot = arg[col * f + e] as usize;
            let Input { row, value } = inputs[col * s + slot];
            gb[slot * f + e] += g[col * f + e];
            gw[row as usize * f + e] += g[col * f + e] * value;
        }
    }
    let tables = RouteTables::new(&inputs, s, k, f).unwrap();
    let (mut vw, mut vb) = (gw0, gb0);
    if !isa.route(&g, &arg, &tables, s, f, &mut vw, &mut vb) {
        return;
    }
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&vw), bits(&gw));
    assert_eq!(bits(&vb), bits(&gb));
}

/// Set in the child process that [`a_batch_beyond_memory_is_an_error_and_the_process_goes_on`]
/// runs under an address-space limit.
const LIMITED_CHILD: &str = "CDL_NN_LIMITED_CHILD";

#[test]
#[cfg(target_os = "linux")]
fn a_batch_beyond_memory_is_an_error_and_the_process_goes_on() {
    if std::env::var_os(LIMITED_CHILD).is_some() {
        return under_a_memory_limit();
    }
    // The limit holds for the whole process, so the check runs in a child: this test binary,
    // running only this test.
    let name = concat!(
        module_path!(),
        "::a_batch_beyond_memory_is_an_error_and_the_process_goes_on"
    );
    let name = name.split_once("::").map_or(name, |(_, rest)| rest);
    let out = Command::new(std::env::current_exe().unwrap())
        .args([name, "--exact", "--nocapture", "--test-threads=1"])
        .env(LIMITED_CHILD, "1")
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        out.status.success(),
        "child: {:?}\n{stdout}\n{stderr}",
        out.status
    );
    assert!(stdout.contains("the process went on"), "{stdout}\n{stderr}");
}

/// The child of [`a_batch_beyond_memory_is_an_error_and_the_process_goes_on`]: a batch whose
/// inputs fit under the limit but whose passes' buffers (about 40 times the inputs) do not.
#[cfg(target_os = "linux")]
fn under_a_memory_limit() {
    let vars = || {
        vec![
            Variable::Categorical { classes: 3 },
            continuous(2.0, 0.5),
            Variable::Categorical { classes: 4 },
        ]
    };
    // A small pass first, so that the thread pools exist before the limit.
    let small = problem(9, vars(), 1, 3);
    let before = small.net().loss_and_gradients(&small.segments()).unwrap();
    let big = problem_sized(9, vars(), 1, 3, 64, 100_000);
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let vm_kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmSize:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    let limit = (vm_kib << 10) + (256 << 20);
    let rlimit = libc::rlimit {
        rlim_cur: limit,
        rlim_max: libc::RLIM_INFINITY,
    };
    // SAFETY: `setrlimit` only reads the struct given.
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_AS, &rlimit) }, 0);
    let is_memory = |err: &NnError| {
        matches!(err, NnError::Memory { .. })
            && err
                .to_string()
                .starts_with("not enough memory for the fused pass's ")
    };
    let err = big.net().loss_and_gradients(&big.segments()).unwrap_err();
    assert!(is_memory(&err), "{err}");
    println!("update: {err}");
    // `s`, `s'` of each segment's first transition (`[B, 2, d]` of the `[B, H + 1, d]`
    // states), ten times: the estimate keeps less per transition than an update.
    let states: Vec<f32> = big
        .states
        .chunks(4 * 3)
        .flat_map(|segment| &segment[..2 * 3])
        .copied()
        .cycle()
        .take(10 * big.batch * 2 * 3)
        .collect();
    let actions: Vec<i32> = big
        .actions
        .iter()
        .step_by(3)
        .copied()
        .cycle()
        .take(10 * big.batch)
        .collect();
    let err = big
        .net()
        .cmi(&states, &actions, 10 * big.batch)
        .unwrap_err();
    assert!(is_memory(&err), "{err}");
    println!("cmi: {err}");
    let x = vec![0.5f32; big.batch * 2 * big.net().features.width()];
    let err = big
        .net()
        .features
        .forward_dropped(&x, big.batch * 2)
        .unwrap_err();
    assert!(is_memory(&err), "{err}");
    println!("forward_dropped: {err}");
    drop(big);
    let after = small.net().loss_and_gradients(&small.segments()).unwrap();
    assert_eq!(before, after);
    println!("the process went on");
}
