use super::*;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

struct Case {
    x: Vec<f32>,
    w: Vec<f32>,
    b: Vec<f32>,
    mask: Vec<bool>,
    slot_start: Vec<usize>,
    n: usize,
    j: usize,
    f: usize,
}

/// Random problem: slots of widths `widths` (width > 1: one-hot, width 1: a real value).
fn case(seed: u64, n: usize, j: usize, f: usize, widths: &[usize]) -> Case {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut slot_start = vec![0];
    for w in widths {
        slot_start.push(slot_start.last().unwrap() + w);
    }
    let (k, s) = (*slot_start.last().unwrap(), widths.len());
    let mut x = vec![0.0f32; n * k];
    for row in x.chunks_mut(k) {
        for (slot, &w) in widths.iter().enumerate() {
            if w == 1 {
                row[slot_start[slot]] = rng.random_range(-2.0..2.0);
            } else {
                row[slot_start[slot] + rng.random_range(0..w)] = 1.0;
            }
        }
    }
    let w = (0..j * k * f)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let b = (0..j * s * f)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut mask: Vec<bool> = (0..n * j * s).map(|_| rng.random_bool(0.7)).collect();
    for row in mask.chunks_mut(s) {
        row[0] = true; // keep every (sample, output) valid
    }
    Case {
        x,
        w,
        b,
        mask,
        slot_start,
        n,
        j,
        f,
    }
}

fn layer(c: &Case) -> PerInputLinear<'_> {
    PerInputLinear {
        w: &c.w,
        b: &c.b,
        slot_start: &c.slot_start,
        outputs: c.j,
        features: c.f,
    }
}

/// Straightforward dense reference of the forward pass.
fn naive(c: &Case) -> Vec<f32> {
    let (k, s) = (*c.slot_start.last().unwrap(), c.slot_start.len() - 1);
    let mut out = vec![f32::NEG_INFINITY; c.n * c.j * c.f];
    for n in 0..c.n {
        for j in 0..c.j {
            for slot in 0..s {
                if !c.mask[(n * c.j + j) * s + slot] {
                    continue;
                }
                for t in 0..c.f {
                    let mut v = c.b[(j * s + slot) * c.f + t];
                    for col in c.slot_start[slot]..c.slot_start[slot + 1] {
                        v += c.x[n * k + col] * c.w[(j * k + col) * c.f + t];
                    }
                    let o = &mut out[(j * c.n + n) * c.f + t];
                    *o = o.max(v);
                }
            }
        }
    }
    out
}

#[test]
fn forward_matches_dense_reference() {
    let c = case(1, 7, 4, 6, &[3, 3, 1, 1, 5]);
    let (out, arg) = layer(&c).forward(&c.x, c.n, &c.mask).unwrap();
    for (a, b) in out.iter().zip(naive(&c)) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
    let s = c.slot_start.len() - 1;
    for (i, &a) in arg.iter().enumerate() {
        let (j, n) = (i / (c.n * c.f), (i / c.f) % c.n);
        assert!(
            c.mask[(n * c.j + j) * s + a as usize],
            "arg-max must be an allowed slot"
        );
    }
}

