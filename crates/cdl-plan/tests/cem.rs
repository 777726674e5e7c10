//! The batched CEM: convergence, exploration statistics, determinism, errors.

use cdl_plan::{ActionSpace, Cem, CemConfig, PlanError};

fn box_space(dim: usize, bound: f32) -> ActionSpace {
    ActionSpace::Continuous {
        low: vec![-bound; dim],
        high: vec![bound; dim],
    }
}

/// Returns `-||a - target||^2` summed over the sequence for every candidate.
fn quadratic_returns(cem: &Cem, target: &[f32]) -> Vec<f32> {
    let w = target.len();
    cem.continuous_candidates()
        .chunks(cem.config().horizon * w)
        .map(|seq| {
            -seq.chunks(w)
                .map(|a| {
                    a.iter()
                        .zip(target)
                        .map(|(x, t)| (x - t) * (x - t))
                        .sum::<f32>()
                })
                .sum::<f32>()
        })
        .collect()
}

#[test]
fn gaussian_cem_converges_to_the_maximiser() {
    let target = [0.5f32, -0.3, 0.8];
    let config = CemConfig::new(2, 128, 32);
    let mut cem = Cem::new(box_space(3, 1.0), config, 8, 7, 0).unwrap();
    for _ in 0..10 {
        cem.sample();
        let r = quadratic_returns(&cem, &target);
        cem.tell(&r).unwrap();
    }
    for i in 0..8 {
        let (mean, std) = cem.belief(i);
        for (t, m) in mean.chunks(3).enumerate() {
            for (d, (&x, &want)) in m.iter().zip(&target).enumerate() {
                assert!(
                    (x - want).abs() < 0.02,
                    "problem {i} step {t} dim {d}: {x} vs {want}"
                );
            }
        }
        assert!(std.iter().all(|&s| s < 0.05), "{std:?}");
    }
    let mut out = vec![0.0; 8 * 3];
    cem.act_continuous(&mut out).unwrap();
    for a in out.chunks(3) {
        for (&x, &want) in a.iter().zip(&target) {
            assert!((x - want).abs() < 0.02);
        }
    }
    // Without warm start the belief is back to the unit normal.
    assert!(cem.belief(0).0.iter().all(|&m| m == 0.0));
    assert!(cem.belief(0).1.iter().all(|&s| s == 1.0));
}

#[test]
fn categorical_cem_finds_the_best_sequence() {
    let best = [3i64, 0, 4];
    let config = CemConfig::new(3, 64, 16);
    let mut cem = Cem::new(ActionSpace::Discrete { n: 5 }, config, 4, 1, 0).unwrap();
    for _ in 0..5 {
        cem.sample();
        let r: Vec<f32> = cem
            .discrete_candidates()
            .chunks(3)
            .map(|seq| seq.iter().zip(&best).filter(|(a, b)| a == b).count() as f32)
            .collect();
        cem.tell(&r).unwrap();
    }
    for i in 0..4 {
        let probs = cem.belief(i).0;
        for (t, &b) in best.iter().enumerate() {
            assert!(
                probs[t * 5 + b as usize] > 0.9,
                "problem {i} step {t}: {probs:?}"
            );
        }
    }
    let mut out = vec![0; 4];
    cem.act_discrete(&mut out).unwrap();
    assert_eq!(out, vec![3; 4]);
}

#[test]
fn first_round_samples_follow_the_initial_belief() {
    // Uniform categorical: chi-square over 10 actions (9 dof), 99.9% quantile 27.88.
    let config = CemConfig::new(2, 500, 10);
    let mut cem = Cem::new(ActionSpace::Discrete { n: 10 }, config.clone(), 20, 3, 0).unwrap();
    cem.sample();
    let cand = cem.discrete_candidates();
    let mut counts = [0f64; 10];
    for &a in cand {
        counts[a as usize] += 1.0;
    }
    let expected = cand.len() as f64 / 10.0;
    let chi2: f64 = counts
        .iter()
        .map(|c| (c - expected).powi(2) / expected)
        .sum();
    assert!(chi2 < 27.88, "chi-square {chi2}: {counts:?}");
    // Unit normal in a wide box: mean within 4 standard errors of 0, variance within 4.
    let mut cem = Cem::new(box_space(2, 100.0), config, 20, 3, 0).unwrap();
    cem.sample();
    let x = cem.continuous_candidates();
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    assert!(mean.abs() < 4.0 / n.sqrt(), "{mean}");
    assert!((var - 1.0).abs() < 4.0 * (2.0 / n).sqrt(), "{var}");
}

