//! The causal DAG over objects: named families, the mini-language, random DAGs, and the exact
//! one-step ground-truth graph that an intervention induces.

use rand::RngExt;
use rand_pcg::Pcg64;

use crate::ChemicalError;

/// Stream of the PCG generator that draws random DAGs (kept apart from the CPT and env streams).
const DAG_STREAM: u128 = 0xd4c5_0001;

/// The named graph families accepted by [`Dag::named`].
pub const NAMES: [&str; 8] = [
    "chain", "collider", "full", "tree", "jungle", "bidiag", "fork", "random",
];

/// A directed acyclic graph over `n` objects. `parents[j]` lists the parents of `j` (ascending).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Dag {
    n: usize,
    parents: Vec<Vec<usize>>,
    /// A topological order: the smallest available index first (so index order whenever all
    /// edges go from lower to higher indices).
    order: Vec<usize>,
    /// `descendants[k]`: the strict descendants of `k`, in topological order.
    descendants: Vec<Vec<usize>>,
}

impl Dag {
    /// Builds a DAG from a dense adjacency matrix (`adj[j * n + i]`: edge `i -> j`, row = child,
    /// column = parent). Self-loops and cycles are errors.
    pub fn from_adjacency(n: usize, adj: &[bool]) -> Result<Self, ChemicalError> {
        if n == 0 {
            return Err(ChemicalError::Graph(
                "a DAG needs at least one object".into(),
            ));
        }
        if adj.len() != n * n {
            return Err(ChemicalError::Graph(format!(
                "adjacency matrix must have shape ({n}, {n}), got {} entries",
                adj.len()
            )));
        }
        let mut parents = vec![Vec::new(); n];
        for (j, row) in adj.chunks(n).enumerate() {
            for (i, &edge) in row.iter().enumerate() {
                if edge {
                    if i == j {
                        return Err(ChemicalError::Graph(format!(
                            "self-loop on object {j} (adjacency[{j}, {j}] is set)"
                        )));
                    }
                    parents[j].push(i);
                }
            }
        }
        Self::from_parents(parents)
    }

    fn from_parents(parents: Vec<Vec<usize>>) -> Result<Self, ChemicalError> {
        let n = parents.len();
        let mut children = vec![Vec::new(); n];
        let mut indegree = vec![0usize; n];
        for (j, ps) in parents.iter().enumerate() {
            indegree[j] = ps.len();
            for &i in ps {
                children[i].push(j);
            }
        }
        // Kahn's algorithm, always taking the smallest ready index.
        let mut ready: std::collections::BTreeSet<usize> =
            (0..n).filter(|&j| indegree[j] == 0).collect();
        let mut order = Vec::with_capacity(n);
        while let Some(i) = ready.pop_first() {
            order.push(i);
            for &j in &children[i] {
                indegree[j] -= 1;
                if indegree[j] == 0 {
                    ready.insert(j);
                }
            }
        }
        if order.len() < n {
            let on_cycle: Vec<usize> = (0..n).filter(|&j| indegree[j] > 0).collect();
            return Err(ChemicalError::Graph(format!(
                "the graph has a cycle through objects {on_cycle:?}"
            )));
        }
        let mut position = vec![0; n];
        for (p, &j) in order.iter().enumerate() {
            position[j] = p;
        }
        let descendants = (0..n)
            .map(|k| {
                let mut seen = vec![false; n];
                let mut stack = vec![k];
                while let Some(i) = stack.pop() {
                    for &j in &children[i] {
                        if !seen[j] {
                            seen[j] = true;
                            stack.push(j);
                        }
                    }
                }
                let mut desc: Vec<usize> = (0..n).filter(|&j| seen[j]).collect();
                desc.sort_by_key(|&j| position[j]);
                desc
            })
            .collect();
        Ok(Dag {
            n,
            parents,
            order,
            descendants,
        })
    }

