//! Causal-graph analysis for Causal Dynamics Learning (Wang et al., ICML 2022, Sec. 3.2): the
//! one-step causal dynamics graph, reachability over its time-unrolled form, the paper's
//! partition of the state variables and the state abstraction derived from it.
//!
//! # The graph convention
//!
//! A causal dynamics graph over `d` state variables and the action is a boolean matrix `G` of
//! shape `(d, d + 1)`, stored row-major: `G[j, i]` means `s_i(t) -> s_j(t+1)` for `i < d`, and
//! `G[j, d]` means `a(t) -> s_j(t+1)`. **Row = effect, column = cause, last column = the
//! action.** Every crate of cdl, and the Python package, uses this one orientation.
//!
//! The same one-step graph holds at every time step, so the time-unrolled graph has an edge
//! `s_i(t+k) -> s_j(t+k+1)` for every `k`. A directed path in the unrolled graph is therefore a
//! walk in `G` where each edge advances time by one step, and "ancestor" / "descendant over any
//! number of time steps" is reachability by walks of length at least one.
//!
//! * Controllable (Definition 1): descendants of the action, i.e. variables reachable from some
//!   `j` with `G[j, d]`.
//! * Action-relevant (Definition 2): ancestors of controllable variables that are not
//!   controllable themselves.
//! * Action-irrelevant (Definition 3): everything else.
//!
//! The abstraction `phi(s) = (s^C, s^R)` keeps the controllable and action-relevant variables;
//! the graph restricted to them is again a causal dynamics graph ([`CausalGraph::abstraction`]).
//!
//! # Example
//!
//! The causal dynamics model of the paper's Fig. 2, 0-based: `a -> s1`, `s1 -> s2`, `s3 -> s2`,
//! `s4 -> s3`, the dashed `s4 -> s5`, and every self-loop.
//!
//! ```
//! use cdl_graph::{CausalGraph, VariableKind};
//!
//! let (d, action) = (5, 5);
//! let mut edges = vec![(0, action), (1, 0), (1, 2), (2, 3), (4, 3)]; // (effect, cause)
//! edges.extend((0..d).map(|i| (i, i)));
//! let g = CausalGraph::from_edges(d, &edges)?;
//!
//! let p = g.partition();
//! assert_eq!(p.controllable, [0, 1]); // s1, s2
//! assert_eq!(p.action_relevant, [2, 3]); // s3, s4: s4(t) -> s3(t+1) -> s2(t+2)
//! assert_eq!(p.action_irrelevant, [4]); // s5
//! assert_eq!(p.kinds()[3], VariableKind::ActionRelevant);
//!
//! // phi(s) = (s^C, s^R): the kept variables and their graph, the action still last.
//! let (kept, sub) = g.abstraction();
//! assert_eq!(kept, [0, 1, 2, 3]);
//! assert!(sub.has_edge(0, sub.num_variables()));
//!
//! // s4 reaches s2 in exactly two steps, not one.
//! let influence = g.influence(2);
//! assert!(!influence[0].has_edge(1, 3) && influence[1].has_edge(1, 3));
//! # Ok::<(), cdl_graph::GraphError>(())
//! ```

#![warn(missing_docs)]

mod bitset;

use bitset::BitSet;
use thiserror::Error;

/// Errors of the graph engine. Every variant names the offending input.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum GraphError {
    /// The matrix is not `(d, d + 1)` for some `d >= 1`.
    #[error("graph must have shape (d, d + 1) with d >= 1, got shape ({rows}, {cols})")]
    Shape {
        /// Rows given.
        rows: usize,
        /// Columns given.
        cols: usize,
    },
    /// The flat buffer does not hold `rows * cols` entries.
    #[error("graph buffer has {len} entries, expected {rows} * {cols} = {}", rows * cols)]
    BufferLength {
        /// Rows of the shape given.
        rows: usize,
        /// Columns of the shape given.
        cols: usize,
        /// Entries in the buffer.
        len: usize,
    },
    /// A score is NaN.
    #[error("score matrix of shape ({rows}, {cols}) contains NaN at [{row}, {col}]")]
    NanScore {
        /// Rows of the score matrix.
        rows: usize,
        /// Columns of the score matrix.
        cols: usize,
        /// Row (effect) of the first NaN.
        row: usize,
        /// Column (cause) of the first NaN.
        col: usize,
    },
    /// The threshold is NaN.
    #[error("threshold must be a number, got NaN")]
    NanThreshold,
    /// A variable index is out of range.
    #[error("variable index {index} out of range for a graph over {d} variables")]
    Index {
        /// The index given.
        index: usize,
        /// The number of state variables.
        d: usize,
    },
    /// An edge's cause is outside `0 ..= d` (`d` is the action) or its effect outside `0 .. d`.
    #[error(
        "edge (effect {effect}, cause {cause}) out of range for a graph over {d} variables \
         (effect < {d}, cause <= {d})"
    )]
    Edge {
        /// The edge's effect (row).
        effect: usize,
        /// The edge's cause (column; `d` is the action).
        cause: usize,
        /// The number of state variables.
        d: usize,
    },
}