#[test]
fn backward_matches_finite_differences() {
    let c = case(2, 5, 3, 4, &[2, 1, 1, 4]);
    let l = layer(&c);
    let (k, s) = (*c.slot_start.last().unwrap(), c.slot_start.len() - 1);
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    let g: Vec<f32> = (0..c.n * c.j * c.f)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let (_, arg) = l.forward(&c.x, c.n, &c.mask).unwrap();
    let grads = l.backward(&c.x, c.n, &arg, &g, &vec![true; s]).unwrap();
    // The objective is piecewise linear: with small steps the arg-max does not change, so the
    // analytic gradient equals the finite difference up to rounding.
    let objective = |case: &Case| -> f64 {
        let (out, _) = layer(case).forward(&case.x, case.n, &case.mask).unwrap();
        out.iter()
            .zip(&g)
            .map(|(&o, &gg)| o as f64 * gg as f64)
            .sum()
    };
    let eps = 1e-3f32;
    let check = |analytic: &[f32], pick: &dyn Fn(&mut Case) -> &mut Vec<f32>| {
        for (i, &value) in analytic.iter().enumerate() {
            let mut plus = case(2, 5, 3, 4, &[2, 1, 1, 4]);
            pick(&mut plus)[i] += eps;
            let mut minus = case(2, 5, 3, 4, &[2, 1, 1, 4]);
            pick(&mut minus)[i] -= eps;
            let numeric = (objective(&plus) - objective(&minus)) / (2.0 * eps as f64);
            assert!(
                (numeric - value as f64).abs() < 2e-2,
                "entry {i}: numeric {numeric}, analytic {value}"
            );
        }
    };
    check(&grads.w, &|c| &mut c.w);
    check(&grads.b, &|c| &mut c.b);
    check(&grads.x, &|c| &mut c.x);
    assert_eq!(grads.x.len(), c.n * k);
}

#[test]
fn input_gradient_only_for_requested_slots() {
    let c = case(4, 3, 2, 3, &[2, 1, 3]);
    let l = layer(&c);
    let (_, arg) = l.forward(&c.x, c.n, &c.mask).unwrap();
    let g = vec![1.0; c.n * c.j * c.f];
    let grads = l
        .backward(&c.x, c.n, &arg, &g, &[false, true, false])
        .unwrap();
    let k = *c.slot_start.last().unwrap();
    for row in grads.x.chunks(k) {
        assert!(row[0..2].iter().chain(&row[3..6]).all(|&v| v == 0.0));
    }
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let c = case(5, 64, 6, 16, &[5, 5, 1, 1, 1, 8]);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let l = layer(&c);
            let (out, arg) = l.forward(&c.x, c.n, &c.mask).unwrap();
            let g: Vec<f32> = out.iter().map(|v| v.sin()).collect();
            let grads = l.backward(&c.x, c.n, &arg, &g, &[true; 6]).unwrap();
            (out, arg, grads)
        })
    };
    assert_eq!(run(1), run(3));
}

#[test]
fn bad_inputs_are_reported() {
    let mut c = case(6, 2, 2, 2, &[2, 1]);
    let l = layer(&c);
    let err = l.forward(&c.x[1..], c.n, &c.mask).unwrap_err();
    assert!(matches!(err, NnError::Size { name: "x", .. }), "{err}");
    let mut arg = vec![0; c.n * c.j * c.f];
    arg[3] = 7;
    let g = vec![0.0; arg.len()];
    let err = l.backward(&c.x, c.n, &arg, &g, &[true, true]).unwrap_err();
    assert_eq!(
        err,
        NnError::BadArg {
            value: 7,
            position: 3,
            slots: 2
        }
    );
    c.mask[2] = false;
    c.mask[3] = false;
    let err = layer(&c).forward(&c.x, c.n, &c.mask).unwrap_err();
    assert_eq!(
        err,
        NnError::NoActiveInput {
            sample: 0,
            output: 1
        }
    );
    let bad = PerInputLinear {
        slot_start: &[1, 3],
        ..layer(&c)
    };
    assert!(matches!(
        bad.forward(&c.x, c.n, &c.mask),
        Err(NnError::Slots { .. })
    ));
}

