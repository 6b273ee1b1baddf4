//! The error type of everything that reads or checks external data.

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Format { path: String, msg: String },
    #[error("{path}")]
    Safetensors {
        path: String,
        source: SafetensorsError,
    },
    #[error("{path}")]
    Pth {
        path: String,
        source: crate::pth::PthError,
    },
    #[error("state dict: {0}")]
    StateDict(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Why bytes are not a safetensors file this reader takes
/// (what `safetensors_io::parse` refuses).
#[derive(Debug, thiserror::Error)]
pub enum SafetensorsError {
    #[error("not a valid safetensors file")]
    Invalid(#[source] safetensors::SafeTensorError),
    #[error("tensor {name}: dtype {dtype} is not supported (F32, F64, I64, I32 are)")]
    Dtype { name: String, dtype: String },
}

impl Error {
    pub fn format(path: impl AsRef<std::path::Path>, msg: impl Into<String>) -> Error {
        Error::Format {
            path: path.as_ref().display().to_string(),
            msg: msg.into(),
        }
    }
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Error {
        Error::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
}