/// A one-step causal dynamics graph in the `(d, d + 1)` orientation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CausalGraph {
    d: usize,
    /// `parents[j]` has bit `i` set iff `G[j, i]`; bit `d` is the action.
    parents: Vec<BitSet>,
}

/// The paper's split of the state variables (Definitions 1-3), each list sorted ascending.
/// Every variable is in exactly one list.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Partition {
    /// `s^C`: descendants of the action (Definition 1).
    pub controllable: Vec<usize>,
    /// `s^R`: ancestors of controllable variables that are not controllable (Definition 2).
    pub action_relevant: Vec<usize>,
    /// `s^I`: the rest (Definition 3); the abstraction omits them.
    pub action_irrelevant: Vec<usize>,
}

/// Kind of a state variable in a [`Partition`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VariableKind {
    /// A descendant of the action.
    Controllable,
    /// Not controllable, but an ancestor of a controllable variable.
    ActionRelevant,
    /// Neither: no influence on what the action can change.
    ActionIrrelevant,
}

impl Partition {
    /// The kind of every variable, indexed by variable.
    pub fn kinds(&self) -> Vec<VariableKind> {
        let d = self.controllable.len() + self.action_relevant.len() + self.action_irrelevant.len();
        let mut kinds = vec![VariableKind::ActionIrrelevant; d];
        for &i in &self.controllable {
            kinds[i] = VariableKind::Controllable;
        }
        for &i in &self.action_relevant {
            kinds[i] = VariableKind::ActionRelevant;
        }
        kinds
    }
}

fn check_shape(rows: usize, cols: usize, len: usize) -> Result<(), GraphError> {
    if rows == 0 || cols != rows + 1 {
        return Err(GraphError::Shape { rows, cols });
    }
    if len != rows * cols {
        return Err(GraphError::BufferLength { rows, cols, len });
    }
    Ok(())
}

impl CausalGraph {
    /// Builds a graph from a row-major boolean `(rows, cols)` buffer.
    pub fn from_dense(rows: usize, cols: usize, data: &[bool]) -> Result<Self, GraphError> {
        check_shape(rows, cols, data.len())?;
        let parents = data
            .chunks_exact(cols)
            .map(|row| {
                let mut set = BitSet::new(cols);
                for (i, &edge) in row.iter().enumerate() {
                    if edge {
                        set.insert(i);
                    }
                }
                set
            })
            .collect();
        Ok(Self { d: rows, parents })
    }

    /// Builds a graph over `d` variables from `(effect, cause)` pairs; `cause == d` is the
    /// action. Repeated pairs are allowed.
    pub fn from_edges(d: usize, edges: &[(usize, usize)]) -> Result<Self, GraphError> {
        let cols = d + 1;
        let mut dense = vec![false; d * cols];
        for &(effect, cause) in edges {
            if effect >= d || cause > d {
                return Err(GraphError::Edge { effect, cause, d });
            }
            dense[effect * cols + cause] = true;
        }
        Self::from_dense(d, cols, &dense)
    }

