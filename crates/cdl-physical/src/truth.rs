//! The ground-truth causal graph of the physical environment.
//!
//! With the random objects' directions `e` as exogenous noise, a transition is a deterministic
//! function `s' = f(s, a, e)`. The one-step graph (`(d, d + 1)`, row = effect, column = cause,
//! last column = the action) has
//!
//! * `s_i(t) -> s_j(t+1)` iff two valid states `s, s~` that differ only in variable `i` give, under
//!   the same `a` and `e`, different `f_j`;
//! * `a(t) -> s_j(t+1)` iff two actions give different `f_j` from the same `s` and `e`.
//!
//! **Exhaustive enumeration** visits every valid placement (ordered distinct cells of all
//! objects), every `e` and every `a`. For a cause `i` the placements that agree on all other
//! variables form a group; comparing every member with the group's first member (the smallest
//! valid value of `i`) covers all pairs, because `f_j(u) != f_j(v)` implies that `u` or `v`
//! differs from the first member in `f_j`. The work is split over placements of the first two
//! objects (rayon); a cause (or the action) whose column is already full for every effect is
//! skipped (pruning cannot change the result: a full column stays full). For the action column
//! only `e = 0` (every distractor stays) is needed: `f(s, a, e) = g(h(s, e), a)` with `h` the
//! distractors' moves and `g` the agent's, and as `s` ranges over all placements so does
//! `h(s, 0) = s`, which already covers every `h(s, e)`. It costs at most
//! `placements * 5^R * actions * (d + 2)` transitions and is used when
//! `placements * 5^R * actions <= EXACT_LIMIT`.
//!
//! **Sampling** (larger boards) draws random `(s, e, a)`, a random other action and, for every
//! cause, a random other valid value. It finds only edges that exist: the estimate is a subgraph
//! of the truth, and [`GroundTruth::exact`] is false.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use cdl_parallel::Pool;
use rand::RngExt;

use crate::env::{random_placement, stream_rng};
use crate::rules::{Board, MAX_OBJECTS, NUM_DIRECTIONS, cell_x, cell_y, diff_mask, occupant, pack};

/// Largest `placements * 5^R * actions` enumerated exactly by [`TruthMethod::Auto`].
pub const EXACT_LIMIT: u64 = 1 << 30;
/// Samples drawn by [`TruthMethod::Auto`] when enumeration is infeasible.
pub const DEFAULT_SAMPLES: u64 = 1 << 21;
/// Samples per independently seeded work item (results do not depend on the thread count).
const SAMPLE_CHUNK: u64 = 1 << 14;
/// Version of the on-disk cache format (2: a checksum line closes the file).
const CACHE_VERSION: u32 = 2;

/// How to compute the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum TruthMethod {
    /// Exhaustive when `placements * 5^R * actions <= EXACT_LIMIT`, else `DEFAULT_SAMPLES` samples.
    Auto,
    /// Exhaustive enumeration, whatever it costs.
    Exact,
    /// A sampling estimate from `samples` random transitions drawn with `seed`.
    Sample {
        /// Random transitions to draw.
        samples: u64,
        /// Seed of the draws.
        seed: u64,
    },
}

/// A ground-truth graph and how it was obtained.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub struct GroundTruth {
    /// Number of state variables `d`.
    pub num_variables: usize,
    /// Row-major `(d, d + 1)` matrix: `graph[j * (d + 1) + i]` is the edge `i -> j`.
    pub graph: Vec<bool>,
    /// True for exhaustive enumeration, false for a sampling estimate (a subgraph of the truth).
    pub exact: bool,
    /// Enumerated `(state, e, action)` tuples (exact) or samples drawn (estimate).
    pub transitions: u64,
}

/// `placements * 5^R * actions`, or `None` when it overflows.
pub fn exhaustive_size(board: &Board) -> Option<u64> {
    let cells = (board.width() * board.height()) as u64;
    let mut size = 1u64;
    for k in 0..board.total_objects() as u64 {
        size = size.checked_mul(cells - k)?;
    }
    for _ in 0..board.num_random() {
        size = size.checked_mul(NUM_DIRECTIONS as u64)?;
    }
    size.checked_mul(board.num_actions() as u64)
}

