//! The grid, its packed cells and the atomic move rule.
//!
//! A cell is packed into a `u16` as `(y << 8) | x`, so equality of cells is one comparison and a
//! move along x (y) adds or subtracts 1 (256). A state of `m` objects is a slice `[u16; m]` of
//! packed cells, controllable objects first, then the random distractors.

use crate::PhysicalError;

/// Number of directions, and the size of an object's action block: `{stay, -x, +y, +x, -y}`.
pub const NUM_DIRECTIONS: usize = 5;
/// Direction index of "stay".
pub const STAY: u8 = 0;
/// Direction index of a move to `x - 1`.
pub const MINUS_X: u8 = 1;
/// Direction index of a move to `y + 1`.
pub const PLUS_Y: u8 = 2;
/// Direction index of a move to `x + 1`.
pub const PLUS_X: u8 = 3;
/// Direction index of a move to `y - 1`.
pub const MINUS_Y: u8 = 4;
/// Most objects (controllable plus random) on one board: the state has at most 64 variables.
pub const MAX_OBJECTS: usize = 32;
/// Largest grid side.
pub const MAX_SIDE: usize = 255;

/// What one attempted move did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Outcome {
    /// The direction was "stay".
    Stay = 0,
    /// The object moved into an empty cell.
    Moved = 1,
    /// The object moved and pushed the lighter occupant one cell further.
    Pushed = 2,
    /// The target cell is outside the grid: nothing moved.
    Wall = 3,
    /// The occupant of the target cell is heavier: nothing moved.
    BlockedHeavier = 4,
    /// The occupant's target cell is occupied (a double push): nothing moved.
    BlockedDouble = 5,
    /// The occupant's target cell is outside the grid: nothing moved.
    BlockedEdge = 6,
}

impl Outcome {
    /// Every outcome, in the order of their discriminants.
    pub const ALL: [Outcome; 7] = [
        Outcome::Stay,
        Outcome::Moved,
        Outcome::Pushed,
        Outcome::Wall,
        Outcome::BlockedHeavier,
        Outcome::BlockedDouble,
        Outcome::BlockedEdge,
    ];

    /// Snake-case name (used as a key in Python).
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Stay => "stay",
            Outcome::Moved => "moved",
            Outcome::Pushed => "pushed",
            Outcome::Wall => "wall",
            Outcome::BlockedHeavier => "blocked_heavier",
            Outcome::BlockedDouble => "blocked_double",
            Outcome::BlockedEdge => "blocked_edge",
        }
    }

    /// True when a move was attempted and nothing moved.
    pub fn is_blocked(self) -> bool {
        matches!(
            self,
            Outcome::Wall | Outcome::BlockedHeavier | Outcome::BlockedDouble | Outcome::BlockedEdge
        )
    }
}

/// Packs `(x, y)` into a cell.
#[inline(always)]
pub fn pack(x: u8, y: u8) -> u16 {
    ((y as u16) << 8) | x as u16
}

/// The `x` coordinate of a packed cell.
#[inline(always)]
pub fn cell_x(cell: u16) -> u8 {
    (cell & 0xff) as u8
}

/// The `y` coordinate of a packed cell.
#[inline(always)]
pub fn cell_y(cell: u16) -> u8 {
    (cell >> 8) as u8
}

/// Index of the object at `cell`, if any.
#[inline(always)]
pub(crate) fn occupant(cells: &[u16], cell: u16) -> Option<usize> {
    cells.iter().position(|&c| c == cell)
}

/// Bit mask of the state variables on which two states differ: bit `2k` for `x` of object `k`,
/// bit `2k + 1` for its `y`.
#[inline(always)]
pub(crate) fn diff_mask(a: &[u16], b: &[u16]) -> u64 {
    let mut mask = 0u64;
    for (k, (&u, &v)) in a.iter().zip(b).enumerate() {
        let d = u ^ v;
        mask |= (((d & 0xff) != 0) as u64) << (2 * k);
        mask |= (((d >> 8) != 0) as u64) << (2 * k + 1);
    }
    mask
}

