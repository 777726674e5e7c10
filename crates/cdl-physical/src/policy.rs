//! Transition-collection policies (App. C.3 of the paper).
//!
//! Interactions between objects are rare under uniformly random actions, so the paper collects
//! physical transitions with a scripted policy that "iteratively selects the object to move and
//! the object to push with it". Here every env runs a small script:
//!
//! * **push**: pick a mover (a controllable object) and a target (with probability
//!   [`LIGHTER_TARGET_PROB`] an object lighter than the mover, else any other object, distractors
//!   included); walk the mover towards the target, along x or y at random while both differ and
//!   along the other axis after a blocked step, for at most `2 * (width + height)` steps; once
//!   adjacent, push towards the target up to `max(width, height)` times. The script ends at the
//!   first blocked step that has no other axis to try (a blocked push included). This produces successful pushes, pushes blocked by a heavier target,
//!   double pushes (the target against another object) and pushes off the grid (target at a wall).
//! * **wall** (probability [`WALL_PROB`]): move one object `1 ..= max(width, height)` times in one
//!   direction, which runs into walls.
//! * with probability [`RANDOM_ACTION_PROB`] a step takes a uniformly random action instead.
//!
//! The uniform policy draws every action from `0 .. 5 * num_objects`.

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use crate::rules::{Board, MINUS_X, MINUS_Y, NUM_DIRECTIONS, PLUS_X, PLUS_Y, cell_x, cell_y};

/// Probability that a scripted step is a uniformly random action.
pub const RANDOM_ACTION_PROB: f64 = 0.1;
/// Probability that a new script drives an object into a wall rather than into another object.
pub const WALL_PROB: f64 = 0.2;
/// Probability that a push script's target is lighter than its mover (when one is).
pub const LIGHTER_TARGET_PROB: f64 = 0.7;
/// Marks "no previous step" in a push script.
const NO_CELL: u16 = u16::MAX;

/// A collection policy (App. C.3 of the paper).
///
/// Interactions between objects are rare under uniformly random actions, so the paper collects
/// physical transitions with a scripted policy that "iteratively selects the object to move and
/// the object to push with it". [`Policy::Scripted`] runs a small script per env: a *push*
/// script walks a mover towards a target (lighter than the mover with probability
/// [`LIGHTER_TARGET_PROB`]) and pushes it; a *wall* script (probability [`WALL_PROB`]) drives
/// one object into a wall; with probability [`RANDOM_ACTION_PROB`] a step takes a uniformly
/// random action instead. The policies draw from their own streams, never the dynamics'.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Policy {
    /// The scripted mover/target policy.
    Scripted,
    /// Uniformly random actions.
    Uniform,
}

/// State of one env's script.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) enum Script {
    #[default]
    Idle,
    Push {
        mover: u8,
        target: u8,
        approach: u16,
        pushes: u16,
        /// The mover's cell before this script's previous action, or `NO_CELL`.
        last: u16,
        /// Whether the previous action moved along x.
        along_x: bool,
    },
    Wall {
        mover: u8,
        direction: u8,
        moves: u16,
    },
}

impl Script {
    /// The script as 7 words: kind (0 idle, 1 push, 2 wall), then the fields in order.
    pub(crate) fn to_words(self) -> [u16; 7] {
        match self {
            Script::Idle => [0; 7],
            Script::Push {
                mover,
                target,
                approach,
                pushes,
                last,
                along_x,
            } => [
                1,
                u16::from(mover),
                u16::from(target),
                approach,
                pushes,
                last,
                u16::from(along_x),
            ],
            Script::Wall {
                mover,
                direction,
                moves,
            } => [2, u16::from(mover), u16::from(direction), moves, 0, 0, 0],
        }
    }