/// The ground-truth graph of `board`, `(d, d + 1)` in the crate's convention.
///
/// With the random objects' directions `e` as exogenous noise, a transition is a deterministic
/// function `s' = f(s, a, e)`; `s_i(t) -> s_j(t+1)` iff two valid states that differ only in
/// variable `i` give, under the same `a` and `e`, different `f_j`, and `a(t) -> s_j(t+1)` iff two
/// actions give different `f_j` from the same `s` and `e`. [`TruthMethod::Exact`] (and
/// [`TruthMethod::Auto`] when [`exhaustive_size`] is at most [`EXACT_LIMIT`]) visits every
/// placement, distractor move and action, in parallel; sampling finds only edges that exist, so
/// its estimate is a subgraph of the truth and [`GroundTruth::exact`] is false. `prune` skips
/// causes whose column is already full (same result, faster).
pub fn ground_truth(board: &Board, method: TruthMethod, prune: bool) -> GroundTruth {
    let size = exhaustive_size(board);
    let method = match method {
        TruthMethod::Auto if size.is_some_and(|s| s <= EXACT_LIMIT) => TruthMethod::Exact,
        TruthMethod::Auto => TruthMethod::Sample {
            samples: DEFAULT_SAMPLES,
            seed: 0,
        },
        other => other,
    };
    let (columns, exact, transitions) = match method {
        TruthMethod::Sample { samples, seed } => {
            (sample(board, samples, seed, prune), false, samples)
        }
        _ => (enumerate(board, prune), true, size.unwrap_or(u64::MAX)),
    };
    let d = board.num_variables();
    let mut graph = vec![false; d * (d + 1)];
    for (i, column) in columns.iter().enumerate() {
        for j in 0..d {
            graph[j * (d + 1) + i] = column >> j & 1 == 1;
        }
    }
    GroundTruth {
        num_variables: d,
        graph,
        exact,
        transitions,
    }
}

/// Edge masks shared by the workers: `columns[i]` has bit `j` iff `i -> j` was found.
struct Columns {
    shared: Vec<AtomicU64>,
    full: u64,
    prune: bool,
    done: AtomicBool,
}

impl Columns {
    fn new(d: usize, prune: bool) -> Columns {
        Columns {
            shared: (0..=d).map(|_| AtomicU64::new(0)).collect(),
            full: if d == 64 { u64::MAX } else { (1u64 << d) - 1 },
            prune,
            done: AtomicBool::new(false),
        }
    }

    /// Which columns may be skipped (all-ones only when pruning), refreshed from the shared masks.
    fn saturated(&self, local: &[u64]) -> u128 {
        if !self.prune {
            return 0;
        }
        let mut skip = 0u128;
        for (i, (s, l)) in self.shared.iter().zip(local).enumerate() {
            if (s.load(Ordering::Relaxed) | l) == self.full {
                skip |= 1 << i;
            }
        }
        if skip.count_ones() as usize == self.shared.len() {
            self.done.store(true, Ordering::Relaxed);
        }
        skip
    }

    fn publish(&self, local: &[u64]) {
        for (s, &l) in self.shared.iter().zip(local) {
            if l & !s.load(Ordering::Relaxed) != 0 {
                s.fetch_or(l, Ordering::Relaxed);
            }
        }
    }

    fn finish(self) -> Vec<u64> {
        self.shared.into_iter().map(AtomicU64::into_inner).collect()
    }
}

/// Decodes `code` into the random objects' directions (base 5).
#[inline(always)]
fn decode_directions(mut code: usize, out: &mut [u8]) {
    for d in out.iter_mut() {
        *d = (code % NUM_DIRECTIONS) as u8;
        code /= NUM_DIRECTIONS;
    }
}

/// The cell of object `k` when variable `i` (an axis of `k`) takes `value`.
#[inline(always)]
fn with_value(cell: u16, axis: usize, value: u8) -> u16 {
    if axis == 0 {
        pack(value, cell_y(cell))
    } else {
        pack(cell_x(cell), value)
    }
}

/// The cell of variable `i`'s object when `i` takes `value`, if no other object holds it.
#[inline(always)]
fn free_cell(cells: &[u16], i: usize, value: u8) -> Option<u16> {
    let k = i / 2;
    let c = with_value(cells[k], i % 2, value);
    cells
        .iter()
        .enumerate()
        .all(|(o, &other)| o == k || other != c)
        .then_some(c)
}

