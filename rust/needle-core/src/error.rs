//! One error type for the core: bad input (names the field) or numerical failure.

/// Errors of the core. The bindings map `InvalidInput` to `ValueError` and `Numerical` to
/// `RuntimeError`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoreError {
    #[error("{field}: {message}")]
    InvalidInput { field: String, message: String },
    #[error("{0}")]
    Numerical(String),
}

pub type Result<T> = std::result::Result<T, CoreError>;

impl CoreError {
    /// The same error with its field put under `prefix` (e.g. "polygon" → "tissue.polygon").
    pub fn under(self, prefix: &str) -> Self {
        match self {
            CoreError::InvalidInput { field, message } => CoreError::InvalidInput {
                field: format!("{prefix}.{field}"),
                message,
            },
            other => other,
        }
    }
}

/// Shorthand for an `InvalidInput` error.
pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> CoreError {
    CoreError::InvalidInput {
        field: field.into(),
        message: message.into(),
    }
}

/// Rejects NaN and infinities in `values`, naming `field`.
pub fn check_finite(field: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(invalid(field, format!("non-finite value at index {i}"))),
    }
}