    /// Builds the DAG named by `spec` over `n` objects:
    ///
    /// * `"chain"` (`0 -> 1 -> ... -> n-1`), `"collider"` (`{0..n-2} -> n-1`), `"full"`
    ///   (`i -> j` for all `i < j`), `"fork"` (`0 -> {1..n-1}`), `"tree"` (binary tree in heap
    ///   order: parent of `j` is `(j - 1) / 2`), `"jungle"` (the tree plus an edge from each
    ///   grandparent), `"bidiag"` (`j-2 -> j` and `j-1 -> j`); a name may carry the object count
    ///   (`"chain10"`), which must then equal `n`;
    /// * `"random"`: a random DAG from `seed` (object `j` takes each `i < j` as a parent with
    ///   probability `min(j / 2, 5) / (j + 1)`, as in the authors' release);
    /// * anything else is parsed as the mini-language (see [`Dag::parse`]).
    pub fn named(spec: &str, n: usize, seed: u64) -> Result<Self, ChemicalError> {
        if n == 0 {
            return Err(ChemicalError::Graph(
                "a DAG needs at least one object".into(),
            ));
        }
        let trimmed = spec.trim();
        let name_end = trimmed
            .find(|c: char| !c.is_ascii_alphabetic())
            .unwrap_or(trimmed.len());
        let (name, count) = trimmed.split_at(name_end);
        let family: Option<fn(usize) -> Vec<usize>> = match name {
            "chain" => Some(|j| if j > 0 { vec![j - 1] } else { vec![] }),
            "full" => Some(|j| (0..j).collect()),
            "fork" => Some(|j| if j > 0 { vec![0] } else { vec![] }),
            "tree" => Some(|j| if j > 0 { vec![(j - 1) / 2] } else { vec![] }),
            "jungle" => Some(|j| {
                let mut ps = Vec::new();
                if j > 0 {
                    let p = (j - 1) / 2;
                    if p > 0 {
                        ps.push((p - 1) / 2);
                    }
                    ps.push(p);
                }
                ps
            }),
            "bidiag" => Some(|j| (j.saturating_sub(2)..j).collect()),
            "collider" | "random" => None,
            "" => return Self::parse(spec, n),
            _ => {
                return Err(ChemicalError::Graph(format!(
                    "unknown graph {spec:?}: expected one of {NAMES:?}, a mini-language string \
                     such as \"0->1->3,0->2\" or an adjacency matrix"
                )));
            }
        };
        if !count.is_empty() {
            match count.parse::<usize>() {
                Ok(m) if m == n => {}
                Ok(m) => {
                    return Err(ChemicalError::Graph(format!(
                        "graph {spec:?} is for {m} objects, but num_objects is {n}"
                    )));
                }
                Err(_) => {
                    return Err(ChemicalError::Graph(format!(
                        "unknown graph {spec:?}: expected one of {NAMES:?} (optionally with the \
                         object count, e.g. \"chain10\")"
                    )));
                }
            }
        }
        let parents: Vec<Vec<usize>> = match (name, family) {
            (_, Some(f)) => (0..n).map(f).collect(),
            ("collider", None) => (0..n)
                .map(|j| if j + 1 == n { (0..j).collect() } else { vec![] })
                .collect(),
            _ => {
                let mut rng = Pcg64::new(u128::from(seed), DAG_STREAM);
                (0..n)
                    .map(|j| {
                        let p = (0.5 * j as f64).min(5.0) / (j as f64 + 1.0);
                        (0..j).filter(|_| rng.random_bool(p)).collect()
                    })
                    .collect()
            }
        };
        Self::from_parents(parents)
    }