#[test]
fn top2_gives_the_max_without_the_argmax_slot() {
    let mut c = case(7, 9, 3, 5, &[3, 1, 1, 4, 2]);
    for row in c.mask.chunks_mut(5) {
        row[1] = true; // at least two slots per row
    }
    let l = layer(&c);
    let (top, arg, second) = l.forward_top2(&c.x, c.n, &c.mask).unwrap();
    let (plain, plain_arg) = l.forward(&c.x, c.n, &c.mask).unwrap();
    assert_eq!((&top, &arg), (&plain, &plain_arg));
    // Dropping the arg-max slot from the mask gives `second`.
    for (i, (&a, &sec)) in arg.iter().zip(&second).enumerate() {
        let (j, n, t) = (i / (c.n * c.f), (i / c.f) % c.n, i % c.f);
        let mut dropped = Case {
            mask: c.mask.clone(),
            ..case(7, 9, 3, 5, &[3, 1, 1, 4, 2])
        };
        dropped.mask[(n * c.j + j) * 5 + a as usize] = false;
        let expect = naive(&dropped)[i];
        assert!(
            (sec - expect).abs() < 1e-5,
            "entry {i} ({j}, {n}, {t}): {sec} vs {expect}"
        );
    }
    c.mask[0..5].copy_from_slice(&[false, true, false, false, false]);
    let err = layer(&c).forward_top2(&c.x, c.n, &c.mask).unwrap_err();
    assert_eq!(
        err,
        NnError::NoActiveInput {
            sample: 0,
            output: 0
        }
    );
}

#[test]
fn dropped_blocks_are_the_forward_pass_without_each_slot() {
    let widths = [3, 1, 1, 4, 2, 1];
    let (n, j, f, s) = (7, 3, 11, widths.len());
    let mut c = case(21, n, j, f, &widths);
    c.mask.iter_mut().for_each(|m| *m = true);
    let out = layer(&c).forward_dropped(&c.x, c.n).unwrap();
    assert_eq!(out.len(), j * (s + 1) * n * f);
    let block = |jj: usize, b: usize| &out[(jj * (s + 1) + b) * n * f..][..n * f];
    for variant in 0..=s {
        let mut dropped = case(21, n, j, f, &widths);
        dropped.mask.iter_mut().enumerate().for_each(|(i, m)| {
            *m = variant == 0 || i % s != variant - 1;
        });
        let reference = naive(&dropped);
        for jj in 0..j {
            let expect = &reference[jj * n * f..][..n * f];
            for (t, (&o, &e)) in block(jj, variant).iter().zip(expect).enumerate() {
                assert!(
                    (o - e).abs() < 1e-5,
                    "output {jj}, variant {variant}, entry {t}: {o} vs {e}"
                );
            }
        }
    }
    // One slot cannot be dropped and leave an input to pool.
    let one = case(22, 2, 1, 4, &[3]);
    assert!(matches!(
        layer(&one).forward_dropped(&one.x, one.n),
        Err(NnError::NoActiveInput { .. })
    ));
}

#[test]
fn register_chunks_and_tails_match_the_reference() {
    // 8-lane chunks plus a tail of 5; the argmax of ties keeps the first allowed slot.
    for f in [8, 21] {
        let mut c = case(11, 13, 5, f, &[5, 5, 1, 1, 1, 12, 2]);
        for row in c.mask.chunks_mut(7) {
            row[3] = true;
        }
        let l = layer(&c);
        let (out, arg) = l.forward(&c.x, c.n, &c.mask).unwrap();
        let (top, top_arg, second) = l.forward_top2(&c.x, c.n, &c.mask).unwrap();
        assert_eq!((&out, &arg), (&top, &top_arg));
        let reference = naive(&c);
        for (i, (&o, &r)) in out.iter().zip(&reference).enumerate() {
            assert!((o - r).abs() < 1e-5, "f = {f}, entry {i}: {o} vs {r}");
            let (j, n) = (i / (c.n * c.f), (i / c.f) % c.n);
            let mut dropped = case(11, 13, 5, f, &[5, 5, 1, 1, 1, 12, 2]);
            dropped.mask = c.mask.clone();
            dropped.mask[(n * c.j + j) * 7 + arg[i] as usize] = false;
            let expect = if dropped.mask[(n * c.j + j) * 7..][..7].iter().any(|&m| m) {
                naive(&dropped)[i]
            } else {
                f32::NEG_INFINITY
            };
            assert!(
                second[i] == expect || (second[i] - expect).abs() < 1e-5,
                "f = {f}, entry {i}: second {} vs {expect}",
                second[i]
            );
        }
    }
    // Equal features: the first allowed slot wins.
    let mut c = case(12, 2, 1, 9, &[1, 1, 1]);
    c.w.iter_mut().for_each(|w| *w = 0.0);
    c.b.iter_mut().for_each(|b| *b = 0.5);
    c.mask
        .copy_from_slice(&[false, true, true, true, true, true]);
    let (out, arg) = layer(&c).forward(&c.x, c.n, &c.mask).unwrap();
    assert!(out.iter().all(|&o| o == 0.5));
    assert_eq!(&arg[..9], &[1; 9]);
    assert_eq!(&arg[9..], &[0; 9]);
}

