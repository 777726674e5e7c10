//! Mapping of engine errors to Python exceptions.
//!
//! Engine errors already name the offending argument and shape; here they only choose the
//! Python exception type. Every engine error type gets one `From` impl below.

use pyo3::PyErr;
use pyo3::exceptions::{PyMemoryError, PyValueError};

/// Wraps engine errors so that `?` converts them into Python exceptions.
pub struct CoreError(PyErr);

impl From<CoreError> for PyErr {
    fn from(err: CoreError) -> PyErr {
        err.0
    }
}

impl From<cdl_graph::GraphError> for CoreError {
    fn from(err: cdl_graph::GraphError) -> Self {
        CoreError(PyValueError::new_err(err.to_string()))
    }
}

impl From<cdl_nn::NnError> for CoreError {
    fn from(err: cdl_nn::NnError) -> Self {
        match err {
            cdl_nn::NnError::Memory { .. } => CoreError(PyMemoryError::new_err(err.to_string())),
            _ => CoreError(PyValueError::new_err(err.to_string())),
        }
    }
}

impl From<cdl_chemical::ChemicalError> for CoreError {
    fn from(err: cdl_chemical::ChemicalError) -> Self {
        CoreError(PyValueError::new_err(err.to_string()))
    }
}

impl From<cdl_physical::PhysicalError> for CoreError {
    fn from(err: cdl_physical::PhysicalError) -> Self {
        CoreError(PyValueError::new_err(err.to_string()))
    }
}

impl From<cdl_tabletop::TableTopError> for CoreError {
    fn from(err: cdl_tabletop::TableTopError) -> Self {
        CoreError(PyValueError::new_err(err.to_string()))
    }
}

impl From<cdl_plan::PlanError> for CoreError {
    fn from(err: cdl_plan::PlanError) -> Self {
        match err {
            cdl_plan::PlanError::Memory { .. } => {
                CoreError(PyMemoryError::new_err(err.to_string()))
            }
            _ => CoreError(PyValueError::new_err(err.to_string())),
        }
    }
}