    /// Builds a graph from a row-major float score buffer: edge iff `score >= threshold`
    /// (the paper's `CMI >= epsilon`). NaN scores or a NaN threshold are errors.
    pub fn from_scores(
        rows: usize,
        cols: usize,
        scores: &[f64],
        threshold: f64,
    ) -> Result<Self, GraphError> {
        check_shape(rows, cols, scores.len())?;
        if threshold.is_nan() {
            return Err(GraphError::NanThreshold);
        }
        if let Some(pos) = scores.iter().position(|s| s.is_nan()) {
            return Err(GraphError::NanScore {
                rows,
                cols,
                row: pos / cols,
                col: pos % cols,
            });
        }
        let edges: Vec<bool> = scores.iter().map(|&s| s >= threshold).collect();
        Self::from_dense(rows, cols, &edges)
    }

    /// Number of state variables `d`.
    pub fn num_variables(&self) -> usize {
        self.d
    }

    /// Whether `G[effect, cause]` is set; `cause == d` is the action.
    pub fn has_edge(&self, effect: usize, cause: usize) -> bool {
        self.parents[effect].contains(cause)
    }

    /// The row-major `(d, d + 1)` boolean matrix.
    pub fn to_dense(&self) -> Vec<bool> {
        let cols = self.d + 1;
        let mut out = vec![false; self.d * cols];
        for (j, row) in self.parents.iter().enumerate() {
            for i in row.iter() {
                out[j * cols + i] = true;
            }
        }
        out
    }

    /// Children lists over state variables only: `children[i]` holds every `j` with `G[j, i]`.
    fn children(&self) -> Vec<Vec<usize>> {
        let mut children = vec![Vec::new(); self.d];
        for (j, row) in self.parents.iter().enumerate() {
            for i in row.iter().filter(|&i| i < self.d) {
                children[i].push(j);
            }
        }
        children
    }

    /// Parent lists over state variables only: `parents[j]` holds every `i < d` with `G[j, i]`.
    fn state_parents(&self) -> Vec<Vec<usize>> {
        self.parents
            .iter()
            .map(|row| row.iter().filter(|&i| i < self.d).collect())
            .collect()
    }

    /// Variables reachable from `start` along `next` adjacency lists, `start` included.
    fn closure(&self, start: impl IntoIterator<Item = usize>, next: &[Vec<usize>]) -> BitSet {
        let mut seen = BitSet::new(self.d);
        let mut queue = Vec::with_capacity(self.d);
        for v in start {
            if !seen.contains(v) {
                seen.insert(v);
                queue.push(v);
            }
        }
        while let Some(v) = queue.pop() {
            for &w in &next[v] {
                if !seen.contains(w) {
                    seen.insert(w);
                    queue.push(w);
                }
            }
        }
        seen
    }

    /// The paper's partition into controllable, action-relevant and action-irrelevant variables.
    pub fn partition(&self) -> Partition {
        let d = self.d;
        let children = self.children();
        let action_children = (0..d).filter(|&j| self.has_edge(j, d));
        let controllable = self.closure(action_children, &children);
        // Ancestors of controllable variables: walk parent edges backwards from them.
        let ancestors = self.closure(controllable.iter(), &self.state_parents());
        let mut partition = Partition::default();
        for v in 0..d {
            if controllable.contains(v) {
                partition.controllable.push(v);
            } else if ancestors.contains(v) {
                partition.action_relevant.push(v);
            } else {
                partition.action_irrelevant.push(v);
            }
        }
        partition
    }

    /// The abstraction `phi(s) = (s^C, s^R)`: the kept variables (ascending) and the graph
    /// restricted to them, shape `(k, k + 1)` with the action last.
    pub fn abstraction(&self) -> (Vec<usize>, CausalGraph) {
        let partition = self.partition();
        let mut kept = partition.controllable;
        kept.extend(partition.action_relevant);
        kept.sort_unstable();
        let sub = self
            .restrict(&kept)
            .expect("kept indices come from this graph");
        (kept, sub)
    }

    /// The graph restricted to the variables `keep` (in the given order) and the action.
    pub fn restrict(&self, keep: &[usize]) -> Result<CausalGraph, GraphError> {
        if let Some(&index) = keep.iter().find(|&&i| i >= self.d) {
            return Err(GraphError::Index { index, d: self.d });
        }
        let k = keep.len();
        let parents = keep
            .iter()
            .map(|&j| {
                let mut row = BitSet::new(k + 1);
                for (new_i, &i) in keep.iter().enumerate() {
                    if self.has_edge(j, i) {
                        row.insert(new_i);
                    }
                }
                if self.has_edge(j, self.d) {
                    row.insert(k);
                }
                row
            })
            .collect();
        Ok(CausalGraph { d: k, parents })
    }