/// The static part of the environment: grid size, objects and their weights.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Board {
    width: u8,
    height: u8,
    num_objects: usize,
    num_random: usize,
    /// Weight rank of every object (controllable, then random); distinct; random objects are the
    /// heaviest, in index order.
    weights: Vec<u8>,
}

impl Board {
    /// A board. `weights` are the ranks of the controllable objects' weights (a permutation of
    /// `0 .. num_objects`, higher is heavier); `None` means object `k` has rank `k`. Random objects
    /// are heavier than every controllable object.
    pub fn new(
        width: usize,
        height: usize,
        num_objects: usize,
        num_random_objects: usize,
        weights: Option<&[usize]>,
    ) -> Result<Board, PhysicalError> {
        let config = |argument, message: String| Err(PhysicalError::Config { argument, message });
        for (argument, side) in [("width", width), ("height", height)] {
            if !(2..=MAX_SIDE).contains(&side) {
                return config(argument, format!("must be in 2 ..= {MAX_SIDE}, got {side}"));
            }
        }
        if num_objects < 1 {
            return config("num_objects", format!("must be >= 1, got {num_objects}"));
        }
        let total = num_objects + num_random_objects;
        if total > MAX_OBJECTS {
            return config(
                "num_random_objects",
                format!(
                    "plus num_objects must be <= {MAX_OBJECTS}, got {num_objects} + \
                     {num_random_objects}"
                ),
            );
        }
        if total >= width * height {
            return config(
                "num_objects",
                format!(
                    "plus num_random_objects must leave an empty cell on the {width} x {height} \
                     grid, got {num_objects} + {num_random_objects}"
                ),
            );
        }
        let mut ranks: Vec<u8> = match weights {
            None => (0..num_objects as u8).collect(),
            Some(w) => {
                if w.len() != num_objects {
                    return config(
                        "weights",
                        format!(
                            "must have num_objects = {num_objects} entries, got {}",
                            w.len()
                        ),
                    );
                }
                let mut seen = vec![false; num_objects];
                for &r in w {
                    if r >= num_objects || seen[r] {
                        return config(
                            "weights",
                            format!("ranks must be a permutation of 0 .. {num_objects}, got {w:?}"),
                        );
                    }
                    seen[r] = true;
                }
                w.iter().map(|&r| r as u8).collect()
            }
        };
        ranks.extend((num_objects..total).map(|r| r as u8));
        Ok(Board {
            width: width as u8,
            height: height as u8,
            num_objects,
            num_random: num_random_objects,
            weights: ranks,
        })
    }

    /// Grid width (number of `x` classes).
    pub fn width(&self) -> usize {
        self.width as usize
    }

    /// Grid height (number of `y` classes).
    pub fn height(&self) -> usize {
        self.height as usize
    }

    /// Number of controllable objects.
    pub fn num_objects(&self) -> usize {
        self.num_objects
    }

    /// Number of random distractor objects.
    pub fn num_random(&self) -> usize {
        self.num_random
    }

    /// All objects, controllable and random.
    pub fn total_objects(&self) -> usize {
        self.num_objects + self.num_random
    }

    /// Number of state variables, `2 * total_objects()`.
    pub fn num_variables(&self) -> usize {
        2 * self.total_objects()
    }

    /// Number of actions, `5 * num_objects`.
    pub fn num_actions(&self) -> usize {
        NUM_DIRECTIONS * self.num_objects
    }

    /// Weight ranks of all objects (controllable, then random).
    pub fn weights(&self) -> &[u8] {
        &self.weights
    }

    /// Number of classes of state variable `v` (`width` for an `x`, `height` for a `y`).
    pub fn num_classes(&self, variable: usize) -> usize {
        if variable.is_multiple_of(2) {
            self.width()
        } else {
            self.height()
        }
    }

