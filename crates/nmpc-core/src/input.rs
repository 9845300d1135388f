//! The input files (scenarios and fault plans): reading one within a size cap, the error
//! that names what is wrong in it, and the checks their validation shares (`Validator`).

use std::path::Path;

use thiserror::Error;

use crate::{Vector, JOINTS};

/// Why a scenario or a fault plan could not be loaded. Every variant names its source (file
/// or built-in).
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{source_name}: cannot read: {error}")]
    Io {
        /// The file.
        source_name: String,
        /// The OS error.
        error: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or a value of the wrong type.
    #[error("{source_name}: {message}")]
    Parse {
        /// The file.
        source_name: String,
        /// The parser's message, with line, column, key and value.
        message: String,
    },
    /// A value is out of its range or inconsistent with another.
    #[error("{source_name}: `{key}` = {value}: {reason}")]
    Invalid {
        /// The file.
        source_name: String,
        /// The dotted key, e.g. `observer.ka_per_s`.
        key: String,
        /// The offending value as written.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The file is a FIFO, a device, a socket or a directory: refused before a byte is read
    /// (a FIFO would block the reader for ever).
    #[error("{source_name}: not a regular file (a {kind}): refused")]
    NotRegular {
        /// The file.
        source_name: String,
        /// What it is.
        kind: &'static str,
    },
    /// The file is larger than [`MAX_INPUT_FILE_BYTES`] (or has no end, like `/dev/zero`):
    /// it is refused after reading at most that much.
    #[error("{source_name}: larger than {limit} bytes, the limit for a scenario or fault plan file: refused")]
    TooLarge {
        /// The file.
        source_name: String,
        /// The cap, bytes.
        limit: u64,
    },
    /// No built-in scenario has this name and no file exists at this path.
    #[error("no built-in scenario `{name}` and no such file (built in: {list})", list = .builtin.join(", "))]
    Unknown {
        /// The name or path asked for.
        name: String,
        /// The names of the built-in scenarios.
        builtin: Vec<&'static str>,
    },
}

/// The largest scenario or fault plan file read, bytes (1 MiB: the built-ins are about 2 KB).
/// A larger file, or one without an end (`/dev/zero`), is refused after reading this much.
pub const MAX_INPUT_FILE_BYTES: u64 = 1 << 20;

/// Reads a scenario or fault plan file as UTF-8 text, at most [`MAX_INPUT_FILE_BYTES`]
/// (a longer file is [`ScenarioError::TooLarge`]); it must be a regular file
/// ([`ScenarioError::NotRegular`], checked before reading).
pub fn read_input_file(path: &Path) -> Result<String, ScenarioError> {
    let source_name = path.display().to_string();
    let io = |error| ScenarioError::Io {
        source_name: source_name.clone(),
        error,
    };
    let bytes = match nmpc_fs::read_regular(path, MAX_INPUT_FILE_BYTES) {
        Ok(b) => b,
        Err(nmpc_fs::InputError::Io { source, .. }) => return Err(io(source)),
        Err(nmpc_fs::InputError::NotRegular { kind, .. }) => {
            return Err(ScenarioError::NotRegular { source_name, kind })
        }
        Err(nmpc_fs::InputError::TooLarge { .. }) => {
            return Err(ScenarioError::TooLarge {
                source_name,
                limit: MAX_INPUT_FILE_BYTES,
            })
        }
    };
    String::from_utf8(bytes).map_err(|e| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("not UTF-8 text ({e})"),
        ))
    })
}

/// The sign every value of a list must have.
#[derive(Clone, Copy)]
pub(crate) enum Sign {
    /// Any finite value.
    Any,
    /// 0 or more.
    NonNegative,
    /// More than 0.
    Positive,
}

/// Checks the values of one input file, each refusal an [`ScenarioError::Invalid`] naming the
/// file, the key and the value.
pub(crate) struct Validator<'a> {
    /// The file, as named in errors.
    pub(crate) source_name: &'a str,
}

impl Validator<'_> {
    /// The error for `key` = `value`: `reason`.
    pub(crate) fn invalid(
        &self,
        key: &str,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> ScenarioError {
        ScenarioError::Invalid {
            source_name: self.source_name.to_string(),
            key: key.to_string(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }

    /// `x` must be finite.
    pub(crate) fn finite(&self, key: &str, x: f64) -> Result<(), ScenarioError> {
        if x.is_finite() {
            Ok(())
        } else {
            Err(self.invalid(key, x, "must be a finite number"))
        }
    }

    /// `x` must be finite and greater than 0.
    pub(crate) fn positive(&self, key: &str, x: f64) -> Result<(), ScenarioError> {
        self.finite(key, x)?;
        if x > 0.0 {
            Ok(())
        } else {
            Err(self.invalid(key, x, "must be greater than 0"))
        }
    }

    /// A key that applies only with `kind` must be absent (`present` false) otherwise.
    pub(crate) fn only_for(
        &self,
        key: &str,
        present: bool,
        kind: &str,
    ) -> Result<(), ScenarioError> {
        if present {
            Err(self.invalid(key, "(set)", format!("applies only with {kind}")))
        } else {
            Ok(())
        }
    }

    /// `xs` must have `len` finite values of the sign `sign`.
    pub(crate) fn slice(
        &self,
        key: &str,
        xs: &[f64],
        len: usize,
        sign: Sign,
    ) -> Result<Vec<f64>, ScenarioError> {
        if xs.len() != len {
            return Err(self.invalid(
                key,
                format!("{xs:?}"),
                format!("needs {len} values, has {}", xs.len()),
            ));
        }
        for &x in xs {
            self.finite(key, x)
                .map_err(|_| self.invalid(key, format!("{xs:?}"), "every value must be finite"))?;
            let ok = match sign {
                Sign::Any => true,
                Sign::NonNegative => x >= 0.0,
                Sign::Positive => x > 0.0,
            };
            if !ok {
                let what = match sign {
                    Sign::NonNegative => "every value must be 0 or more",
                    _ => "every value must be greater than 0",
                };
                return Err(self.invalid(key, format!("{xs:?}"), what));
            }
        }
        Ok(xs.to_vec())
    }

    /// `xs` as a joint vector: [`JOINTS`] finite values of the sign `sign`.
    pub(crate) fn vector(
        &self,
        key: &str,
        xs: &[f64],
        sign: Sign,
    ) -> Result<Vector<JOINTS>, ScenarioError> {
        Ok(Vector::from_vec(self.slice(key, xs, JOINTS, sign)?))
    }

    /// [`Validator::vector`] of `xs`, or zeros when the key is absent.
    pub(crate) fn vector_or_zero(
        &self,
        key: &str,
        xs: Option<&[f64]>,
        sign: Sign,
    ) -> Result<Vector<JOINTS>, ScenarioError> {
        xs.map_or(Ok(Vector::zeros()), |xs| self.vector(key, xs, sign))
    }
}
