//! Partition and abstraction of the causal dynamics model of the paper's Fig. 2:
//! `cargo run -p cdl-graph --example paper_fig2`.
//!
//! Five state variables with self-loops, `a -> s1`, `s1 -> s2`, `s3 -> s2`, `s4 -> s3` and the
//! dashed `s4 -> s5`. Prints the graph (row = effect, column = cause, last column = the action),
//! the split into controllable, action-relevant and action-irrelevant variables, the
//! abstraction `phi(s) = (s^C, s^R)` with its graph, and which variables each one reaches in
//! `k` steps; then checks the split the paper states, with and without the dashed edge.
//! `cargo test` runs it too.

use cdl_graph::{CausalGraph, GraphError, Partition};

const NAMES: [&str; 5] = ["s1", "s2", "s3", "s4", "s5"];

/// The graph as a table: one row per effect, one column per cause, `x` for an edge.
fn table(g: &CausalGraph, names: &[&str]) -> String {
    let d = g.num_variables();
    let mut out = format!("{:>4}", "");
    for cause in names.iter().copied().chain(["a"]) {
        out += &format!("{cause:>4}");
    }
    for (effect, name) in names.iter().enumerate() {
        out += &format!("\n{name:>4}");
        for cause in 0..=d {
            out += &format!("{:>4}", if g.has_edge(effect, cause) { "x" } else { "." });
        }
    }
    out
}

fn named(indices: &[usize]) -> Vec<&'static str> {
    indices.iter().map(|&i| NAMES[i]).collect()
}

fn fig2(dashed: bool) -> Result<CausalGraph, GraphError> {
    let (d, action) = (5, 5);
    let mut edges = vec![(0, action), (1, 0), (1, 2), (2, 3)]; // (effect, cause)
    if dashed {
        edges.push((4, 3));
    }
    edges.extend((0..d).map(|i| (i, i)));
    CausalGraph::from_edges(d, &edges)
}

fn main() -> Result<(), GraphError> {
    let g = fig2(true)?;
    println!("Fig. 2 (a): G[effect, cause]\n{}\n", table(&g, &NAMES));

    let p = g.partition();
    println!("controllable      {:?}", named(&p.controllable));
    println!("action-relevant   {:?}", named(&p.action_relevant));
    println!("action-irrelevant {:?}\n", named(&p.action_irrelevant));

    let (kept, sub) = g.abstraction();
    let kept_names = named(&kept);
    println!(
        "phi(s) keeps {kept_names:?}; its graph:\n{}\n",
        table(&sub, &kept_names)
    );

    for (k, reach) in g.influence(3).iter().enumerate() {
        let from_action: Vec<_> = (0..5).filter(|&j| reach.has_edge(j, 5)).collect();
        let from_s4: Vec<_> = (0..5).filter(|&j| reach.has_edge(j, 3)).collect();
        println!(
            "after {} step(s): a reaches {:?}, s4 reaches {:?}",
            k + 1,
            named(&from_action),
            named(&from_s4)
        );
    }

    // The split the paper states for Fig. 2 (b), unchanged by the dashed edge.
    let expected = Partition {
        controllable: vec![0, 1],
        action_relevant: vec![2, 3],
        action_irrelevant: vec![4],
    };
    assert_eq!(p, expected);
    assert_eq!(fig2(false)?.partition(), expected);
    assert_eq!(kept, [0, 1, 2, 3]);
    assert!(
        sub.has_edge(2, 3) && sub.has_edge(0, 4),
        "s4 -> s3 and a -> s1 are kept"
    );
    println!("\nthe split matches the paper's Fig. 2 (b), with or without the dashed edge");
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_example_runs() {
        super::main().unwrap();
    }
}
