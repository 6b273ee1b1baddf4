//! The FPN decoder and segmentation head of smp's FPN (pyramid 256,
//! segmentation 128, merge by add, Dropout2d 0.2, bilinear x4 head).

use tensor::{DType, Rng, Tensor};

use crate::init::Init;
use crate::layers::{Conv2d, GroupNorm, dropout2d};
use crate::module::{Ctx, Kind, Module, visit_child, visit_list};

/// Conv 3x3 (no bias) + GroupNorm(32) + ReLU, then bilinear x2 when `upsample`.
pub struct Conv3x3GnRelu {
    pub conv: Conv2d,
    pub gn: GroupNorm,
    pub upsample: bool,
}

impl Conv3x3GnRelu {
    fn new(cin: usize, cout: usize, upsample: bool, dt: DType, rng: &mut Rng) -> Self {
        Conv3x3GnRelu {
            conv: Conv2d::new(cin, cout, 3, 1, 1, 1, false, Init::KaimingRelu, dt, rng),
            gn: GroupNorm::new(32, cout, dt),
            upsample,
        }
    }
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.gn.forward_relu(&self.conv.forward(x));
        if self.upsample {
            y.upsample_bilinear((y.dim(2) * 2, y.dim(3) * 2), true)
        } else {
            y
        }
    }
}

impl Module for Conv3x3GnRelu {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("block.0", &self.conv, f);
        visit_child("block.1", &self.gn, f);
    }
}

/// One pyramid level's stack of `max(1, n)` units, `n` of them upsampling.
pub struct SegBlock {
    pub units: Vec<Conv3x3GnRelu>,
}

impl Module for SegBlock {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_list("block", &self.units, f);
    }
}

pub struct FpnDecoder {
    pub p5: Conv2d,
    /// skip convs of p4, p3, p2
    pub skips: [Conv2d; 3],
    pub seg_blocks: Vec<SegBlock>,
    pub dropout: f64,
}

impl FpnDecoder {
    /// Encoder channels of c2..c5: 256, 512, 1024, 2048.
    pub fn new(dt: DType, rng: &mut Rng) -> Self {
        let (pyr, seg) = (256, 128);
        let p5 = Conv2d::new(2048, pyr, 1, 1, 0, 1, true, Init::KaimingRelu, dt, rng);
        let skips = [1024, 512, 256]
            .map(|c| Conv2d::new(c, pyr, 1, 1, 0, 1, true, Init::KaimingRelu, dt, rng));
        let seg_blocks = [3usize, 2, 1, 0]
            .iter()
            .map(|&n| SegBlock {
                units: (0..n.max(1))
                    .map(|u| {
                        Conv3x3GnRelu::new(if u == 0 { pyr } else { seg }, seg, n > 0, dt, rng)
                    })
                    .collect(),
            })
            .collect();
        FpnDecoder {
            p5,
            skips,
            seg_blocks,
            dropout: 0.2,
        }
    }
    /// `feats` = the encoder's [f1, c2, c3, c4, c5].
    pub fn forward(&self, feats: &[Tensor], ctx: &mut Ctx) -> Tensor {
        let (c2, c3, c4, c5) = (&feats[1], &feats[2], &feats[3], &feats[4]);
        let p5 = self.p5.forward(c5);
        let p4 = p5.upsample_nearest(2).add(&self.skips[0].forward(c4));
        let p3 = p4.upsample_nearest(2).add(&self.skips[1].forward(c3));
        let p2 = p3.upsample_nearest(2).add(&self.skips[2].forward(c2));
        let mut sum: Option<Tensor> = None;
        for (blk, p) in self.seg_blocks.iter().zip([p5, p4, p3, p2]) {
            let mut y = p;
            for u in &blk.units {
                y = u.forward(&y);
            }
            sum = Some(match sum {
                Some(s) => s.add(&y),
                None => y,
            });
        }
        dropout2d(&sum.expect("four levels"), self.dropout, ctx)
    }

    /// What `forward` on a batch of `n` does to `ctx` without computing it:
    /// the dropout's draws (the decoder has no other state), for a batch
    /// whose decoder output nobody reads.
    pub fn skip(&self, n: usize, ctx: &mut Ctx) {
        let channels = self.seg_blocks[0]
            .units
            .last()
            .expect("a unit")
            .conv
            .weight
            .dim(0);
        tensor::ops::dropout::skip_dropout_mask(
            n * channels,
            self.dropout,
            ctx.dropout,
            &mut ctx.rng,
        );
    }
}

impl Module for FpnDecoder {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("p5", &self.p5, f);
        for (s, name) in self.skips.iter().zip(["p4", "p3", "p2"]) {
            visit_child(&format!("{name}.skip_conv"), s, f);
        }
        visit_list("seg_blocks", &self.seg_blocks, f);
    }
}

/// 1x1 conv to the classes, bilinear x4 (align_corners = true).
pub struct SegHead {
    pub conv: Conv2d,
}

impl SegHead {
    pub fn new(cin: usize, classes: usize, dt: DType, rng: &mut Rng) -> Self {
        SegHead {
            conv: Conv2d::new(cin, classes, 1, 1, 0, 1, true, Init::Xavier, dt, rng),
        }
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.conv.forward(x);
        y.upsample_bilinear((y.dim(2) * 4, y.dim(3) * 4), true)
    }
}

impl Module for SegHead {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("0", &self.conv, f);
    }
}
