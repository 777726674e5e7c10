//! Ground-truth enumeration: checked against a naive all-pairs definition on small boards.

use cdl_physical::{
    Board, GroundTruth, NUM_DIRECTIONS, TruthMethod, exhaustive_size, ground_truth, pack,
};

/// All valid placements, every pair of states differing in one variable, every action and every
/// random direction vector: the definition of the graph, with no shortcuts.
fn naive(board: &Board) -> Vec<bool> {
    let (m, d, r) = (
        board.total_objects(),
        board.num_variables(),
        board.num_random(),
    );
    let (w, h) = (board.width() as u8, board.height() as u8);
    let mut states: Vec<Vec<u16>> = vec![vec![]];
    for _ in 0..m {
        let mut longer = Vec::new();
        for s in &states {
            for y in 0..h {
                for x in 0..w {
                    if !s.contains(&pack(x, y)) {
                        longer.push([s.clone(), vec![pack(x, y)]].concat());
                    }
                }
            }
        }
        states = longer;
    }
    let succ = |s: &[u16], a: usize, code: usize| {
        let mut dirs = vec![0u8; r];
        let mut c = code;
        for x in dirs.iter_mut() {
            *x = (c % NUM_DIRECTIONS) as u8;
            c /= NUM_DIRECTIONS;
        }
        let mut t = s.to_vec();
        board.transition(&mut t, a, &dirs);
        t
    };
    let coords = |s: &[u16]| -> Vec<u8> {
        s.iter()
            .flat_map(|&c| [(c & 0xff) as u8, (c >> 8) as u8])
            .collect()
    };
    let mut g = vec![false; d * (d + 1)];
    for s in &states {
        for code in 0..NUM_DIRECTIONS.pow(r as u32) {
            for a in 0..board.num_actions() {
                let f = coords(&succ(s, a, code));
                for b in 0..board.num_actions() {
                    let f2 = coords(&succ(s, b, code));
                    for j in 0..d {
                        g[j * (d + 1) + d] |= f[j] != f2[j];
                    }
                }
                for t in &states {
                    let cs = coords(s);
                    let ct = coords(t);
                    let differing: Vec<usize> = (0..d).filter(|&i| cs[i] != ct[i]).collect();
                    if differing.len() != 1 {
                        continue;
                    }
                    let f2 = coords(&succ(t, a, code));
                    for j in 0..d {
                        g[j * (d + 1) + differing[0]] |= f[j] != f2[j];
                    }
                }
            }
        }
    }
    g
}

fn exact(board: &Board, prune: bool) -> GroundTruth {
    ground_truth(board, TruthMethod::Exact, prune)
}

#[test]
fn enumeration_matches_the_naive_definition() {
    for (w, h, n, r) in [
        (3, 3, 1, 0),
        (3, 2, 2, 0),
        (3, 3, 2, 0),
        (3, 3, 3, 0),
        (2, 3, 2, 1),
        (3, 2, 1, 2),
    ] {
        let board = Board::new(w, h, n, r, None).unwrap();
        let expected = naive(&board);
        for prune in [false, true] {
            let truth = exact(&board, prune);
            assert!(truth.exact);
            assert_eq!(
                truth.graph, expected,
                "{w}x{h}, {n} objects, {r} random, prune {prune}"
            );
        }
    }
}

#[test]
fn single_object_axes_are_independent() {
    let board = Board::new(4, 3, 1, 0, None).unwrap();
    let truth = exact(&board, false);
    // x -> x, y -> y and the action; no x -> y or y -> x.
    assert_eq!(truth.graph, vec![true, false, true, false, true, true]);
    assert_eq!(truth.transitions, 12 * 5);
}

#[test]
fn random_objects_do_not_depend_on_the_action() {
    let board = Board::new(3, 3, 2, 1, None).unwrap();
    let truth = exact(&board, true);
    let d = truth.num_variables;
    let action_column: Vec<bool> = (0..d).map(|j| truth.graph[j * (d + 1) + d]).collect();
    assert_eq!(action_column, vec![true, true, true, true, false, false]);
}

#[test]
fn default_board_is_dense() {
    let board = Board::new(5, 5, 5, 0, None).unwrap();
    assert_eq!(exhaustive_size(&board), Some(25 * 24 * 23 * 22 * 21 * 25));
    let truth = ground_truth(&board, TruthMethod::Auto, true);
    assert!(truth.exact);
    assert!(
        truth.graph.iter().all(|&e| e),
        "every s_i(t) -> s_j(t+1) and a -> s_j exist"
    );
}

#[test]
fn sampling_finds_a_subgraph_and_is_deterministic() {
    let board = Board::new(4, 4, 3, 1, None).unwrap();
    let truth = exact(&board, true);
    let few = TruthMethod::Sample {
        samples: 3000,
        seed: 7,
    };
    let a = ground_truth(&board, few, false);
    assert!(!a.exact);
    assert_eq!(a.transitions, 3000);
    assert_eq!(
        a,
        ground_truth(&board, few, true),
        "pruning never changes the estimate"
    );
    assert!(
        a.graph.iter().zip(&truth.graph).all(|(&s, &t)| !s || t),
        "no false edges"
    );
    let many = ground_truth(
        &board,
        TruthMethod::Sample {
            samples: 400_000,
            seed: 1,
        },
        true,
    );
    assert_eq!(many.graph, truth.graph, "enough samples recover the graph");
}

#[test]
fn auto_samples_when_enumeration_is_infeasible() {
    // 36 * 35 * ... * 31 placements x 30 actions > EXACT_LIMIT; dense, so pruning stops early.
    let board = Board::new(6, 6, 6, 0, None).unwrap();
    assert!(exhaustive_size(&board).unwrap() > cdl_physical::EXACT_LIMIT);
    let truth = ground_truth(&board, TruthMethod::Auto, true);
    assert!(!truth.exact);
    assert_eq!(truth.transitions, cdl_physical::DEFAULT_SAMPLES);
    assert!(truth.graph.iter().all(|&e| e));
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let board = Board::new(4, 4, 3, 1, None).unwrap();
    let run = |threads: usize, method: TruthMethod| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| ground_truth(&board, method, true))
    };
    for method in [
        TruthMethod::Exact,
        TruthMethod::Sample {
            samples: 5000,
            seed: 2,
        },
    ] {
        assert_eq!(run(1, method), run(2, method));
    }
}