#[test]
fn later_rounds_sample_the_refitted_belief() {
    // After a tell, each problem's step-t draws follow its belief's probabilities: a chi-square
    // statistic per problem and step over the actions of positive probability, summed over the
    // 100 problems and 2 steps (independent), against its mean D (the degrees of freedom) plus
    // 4.5 standard deviations sqrt(2 D).
    let (b, n, j) = (100, 6, 600);
    let mut cem = Cem::new(
        ActionSpace::Discrete { n },
        CemConfig::new(2, j, 7),
        b,
        5,
        0,
    )
    .unwrap();
    cem.sample();
    // Returns unrelated to the actions: the elites are 7 arbitrary candidates of each problem,
    // so the refitted beliefs are mixtures of several actions that differ between problems.
    let r: Vec<f32> = (0..b * j)
        .map(|c| ((c * 7919 + 13) % 1009) as f32)
        .collect();
    cem.tell(&r).unwrap();
    cem.sample();
    let cand = cem.discrete_candidates();
    let (mut chi2, mut dof) = (0.0f64, 0usize);
    for i in 0..b {
        for t in 0..2 {
            let probs = &cem.belief(i).0[t * n..(t + 1) * n];
            let mut observed = vec![0f64; n];
            for c in 0..j {
                let a = cand[(i * j + c) * 2 + t] as usize;
                assert!(probs[a] > 0.0, "an action of probability 0 was drawn");
                observed[a] += 1.0;
            }
            let positive: Vec<usize> = (0..n).filter(|&a| probs[a] > 0.0).collect();
            dof += positive.len() - 1;
            for a in positive {
                let e = j as f64 * probs[a] as f64;
                chi2 += (observed[a] - e).powi(2) / e;
            }
        }
    }
    let bound = dof as f64 + 4.5 * (2.0 * dof as f64).sqrt();
    assert!(
        dof > 100 && chi2 < bound,
        "chi-square {chi2} over {dof} degrees of freedom"
    );
    // Gaussian: the next round's values have the refitted mean and standard deviation.
    let mut cem = Cem::new(box_space(1, 100.0), CemConfig::new(1, 400, 100), b, 5, 0).unwrap();
    cem.sample();
    let r: Vec<f32> = cem
        .continuous_candidates()
        .iter()
        .map(|&x| -(x - 0.5).abs())
        .collect();
    cem.tell(&r).unwrap();
    cem.sample();
    let x = cem.continuous_candidates();
    let z: Vec<f64> = (0..b)
        .flat_map(|i| {
            let (m, s) = (cem.belief(i).0[0] as f64, cem.belief(i).1[0] as f64);
            x[i * 400..(i + 1) * 400]
                .iter()
                .map(move |&v| (v as f64 - m) / s)
        })
        .collect();
    let k = z.len() as f64;
    let mean = z.iter().sum::<f64>() / k;
    let var = z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / k;
    assert!(mean.abs() < 4.0 / k.sqrt(), "{mean}");
    assert!((var - 1.0).abs() < 4.0 * (2.0 / k).sqrt(), "{var}");
}

#[test]
fn exploration_rules_have_the_stated_rates() {
    // Discrete: with probability 0.2 a uniform action (which is the planned one 1 time in 5),
    // so 0.16 of the actions differ from the argmax. 20,000 draws: 4 standard errors.
    let mut config = CemConfig::new(1, 4, 2);
    config.random_prob = 0.2;
    let b = 20_000;
    let mut cem = Cem::new(ActionSpace::Discrete { n: 5 }, config, b, 11, 0).unwrap();
    let mut out = vec![0; b];
    cem.act_discrete(&mut out).unwrap();
    let differ = out.iter().filter(|&&a| a != 0).count() as f64 / b as f64;
    let se = (0.16f64 * 0.84 / b as f64).sqrt();
    assert!((differ - 0.16).abs() < 4.0 * se, "{differ}");
    // Continuous: mu + N(0, 0.03^2), so the returned actions' std is 0.03 (4 standard errors).
    let mut config = CemConfig::new(1, 4, 2);
    config.noise_std = 0.03;
    let mut cem = Cem::new(box_space(1, 1.0), config, b, 11, 0).unwrap();
    let mut out = vec![0.0; b];
    cem.act_continuous(&mut out).unwrap();
    let var = out.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / b as f64;
    let se = 0.03f64.powi(2) * (2.0 / b as f64).sqrt();
    assert!((var - 0.0009).abs() < 4.0 * se, "{var}");
}

#[test]
fn warm_start_shifts_the_belief() {
    let mut config = CemConfig::new(3, 32, 8);
    config.warm_start = true;
    let mut cem = Cem::new(box_space(1, 5.0), config, 1, 0, 0).unwrap();
    for _ in 0..8 {
        cem.sample();
        // Reward step t's action for being close to t + 1.
        let r: Vec<f32> = cem
            .continuous_candidates()
            .chunks(3)
            .map(|s| {
                -s.iter()
                    .enumerate()
                    .map(|(t, x)| (x - (t as f32 + 1.0)).powi(2))
                    .sum::<f32>()
            })
            .collect();
        cem.tell(&r).unwrap();
    }
    let before = cem.belief(0).0.to_vec();
    let mut out = [0.0];
    cem.act_continuous(&mut out).unwrap();
    let (mean, std) = cem.belief(0);
    assert_eq!(&mean[..2], &before[1..]);
    assert_eq!((mean[2], std[2]), (0.0, 1.0));
    cem.reset(Some(&[true])).unwrap();
    assert!(cem.belief(0).0.iter().all(|&m| m == 0.0));
}

