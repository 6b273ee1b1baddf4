//! PyTorch `.pth` import without executing anything. Three layers:
//! [`pickle`] runs the pickle stream into inert objects, [`torch`] reads
//! what torch's objects mean (storages, tensors, parameters, ordered dicts,
//! a pickled module's tree), [`container`] holds the file formats around
//! them (the zip archive of torch >= 1.6, and the legacy stream). Reads both
//! a saved `state_dict()` and a whole pickled module (`torch.save(model)`,
//! the authors' checkpoint format), from any device (the location tag is
//! ignored).
//!
//! Untrusted input: every size, offset and count is checked against the
//! bytes present before anything is allocated; the pickle reader's limits
//! are in [`pickle`].

mod container;
mod error;
pub mod pickle;
mod torch;

use std::collections::BTreeMap;

use tensor::Tensor;

pub use error::PthError;

/// The weights of a file by name (the same map as `nn::StateDict`; named
/// here so that this reader depends on nothing else in the crate).
pub type Weights = BTreeMap<String, Tensor>;
pub use pickle::PickleError;

/// Reads the weights of a `.pth` file (zip or legacy format).
pub fn read(bytes: &[u8]) -> Result<Weights, PthError> {
    if bytes.starts_with(b"PK\x03\x04") {
        container::read_zip(bytes)
    } else {
        container::read_legacy(bytes)
    }
}