    /// Parses the DAG mini-language over `n` objects.
    ///
    /// ```text
    /// GRAPH = CHAIN { "," CHAIN }       CHAIN = ITEM { "->" ITEM }
    /// ITEM  = INT | "{" ELEM { "," ELEM } "}"       ELEM = INT | INT "-" INT
    /// ```
    ///
    /// `a -> b` links every element of `a` to every element of `b`. Between two sets only the
    /// pairs from a lower to a higher index are linked, so `"{0-9}->{0-9}"` is the full DAG.
    /// Errors (malformed text, an index >= n, a self-loop, a cycle) say where.
    pub fn parse(spec: &str, n: usize) -> Result<Self, ChemicalError> {
        let mut parser = Parser {
            text: spec,
            bytes: spec.as_bytes(),
            pos: 0,
            n,
        };
        let mut adj = vec![false; n * n];
        loop {
            let (mut prev, mut prev_set, mut prev_at) = parser.item()?;
            while parser.eat("->") {
                let (next, next_set, next_at) = parser.item()?;
                for &i in &prev {
                    for &j in &next {
                        if prev_set && next_set && i >= j {
                            continue;
                        }
                        if i == j {
                            return Err(parser.error_at(
                                prev_at.min(next_at),
                                &format!("self-loop on object {i}"),
                            ));
                        }
                        adj[j * n + i] = true;
                    }
                }
                (prev, prev_set, prev_at) = (next, next_set, next_at);
            }
            if parser.at_end() {
                break;
            }
            if !parser.eat(",") {
                return Err(parser.error_here("expected \"->\" or \",\""));
            }
        }
        Self::from_adjacency(n, &adj).map_err(|e| match e {
            ChemicalError::Graph(msg) => ChemicalError::Graph(format!("graph {spec:?}: {msg}")),
            other => other,
        })
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True for a DAG without objects (never: construction rejects it).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Parents of object `j`, ascending.
    pub fn parents(&self, j: usize) -> &[usize] {
        &self.parents[j]
    }

    /// Strict descendants of object `k` in topological order.
    pub fn descendants(&self, k: usize) -> &[usize] {
        &self.descendants[k]
    }

    /// A topological order of all objects.
    pub fn order(&self) -> &[usize] {
        &self.order
    }

    /// Dense adjacency `(n, n)`, row = child, column = parent.
    pub fn adjacency(&self) -> Vec<bool> {
        let mut adj = vec![false; self.n * self.n];
        for (j, ps) in self.parents.iter().enumerate() {
            for &i in ps {
                adj[j * self.n + i] = true;
            }
        }
        adj
    }

    /// The exact one-step dependence between object colors, `(n, n)` row-major: entry `[j, i]`
    /// (for `i != j`) is true iff `color_j(t+1)` depends on `color_i(t)` for some action.
    ///
    /// An intervention on `k` sets `color_k` and resamples every descendant of `k` in
    /// topological order from its parents' newest colors. A resampled node `m` reads the old
    /// color of each parent outside `{k} U desc(k)`; its value reaches `j` iff `m` is an
    /// ancestor of `j` (or `j` itself). Hence `i -> j` iff, for some `k` with `j` in `desc(k)`,
    /// `i` is outside `{k} U desc(k)` and a parent of some `m` in `desc(k)` that is `j` or an
    /// ancestor of `j`. The diagonal is left false here.
    pub fn one_step_color_graph(&self) -> Vec<bool> {
        let n = self.n;
        let mut graph = vec![false; n * n];
        for k in 0..n {
            let mut affected = vec![false; n];
            affected[k] = true;
            for &m in &self.descendants[k] {
                affected[m] = true;
            }
            for &j in &self.descendants[k] {
                // m in desc(k) with m == j or m an ancestor of j, i.e. j in {m} U desc(m).
                for &m in &self.descendants[k] {
                    if m != j && !self.descendants[m].contains(&j) {
                        continue;
                    }
                    for &i in &self.parents[m] {
                        if !affected[i] {
                            graph[j * n + i] = true;
                        }
                    }
                }
            }
        }
        graph
    }

    /// The one-step ground-truth graph over the `3n` state variables (per object: color, x, y)
    /// and the action, `(3n, 3n + 1)` row-major (row = effect, column = cause, last column =
    /// action). Every variable has its diagonal edge (Assumption A3); every color depends on
    /// the action; positions depend on nothing else.
    pub fn ground_truth_graph(&self) -> Vec<bool> {
        let n = self.n;
        let d = 3 * n;
        let cols = d + 1;
        let colors = self.one_step_color_graph();
        let mut graph = vec![false; d * cols];
        for v in 0..d {
            graph[v * cols + v] = true;
        }
        for j in 0..n {
            graph[3 * j * cols + d] = true;
            for i in 0..n {
                if colors[j * n + i] {
                    graph[3 * j * cols + 3 * i] = true;
                }
            }
        }
        graph
    }
}

struct Parser<'a> {
    text: &'a str,
    bytes: &'a [u8],
    pos: usize,
    n: usize,
}

