//! What can go wrong reading a `.pth` file.

use super::pickle::PickleError;

/// Why a `.pth` file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum PthError {
    #[error(transparent)]
    Pickle(#[from] PickleError),
    #[error("not a readable zip archive")]
    Zip(#[source] zip::result::ZipError),
    #[error("zip entry {name}")]
    Entry {
        name: String,
        #[source]
        source: zip::result::ZipError,
    },
    #[error("zip entry {name}")]
    EntryRead {
        name: String,
        #[source]
        source: std::io::Error,
    },
    /// the file's objects are not weights torch would write
    #[error("{0}")]
    Torch(String),
    /// the layout around the pickles is broken
    #[error("{0}")]
    Layout(String),
}
