//! The SE-ResNeXt-50 (32x4d) encoder: stem, SE module, bottlenecks, stages.
//! Names follow pretrainedmodels' SENet as wrapped by smp (`layer0.conv1`,
//! `layer1.0.se_module.fc1`, `layer2.0.downsample.0`, ...).

use tensor::{DType, Pool2dParams, Rng, Tensor};

use crate::init::Init;
use crate::layers::{BatchNorm, Conv2d};
use crate::module::{Ctx, Kind, Module, visit_child, visit_list};

/// Squeeze-and-excitation: channel gates from the global average.
pub struct SeModule {
    pub fc1: Conv2d,
    pub fc2: Conv2d,
}

impl SeModule {
    pub fn new(c: usize, reduction: usize, dt: DType, rng: &mut Rng) -> Self {
        SeModule {
            fc1: Conv2d::new(c, c / reduction, 1, 1, 0, 1, true, Init::Default, dt, rng),
            fc2: Conv2d::new(c / reduction, c, 1, 1, 0, 1, true, Init::Default, dt, rng),
        }
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.mul(&self.gate(x))
    }
    /// The channel gates `[N, C, 1, 1]` of `x`.
    pub fn gate(&self, x: &Tensor) -> Tensor {
        let s = x.adaptive_avg_pool2d((1, 1));
        self.fc2.forward(&self.fc1.forward(&s).relu()).sigmoid()
    }
}

impl Module for SeModule {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("fc1", &self.fc1, f);
        visit_child("fc2", &self.fc2, f);
    }
}

/// ResNeXt bottleneck (type C) with SE on the residual branch.
pub struct Bottleneck {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub conv3: Conv2d,
    pub bn3: BatchNorm,
    pub se_module: SeModule,
    pub downsample: Option<(Conv2d, BatchNorm)>,
}

impl Bottleneck {
    /// `planes` p: width = floor(p * 4 / 64) * 32, output 4p, 32 groups.
    pub fn new(
        inplanes: usize,
        planes: usize,
        stride: usize,
        downsample: bool,
        dt: DType,
        rng: &mut Rng,
    ) -> Self {
        let width = planes * 4 / 64 * 32;
        let out = planes * 4;
        Bottleneck {
            conv1: Conv2d::new(inplanes, width, 1, 1, 0, 1, false, Init::Default, dt, rng),
            bn1: BatchNorm::new(width, dt),
            conv2: Conv2d::new(
                width,
                width,
                3,
                stride,
                1,
                32,
                false,
                Init::Default,
                dt,
                rng,
            ),
            bn2: BatchNorm::new(width, dt),
            conv3: Conv2d::new(width, out, 1, 1, 0, 1, false, Init::Default, dt, rng),
            bn3: BatchNorm::new(out, dt),
            se_module: SeModule::new(out, 16, dt, rng),
            downsample: downsample.then(|| {
                (
                    Conv2d::new(
                        inplanes,
                        out,
                        1,
                        stride,
                        0,
                        1,
                        false,
                        Init::Default,
                        dt,
                        rng,
                    ),
                    BatchNorm::new(out, dt),
                )
            }),
        }
    }
    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Tensor {
        let h = self.bn1.after_conv_relu(&self.conv1, x, ctx);
        let h = self.bn2.after_conv_relu(&self.conv2, &h, ctx);
        let h = self.bn3.forward(&self.conv3.forward(&h), ctx);
        let gate = self.se_module.gate(&h);
        let short = match &self.downsample {
            Some((c, bn)) => bn.forward(&c.forward(x), ctx),
            None => x.clone(),
        };
        // relu(h * gate + short) in one pass
        h.gate_add_relu(&gate, &short)
    }
}

impl Module for Bottleneck {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("conv1", &self.conv1, f);
        visit_child("bn1", &self.bn1, f);
        visit_child("conv2", &self.conv2, f);
        visit_child("bn2", &self.bn2, f);
        visit_child("conv3", &self.conv3, f);
        visit_child("bn3", &self.bn3, f);
        visit_child("se_module", &self.se_module, f);
        if let Some((c, bn)) = &self.downsample {
            visit_child("downsample.0", c, f);
            visit_child("downsample.1", bn, f);
        }
    }
}

/// SE-ResNeXt-50 32x4d: stem + 4 stages of [3, 4, 6, 3] blocks.
pub struct Encoder {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub layers: [Vec<Bottleneck>; 4],
}

impl Encoder {
    pub fn new(dt: DType, rng: &mut Rng) -> Self {
        let conv1 = Conv2d::new(3, 64, 7, 2, 3, 1, false, Init::Default, dt, rng);
        let bn1 = BatchNorm::new(64, dt);
        let mut inplanes = 64;
        let mut stage =
            |planes: usize, blocks: usize, stride: usize, rng: &mut Rng| -> Vec<Bottleneck> {
                let v = (0..blocks)
                    .map(|j| {
                        Bottleneck::new(
                            if j == 0 { inplanes } else { planes * 4 },
                            planes,
                            if j == 0 { stride } else { 1 },
                            j == 0,
                            dt,
                            rng,
                        )
                    })
                    .collect();
                inplanes = planes * 4;
                v
            };
        let l1 = stage(64, 3, 1, rng);
        let l2 = stage(128, 4, 2, rng);
        let l3 = stage(256, 6, 2, rng);
        let l4 = stage(512, 3, 2, rng);
        Encoder {
            conv1,
            bn1,
            layers: [l1, l2, l3, l4],
        }
    }
    /// The stem output (stride 2) and the four stage outputs (strides 4..32).
    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Vec<Tensor> {
        assert!(
            x.rank() == 4 && x.dim(2).is_multiple_of(32) && x.dim(3).is_multiple_of(32),
            "encoder input must be N x 3 x H x W with H, W multiples of 32, got {:?}",
            x.shape()
        );
        let f1 = self.stem(x, ctx);
        let mut h = f1.max_pool2d(Pool2dParams::new(3, 2, 0, true));
        let mut feats = vec![f1];
        for layer in &self.layers {
            for b in layer {
                h = b.forward(&h, ctx);
            }
            feats.push(h.clone());
        }
        feats
    }
    /// `layer0` without its pool: conv 7x7/2, BN, ReLU.
    pub fn stem(&self, x: &Tensor, ctx: &Ctx) -> Tensor {
        self.bn1.after_conv_relu(&self.conv1, x, ctx)
    }
}

impl Module for Encoder {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("layer0.conv1", &self.conv1, f);
        visit_child("layer0.bn1", &self.bn1, f);
        for (i, l) in self.layers.iter().enumerate() {
            visit_list(&format!("layer{}", i + 1), l, f);
        }
    }
}
