//! The kernels' errors: each message names the argument at fault.

use thiserror::Error;

/// Errors of the kernels; each message names the argument at fault.
#[derive(Debug, Error, PartialEq)]
pub enum NnError {
    #[error("{name} must have {expected} elements ({shape}), got {got}")]
    Size {
        name: &'static str,
        shape: String,
        expected: usize,
        got: usize,
    },
    #[error("slot_start must start at 0, be non-decreasing and end at K = {k}, got {slot_start:?}")]
    Slots { k: usize, slot_start: Vec<usize> },
    #[error("mask allows no input for sample {sample}, output {output}: at least one is needed")]
    NoActiveInput { sample: usize, output: usize },
    #[error("{name} value {value} at flat position {position} is out of range [0, {limit})")]
    OutOfRange {
        name: &'static str,
        position: usize,
        value: i64,
        limit: usize,
    },
    #[error(
        "{name} value {value} at flat position {position} is not a valid value of its variable"
    )]
    BadValue {
        name: &'static str,
        position: usize,
        value: f32,
    },
    #[error("network does not fit: {message}")]
    Network { message: String },
    #[error("optimizer: {message}")]
    Optimizer { message: String },
    #[error("arg-max index {value} at flat position {position} is not a slot index (< {slots})")]
    BadArg {
        value: i32,
        position: usize,
        slots: usize,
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
