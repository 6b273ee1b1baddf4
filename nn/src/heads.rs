//! The F/T regression head and the domain discriminator: the same layout
//! (conv 1x1 + BN + ReLU, global average, Linear + BN1d + ReLU + Dropout,
//! Linear, optional trailing Dropout as torchvision's MLP), with the
//! authors' two naming schemes.

use tensor::{DType, Rng, Tensor};

use crate::init::Init;
use crate::layers::{BatchNorm, Conv2d, Linear, dropout};
use crate::module::{Ctx, Kind, Module, visit_child};

/// Which checkpoint names the head carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadNames {
    /// `BottleneckRegressionModel`: conv1, batch_norm1, mlp.{0,1,4}
    Regression,
    /// the domain `nn.Sequential`: 0, 1, 5.{0,1,4}
    Sequential,
}

pub struct FeatureHead {
    pub conv: Conv2d,
    pub bn: BatchNorm,
    pub fc1: Linear,
    pub bn1: BatchNorm,
    pub fc2: Linear,
    pub p_drop: f64,
    /// torchvision's MLP ends with a Dropout on the outputs (the authors' model does)
    pub trailing_dropout: bool,
    pub names: HeadNames,
}

impl FeatureHead {
    pub fn new(
        c: usize,
        hidden: usize,
        out: usize,
        names: HeadNames,
        dt: DType,
        rng: &mut Rng,
    ) -> Self {
        FeatureHead {
            conv: Conv2d::new(c, c, 1, 1, 0, 1, true, Init::Xavier, dt, rng),
            bn: BatchNorm::new(c, dt),
            fc1: Linear::new(c, hidden, true, Init::Xavier, dt, rng),
            bn1: BatchNorm::new(hidden, dt),
            fc2: Linear::new(hidden, out, true, Init::Xavier, dt, rng),
            p_drop: 0.2,
            trailing_dropout: true,
            names,
        }
    }
    pub fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor {
        let h = self.bn.after_conv_relu(&self.conv, x, ctx);
        let h = h.adaptive_avg_pool2d((1, 1)).flatten(1, 3);
        let h = self.bn1.forward_relu(&self.fc1.forward(&h), ctx);
        let h = dropout(&h, self.p_drop, ctx);
        let y = self.fc2.forward(&h);
        if self.trailing_dropout {
            dropout(&y, self.p_drop, ctx)
        } else {
            y
        }
    }
}

impl Module for FeatureHead {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        let n = match self.names {
            HeadNames::Regression => ["conv1", "batch_norm1", "mlp.0", "mlp.1", "mlp.4"],
            HeadNames::Sequential => ["0", "1", "5.0", "5.1", "5.4"],
        };
        visit_child(n[0], &self.conv, f);
        visit_child(n[1], &self.bn, f);
        visit_child(n[2], &self.fc1, f);
        visit_child(n[3], &self.bn1, f);
        visit_child(n[4], &self.fc2, f);
    }
}