    /// Multi-step influence: element `k - 1` (for `k = 1..=steps`) is the `(d, d + 1)` matrix
    /// whose `[j, i]` says that `s_i(t)` (or, in the last column, `a(t)`) can affect `s_j(t+k)`,
    /// i.e. there is a walk of exactly `k` edges in the unrolled graph. Self-loops are taken
    /// from `G` as given (add the diagonal first to apply Assumption A3).
    pub fn influence(&self, steps: usize) -> Vec<CausalGraph> {
        let d = self.d;
        let mut out = Vec::with_capacity(steps);
        let mut current = self.clone();
        for _ in 0..steps {
            out.push(current.clone());
            // next[j] = union over parents m < d of G[j] of current[m]:
            // a walk of k + 1 edges into j ends with an edge m -> j.
            let next: Vec<BitSet> = self
                .parents
                .iter()
                .map(|row| {
                    let mut acc = BitSet::new(d + 1);
                    for m in row.iter().filter(|&m| m < d) {
                        acc.union_with(&current.parents[m]);
                    }
                    acc
                })
                .collect();
            current = CausalGraph { d, parents: next };
        }
        out
    }

    /// A copy with every diagonal entry `G[i, i]` set (Assumption A3).
    pub fn with_diagonal(&self) -> CausalGraph {
        let mut g = self.clone();
        for (i, row) in g.parents.iter_mut().enumerate() {
            row.insert(i);
        }
        g
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// Builds a graph from `(effect, cause)` edges; `cause == d` is the action.
    fn graph(d: usize, edges: &[(usize, usize)]) -> CausalGraph {
        let mut dense = vec![false; d * (d + 1)];
        for &(j, i) in edges {
            dense[j * (d + 1) + i] = true;
        }
        CausalGraph::from_dense(d, d + 1, &dense).unwrap()
    }

    /// The example of the paper's Fig. 2 (0-based): a -> s1, s1 -> s2, s3 -> s2, s4 -> s3 (so
    /// s4 is an ancestor of s2 through s4(t) -> s3(t+1) -> s2(t+2)), s4 -> s5 dashed, all
    /// self-loops.
    fn paper_example() -> CausalGraph {
        let a = 5;
        let mut edges = vec![(0, a), (1, 0), (1, 2), (2, 3), (4, 3)];
        edges.extend((0..5).map(|i| (i, i)));
        graph(5, &edges)
    }

    #[test]
    fn paper_example_partition() {
        let p = paper_example().partition();
        assert_eq!(p.controllable, vec![0, 1]);
        assert_eq!(p.action_relevant, vec![2, 3]);
        assert_eq!(p.action_irrelevant, vec![4]);
    }

    #[test]
    fn dashed_edge_does_not_change_the_split() {
        let a = 5;
        let mut edges = vec![(0, a), (1, 0), (1, 2), (2, 3)];
        edges.extend((0..5).map(|i| (i, i)));
        assert_eq!(graph(5, &edges).partition(), paper_example().partition());
    }

    #[test]
    fn abstraction_restricts_to_kept_variables() {
        let (kept, sub) = paper_example().abstraction();
        assert_eq!(kept, vec![0, 1, 2, 3]);
        assert_eq!(sub.num_variables(), 4);
        assert!(sub.has_edge(0, 4), "action column moves to the end");
        assert!(sub.has_edge(1, 2));
        assert!(sub.has_edge(2, 3));
        assert!(!sub.has_edge(1, 3));
    }

    #[test]
    fn influence_follows_walks_of_exact_length() {
        let g = paper_example();
        let inf = g.influence(3);
        assert!(!inf[0].has_edge(1, 3), "s4 does not reach s2 in one step");
        assert!(inf[1].has_edge(1, 3), "s4(t) -> s3(t+1) -> s2(t+2)");
        assert!(inf[1].has_edge(1, 5), "a(t) -> s1(t+1) -> s2(t+2)");
        assert!(!inf[2].has_edge(3, 5), "the action never reaches s4");
        // Without self-loops, a chain 0 -> 1 only reaches 1 at exactly one step.
        let chain = graph(2, &[(1, 0)]);
        let inf = chain.influence(2);
        assert!(inf[0].has_edge(1, 0));
        assert!(!inf[1].has_edge(1, 0));
    }

    #[test]
    fn empty_graph_is_all_irrelevant() {
        let p = graph(3, &[]).partition();
        assert_eq!(p.action_irrelevant, vec![0, 1, 2]);
    }

    #[test]
    fn bad_shapes_are_errors_not_panics() {
        assert_eq!(
            CausalGraph::from_dense(3, 3, &[false; 9]),
            Err(GraphError::Shape { rows: 3, cols: 3 })
        );
        assert_eq!(
            CausalGraph::from_dense(0, 1, &[]),
            Err(GraphError::Shape { rows: 0, cols: 1 })
        );
        assert!(matches!(
            CausalGraph::from_dense(2, 3, &[false; 5]),
            Err(GraphError::BufferLength { .. })
        ));
        assert!(matches!(
            CausalGraph::from_scores(1, 2, &[0.5, f64::NAN], 0.1),
            Err(GraphError::NanScore { row: 0, col: 1, .. })
        ));
        assert_eq!(
            CausalGraph::from_scores(1, 2, &[0.5, 0.1], f64::NAN),
            Err(GraphError::NanThreshold)
        );
        assert!(matches!(
            paper_example().restrict(&[7]),
            Err(GraphError::Index { index: 7, d: 5 })
        ));
    }

    #[test]
    fn from_edges_matches_the_dense_matrix_and_checks_indices() {
        let edges = [(0, 2), (1, 0), (1, 0)];
        assert_eq!(
            CausalGraph::from_edges(2, &edges).unwrap(),
            graph(2, &edges)
        );
        assert_eq!(
            CausalGraph::from_edges(2, &[(2, 0)]),
            Err(GraphError::Edge {
                effect: 2,
                cause: 0,
                d: 2
            })
        );
        assert!(matches!(
            CausalGraph::from_edges(2, &[(0, 3)]),
            Err(GraphError::Edge { cause: 3, .. })
        ));
        assert!(matches!(
            CausalGraph::from_edges(0, &[]),
            Err(GraphError::Shape { rows: 0, .. })
        ));
    }

    #[test]
    fn scores_threshold_inclusively() {
        let g = CausalGraph::from_scores(1, 2, &[0.02, 0.0199], 0.02).unwrap();
        assert!(g.has_edge(0, 0));
        assert!(!g.has_edge(0, 1));
    }

    /// Reference: Floyd-Warshall style transitive closure on a dense matrix.
    #[allow(clippy::needless_range_loop)]
    fn reference_partition(g: &CausalGraph) -> Partition {
        let d = g.num_variables();
        // reach[i][j]: walk of length >= 1 from i to j over state edges.
        let mut reach = vec![vec![false; d]; d];
        for i in 0..d {
            for (j, r) in reach[i].iter_mut().enumerate() {
                *r = g.has_edge(j, i);
            }
        }
        for k in 0..d {
            for i in 0..d {
                if reach[i][k] {
                    for j in 0..d {
                        if reach[k][j] {
                            reach[i][j] = true;
                        }
                    }
                }
            }
        }
        let controllable: Vec<bool> = (0..d)
            .map(|j| (0..d).any(|m| g.has_edge(m, d) && (m == j || reach[m][j])))
            .collect();
        let mut p = Partition::default();
        for v in 0..d {
            if controllable[v] {
                p.controllable.push(v);
            } else if (0..d).any(|c| controllable[c] && reach[v][c]) {
                p.action_relevant.push(v);
            } else {
                p.action_irrelevant.push(v);
            }
        }
        p
    }

    #[test]
    fn partition_matches_dense_closure_on_random_graphs() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
        for trial in 0..300 {
            let d = 1 + trial % 24;
            let density = [0.02, 0.08, 0.2][trial % 3];
            let dense: Vec<bool> = (0..d * (d + 1)).map(|_| rng.random_bool(density)).collect();
            let g = CausalGraph::from_dense(d, d + 1, &dense).unwrap();
            assert_eq!(g.partition(), reference_partition(&g), "trial {trial}");
            assert_eq!(g.to_dense(), dense);
        }
    }
}