/// One worker of the enumeration: walks the placements below a prefix.
struct Walker<'a> {
    board: &'a Board,
    columns: &'a Columns,
    local: Vec<u64>,
    cells: [u16; MAX_OBJECTS],
}

impl Walker<'_> {
    /// Places objects `k..` in every free cell; returns false to stop early.
    fn place(&mut self, k: usize) -> bool {
        let m = self.board.total_objects();
        if k == m {
            return self.visit();
        }
        for y in 0..self.board.height() as u8 {
            for x in 0..self.board.width() as u8 {
                let c = pack(x, y);
                if occupant(&self.cells[..k], c).is_none() {
                    self.cells[k] = c;
                    if !self.place(k + 1) {
                        return false;
                    }
                }
            }
        }
        true
    }

    /// Every `(e, a)` for the current placement.
    fn visit(&mut self) -> bool {
        let board = self.board;
        let (m, d, r) = (
            board.total_objects(),
            board.num_variables(),
            board.num_random(),
        );
        let skip = self.columns.saturated(&self.local);
        if self.columns.done.load(Ordering::Relaxed) {
            return false;
        }
        let cells = &self.cells[..m];
        // The first member of each cause's group; causes already at their first member skip.
        let mut alternatives = [(0usize, 0u16); 2 * MAX_OBJECTS];
        let mut num_alternatives = 0;
        for i in (0..d).filter(|&i| skip >> i & 1 == 0) {
            let classes = board.num_classes(i) as u8;
            let first = (0..classes)
                .find_map(|v| free_cell(cells, i, v))
                .expect("own value is free");
            if first != cells[i / 2] {
                alternatives[num_alternatives] = (i, first);
                num_alternatives += 1;
            }
        }
        let alternatives = &alternatives[..num_alternatives];
        let check_action = skip >> d & 1 == 0;
        let before = self.local.clone();
        let mut directions = [0u8; MAX_OBJECTS];
        let directions = &mut directions[..r];
        let (mut base, mut next, mut other) = (
            [0u16; MAX_OBJECTS],
            [0u16; MAX_OBJECTS],
            [0u16; MAX_OBJECTS],
        );
        for code in 0..NUM_DIRECTIONS.pow(r as u32) {
            // The action column needs only `e = 0` (see the module docs); the other `e` serve
            // the causes with something to compare.
            if code > 0 && alternatives.is_empty() {
                break;
            }
            decode_directions(code, directions);
            for a in 0..board.num_actions() {
                let next = &mut next[..m];
                next.copy_from_slice(cells);
                board.transition(next, a, directions);
                if a == 0 {
                    base[..m].copy_from_slice(next);
                } else if check_action && code == 0 {
                    self.local[d] |= diff_mask(&base[..m], next);
                }
                for &(i, first) in alternatives {
                    let other = &mut other[..m];
                    other.copy_from_slice(cells);
                    other[i / 2] = first;
                    board.transition(other, a, directions);
                    self.local[i] |= diff_mask(next, other);
                }
            }
        }
        if self.local != before {
            self.columns.publish(&self.local);
        }
        true
    }
}

fn enumerate(board: &Board, prune: bool) -> Vec<u64> {
    let (m, d) = (board.total_objects(), board.num_variables());
    let columns = Columns::new(d, prune);
    let all_cells: Vec<u16> = (0..board.height() as u8)
        .flat_map(|y| (0..board.width() as u8).map(move |x| pack(x, y)))
        .collect();
    let prefixes: Vec<Vec<u16>> = if m == 1 {
        all_cells.iter().map(|&c| vec![c]).collect()
    } else {
        all_cells
            .iter()
            .flat_map(|&a| {
                all_cells
                    .iter()
                    .filter(move |&&b| b != a)
                    .map(move |&b| vec![a, b])
            })
            .collect()
    };
    Pool::global().for_each(prefixes, |prefix| {
        let mut walker = Walker {
            board,
            columns: &columns,
            local: vec![0; d + 1],
            cells: [0; MAX_OBJECTS],
        };
        walker.cells[..prefix.len()].copy_from_slice(&prefix);
        walker.place(prefix.len());
        columns.publish(&walker.local);
    });
    columns.finish()
}

