//! Brute-force check of the exact one-step graph: the distribution of every next color is
//! computed exactly from the mechanism (enumerating all resampling outcomes) for every state
//! and action of a small instance, and `i -> j` must hold iff changing `color_i` alone can
//! change the distribution of `color_j(t+1)`.

use cdl_chemical::{Cpt, Dag};

const N: usize = 5;
const C: usize = 3;

/// `marginals[j * C + c]` = P(color_j(t+1) = c | colors, action (k, color)).
fn marginals(dag: &Dag, cpt: &Cpt, colors: &[u8], k: usize, color: u8) -> Vec<f64> {
    let mut out = vec![0.0; N * C];
    let mut state = colors.to_vec();
    state[k] = color;
    let desc = dag.descendants(k);
    fn recurse(
        dag: &Dag,
        cpt: &Cpt,
        desc: &[usize],
        state: &mut Vec<u8>,
        prob: f64,
        out: &mut Vec<f64>,
    ) {
        match desc.split_first() {
            None => {
                for (j, &c) in state.iter().enumerate() {
                    out[j * C + c as usize] += prob;
                }
            }
            Some((&m, rest)) => {
                let probs = cpt.probs(m, dag.parents(m), state);
                let old = state[m];
                for (c, p) in probs.into_iter().enumerate() {
                    state[m] = c as u8;
                    recurse(dag, cpt, rest, state, prob * p, out);
                }
                state[m] = old;
            }
        }
    }
    recurse(dag, cpt, desc, &mut state, 1.0, &mut out);
    out
}

fn brute_force(dag: &Dag, cpt: &Cpt) -> Vec<bool> {
    let num_states = C.pow(N as u32);
    let decode = |mut s: usize| -> Vec<u8> {
        (0..N)
            .map(|_| {
                let c = (s % C) as u8;
                s /= C;
                c
            })
            .collect()
    };
    let table: Vec<Vec<Vec<f64>>> = (0..num_states)
        .map(|s| {
            let colors = decode(s);
            (0..N * C)
                .map(|a| marginals(dag, cpt, &colors, a / C, (a % C) as u8))
                .collect()
        })
        .collect();
    let mut graph = vec![false; N * N];
    for s in 0..num_states {
        for i in 0..N {
            let digit = (s / C.pow(i as u32)) % C;
            for other in digit + 1..C {
                let s2 = s + (other - digit) * C.pow(i as u32);
                for (row, row2) in table[s].iter().zip(&table[s2]) {
                    for j in (0..N).filter(|&j| j != i) {
                        let (p, q) = (&row[j * C..(j + 1) * C], &row2[j * C..(j + 1) * C]);
                        if p.iter().zip(q).any(|(x, y)| (x - y).abs() > 1e-9) {
                            graph[j * N + i] = true;
                        }
                    }
                }
            }
        }
    }
    graph
}

#[test]
fn one_step_graph_matches_brute_force() {
    let mut graphs: Vec<(String, Dag)> = [
        "chain", "collider", "full", "tree", "jungle", "bidiag", "fork",
    ]
    .iter()
    .map(|name| (name.to_string(), Dag::named(name, N, 0).unwrap()))
    .collect();
    for seed in 1..4 {
        graphs.push((
            format!("random seed {seed}"),
            Dag::named("random", N, seed).unwrap(),
        ));
    }
    // Edges against the index order, two roots, a node with three parents.
    let text = "3->1->0,3->4,2->4,1->4";
    graphs.push((text.to_string(), Dag::parse(text, N).unwrap()));
    for (seed, (name, dag)) in graphs.iter().enumerate() {
        let cpt = Cpt::random(N, C, 100 + seed as u64);
        let exact = dag.one_step_color_graph();
        let brute = brute_force(dag, &cpt);
        assert_eq!(exact, brute, "graph {name}");
        // The one-step graph is not the DAG in general: check the rule is exercised.
        if *name == "full" {
            assert_ne!(exact, dag.adjacency());
        }
    }
}
