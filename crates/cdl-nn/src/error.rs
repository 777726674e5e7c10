//! The kernels' errors: each message names the argument at fault.

use thiserror::Error;

/// Errors of the kernels; each message names the argument at fault.
#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum NnError {
    /// A buffer has the wrong number of elements.
    #[error("{name} must have {expected} elements ({shape}), got {got}")]
    Size {
        /// The buffer's name.
        name: &'static str,
        /// Its shape, with the sizes filled in.
        shape: String,
        /// The elements it must have.
        expected: usize,
        /// The elements it has.
        got: usize,
    },
    /// The slot boundaries are not a non-decreasing list from 0 to the input width.
    #[error("slot_start must start at 0, be non-decreasing and end at K = {k}, got {slot_start:?}")]
    Slots {
        /// The input width `K`.
        k: usize,
        /// The boundaries given.
        slot_start: Vec<usize>,
    },
    /// A mask leaves an output without any input.
    #[error("mask allows no input for sample {sample}, output {output}: at least one is needed")]
    NoActiveInput {
        /// The sample (column) at fault.
        sample: usize,
        /// The output variable at fault.
        output: usize,
    },
    /// An index (a class, an action) is outside its range.
    #[error("{name} value {value} at flat position {position} is out of range [0, {limit})")]
    OutOfRange {
        /// The buffer's name.
        name: &'static str,
        /// The flat index of the value.
        position: usize,
        /// The value given.
        value: i64,
        /// The exclusive upper bound.
        limit: usize,
    },
    /// A state value is not a valid value of its variable (a class that is not a whole number,
    /// a non-finite continuous value).
    #[error(
        "{name} value {value} at flat position {position} is not a valid value of its variable"
    )]
    BadValue {
        /// The buffer's name.
        name: &'static str,
        /// The flat index of the value.
        position: usize,
        /// The value given.
        value: f32,
    },
    /// The network's layout is inconsistent (layer sizes, slots, variables).
    #[error("network does not fit: {message}")]
    Network {
        /// What does not fit.
        message: String,
    },
    /// An optimizer setting or buffer is invalid.
    #[error("optimizer: {message}")]
    Optimizer {
        /// What is invalid.
        message: String,
    },
    /// An arg-max buffer holds an index that is not a slot.
    #[error("arg-max index {value} at flat position {position} is not a slot index (< {slots})")]
    BadArg {
        /// The index given.
        value: i32,
        /// Its flat position.
        position: usize,
        /// The number of slots.
        slots: usize,
    },
    /// A buffer whose size comes from the batch (or the network) cannot be allocated, or its
    /// size overflows: the pass stops before it computes anything further.
    #[error(
        "not enough memory for the fused pass's {what}: {elements} elements of {element_bytes} \
         bytes (the batch is too large; use a smaller one)"
    )]
    Memory {
        /// The buffer.
        what: &'static str,
        /// Its elements (`u128`: the product of its sizes may overflow `usize`).
        elements: u128,
        /// Bytes per element.
        element_bytes: usize,
    },
}

/// `Ok` where `name` has the `expected` number of elements of its `shape`.
pub(crate) fn check(
    name: &'static str,
    shape: String,
    expected: usize,
    got: usize,
) -> Result<(), NnError> {
    if expected == got {
        Ok(())
    } else {
        Err(NnError::Size {
            name,
            shape,
            expected,
            got,
        })
    }
}
