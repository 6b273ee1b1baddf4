//! Stateless layers as modules and `Sequential`, for models assembled at
//! run time. Children of a `Sequential` are named `0`, `1`, … as in PyTorch.

use tensor::{Pool2dParams, Tensor, UpsampleMode};

use crate::layers::{BatchNorm, Conv2d, GroupNorm, Linear, dropout, dropout2d};
use crate::module::{Ctx, Kind, Module, visit_child};

/// A module with a forward pass over one tensor.
pub trait Layer: Module {
    fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor;
}

macro_rules! stateless {
    ($name:ident, $doc:literal, |$s:ident, $x:ident, $ctx:ident| $body:expr) => {
        #[doc = $doc]
        #[derive(Clone, Debug)]
        pub struct $name;
        impl Module for $name {
            fn visit(&self, _f: &mut dyn FnMut(&str, &Tensor, Kind)) {}
        }
        impl Layer for $name {
            fn forward(&self, $x: &Tensor, $ctx: &mut Ctx) -> Tensor {
                let $s = self;
                let _ = ($s, &$ctx);
                $body
            }
        }
    };
}

stateless!(ReLU, "`nn.ReLU`", |s, x, ctx| x.relu());
stateless!(Sigmoid, "`nn.Sigmoid`", |s, x, ctx| x.sigmoid());
stateless!(
    Flatten,
    "`nn.Flatten()`: all dims after the first into one",
    |s, x, ctx| x.flatten(1, x.rank() - 1)
);

/// `nn.MaxPool2d`.
#[derive(Clone, Debug)]
pub struct MaxPool2d(pub Pool2dParams);
/// `nn.AdaptiveAvgPool2d((h, w))`.
#[derive(Clone, Debug)]
pub struct AdaptiveAvgPool2d(pub usize, pub usize);
/// `nn.Upsample(scale_factor, mode)` for integer factors.
#[derive(Clone, Debug)]
pub struct Upsample {
    pub scale: usize,
    pub mode: UpsampleMode,
}
/// `nn.Dropout(p)`.
#[derive(Clone, Debug)]
pub struct Dropout(pub f64);
/// `nn.Dropout2d(p)`.
#[derive(Clone, Debug)]
pub struct Dropout2d(pub f64);

macro_rules! no_params {
    ($($t:ty),*) => {$(
        impl Module for $t {
            fn visit(&self, _f: &mut dyn FnMut(&str, &Tensor, Kind)) {}
        }
    )*};
}
no_params!(MaxPool2d, AdaptiveAvgPool2d, Upsample, Dropout, Dropout2d);

impl Layer for MaxPool2d {
    fn forward(&self, x: &Tensor, _: &mut Ctx) -> Tensor {
        x.max_pool2d(self.0)
    }
}
impl Layer for AdaptiveAvgPool2d {
    fn forward(&self, x: &Tensor, _: &mut Ctx) -> Tensor {
        x.adaptive_avg_pool2d((self.0, self.1))
    }
}
impl Layer for Upsample {
    fn forward(&self, x: &Tensor, _: &mut Ctx) -> Tensor {
        x.upsample((x.dim(2) * self.scale, x.dim(3) * self.scale), self.mode)
    }
}
impl Layer for Dropout {
    fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor {
        dropout(x, self.0, ctx)
    }
}
impl Layer for Dropout2d {
    fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor {
        dropout2d(x, self.0, ctx)
    }
}
impl Layer for Conv2d {
    fn forward(&self, x: &Tensor, _: &mut Ctx) -> Tensor {
        Conv2d::forward(self, x)
    }
}
impl Layer for Linear {
    fn forward(&self, x: &Tensor, _: &mut Ctx) -> Tensor {
        Linear::forward(self, x)
    }
}
impl Layer for BatchNorm {
    fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor {
        BatchNorm::forward(self, x, ctx)
    }
}
impl Layer for GroupNorm {
    fn forward(&self, x: &Tensor, _: &mut Ctx) -> Tensor {
        GroupNorm::forward(self, x)
    }
}

/// Layers applied in order; child `i` is named `i`.
#[derive(Default)]
pub struct Sequential {
    pub layers: Vec<Box<dyn Layer + Send + Sync>>,
}

impl Sequential {
    pub fn new() -> Self {
        Sequential::default()
    }
    pub fn push(mut self, l: impl Layer + Send + Sync + 'static) -> Self {
        self.layers.push(Box::new(l));
        self
    }
}

impl Module for Sequential {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        for (i, l) in self.layers.iter().enumerate() {
            visit_child(&i.to_string(), l.as_ref(), f);
        }
    }
}

impl Layer for Sequential {
    fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor {
        self.layers
            .iter()
            .fold(x.clone(), |h, l| l.forward(&h, ctx))
    }
}
