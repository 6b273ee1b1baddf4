//! The basic layers, each a thin owner of its parameters over a `tensor` op.

use tensor::{BatchNormParams, Conv2dParams, DType, Rng, Tensor};

use crate::init::{Init, weight_and_bias};
use crate::module::{Ctx, Kind, Module, param};

pub struct Conv2d {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub p: Conv2dParams,
}

impl Conv2d {
    /// `nn.Conv2d(cin, cout, k, stride, padding, groups=groups, bias=bias)`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        groups: usize,
        bias: bool,
        init: Init,
        dt: DType,
        rng: &mut Rng,
    ) -> Self {
        let (w, b) = weight_and_bias(&[cout, cin / groups, k, k], bias, init, dt, rng);
        Conv2d {
            weight: param(w),
            bias: b.map(param),
            p: Conv2dParams::new(stride, padding, 1, groups),
        }
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.conv2d(&self.weight, self.bias.as_ref(), self.p)
    }
}

impl Module for Conv2d {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        f("weight", &self.weight, Kind::Param);
        if let Some(b) = &self.bias {
            f("bias", b, Kind::Param);
        }
    }
}

pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn new(cin: usize, cout: usize, bias: bool, init: Init, dt: DType, rng: &mut Rng) -> Self {
        let (w, b) = weight_and_bias(&[cout, cin], bias, init, dt, rng);
        Linear {
            weight: param(w),
            bias: b.map(param),
        }
    }
    /// `x [N, in] -> [N, out]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        // the transpose is a view: autocast could not tell it is a weight
        let y = x.matmul(&tensor::autocast::weight(&self.weight).t());
        match &self.bias {
            Some(b) => y.add(b),
            None => y,
        }
    }
}

impl Module for Linear {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        f("weight", &self.weight, Kind::Param);
        if let Some(b) = &self.bias {
            f("bias", b, Kind::Param);
        }
    }
}

/// BatchNorm1d / BatchNorm2d (the same over `[N, C, *]`).
pub struct BatchNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub running_mean: Tensor,
    pub running_var: Tensor,
    pub num_batches_tracked: Tensor,
    pub eps: f64,
    pub momentum: f64,
    /// folded into the preceding layer: the identity (inference only)
    pub folded: bool,
}

impl BatchNorm {
    pub fn new(c: usize, dt: DType) -> Self {
        BatchNorm {
            weight: param(Tensor::ones(&[c], dt)),
            bias: param(Tensor::zeros(&[c], dt)),
            running_mean: Tensor::zeros(&[c], dt),
            running_var: Tensor::ones(&[c], dt),
            num_batches_tracked: Tensor::zeros(&[], dt),
            eps: 1e-5,
            momentum: 0.1,
            folded: false,
        }
    }
    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Tensor {
        match self.begin(ctx) {
            None => x.clone(),
            Some(p) => x.batch_norm(
                Some(&self.running_mean),
                Some(&self.running_var),
                Some(&self.weight),
                Some(&self.bias),
                p,
            ),
        }
    }
    /// The op's parameters for this pass (counting the batch in train
    /// mode), or `None` when folded away.
    fn begin(&self, ctx: &Ctx) -> Option<BatchNormParams> {
        if self.folded {
            assert!(
                !ctx.bn_train,
                "a BatchNorm folded for inference cannot run in train mode"
            );
            return None;
        }
        if ctx.bn_train {
            let n = self.num_batches_tracked.item();
            self.num_batches_tracked
                .set_data(&Tensor::scalar(n + 1.0, self.num_batches_tracked.dtype()));
        }
        Some(BatchNormParams {
            training: ctx.bn_train,
            momentum: self.momentum,
            eps: self.eps,
        })
    }
    /// `relu(self.forward(conv.forward(x)))`: where this BatchNorm is folded
    /// into `conv`, the convolution's fused bias + ReLU
    /// (`Tensor::conv2d_relu`), else `forward_relu` of its output.
    pub fn after_conv_relu(&self, conv: &Conv2d, x: &Tensor, ctx: &Ctx) -> Tensor {
        if self.folded {
            assert!(
                !ctx.bn_train,
                "a BatchNorm folded for inference cannot run in train mode"
            );
            return x.conv2d_relu(&conv.weight, conv.bias.as_ref(), conv.p);
        }
        self.forward_relu(&conv.forward(x), ctx)
    }
    /// `relu(self.forward(x))` as one fused op (less graph memory).
    pub fn forward_relu(&self, x: &Tensor, ctx: &Ctx) -> Tensor {
        match self.begin(ctx) {
            None => x.relu(),
            Some(p) => x.batch_norm_relu(
                Some(&self.running_mean),
                Some(&self.running_var),
                Some(&self.weight),
                Some(&self.bias),
                p,
            ),
        }
    }
    /// Folds this eval-mode BatchNorm into the layer before it, whose
    /// weight is `[C, ...]` and bias `[C]`: `W' = W * scale`, `b' = b * scale + shift`.
    pub fn fold_into(&mut self, weight: &mut Tensor, bias: &mut Option<Tensor>) {
        let (scale, shift) = self.folded();
        let mut sshape = vec![1; weight.rank()];
        sshape[0] = scale.numel();
        let w = weight.detach().mul(&scale.reshape(&sshape));
        let b = match bias {
            Some(b) => b.detach().mul(&scale).add(&shift),
            None => shift,
        };
        *weight = param(w);
        *bias = Some(param(b));
        self.folded = true;
    }
    /// The per-channel `(scale, shift)` of eval mode: `y = x * scale + shift`.
    pub fn folded(&self) -> (Tensor, Tensor) {
        let inv = self.running_var.add_scalar(self.eps).sqrt();
        let scale = self.weight.detach().div(&inv);
        let shift = self.bias.detach().sub(&self.running_mean.mul(&scale));
        (scale, shift)
    }
}

impl Module for BatchNorm {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        f("weight", &self.weight, Kind::Param);
        f("bias", &self.bias, Kind::Param);
        f("running_mean", &self.running_mean, Kind::Buffer);
        f("running_var", &self.running_var, Kind::Buffer);
        f(
            "num_batches_tracked",
            &self.num_batches_tracked,
            Kind::Counter,
        );
    }
}

pub struct GroupNorm {
    pub groups: usize,
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl GroupNorm {
    pub fn new(groups: usize, c: usize, dt: DType) -> Self {
        GroupNorm {
            groups,
            weight: param(Tensor::ones(&[c], dt)),
            bias: param(Tensor::zeros(&[c], dt)),
            eps: 1e-5,
        }
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.group_norm(self.groups, Some(&self.weight), Some(&self.bias), self.eps)
    }
    /// `relu(self.forward(x))` as one fused op.
    pub fn forward_relu(&self, x: &Tensor) -> Tensor {
        x.group_norm_relu(self.groups, Some(&self.weight), Some(&self.bias), self.eps)
    }
}

impl Module for GroupNorm {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        f("weight", &self.weight, Kind::Param);
        f("bias", &self.bias, Kind::Param);
    }
}

/// `nn.Dropout(p)`: active only when `ctx.dropout`.
pub fn dropout(x: &Tensor, p: f64, ctx: &mut Ctx) -> Tensor {
    x.dropout(p, ctx.dropout, &mut ctx.rng)
}

/// `nn.Dropout2d(p)`: whole channels, active only when `ctx.dropout`.
pub fn dropout2d(x: &Tensor, p: f64, ctx: &mut Ctx) -> Tensor {
    x.dropout2d(p, ctx.dropout, &mut ctx.rng)
}