fn run(cem: &mut Cem) -> (Vec<f32>, Vec<f32>) {
    let mut out = vec![0.0; cem.num_problems() * 2];
    let mut drawn = Vec::new();
    for _ in 0..3 {
        cem.sample();
        drawn.extend_from_slice(cem.continuous_candidates());
        let r = quadratic_returns(cem, &[0.1, 0.2]);
        cem.tell(&r).unwrap();
    }
    cem.act_continuous(&mut out).unwrap();
    (drawn, out)
}

#[test]
fn results_do_not_depend_on_threads_or_how_problems_are_split() {
    // 600 problems of 64 values: several work items, so two threads do split the work.
    let mut config = CemConfig::new(2, 16, 4);
    config.noise_std = 0.1;
    let make = |n, first| Cem::new(box_space(2, 1.0), config.clone(), n, 42, first).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let (a_drawn, a_out) = one.install(|| run(&mut make(600, 0)));
    let (b_drawn, b_out) = two.install(|| run(&mut make(600, 0)));
    assert_eq!(a_drawn, b_drawn);
    assert_eq!(a_out, b_out);
    // Problems 0..200 and 200..600 as two planners: the same actions.
    let (_, head) = run(&mut make(200, 0));
    let (_, tail) = run(&mut make(400, 200));
    assert_eq!([head, tail].concat(), a_out);
    // Another seed draws other candidates.
    let other = Cem::new(box_space(2, 1.0), config.clone(), 600, 43, 0).unwrap();
    assert_ne!(run(&mut other.clone()).0, a_drawn);
}

#[test]
fn bad_sizes_and_values_are_errors_naming_the_argument() {
    let d = ActionSpace::Discrete { n: 5 };
    let cfg = |h, j, k| CemConfig::new(h, j, k);
    let msg = |e: PlanError| e.to_string();
    assert!(msg(Cem::new(d.clone(), cfg(3, 8, 9), 1, 0, 0).unwrap_err()).starts_with("elites"));
    assert!(msg(Cem::new(d.clone(), cfg(0, 8, 4), 1, 0, 0).unwrap_err()).starts_with("horizon"));
    assert!(
        msg(Cem::new(d.clone(), cfg(3, 8, 4), 0, 0, 0).unwrap_err()).starts_with("num_problems")
    );
    let bad_box = ActionSpace::Continuous {
        low: vec![1.0],
        high: vec![0.0],
    };
    assert!(msg(Cem::new(bad_box, cfg(1, 8, 4), 1, 0, 0).unwrap_err()).contains("low[0] = 1"));
    let mut nan_prob = cfg(1, 8, 4);
    nan_prob.random_prob = f32::NAN;
    assert!(msg(Cem::new(d.clone(), nan_prob, 1, 0, 0).unwrap_err()).starts_with("random_prob"));
    let mut cem = Cem::new(d, cfg(2, 8, 4), 2, 0, 0).unwrap();
    assert_eq!(cem.tell(&[0.0; 16]), Err(PlanError::NoSample));
    cem.sample();
    assert!(
        msg(cem.tell(&[0.0; 15]).unwrap_err()).contains("returns must have 16 elements ([2, 8])")
    );
    let mut r = [0.0f32; 16];
    r[11] = f32::NAN;
    assert!(msg(cem.tell(&r).unwrap_err()).starts_with("returns[1, 3] is not finite"));
    assert!(cem.act_continuous(&mut [0.0; 2]).is_err());
    assert!(msg(cem.act_discrete(&mut [0; 3]).unwrap_err()).contains("out must have 2 elements"));
    assert!(msg(cem.reset(Some(&[true])).unwrap_err()).contains("mask must have 2 elements"));
}

#[test]
fn actions_without_probability_are_never_drawn() {
    let config = CemConfig::new(2, 200, 20);
    let mut cem = Cem::new(ActionSpace::Discrete { n: 7 }, config, 3, 9, 0).unwrap();
    cem.sample();
    // Reward step 0's action 6 (about 29 of 200 candidates take it): the 20 elites all do.
    let r: Vec<f32> = cem
        .discrete_candidates()
        .chunks(2)
        .map(|s| f32::from(s[0] == 6))
        .collect();
    cem.tell(&r).unwrap();
    let probs = cem.belief(0).0.to_vec();
    assert_eq!(probs[6], 1.0, "{probs:?}");
    for _ in 0..20 {
        cem.sample();
        for s in cem.discrete_candidates()[..400].chunks(2) {
            assert_eq!(s[0], 6, "step 0's actions 0 - 5 have no probability");
        }
    }
}