/// Pools output `jj` of `pool` on `isa`.
fn run(
    pool: &MaxPool<'_>,
    isa: Isa,
    jj: usize,
    out_j: &mut [f32],
    arg_j: &mut [i32],
    second_j: Option<&mut [f32]>,
) {
    isa.run(PoolOutput {
        pool,
        jj,
        out_j,
        arg_j,
        second_j,
    })
}

#[test]
fn simd_pooling_is_bitwise_the_portable_pooling() {
    // Every instruction set the CPU has against the scalar one: groups of 4 registers
    // (AVX-512 from 64 features, then AVX2), single registers and a scalar tail; one-hot,
    // real, several non-zero and all-zero inputs; a NaN weight; ties from a shared bias.
    for f in [8, 32, 45, 64, 70, 136, 171] {
        let widths = [4, 1, 1, 3, 6, 1];
        let mut c = case(21 + f as u64, 9, 3, f, &widths);
        let k = *c.slot_start.last().unwrap();
        for (n, row) in c.x.chunks_mut(k).enumerate() {
            row[6..9].copy_from_slice(&[0.5, -1.0, 2.0]); // slot 3: three non-zeros
            if n % 3 == 0 {
                row[9..15].fill(0.0); // slot 4: nothing
            }
        }
        c.w[3 * f + 1] = f32::NAN;
        // Output 0: slots 1 and 2 (columns 4 and 5) tie at the max in every feature.
        for t in 0..f {
            c.w[4 * f + t] = 0.0;
            c.w[5 * f + t] = 0.0;
            c.b[f + t] = 10.0;
            c.b[2 * f + t] = 10.0;
        }
        let sparse = Sparse::new(&c.x, c.n, &c.slot_start).unwrap();
        let l = layer(&c);
        let pool = MaxPool {
            layer: &l,
            sparse: &sparse,
            mask: &c.mask,
            n: c.n,
        };
        for (jj, isa) in (0..c.j).flat_map(|jj| [(jj, Isa::Avx2), (jj, Isa::Avx512)]) {
            let mut portable = (vec![0.0; c.n * f], vec![0; c.n * f], vec![0.0; c.n * f]);
            let mut simd = portable.clone();
            let (o, a, s) = (&mut portable.0, &mut portable.1, &mut portable.2);
            run(&pool, Isa::Scalar, jj, o, a, Some(s));
            let (o, a, s) = (&mut simd.0, &mut simd.1, &mut simd.2);
            run(&pool, isa, jj, o, a, Some(s));
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&portable.0),
                bits(&simd.0),
                "f = {f}, output {jj}: max"
            );
            assert_eq!(portable.1, simd.1, "f = {f}, output {jj}: arg-max");
            assert_eq!(
                bits(&portable.2),
                bits(&simd.2),
                "f = {f}, output {jj}: second"
            );
            let (mut o, mut a) = (vec![0.0; c.n * f], vec![0; c.n * f]);
            run(&pool, isa, jj, &mut o, &mut a, None);
            assert_eq!((bits(&o), a), (bits(&simd.0), simd.1.clone()));
        }
    }
}