impl Parser<'_> {
    fn skip_ws(&mut self) {
        while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }

    fn at_end(&mut self) -> bool {
        self.skip_ws();
        self.pos >= self.bytes.len()
    }

    fn eat(&mut self, token: &str) -> bool {
        self.skip_ws();
        if self.bytes[self.pos..].starts_with(token.as_bytes()) {
            self.pos += token.len();
            true
        } else {
            false
        }
    }

    fn error_at(&self, at: usize, msg: &str) -> ChemicalError {
        ChemicalError::Graph(format!(
            "graph {:?}: {msg} at position {at} (near {:?})",
            self.text,
            self.text.get(at..).unwrap_or("")
        ))
    }

    fn error_here(&mut self, msg: &str) -> ChemicalError {
        self.skip_ws();
        if self.pos >= self.bytes.len() {
            ChemicalError::Graph(format!("graph {:?}: {msg} at the end", self.text))
        } else {
            self.error_at(self.pos, msg)
        }
    }

    fn int(&mut self) -> Result<usize, ChemicalError> {
        self.skip_ws();
        let start = self.pos;
        while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_digit() {
            self.pos += 1;
        }
        if start == self.pos {
            return Err(self.error_here("expected an object index"));
        }
        let value: usize = self.text[start..self.pos]
            .parse()
            .map_err(|_| self.error_at(start, "object index too large"))?;
        if value >= self.n {
            return Err(self.error_at(
                start,
                &format!("object {value} out of range for {} objects", self.n),
            ));
        }
        Ok(value)
    }

    /// One ITEM: the objects it names, whether it is a set, and where it starts.
    fn item(&mut self) -> Result<(Vec<usize>, bool, usize), ChemicalError> {
        self.skip_ws();
        let start = self.pos;
        if !self.eat("{") {
            return Ok((vec![self.int()?], false, start));
        }
        let mut members = Vec::new();
        loop {
            let a = self.int()?;
            if self.eat("-") {
                let b = self.int()?;
                members.extend(a.min(b)..=a.max(b));
            } else {
                members.push(a);
            }
            if self.eat("}") {
                break;
            }
            if !self.eat(",") {
                return Err(self.error_here("expected \",\", \"-\" or \"}\" in a set"));
            }
        }
        members.sort_unstable();
        members.dedup();
        Ok((members, true, start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn edges(dag: &Dag) -> Vec<(usize, usize)> {
        (0..dag.len())
            .flat_map(|j| dag.parents(j).iter().map(move |&i| (i, j)))
            .collect()
    }

    #[test]
    fn named_families() {
        let chain = Dag::named("chain", 4, 0).unwrap();
        assert_eq!(edges(&chain), vec![(0, 1), (1, 2), (2, 3)]);
        let collider = Dag::named("collider", 4, 0).unwrap();
        assert_eq!(edges(&collider), vec![(0, 3), (1, 3), (2, 3)]);
        let full = Dag::named("full", 3, 0).unwrap();
        assert_eq!(edges(&full), vec![(0, 1), (0, 2), (1, 2)]);
        let fork = Dag::named("fork", 3, 0).unwrap();
        assert_eq!(edges(&fork), vec![(0, 1), (0, 2)]);
        // The release's tree10 / jungle10 / bidiag10 strings give the same DAGs.
        let release = [
            ("tree", "0->1->3->7,0->2->6,1->4->9,3->8,2->5"),
            (
                "jungle",
                "0->1->3->7,3->8,1->4->9,0->2->5,2->6,0->3,0->4,0->5,0->6,1->7,1->8,1->9",
            ),
            (
                "bidiag",
                "{0-1}->{1-2}->{2-3}->{3-4}->{4-5}->{5-6}->{6-7}->{7-8}->{8-9}",
            ),
            ("full", "{0-9}->{0-9}"),
            ("collider", "{0-8}->9"),
        ];
        for (name, text) in release {
            assert_eq!(
                Dag::named(name, 10, 0).unwrap(),
                Dag::parse(text, 10).unwrap(),
                "{name}"
            );
        }
        assert!(Dag::named("chain10", 10, 0).is_ok());
        let err = Dag::named("chain10", 5, 0).unwrap_err().to_string();
        assert!(err.contains("10 objects"), "{err}");
    }

    #[test]
    fn mini_language() {
        let dag = Dag::parse("0->1->3,0->2", 4).unwrap();
        assert_eq!(edges(&dag), vec![(0, 1), (0, 2), (1, 3)]);
        let dag = Dag::parse(" {0-2, 4} -> 5 ", 6).unwrap();
        assert_eq!(edges(&dag), vec![(0, 5), (1, 5), (2, 5), (4, 5)]);
        // Edges against the index order are fine as long as the graph stays acyclic.
        let dag = Dag::parse("2->0", 3).unwrap();
        assert_eq!(dag.order(), &[1, 2, 0]);
        assert_eq!(dag.descendants(2), &[0]);
    }

    #[test]
    fn errors_say_where() {
        let cases = [
            ("0->->1", "expected an object index at position 3"),
            ("0->1 1", "expected \"->\" or \",\" at position 5"),
            ("0->7", "object 7 out of range for 4 objects at position 3"),
            ("1->1", "self-loop on object 1"),
            ("0->1->2->0", "cycle through objects [0, 1, 2]"),
            (
                "{0-2->3",
                "expected \",\", \"-\" or \"}\" in a set at position 4",
            ),
            ("0->", "expected an object index at the end"),
        ];
        for (text, expected) in cases {
            let err = Dag::parse(text, 4).unwrap_err().to_string();
            assert!(err.contains(expected), "{text}: {err}");
        }
        let err = Dag::from_adjacency(2, &[false, true, true, false])
            .unwrap_err()
            .to_string();
        assert!(err.contains("cycle"), "{err}");
        let err = Dag::from_adjacency(2, &[true, false, false, false])
            .unwrap_err()
            .to_string();
        assert!(err.contains("self-loop on object 0"), "{err}");
    }

    #[test]
    fn random_dags_are_seeded() {
        let a = Dag::named("random", 10, 1).unwrap();
        assert_eq!(a, Dag::named("random", 10, 1).unwrap());
        assert_ne!(a, Dag::named("random", 10, 2).unwrap());
        assert!(edges(&a).iter().all(|&(i, j)| i < j));
    }

    #[test]
    fn ground_truth_closed_forms() {
        let n = 10;
        let chain = Dag::named("chain", n, 0).unwrap().one_step_color_graph();
        assert!(chain.iter().all(|&e| !e), "a chain has no cross edge");
        let full = Dag::named("full", n, 0).unwrap().one_step_color_graph();
        for j in 0..n {
            for i in 0..n {
                assert_eq!(full[j * n + i], i + 2 <= j, "full {i}->{j}");
            }
        }
        let collider = Dag::named("collider", n, 0).unwrap();
        let graph = collider.one_step_color_graph();
        let adj = collider.adjacency();
        assert_eq!(graph, adj, "in a collider every DAG edge exists");
        let gt = Dag::named("chain", 3, 0).unwrap().ground_truth_graph();
        let cols = 10;
        for v in 0..9 {
            for c in 0..cols {
                let expected = c == v || (c == 9 && v % 3 == 0);
                assert_eq!(gt[v * cols + c], expected, "chain3 [{v}, {c}]");
            }
        }
    }
}
