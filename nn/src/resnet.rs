//! The VFTS baseline (docs/network.md): torchvision's ResNet-18 without its
//! classifier, then dropout and a linear layer to the 6 F/T values. Names
//! follow torchvision (`resnet.conv1`, `resnet.layer1.0.bn2`,
//! `resnet.layer2.0.downsample.0`), so its ImageNet file loads by name.

use tensor::{DType, Pool2dParams, Rng, Tensor};

use crate::init::Init;
use crate::layers::{BatchNorm, Conv2d, Linear, dropout};
use crate::module::{Ctx, Kind, Module, visit_child, visit_list};

/// torchvision's `BasicBlock`: two 3x3 convolutions and the shortcut.
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<(Conv2d, BatchNorm)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, dt: DType, rng: &mut Rng) -> Self {
        let conv = |i, o, k, s, p, rng: &mut Rng| {
            Conv2d::new(i, o, k, s, p, 1, false, Init::KaimingRelu, dt, rng)
        };
        let conv1 = conv(cin, cout, 3, stride, 1, rng);
        let conv2 = conv(cout, cout, 3, 1, 1, rng);
        let downsample = (stride != 1 || cin != cout)
            .then(|| (conv(cin, cout, 1, stride, 0, rng), BatchNorm::new(cout, dt)));
        BasicBlock {
            conv1,
            bn1: BatchNorm::new(cout, dt),
            conv2,
            bn2: BatchNorm::new(cout, dt),
            downsample,
        }
    }

    fn forward(&self, x: &Tensor, ctx: &Ctx) -> Tensor {
        let h = self.bn1.forward_relu(&self.conv1.forward(x), ctx);
        let h = self.bn2.forward(&self.conv2.forward(&h), ctx);
        let short = match &self.downsample {
            Some((c, bn)) => bn.forward(&c.forward(x), ctx),
            None => x.clone(),
        };
        h.add(&short).relu()
    }
}

impl Module for BasicBlock {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("conv1", &self.conv1, f);
        visit_child("bn1", &self.bn1, f);
        visit_child("conv2", &self.conv2, f);
        visit_child("bn2", &self.bn2, f);
        if let Some((c, bn)) = &self.downsample {
            visit_child("downsample.0", c, f);
            visit_child("downsample.1", bn, f);
        }
    }
}

/// ResNet-18: stem, 4 stages of 2 blocks (64, 128, 256, 512 channels),
/// global average pool. Convolutions start as kaiming-uniform (fan-in,
/// ReLU gain), not torchvision's kaiming-normal (fan-out): VFTS always
/// starts from ImageNet weights.
pub struct ResNet18 {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub layers: [Vec<BasicBlock>; 4],
}

impl ResNet18 {
    pub fn new(dt: DType, rng: &mut Rng) -> Self {
        let conv1 = Conv2d::new(3, 64, 7, 2, 3, 1, false, Init::KaimingRelu, dt, rng);
        let mut cin = 64;
        let mut stage = |cout: usize, stride: usize, rng: &mut Rng| {
            let first = BasicBlock::new(cin, cout, stride, dt, rng);
            cin = cout;
            vec![first, BasicBlock::new(cout, cout, 1, dt, rng)]
        };
        let layers = [
            stage(64, 1, rng),
            stage(128, 2, rng),
            stage(256, 2, rng),
            stage(512, 2, rng),
        ];
        ResNet18 {
            conv1,
            bn1: BatchNorm::new(64, dt),
            layers,
        }
    }

    /// `[N, 3, H, W] -> [N, 512]` (the pooled features; no classifier).
    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Tensor {
        let h = self.bn1.forward_relu(&self.conv1.forward(x), ctx);
        let mut h = h.max_pool2d(Pool2dParams::new(3, 2, 1, false));
        for layer in &self.layers {
            for b in layer {
                h = b.forward(&h, ctx);
            }
        }
        let n = h.dim(0);
        h.adaptive_avg_pool2d((1, 1)).reshape(&[n, 512])
    }
}

impl Module for ResNet18 {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("conv1", &self.conv1, f);
        visit_child("bn1", &self.bn1, f);
        for (i, l) in self.layers.iter().enumerate() {
            visit_list(&format!("layer{}", i + 1), l, f);
        }
    }
}

/// The VFTS network: ResNet-18 features → Dropout(p) → Linear(512, 6).
pub struct Vfts {
    pub resnet: ResNet18,
    pub fc: Linear,
    /// the dropout before the linear layer (0 in VFTS's final config)
    pub dropout: f64,
}

/// VFTS's input: 224 x 224 (docs/data.md: the bottom-centre crop).
pub const VFTS_INPUT: usize = 224;

impl Vfts {
    pub fn new(dt: DType, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let resnet = ResNet18::new(dt, &mut rng);
        let fc = Linear::new(512, 6, true, Init::Default, dt, &mut rng);
        Vfts {
            resnet,
            fc,
            dropout: 0.0,
        }
    }

    /// `[N, 3, H, W]` images → `[N, 6]` F/T (N, N·m).
    pub fn forward(&self, x: &Tensor, ctx: &mut Ctx) -> Tensor {
        let h = self.resnet.forward(x, ctx);
        let h = if self.dropout > 0.0 {
            dropout(&h, self.dropout, ctx)
        } else {
            h
        };
        self.fc.forward(&h)
    }
}

impl Module for Vfts {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("resnet", &self.resnet, f);
        visit_child("fc", &self.fc, f);
    }
}
