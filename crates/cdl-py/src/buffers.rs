//! Borrowing numpy buffers as Rust slices, with errors that name the argument.

use pyo3::PyResult;
use pyo3::exceptions::PyValueError;

/// The data of a C-contiguous array, or a ValueError naming `name`.
pub fn contiguous<'a, T>(
    name: &str,
    slice: Result<&'a [T], numpy::AsSliceError>,
) -> PyResult<&'a [T]> {
    slice.map_err(|_| PyValueError::new_err(format!("{name} must be a C-contiguous array")))
}

/// The data of a C-contiguous writeable array, or a ValueError naming `name`.
pub fn contiguous_mut<'a, T>(
    name: &str,
    slice: Result<&'a mut [T], numpy::AsSliceError>,
) -> PyResult<&'a mut [T]> {
    slice.map_err(|_| PyValueError::new_err(format!("{name} must be a C-contiguous array")))
}
