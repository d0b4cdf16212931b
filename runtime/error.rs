//! The one error type of the crate. Every fallible public function returns [`Result`].

use std::fmt;

/// Everything that can go wrong in flashvla, with enough context to act on.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No GPU adapter matched (or none exists). The message says how to get one.
    #[error("no GPU adapter available: {0}")]
    NoAdapter(String),
    /// The adapter exists but the device could not be created with what we asked for.
    #[error("could not open the GPU device: {0}")]
    Device(String),
    /// A kernel launch was refused before reaching the GPU: shapes, dtypes, sizes or limits.
    #[error("kernel `{kernel}`: {message}")]
    Launch {
        /// The kernel family.
        kernel: &'static str,
        /// What was wrong.
        message: String,
    },
    /// wgpu reported a validation or out-of-memory error for an operation.
    #[error("GPU error during {context}: {message}")]
    Gpu {
        /// What was being done.
        context: String,
        /// wgpu's message.
        message: String,
    },
    /// A shader failed to parse or validate (a bug in flashvla, reported rather than panicking).
    #[error("shader `{name}` is invalid: {message}")]
    Shader {
        /// The shader variant.
        name: String,
        /// naga's report.
        message: String,
    },
    /// A policy config that is missing a field or holds an impossible value (names the field).
    #[error("bad policy config: {0}")]
    Config(String),
    /// A checkpoint whose tensors do not match the config: missing, unexpected or mis-shaped
    /// tensors (named), a truncated or unreadable file.
    #[error("bad checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint (or file) path.
        path: String,
        /// What is wrong, naming the tensors or fields.
        message: String,
    },
    /// Invalid input data (NaN/Inf, out-of-range ids, wrong lengths...).
    #[error("invalid input: {0}")]
    Input(String),
    /// The inference worker thread is gone (it failed to start, or a job panicked).
    #[error("inference worker: {0}")]
    Worker(String),
    /// A policy-server request that does not follow the openpi protocol or the key map.
    #[error("bad request: {0}")]
    Request(String),
    /// A chunk the policy produced that must not reach a robot: NaN or infinite values, or values
    /// outside the action bounds ([`crate::guard`]). No actions were handed out.
    #[error("unsafe actions withheld: {0}")]
    UnsafeAction(String),
    #[error("I/O error: {0}")]
    /// An I/O error (a file, a socket).
    Io(#[from] std::io::Error),
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// A launch error for `kernel`, with a formatted message.
    pub fn launch(kernel: &'static str, message: impl fmt::Display) -> Self {
        Error::Launch {
            kernel,
            message: message.to_string(),
        }
    }
}