fn sample(board: &Board, samples: u64, seed: u64, prune: bool) -> Vec<u64> {
    let (m, d, r) = (
        board.total_objects(),
        board.num_variables(),
        board.num_random(),
    );
    let columns = Columns::new(d, prune);
    let num_actions = board.num_actions();
    let chunks: Vec<u64> = (0..samples.div_ceil(SAMPLE_CHUNK)).collect();
    Pool::global().for_each(chunks, |chunk| {
        let mut rng = stream_rng(seed.wrapping_add(chunk), 2);
        let mut local = vec![0u64; d + 1];
        let (mut cells, mut directions) = ([0u16; MAX_OBJECTS], [0u8; MAX_OBJECTS]);
        let (mut next, mut other) = ([0u16; MAX_OBJECTS], [0u16; MAX_OBJECTS]);
        let mut free = Vec::with_capacity(256);
        let count = SAMPLE_CHUNK.min(samples - chunk * SAMPLE_CHUNK);
        for _ in 0..count {
            let skip = columns.saturated(&local);
            if columns.done.load(Ordering::Relaxed) {
                break;
            }
            let cells = &mut cells[..m];
            random_placement(board, &mut rng, cells);
            for dir in directions[..r].iter_mut() {
                *dir = rng.random_range(0..NUM_DIRECTIONS as u8);
            }
            let directions = &directions[..r];
            let a = rng.random_range(0..num_actions);
            let next = &mut next[..m];
            next.copy_from_slice(cells);
            board.transition(next, a, directions);
            let other = &mut other[..m];
            if num_actions > 1 {
                let b = (a + rng.random_range(1..num_actions)) % num_actions;
                if skip >> d & 1 == 0 {
                    other.copy_from_slice(cells);
                    board.transition(other, b, directions);
                    local[d] |= diff_mask(next, other);
                }
            }
            for i in 0..d {
                free.clear();
                let own = if i % 2 == 0 {
                    cell_x(cells[i / 2])
                } else {
                    cell_y(cells[i / 2])
                };
                free.extend(
                    (0..board.num_classes(i) as u8)
                        .filter_map(|v| (v != own).then(|| free_cell(cells, i, v)).flatten()),
                );
                if free.is_empty() {
                    continue;
                }
                let alternative = free[rng.random_range(0..free.len())];
                if skip >> i & 1 == 0 {
                    other.copy_from_slice(cells);
                    other[i / 2] = alternative;
                    board.transition(other, a, directions);
                    local[i] |= diff_mask(next, other);
                }
            }
        }
        columns.publish(&local);
    });
    columns.finish()
}

/// The graph of `board` by [`TruthMethod::Auto`] with pruning, computed once per board and
/// process (concurrent callers wait for one computation) and, when `cache_dir` is given, stored
/// there as a small text file that later processes read instead of recomputing. The disk cache is
/// best-effort: a file that is unreadable, of another board or format, or whose checksum line
/// does not match its content is recomputed and rewritten; a failed write is ignored.
pub fn cached_ground_truth(board: &Board, cache_dir: Option<&Path>) -> Arc<GroundTruth> {
    type Cells = Mutex<HashMap<Board, Arc<OnceLock<Arc<GroundTruth>>>>>;
    static MEMORY: OnceLock<Cells> = OnceLock::new();
    let cell = {
        let mut map = MEMORY
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        Arc::clone(map.entry(board.clone()).or_default())
    };
    Arc::clone(cell.get_or_init(|| {
        let path = cache_dir.map(|dir| dir.join(cache_file_name(board)));
        if let Some(truth) = path.as_deref().and_then(|p| read_cache(board, p)) {
            return Arc::new(truth);
        }
        let truth = ground_truth(board, TruthMethod::Auto, true);
        if let Some(path) = path {
            write_cache(board, &path, &truth);
        }
        Arc::new(truth)
    }))
}

