//! The graph engine from Rust: `cargo bench -p cdl-graph`.
//!
//! The partition of random graphs at 5% density (self-loops as drawn), from a built
//! `CausalGraph` and from a dense boolean matrix (the work `cdl.graph.partition` does after
//! its Python call), and the abstraction.

use cdl_graph::CausalGraph;
use divan::Bencher;

fn main() {
    divan::main();
}

const SIZES: [usize; 3] = [100, 1000, 2000];

/// A random `(d, d + 1)` matrix at 5% density from a fixed LCG.
fn dense(d: usize) -> Vec<bool> {
    let mut state = 7u64;
    (0..d * (d + 1))
        .map(|_| {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            (state >> 33) % 100 < 5
        })
        .collect()
}

/// Partition of a built graph.
#[divan::bench(args = SIZES)]
fn partition(bencher: Bencher, d: usize) {
    let g = CausalGraph::from_dense(d, d + 1, &dense(d)).unwrap();
    bencher.bench_local(|| g.partition());
}

/// Building the graph from the dense matrix, then its partition.
#[divan::bench(args = SIZES)]
fn from_dense_and_partition(bencher: Bencher, d: usize) {
    let m = dense(d);
    bencher.bench_local(|| CausalGraph::from_dense(d, d + 1, &m).unwrap().partition());
}

/// The abstraction (partition, then the restricted graph).
#[divan::bench(args = SIZES)]
fn abstraction(bencher: Bencher, d: usize) {
    let g = CausalGraph::from_dense(d, d + 1, &dense(d)).unwrap();
    bencher.bench_local(|| g.abstraction());
}