    /// Reward offset `width + height - 2`: the largest L1 distance on the grid.
    pub fn max_distance(&self) -> f64 {
        (self.width as f64) + (self.height as f64) - 2.0
    }

    /// The cell next to `cell` in `direction`, or `None` outside the grid. Branch-free: a step
    /// to `-1` wraps to 255, which is outside every grid (sides are at most 255).
    #[inline(always)]
    pub fn neighbour(&self, cell: u16, direction: u8) -> Option<u16> {
        const DX: [u8; NUM_DIRECTIONS] = [0, u8::MAX, 0, 1, 0];
        const DY: [u8; NUM_DIRECTIONS] = [0, 0, 1, 0, u8::MAX];
        let x = cell_x(cell).wrapping_add(DX[direction as usize]);
        let y = cell_y(cell).wrapping_add(DY[direction as usize]);
        (x < self.width && y < self.height).then_some(pack(x, y))
    }

    /// Attempts to move object `k` one cell in `direction` (the atomic rule of the crate docs).
    #[inline]
    pub fn try_move(&self, cells: &mut [u16], k: usize, direction: u8) -> Outcome {
        if direction == STAY {
            return Outcome::Stay;
        }
        let Some(target) = self.neighbour(cells[k], direction) else {
            return Outcome::Wall;
        };
        let Some(other) = occupant(cells, target) else {
            cells[k] = target;
            return Outcome::Moved;
        };
        if self.weights[other] > self.weights[k] {
            return Outcome::BlockedHeavier;
        }
        let Some(beyond) = self.neighbour(target, direction) else {
            return Outcome::BlockedEdge;
        };
        if occupant(cells, beyond).is_some() {
            return Outcome::BlockedDouble;
        }
        cells[other] = beyond;
        cells[k] = target;
        Outcome::Pushed
    }

    /// Applies the random objects' moves (`random_directions[r]` for random object `r`, in index
    /// order), then the agent's `action`; returns the agent's outcome.
    #[inline]
    pub fn transition(
        &self,
        cells: &mut [u16],
        action: usize,
        random_directions: &[u8],
    ) -> Outcome {
        for (r, &direction) in random_directions.iter().enumerate() {
            self.try_move(cells, self.num_objects + r, direction);
        }
        self.apply_action(cells, action)
    }

    /// Applies the agent's `action` alone.
    #[inline(always)]
    pub fn apply_action(&self, cells: &mut [u16], action: usize) -> Outcome {
        self.try_move(
            cells,
            action / NUM_DIRECTIONS,
            (action % NUM_DIRECTIONS) as u8,
        )
    }

    /// Mean L1 distance of the controllable objects to their goal cells.
    #[inline]
    pub fn mean_distance(&self, cells: &[u16], goal: &[u16]) -> f64 {
        let total: u32 = cells[..self.num_objects]
            .iter()
            .zip(goal)
            .map(|(&c, &g)| {
                (cell_x(c).abs_diff(cell_x(g)) as u32) + (cell_y(c).abs_diff(cell_y(g)) as u32)
            })
            .sum();
        total as f64 / self.num_objects as f64
    }

    /// Checks one observation row and packs it into cells; `env` is used in error messages.
    pub fn pack_state(
        &self,
        env: usize,
        obs: &[f32],
        cells: &mut [u16],
    ) -> Result<(), PhysicalError> {
        for (k, cell) in cells.iter_mut().enumerate() {
            let mut xy = [0u8; 2];
            for (axis, value) in xy.iter_mut().enumerate() {
                let variable = 2 * k + axis;
                let v = obs[variable];
                let num_classes = self.num_classes(variable);
                if !(v >= 0.0 && v < num_classes as f32 && v.fract() == 0.0) {
                    return Err(PhysicalError::StateValue {
                        env,
                        variable,
                        value: v,
                        num_classes,
                    });
                }
                *value = v as u8;
            }
            *cell = pack(xy[0], xy[1]);
        }
        for second in 1..cells.len() {
            if let Some(first) = occupant(&cells[..second], cells[second]) {
                let (x, y) = (cell_x(cells[second]), cell_y(cells[second]));
                return Err(PhysicalError::Overlap {
                    argument: "obs",
                    env,
                    first,
                    second,
                    x,
                    y,
                });
            }
        }
        Ok(())
    }
}