fn board_key(board: &Board) -> String {
    let weights: Vec<String> = board.weights()[..board.num_objects()]
        .iter()
        .map(u8::to_string)
        .collect();
    format!(
        "{}x{}-n{}-r{}-w{}",
        board.width(),
        board.height(),
        board.num_objects(),
        board.num_random(),
        weights.join(".")
    )
}

/// File name of a board's cache entry.
pub fn cache_file_name(board: &Board) -> String {
    format!("physical-truth-v{CACHE_VERSION}-{}.txt", board_key(board))
}

fn format_cache(board: &Board, truth: &GroundTruth) -> String {
    let d = truth.num_variables;
    let mut text = format!(
        "cdl physical ground truth v{CACHE_VERSION}\nboard {}\nexact {}\ntransitions {}\n",
        board_key(board),
        truth.exact as u8,
        truth.transitions
    );
    for row in truth.graph.chunks(d + 1) {
        text.extend(row.iter().map(|&e| if e { '1' } else { '0' }));
        text.push('\n');
    }
    let sum = checksum(&text);
    text.push_str(&format!("checksum {sum:016x}\n"));
    text
}

/// FNV-1a (64 bits) of `text`: the cache's integrity check, so that a file edited or damaged
/// after it was written is recomputed instead of trusted.
fn checksum(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn read_cache(board: &Board, path: &Path) -> Option<GroundTruth> {
    let text = std::fs::read_to_string(path).ok()?;
    // The last line holds the checksum of everything before it.
    let body_end = text.trim_end_matches('\n').rfind('\n')? + 1;
    let (body, last) = text.split_at(body_end);
    let sum = u64::from_str_radix(last.trim_end().strip_prefix("checksum ")?, 16).ok()?;
    (sum == checksum(body)).then_some(())?;
    let mut lines = body.lines();
    let d = board.num_variables();
    (lines.next()? == format!("cdl physical ground truth v{CACHE_VERSION}")).then_some(())?;
    (lines.next()? == format!("board {}", board_key(board))).then_some(())?;
    let exact = match lines.next()?.strip_prefix("exact ")? {
        "1" => true,
        "0" => false,
        _ => return None,
    };
    let transitions = lines.next()?.strip_prefix("transitions ")?.parse().ok()?;
    let mut graph = Vec::with_capacity(d * (d + 1));
    for _ in 0..d {
        let row = lines.next()?;
        (row.len() == d + 1).then_some(())?;
        for ch in row.chars() {
            graph.push(match ch {
                '1' => true,
                '0' => false,
                _ => return None,
            });
        }
    }
    lines.next().is_none().then_some(GroundTruth {
        num_variables: d,
        graph,
        exact,
        transitions,
    })
}

fn write_cache(board: &Board, path: &Path, truth: &GroundTruth) {
    let Some(dir) = path.parent() else { return };
    let tmp: PathBuf = dir.join(format!(
        ".{}.{}.tmp",
        cache_file_name(board),
        std::process::id()
    ));
    let ok = std::fs::create_dir_all(dir).is_ok()
        && std::fs::write(&tmp, format_cache(board, truth)).is_ok();
    if !ok || std::fs::rename(&tmp, path).is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_files_verify_their_checksum() {
        let board = Board::new(3, 2, 1, 0, None).unwrap();
        let truth = GroundTruth {
            num_variables: 2,
            graph: vec![true, false, true, false, true, true],
            exact: true,
            transitions: 42,
        };
        let dir = std::env::temp_dir().join(format!("cdl-truth-test-{}", std::process::id()));
        let path = dir.join(cache_file_name(&board));
        write_cache(&board, &path, &truth);
        assert_eq!(read_cache(&board, &path), Some(truth.clone()));
        // One digit changed (a graph entry): the checksum no longer matches.
        let text = std::fs::read_to_string(&path).unwrap();
        let edited = text.replacen("101\n", "111\n", 1);
        assert_ne!(edited, text);
        std::fs::write(&path, edited).unwrap();
        assert_eq!(read_cache(&board, &path), None);
        // Another board's file is not read for this one, nor is a file without its checksum.
        let other = Board::new(2, 3, 1, 0, None).unwrap();
        assert_eq!(read_cache(&other, &path), None);
        std::fs::write(&path, &text[..text.rfind("checksum").unwrap()]).unwrap();
        assert_eq!(read_cache(&board, &path), None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
