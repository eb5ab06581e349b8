//! The one map from core errors to Python exceptions: bad input is a `ValueError` naming the field,
//! a numerical failure a `RuntimeError`.

use needle_core::CoreError;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::PyErr;

pub(crate) fn to_py(e: CoreError) -> PyErr {
    match e {
        CoreError::InvalidInput { .. } => PyValueError::new_err(e.to_string()),
        CoreError::Numerical(_) => PyRuntimeError::new_err(e.to_string()),
    }
}

/// A `ValueError` for input the bindings reject before it reaches the core.
pub(crate) fn value_error(field: &str, message: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(format!("{field}: {message}"))
}