/// Writes the observation of one state: `x, y` of every object as float class indices.
#[inline(always)]
pub(crate) fn write_obs(cells: &[u16], obs: &mut [f32]) {
    for (&c, xy) in cells.iter().zip(obs.chunks_exact_mut(2)) {
        xy[0] = cell_x(c) as f32;
        xy[1] = cell_y(c) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Board of `n` objects (object `k` has weight rank `k`) on a 5 x 5 grid.
    fn board(n: usize, random: usize) -> Board {
        Board::new(5, 5, n, random, None).unwrap()
    }

    fn cells(xy: &[(u8, u8)]) -> Vec<u16> {
        xy.iter().map(|&(x, y)| pack(x, y)).collect()
    }

    #[test]
    fn move_into_empty_cell() {
        let b = board(2, 0);
        let mut s = cells(&[(2, 2), (0, 0)]);
        for (dir, to) in [
            (MINUS_X, (1, 2)),
            (PLUS_Y, (1, 3)),
            (PLUS_X, (2, 3)),
            (MINUS_Y, (2, 2)),
        ] {
            assert_eq!(b.try_move(&mut s, 0, dir), Outcome::Moved);
            assert_eq!(s, cells(&[to, (0, 0)]));
        }
        assert_eq!(b.try_move(&mut s, 0, STAY), Outcome::Stay);
        assert_eq!(s, cells(&[(2, 2), (0, 0)]));
    }

    #[test]
    fn walls_block_every_side() {
        let b = board(1, 0);
        for (start, dir) in [
            ((0, 2), MINUS_X),
            ((4, 2), PLUS_X),
            ((2, 0), MINUS_Y),
            ((2, 4), PLUS_Y),
        ] {
            let mut s = cells(&[start]);
            assert_eq!(b.try_move(&mut s, 0, dir), Outcome::Wall);
            assert_eq!(s, cells(&[start]));
        }
    }

    #[test]
    fn heavier_pushes_lighter() {
        let b = board(2, 0);
        let mut s = cells(&[(3, 1), (2, 1)]);
        assert_eq!(b.try_move(&mut s, 1, PLUS_X), Outcome::Pushed);
        assert_eq!(s, cells(&[(4, 1), (3, 1)]));
        // The pushed object is now at the wall: pushing it again moves nothing at all.
        assert_eq!(b.try_move(&mut s, 1, PLUS_X), Outcome::BlockedEdge);
        assert_eq!(s, cells(&[(4, 1), (3, 1)]));
    }

    #[test]
    fn lighter_is_blocked_by_heavier() {
        let b = board(2, 0);
        let mut s = cells(&[(1, 1), (1, 2)]);
        assert_eq!(b.try_move(&mut s, 0, PLUS_Y), Outcome::BlockedHeavier);
        assert_eq!(s, cells(&[(1, 1), (1, 2)]));
    }

    #[test]
    fn no_double_push_even_when_both_are_lighter() {
        let b = board(3, 0);
        let mut s = cells(&[(2, 3), (2, 2), (2, 1)]);
        assert_eq!(b.try_move(&mut s, 2, PLUS_Y), Outcome::BlockedDouble);
        assert_eq!(s, cells(&[(2, 3), (2, 2), (2, 1)]));
    }

    #[test]
    fn custom_weights_change_who_pushes() {
        let b = Board::new(5, 5, 2, 0, Some(&[1, 0])).unwrap();
        let mut s = cells(&[(1, 1), (2, 1)]);
        assert_eq!(b.try_move(&mut s, 0, PLUS_X), Outcome::Pushed);
        assert_eq!(s, cells(&[(2, 1), (3, 1)]));
        assert_eq!(b.try_move(&mut s, 1, MINUS_X), Outcome::BlockedHeavier);
    }

    #[test]
    fn random_objects_move_first_and_are_heaviest() {
        let b = board(2, 1);
        assert_eq!(b.weights(), &[0, 1, 2]);
        // The random object (index 2) cannot push object 0 out of the grid.
        let mut s = cells(&[(1, 0), (2, 0), (1, 1)]);
        assert_eq!(b.try_move(&mut s, 2, MINUS_Y), Outcome::BlockedEdge);
        assert_eq!(s, cells(&[(1, 0), (2, 0), (1, 1)]));
        // It moves before the agent: it pushes object 1 from (2, 2) to (1, 2), then object 1
        // moves +y from its new cell. (Agent first would end with object 1 at (2, 3).)
        let mut s = cells(&[(0, 2), (2, 2), (3, 2)]);
        let action = NUM_DIRECTIONS + PLUS_Y as usize;
        assert_eq!(b.transition(&mut s, action, &[MINUS_X]), Outcome::Moved);
        assert_eq!(s, cells(&[(0, 2), (1, 3), (2, 2)]));
        // A controllable object never pushes a random one.
        let mut s = cells(&[(0, 0), (3, 3), (0, 1)]);
        assert_eq!(
            b.transition(&mut s, PLUS_Y as usize, &[STAY]),
            Outcome::BlockedHeavier
        );
        assert_eq!(s, cells(&[(0, 0), (3, 3), (0, 1)]));
    }

    #[test]
    fn distance_and_diff_mask() {
        let b = board(2, 1);
        let s = cells(&[(0, 0), (4, 4), (2, 2)]);
        let g = cells(&[(1, 2), (4, 4)]);
        assert_eq!(b.mean_distance(&s, &g), 1.5);
        let t = cells(&[(0, 1), (4, 4), (3, 2)]);
        assert_eq!(diff_mask(&s, &t), 0b01_0010);
    }

    #[test]
    fn pack_state_checks_values_and_overlaps() {
        let b = board(2, 0);
        let mut c = [0u16; 2];
        b.pack_state(0, &[0.0, 1.0, 4.0, 4.0], &mut c).unwrap();
        assert_eq!(c, [pack(0, 1), pack(4, 4)]);
        let err = b.pack_state(3, &[0.0, 1.5, 4.0, 4.0], &mut c).unwrap_err();
        assert!(matches!(
            err,
            PhysicalError::StateValue {
                env: 3,
                variable: 1,
                ..
            }
        ));
        let err = b.pack_state(0, &[0.0, 1.0, 5.0, 4.0], &mut c).unwrap_err();
        assert!(matches!(err, PhysicalError::StateValue { variable: 2, .. }));
        let err = b
            .pack_state(0, &[0.0, f32::NAN, 5.0, 4.0], &mut c)
            .unwrap_err();
        assert!(matches!(err, PhysicalError::StateValue { variable: 1, .. }));
        let err = b.pack_state(2, &[1.0, 1.0, 1.0, 1.0], &mut c).unwrap_err();
        assert_eq!(
            err,
            PhysicalError::Overlap {
                argument: "obs",
                env: 2,
                first: 0,
                second: 1,
                x: 1,
                y: 1
            }
        );
    }

    #[test]
    fn board_validation() {
        assert!(Board::new(1, 5, 1, 0, None).is_err());
        assert!(Board::new(5, 256, 1, 0, None).is_err());
        assert!(Board::new(5, 5, 0, 0, None).is_err());
        assert!(Board::new(2, 2, 3, 1, None).is_err());
        assert!(Board::new(2, 2, 3, 0, None).is_ok());
        assert!(Board::new(10, 10, 30, 3, None).is_err());
        assert!(Board::new(5, 5, 2, 0, Some(&[0, 0])).is_err());
        assert!(Board::new(5, 5, 2, 0, Some(&[0])).is_err());
        assert!(Board::new(5, 5, 2, 0, Some(&[2, 0])).is_err());
    }
}
