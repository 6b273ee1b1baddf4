//! `nn`: modules with PyTorch's parameter names, layers, the ViPER network,
//! losses, optimisers and checkpoint files, on top of `tensor`.

pub mod checkpoint;
pub mod error;
#[cfg(feature = "test-support")]
pub mod fixtures;
pub mod fpn;
pub mod heads;
pub mod init;
pub mod layers;
pub mod loss;
pub mod module;
pub mod optim;
pub mod pth;
pub mod resnet;
pub mod safetensors_io;
pub mod senet;
#[cfg(feature = "test-support")]
pub mod sequential;
pub mod viper;
pub mod weights;

pub use error::{Error, Result};
pub use module::{Ctx, Kind, Module, ModuleExt, StateDict};
pub use viper::{HeadsOutput, Viper, ViperOutput};