    /// The script of [`Self::to_words`]'s words, or `None` when they describe none on `board`.
    pub(crate) fn from_words(w: [u16; 7], board: &Board) -> Option<Script> {
        let (n, m) = (board.num_objects() as u16, board.total_objects() as u16);
        let on_board = |c: u16| {
            c == NO_CELL
                || (usize::from(cell_x(c)) < board.width()
                    && usize::from(cell_y(c)) < board.height())
        };
        match w[0] {
            0 if w[1..].iter().all(|&x| x == 0) => Some(Script::Idle),
            1 if w[1] < n && w[2] < m && on_board(w[5]) && w[6] <= 1 => Some(Script::Push {
                mover: w[1] as u8,
                target: w[2] as u8,
                approach: w[3],
                pushes: w[4],
                last: w[5],
                along_x: w[6] == 1,
            }),
            2 if w[1] < n && (1..NUM_DIRECTIONS as u16).contains(&w[2]) && w[4..] == [0; 3] => {
                Some(Script::Wall {
                    mover: w[1] as u8,
                    direction: w[2] as u8,
                    moves: w[3],
                })
            }
            _ => None,
        }
    }
}

fn new_script(board: &Board, rng: &mut Pcg64Mcg) -> Script {
    let (n, m) = (board.num_objects(), board.total_objects());
    let mover = rng.random_range(0..n) as u8;
    let longest = board.width().max(board.height()) as u16;
    if m == 1 || rng.random_bool(WALL_PROB) {
        return Script::Wall {
            mover,
            direction: rng.random_range(1..NUM_DIRECTIONS as u8),
            moves: rng.random_range(1..=longest),
        };
    }
    let weights = board.weights();
    let lighter = (0..m)
        .filter(|&o| weights[o] < weights[mover as usize])
        .count();
    let target = if lighter > 0 && rng.random_bool(LIGHTER_TARGET_PROB) {
        (0..m)
            .filter(|&o| weights[o] < weights[mover as usize])
            .nth(rng.random_range(0..lighter))
    } else {
        (0..m)
            .filter(|&o| o != mover as usize)
            .nth(rng.random_range(0..m - 1))
    };
    Script::Push {
        mover,
        target: target.expect("index below the count") as u8,
        approach: 2 * (board.width() + board.height()) as u16,
        pushes: longest,
        last: NO_CELL,
        along_x: false,
    }
}

/// One scripted action for the state `cells`, advancing `script`.
pub(crate) fn scripted_action(
    board: &Board,
    cells: &[u16],
    script: &mut Script,
    rng: &mut Pcg64Mcg,
) -> usize {
    if rng.random_bool(RANDOM_ACTION_PROB) {
        if let Script::Push { last, .. } = script {
            *last = NO_CELL;
        }
        return rng.random_range(0..board.num_actions());
    }
    loop {
        match script {
            Script::Idle => *script = new_script(board, rng),
            Script::Wall {
                mover,
                direction,
                moves,
            } => {
                if *moves == 0 {
                    *script = Script::Idle;
                    continue;
                }
                *moves -= 1;
                return *mover as usize * NUM_DIRECTIONS + *direction as usize;
            }
            Script::Push {
                mover,
                target,
                approach,
                pushes,
                last,
                along_x,
            } => {
                let (from, to) = (cells[*mover as usize], cells[*target as usize]);
                let blocked = *last == from;
                let dx = cell_x(to) as i32 - cell_x(from) as i32;
                let dy = cell_y(to) as i32 - cell_y(from) as i32;
                let adjacent = dx.abs() + dy.abs() == 1;
                let aligned = dx == 0 || dy == 0;
                let budget = if adjacent { pushes } else { approach };
                if *budget == 0 || (aligned && blocked) {
                    *script = Script::Idle;
                    continue;
                }
                *budget -= 1;
                *last = from;
                *along_x = if aligned {
                    dy == 0
                } else if blocked {
                    !*along_x
                } else {
                    rng.random_bool(0.5)
                };
                let direction = match (*along_x, dx > 0, dy > 0) {
                    (true, true, _) => PLUS_X,
                    (true, false, _) => MINUS_X,
                    (false, _, true) => PLUS_Y,
                    (false, _, false) => MINUS_Y,
                };
                return *mover as usize * NUM_DIRECTIONS + direction as usize;
            }
        }
    }
}
