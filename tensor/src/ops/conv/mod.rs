//! 2-D convolution (NCHW input, OIHW weight) with stride, padding, dilation
//! and groups; forward and backward to input, weight and bias.
//!
//! Kernels (`conv2d_plan` chooses): a direct kernel for grouped
//! convolutions with few channels per group (ResNeXt's 3x3 g32), where a
//! GEMM with M = 4 would waste the micro-kernel; Winograd's F(2x2, 3x3)
//! for dense 3x3 convolutions at stride 1, padding 1 (F(4x4, 3x3) for the
//! float32 forward and input gradient); products over
//! shifted views of the padded input for other stride-1 convolutions; and
//! im2col over tiles of output rows for the rest.

mod direct;
mod im2col;
mod phases;
mod shifted;
mod stride2;
mod trace;
mod winograd;
mod winograd4;

pub use trace::{ConvPass, ConvTiming, set_conv_trace, take_conv_trace};

use crate::dtype::{DType, Float};
use crate::node::{Backward, Saved, saved};
use crate::ops::matmul::{MatView, mat_ref};
use crate::ops::packed::{self, WeightId};
use crate::{Tensor, with_dtype};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dParams {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
}

impl Default for Conv2dParams {
    fn default() -> Self {
        Conv2dParams {
            stride: (1, 1),
            padding: (0, 0),
            dilation: (1, 1),
            groups: 1,
        }
    }
}

impl Conv2dParams {
    /// Square stride, padding and dilation.
    pub fn new(stride: usize, padding: usize, dilation: usize, groups: usize) -> Self {
        Conv2dParams {
            stride: (stride, stride),
            padding: (padding, padding),
            dilation: (dilation, dilation),
            groups,
        }
    }
}

/// A convolution kernel (see BENCHMARKS.md, "Which kernel runs where").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvKernel {
    /// `direct.rs`: grouped, few output channels per group; and the
    /// forward of a one-group convolution of few input channels (an image's).
    Direct,
    /// `shifted.rs`: stride 1, products over the input shifted by each tap.
    Shifted,
    /// `winograd.rs`: 3x3, stride 1, padding 1, one group, by F(2x2, 3x3)
    /// (forward and both gradients); the float32 forward and input gradient
    /// by F(4x4, 3x3) (`winograd4.rs`).
    Winograd,
    /// `im2col.rs`, per image and tile of output rows.
    Im2col,
    /// `im2col.rs`, the whole batch in one product (small maps, gradients only).
    Im2colBatched,
}

/// Which kernel computes the forward and each gradient of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvPlan {
    pub forward: ConvKernel,
    pub input_grad: ConvKernel,
    pub weight_grad: ConvKernel,
}

/// The plan for input shape `x` (NCHW) and weight shape `w` (OIHW): the one
/// place kernels are chosen, public so tests can check that a shape meant
/// for a kernel branch reaches it.
pub fn conv2d_plan(x: &[usize], w: &[usize], p: Conv2dParams) -> ConvPlan {
    Geom::new(x, w, p).plan()
}

/// The tile sizes the kernels are built from, so tests can derive shapes
/// that reach every branch (whole tiles, remainders, several tiles) and
/// keep reaching them when a constant changes.
pub mod tiles {
    /// direct: output columns per register tile
    pub const DIRECT_LANES: usize = super::direct::LANES;
    /// direct: output columns of the forward's paired tile (f32, AVX-512)
    pub const DIRECT_PAIR: usize = super::direct::PAIR;
    /// direct: output channels per forward register tile
    pub const DIRECT_OB: usize = super::direct::OB;
    /// direct's float32 3x3 stride-2 input gradient: output columns and
    /// input channels per AVX-512 register tile (AVX2's: half of each)
    pub const STRIDE2_LANES: usize = super::stride2::LANES;
    pub const STRIDE2_OB: usize = super::stride2::OB;
    /// whether that kernel runs for this convolution (float32)
    pub fn stride2_applies(x: &[usize], w: &[usize], p: crate::Conv2dParams) -> bool {
        super::stride2::applies(&super::Geom::new(x, w, p))
    }
    /// direct: most output channels per group
    pub const DIRECT_MAX_OG: usize = super::direct::MAX_OG;
    /// direct: most input channels of a one-group forward
    pub const DIRECT_FEW_CHANNELS: usize = super::direct::FEW_CHANNELS;
    /// direct: output channel blocks per forward job under the current
    /// thread count (fewer than a group's where (image, group) pairs are
    /// fewer than threads)
    pub fn direct_part_blocks(x: &[usize], w: &[usize], p: crate::Conv2dParams) -> usize {
        super::direct::part_blocks(&super::Geom::new(x, w, p))
    }
    /// direct: weight-gradient register tile, channels x taps
    pub const DIRECT_WO: usize = super::direct::WO;
    pub const DIRECT_WT: usize = super::direct::WT;
    /// direct: fewest flat outputs per weight-gradient block
    pub const DIRECT_WBLOCK: usize = super::direct::WBLOCK;
    /// direct: how it lays out a convolution (input and weight shapes as
    /// for `conv2d_plan`)
    pub use super::direct::Layout as DirectLayout;
    pub fn direct_layout(x: &[usize], w: &[usize], p: crate::Conv2dParams) -> DirectLayout {
        super::direct::layout(&super::Geom::new(x, w, p))
    }
    /// direct: flat outputs per block of the forward
    pub const DIRECT_CHUNK: usize = super::direct::CHUNK;
    /// grouped convolutions in a batch on output maps of at most this many
    /// pixels run batch-wide, forward and gradients
    pub const GROUPED_SMALL_MAP: usize = super::GROUPED_SMALL_MAP;
    /// im2col: output columns per row tile
    pub const IM2COL_TILE_COLS: usize = super::im2col::TILE_COLS;
    /// im2col: maps of at most this many output pixels run batch-wide
    pub const SMALL_MAP: usize = super::im2col::SMALL_MAP;
    /// shifted: padded-grid columns per tile
    pub const SHIFTED_TILE: usize = super::shifted::TILE;
    /// winograd: 2x2 output tiles per job (jobs run over the whole batch)
    pub const WINOGRAD_JOB: usize = super::winograd::JOB;
    /// winograd: 2x2 output tiles per chunk of the weight gradient
    pub const WINOGRAD_WGRAD_JOB: usize = super::winograd::WGRAD_JOB;
    /// winograd F(4x4, 3x3) (the float32 forward and input gradient): most
    /// 4x4 output tiles per job
    pub const WINOGRAD4_JOB: usize = super::winograd4::JOB;
    /// winograd F(4x4, 3x3): the tiles per job of a batch of `total` tiles
    pub fn winograd4_job_tiles(total: usize) -> usize {
        super::winograd4::job_tiles(total)
    }
    /// winograd: fewest input and output channels it runs for
    pub const WINOGRAD_MIN_CHANNELS: usize = super::winograd::MIN_CHANNELS;
    /// winograd: fewest output pixels per image it runs for
    pub const WINOGRAD_MIN_MAP: usize = super::winograd::MIN_MAP;
    /// products with fewer output columns than this (and at least twice
    /// as many rows, inner dimension >= `NARROW_MIN_K`) run transposed
    pub const NARROW: usize = crate::ops::matmul::NARROW;
    pub const NARROW_MIN_K: usize = crate::ops::matmul::NARROW_MIN_K;
}

/// A grouped convolution in a batch on output maps of at most this many
/// pixels runs batch-wide, forward and both gradients (per group one
/// product of the whole batch's columns, gathered by a table of taps):
/// there the direct kernel and shifted are mostly overhead. 3x3 g32 at
/// batch 4, 2 threads, forward / input / weight gradient: 16 channels per
/// group at 4x4 (direct) 0.27 / 0.35 / 0.30 ms against 0.25 / 0.27 /
/// 0.23 batch-wide, at stride 2 from 8x8 0.33 / 0.64 / 0.39 against 0.23
/// / 0.33 / 0.25; 32 per group at 2x2 (shifted forward) 0.42 against
/// 0.25. Above it the per-image kernels win: 8 per group at 8x8 direct
/// 0.17 / 0.20 / 0.31 against 0.42 / 0.97 / 0.44; 32 per group at 14²,
/// batch 2, shifted 2.1 / 2.2 / 2.4 against 3.1 / 7.4 / 3.1.
const GROUPED_SMALL_MAP: usize = 16;

#[derive(Clone, Copy, Debug)]
pub(crate) struct Geom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub ho: usize,
    pub wo: usize,
    pub g: usize,
    /// input / output channels per group
    pub cg: usize,
    pub og: usize,
    pub p: Conv2dParams,
    /// A bf16 convolution (`ops/mixed.rs`): the products of im2col and
    /// shifted take their operands as a bf16 product's (`Geom::view`,
    /// `packed::View::bf16`).
    pub bf16: bool,
    /// The weight registered for kept panels (`packed::register`): set
    /// where nothing is recorded, so the weight cannot change meanwhile.
    pub weight: Option<WeightId>,
}

impl Geom {
    pub(crate) fn new(x: &[usize], w: &[usize], p: Conv2dParams) -> Geom {
        assert_eq!(x.len(), 4, "conv2d: input must be NCHW, got {x:?}");
        assert_eq!(w.len(), 4, "conv2d: weight must be OIHW, got {w:?}");
        let (n, c, h, wd) = (x[0], x[1], x[2], x[3]);
        let (o, cg, kh, kw) = (w[0], w[1], w[2], w[3]);
        let g = p.groups;
        assert!(
            g >= 1 && c % g == 0 && o % g == 0,
            "conv2d: groups {g} must divide in channels {c} and out channels {o}"
        );
        assert_eq!(
            cg,
            c / g,
            "conv2d: weight {w:?} expects {} input channels per group, input {x:?} has {} with groups {g}",
            cg,
            c / g
        );
        assert!(
            p.stride.0 > 0 && p.stride.1 > 0 && p.dilation.0 > 0 && p.dilation.1 > 0,
            "conv2d: stride and dilation must be positive"
        );
        let span_h = p.dilation.0 * (kh - 1) + 1;
        let span_w = p.dilation.1 * (kw - 1) + 1;
        assert!(
            h + 2 * p.padding.0 >= span_h && wd + 2 * p.padding.1 >= span_w,
            "conv2d: kernel {kh}x{kw} (dilation {:?}) larger than padded input {h}x{wd} (padding {:?})",
            p.dilation,
            p.padding
        );
        let ho = (h + 2 * p.padding.0 - span_h) / p.stride.0 + 1;
        let wo = (wd + 2 * p.padding.1 - span_w) / p.stride.1 + 1;
        Geom {
            n,
            c,
            h,
            w: wd,
            o,
            kh,
            kw,
            ho,
            wo,
            g,
            cg,
            og: o / g,
            p,
            bf16: false,
            weight: None,
        }
    }
    /// This geometry, of a bf16 convolution or not.
    pub(crate) fn with_bf16(self, bf16: bool) -> Geom {
        Geom { bf16, ..self }
    }
    /// This geometry with weight `id` registered for kept panels, or none.
    pub(crate) fn with_weight(self, weight: Option<WeightId>) -> Geom {
        Geom { weight, ..self }
    }
    /// A view of an operand (or of a copy of one) of this convolution,
    /// marked as a bf16 product's where the convolution is bf16.
    pub(crate) fn view<'a, T: Float>(
        &self,
        data: &'a [T],
        off: usize,
        rows: usize,
        cols: usize,
        rs: usize,
        cs: usize,
    ) -> MatView<'a, T> {
        mat_ref(data, off, rows, cols, rs, cs).bf16(self.bf16)
    }
    pub fn k(&self) -> usize {
        self.cg * self.kh * self.kw
    }
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.p.stride == (1, 1) && self.p.padding == (0, 0)
    }
    /// A one-group convolution of at most `direct::FEW_CHANNELS` input
    /// channels and more than one tap, whose forward runs direct.
    fn few_channels(&self) -> bool {
        self.g == 1 && self.c <= direct::FEW_CHANNELS && self.kh * self.kw > 1
    }
    /// A grouped convolution run batch-wide (`GROUPED_SMALL_MAP`).
    fn grouped_small_map(&self) -> bool {
        self.g > 1 && im2col::batched(self) && self.ho * self.wo <= GROUPED_SMALL_MAP
    }
    fn forward_kernel(&self) -> ConvKernel {
        if self.grouped_small_map() {
            ConvKernel::Im2col
        } else if self.g > 1 && self.og <= direct::MAX_OG || self.few_channels() {
            // a GEMM with M = og would waste the micro-kernel, one with
            // K = c kh kw its im2col copy (kh kw values per input value)
            ConvKernel::Direct
        } else if winograd::applies(self) {
            ConvKernel::Winograd
        } else if self.p.stride == (1, 1) && !self.is_pointwise() {
            ConvKernel::Shifted
        } else {
            ConvKernel::Im2col
        }
    }
    fn plan(&self) -> ConvPlan {
        use ConvKernel::*;
        let forward = self.forward_kernel();
        let small = im2col::batched(self);
        let (input_grad, weight_grad) = match forward {
            // the direct gradients were slower here (the stem on one
            // thread: input 21 against 18 ms, weight 27 against 18)
            Direct if self.few_channels() && small => (Im2colBatched, Im2colBatched),
            Direct if self.few_channels() => (Im2col, Im2col),
            Direct => (Direct, Direct),
            Shifted | Im2col | Winograd if small && (self.g == 1 || self.grouped_small_map()) => {
                (Im2colBatched, Im2colBatched)
            }
            other => (other, other),
        };
        ConvPlan {
            forward,
            input_grad,
            weight_grad,
        }
    }
}

impl Tensor {
    /// 2-D convolution, PyTorch's `F.conv2d(x, w, b, stride, padding, dilation, groups)`.
    /// bf16 operands (or float32 ones inside `autocast::bf16_autocast`) run
    /// as a mixed-precision product with a float32 result (`ops/mixed.rs`).
    pub fn conv2d(&self, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Tensor {
        if let Some(y) = crate::ops::mixed::conv2d_uncast(self, w, b, p) {
            return y;
        }
        if let Some((xb, wb)) = crate::autocast::operands(self, w) {
            return crate::ops::mixed::conv2d(&xb, &wb, b, p, Some((self, w)));
        }
        if self.dtype() == DType::BF16 || w.dtype() == DType::BF16 {
            return crate::ops::mixed::conv2d(self, w, b, p, None);
        }
        self.conv2d_float(w, b, p, false, WeightPanels::Keep)
    }

    /// `relu(conv2d(x, w, b))`. Where no graph is recorded (inference), the
    /// bias and the ReLU are one pass over the convolution's own output, in
    /// place, instead of a bias pass and a ReLU into a new tensor: the same
    /// values, a pass and a buffer fewer (a layer whose BatchNorm was folded
    /// into its weights and bias runs this way).
    pub fn conv2d_relu(&self, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Tensor {
        if records(self, w, b) {
            return self.conv2d(w, b, p).relu();
        }
        let y = self.conv2d(w, None, p);
        let plane = y.shape()[2] * y.shape()[3];
        if let Some(b) = b {
            assert_eq!(
                b.shape(),
                &[y.shape()[1]],
                "conv2d: bias shape {:?}, expected [{}]",
                b.shape(),
                y.shape()[1]
            );
        }
        with_dtype!(y.dtype(), T, {
            let bias = b.map(|b| b.to_vec::<T>());
            y.update_data::<T, _>(|v| bias_relu(v, bias.as_deref(), plane));
        });
        y
    }

    /// `conv2d` of float32 or float64 operands, whatever the autocast scope;
    /// with `bf16`, as a bf16 convolution (`Geom::bf16`), its gradients too.
    /// `panels`: whether the weight's packed panels may be kept (see
    /// `WeightPanels`).
    pub(crate) fn conv2d_float(
        &self,
        w: &Tensor,
        b: Option<&Tensor>,
        p: Conv2dParams,
        bf16: bool,
        panels: WeightPanels,
    ) -> Tensor {
        assert_eq!(self.dtype(), w.dtype(), "conv2d: dtype mismatch");
        let geo = Geom::new(self.shape(), w.shape(), p).with_bf16(bf16);
        if let Some(b) = b {
            assert_eq!(
                b.shape(),
                &[geo.o],
                "conv2d: bias shape {:?}, expected [{}]",
                b.shape(),
                geo.o
            );
        }
        let kept = kept_weight(w, panels == WeightPanels::Keep && !records(self, w, b));
        let storage = with_dtype!(self.dtype(), T, {
            let mut out = self.with_contig(|xs: &[T]| {
                w.with_contig(|ws: &[T]| {
                    let geo = geo.with_weight(kept.as_ref().and_then(|k| k.of(ws)));
                    let kernel = geo.forward_kernel();
                    trace::timed(ConvPass::Forward, &geo, kernel, || match kernel {
                        ConvKernel::Direct => direct::forward(xs, ws, &geo),
                        ConvKernel::Shifted => shifted::forward(xs, ws, &geo),
                        ConvKernel::Winograd => winograd::forward(xs, ws, &geo),
                        ConvKernel::Im2col | ConvKernel::Im2colBatched => {
                            im2col::forward(xs, ws, &geo)
                        }
                    })
                })
            });
            if let Some(b) = b {
                add_bias(&mut out, &b.to_vec::<T>(), geo.ho * geo.wo);
            }
            T::wrap(out)
        });
        let mut inputs = vec![self, w];
        inputs.extend(b);
        Tensor::from_result(storage, &[geo.n, geo.o, geo.ho, geo.wo], &inputs, |_| {
            // the weight gradient reads x, the input gradient w
            Conv2d {
                x: w.requires_grad().then(|| saved(self)),
                w: self.requires_grad().then(|| saved(w)),
                x_shape: self.shape().to_vec(),
                w_shape: w.shape().to_vec(),
                p,
                bf16,
            }
        })
    }
}

/// Whether a bf16 convolution's direct passes run on the bf16 unit here
/// (`direct::on_unit`), for `ops/mixed.rs`.
pub(crate) fn direct_on_unit() -> bool {
    direct::unit_present()
}

/// Whether a convolution of `x`, `w` and `b` records a gradient rule.
pub(crate) fn records(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> bool {
    crate::grad_enabled()
        && (x.requires_grad() || w.requires_grad() || b.is_some_and(Tensor::requires_grad))
}

/// A float32 weight registered for kept panels (`packed::kept`), for a
/// convolution that records nothing; held for the call, so its storage
/// stays alive and unchanged while the products read it.
struct KeptWeight {
    storage: std::sync::Arc<crate::dtype::Storage>,
    id: WeightId,
}

impl KeptWeight {
    /// The id, if `ws` (the values the kernels read) lies in this storage:
    /// a weight's buffer replaced by another thread meanwhile is not.
    fn of<T: Float>(&self, ws: &[T]) -> Option<WeightId> {
        let buf = T::slice(&self.storage).as_ptr_range();
        let at = ws.as_ptr_range();
        (buf.start <= at.start && at.end <= buf.end).then_some(self.id)
    }
}

/// Whether a convolution may keep its weight's packed panels: `Keep` for a
/// weight that outlives the call (a parameter), `Pack` for a temporary
/// (the float32 copy of a bf16 weight), whose panels no later call reads.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum WeightPanels {
    Keep,
    Pack,
}

/// Registers `w` for kept panels where `keep` (nothing is recorded, the
/// weight outlives the call) and the packed float32 kernel runs; otherwise
/// sweeps the panels of weights gone or changed (a training step after an
/// evaluation frees its panels).
fn kept_weight(w: &Tensor, keep: bool) -> Option<KeptWeight> {
    if !keep || w.dtype() != DType::F32 || !packed::available() {
        packed::sweep();
        return None;
    }
    let storage = w.storage();
    let id = packed::register(&storage);
    Some(KeptWeight { storage, id })
}

/// Gradient rule: the input when the weight takes a gradient, the weight
/// when the input does. Only the gradients that flow somewhere are made;
/// those of a bf16 convolution as bf16 products.
struct Conv2d {
    x: Option<Saved>,
    w: Option<Saved>,
    x_shape: Vec<usize>,
    w_shape: Vec<usize>,
    p: Conv2dParams,
    bf16: bool,
}
impl Backward for Conv2d {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        self.gradients(g, needs, None).0
    }

    /// The weight gradient added onto the weight's gradient so far (the
    /// step's other pass) where its kernel can.
    fn backward_onto(
        &self,
        g: &Tensor,
        needs: &[bool],
        sums: &mut [Option<Tensor>],
    ) -> Vec<Option<Tensor>> {
        let (v, unused) = self.gradients(g, needs, sums[1].take());
        sums[1] = unused;
        v
    }
}

impl Conv2d {
    /// The gradients `needs` asks for; with `weight_sum`, the weight's
    /// added onto it where the kernel can (else `weight_sum` is handed back).
    fn gradients(
        &self,
        g: &Tensor,
        needs: &[bool],
        weight_sum: Option<Tensor>,
    ) -> (Vec<Option<Tensor>>, Option<Tensor>) {
        let kept = "the rule saved what the gradient reads";
        let mut sum = weight_sum;
        let mut v = vec![
            needs[0].then(|| {
                let w = self.w.as_ref().expect(kept).get();
                backward_input(&self.x_shape, &w, &self.p, g, self.bf16)
            }),
            needs[1].then(|| {
                let x = self.x.as_ref().expect(kept).get();
                let (w_shape, p, bf16) = (&self.w_shape, &self.p, self.bf16);
                if let Some(s) = sum.take() {
                    match backward_weight_onto(&x, w_shape, p, g, bf16, s) {
                        Ok(total) => return total,
                        Err(s) => sum = Some(s),
                    }
                }
                backward_weight(&x, w_shape, p, g, bf16)
            }),
        ];
        if let Some(&nb) = needs.get(2) {
            v.push(nb.then(|| conv2d_backward_bias(g)));
        }
        (v, sum)
    }
}

/// A gradient kernel: (output gradient, weight or input, geometry) -> gradient.
type Bwd<T> = fn(&[T], &[T], &Geom) -> Vec<T>;

/// `out = relu(out + b[channel])` per `plane`-sized channel plane (no bias:
/// the ReLU alone), as `add_bias` then `Tensor::relu` compute it.
fn bias_relu<T: Float>(out: &mut [T], b: Option<&[T]>, plane: usize) {
    use rayon::prelude::*;
    if plane == 0 {
        return;
    }
    out.par_chunks_mut(plane).enumerate().for_each(|(i, c)| {
        let v = b.map_or(T::ZERO, |b| b[i % b.len()]);
        for x in c.iter_mut() {
            let y = if b.is_some() { *x + v } else { *x };
            *x = if y > T::ZERO { y } else { T::ZERO };
        }
    });
}

fn add_bias<T: Float>(out: &mut [T], b: &[T], plane: usize) {
    use rayon::prelude::*;
    let o = b.len();
    out.par_chunks_mut(plane).enumerate().for_each(|(i, c)| {
        let v = b[i % o];
        c.iter_mut().for_each(|x| *x += v);
    });
}

fn input_grad_kernel<T: Float>(kernel: ConvKernel) -> Bwd<T> {
    match kernel {
        ConvKernel::Direct => direct::backward_input,
        ConvKernel::Shifted => shifted::backward_input,
        ConvKernel::Winograd => winograd::backward_input,
        ConvKernel::Im2col => im2col::backward_input,
        ConvKernel::Im2colBatched => im2col::backward_input_batched,
    }
}

fn weight_grad_kernel<T: Float>(kernel: ConvKernel) -> Bwd<T> {
    match kernel {
        ConvKernel::Direct => direct::backward_weight,
        ConvKernel::Shifted => shifted::backward_weight,
        ConvKernel::Winograd => winograd::backward_weight,
        ConvKernel::Im2col => im2col::backward_weight,
        ConvKernel::Im2colBatched => im2col::backward_weight_batched,
    }
}

/// Gradient of `conv2d` with respect to its input (of shape `x_shape`).
pub fn conv2d_backward_input(
    x_shape: &[usize],
    w: &Tensor,
    p: &Conv2dParams,
    g: &Tensor,
) -> Tensor {
    backward_input(x_shape, w, p, g, false)
}

/// `conv2d_backward_input`; with `bf16`, of a bf16 convolution
/// (`Geom::bf16`).
pub(crate) fn backward_input(
    x_shape: &[usize],
    w: &Tensor,
    p: &Conv2dParams,
    g: &Tensor,
    bf16: bool,
) -> Tensor {
    let geo = Geom::new(x_shape, w.shape(), *p).with_bf16(bf16);
    let kernel = geo.plan().input_grad;
    let gx = with_dtype!(w.dtype(), T, {
        g.with_contig(|gs: &[T]| {
            w.with_contig(|ws: &[T]| {
                T::wrap(trace::timed(ConvPass::InputGrad, &geo, kernel, || {
                    input_grad_kernel::<T>(kernel)(gs, ws, &geo)
                }))
            })
        })
    });
    Tensor::new_contig(gx, x_shape)
}

/// Gradient of `conv2d` with respect to its weight (of shape `w_shape`).
pub fn conv2d_backward_weight(
    x: &Tensor,
    w_shape: &[usize],
    p: &Conv2dParams,
    g: &Tensor,
) -> Tensor {
    backward_weight(x, w_shape, p, g, false)
}

/// `conv2d_backward_weight`; with `bf16`, of a bf16 convolution
/// (`Geom::bf16`).
pub(crate) fn backward_weight(
    x: &Tensor,
    w_shape: &[usize],
    p: &Conv2dParams,
    g: &Tensor,
    bf16: bool,
) -> Tensor {
    let geo = Geom::new(x.shape(), w_shape, *p).with_bf16(bf16);
    let kernel = geo.plan().weight_grad;
    let gw = with_dtype!(x.dtype(), T, {
        g.with_contig(|gs: &[T]| {
            x.with_contig(|xs: &[T]| {
                T::wrap(trace::timed(ConvPass::WeightGrad, &geo, kernel, || {
                    weight_grad_kernel::<T>(kernel)(gs, xs, &geo)
                }))
            })
        })
    });
    Tensor::new_contig(gw, w_shape)
}

/// `sum + ` the weight gradient, written into `sum`'s buffer where the
/// plan's kernel can add onto it (the batch-wide product) and the buffer
/// allows (`backprop::add_onto`); `Err(sum)` untouched otherwise.
fn backward_weight_onto(
    x: &Tensor,
    w_shape: &[usize],
    p: &Conv2dParams,
    g: &Tensor,
    bf16: bool,
    sum: Tensor,
) -> Result<Tensor, Tensor> {
    let geo = Geom::new(x.shape(), w_shape, *p).with_bf16(bf16);
    let kernel = geo.plan().weight_grad;
    if kernel != ConvKernel::Im2colBatched {
        return Err(sum);
    }
    let added = with_dtype!(x.dtype(), T, {
        g.with_contig(|gs: &[T]| {
            x.with_contig(|xs: &[T]| {
                crate::backprop::add_onto::<T, _>(&sum, w_shape, |acc| {
                    trace::timed(ConvPass::WeightGrad, &geo, kernel, || {
                        im2col::backward_weight_batched_onto(gs, xs, &geo, acc)
                    })
                })
            })
        })
    });
    match added {
        Some(()) => Ok(sum),
        None => Err(sum),
    }
}

/// Gradient of `conv2d` with respect to its bias: the sum over N, H, W.
pub fn conv2d_backward_bias(g: &Tensor) -> Tensor {
    g.sum(&[0, 2, 3], false)
}

/// Gradients of `conv2d` to input, weight and (when `has_bias`) bias for
/// output gradient `g`.
pub fn conv2d_backward(
    x: &Tensor,
    w: &Tensor,
    has_bias: bool,
    p: &Conv2dParams,
    g: &Tensor,
) -> (Tensor, Tensor, Option<Tensor>) {
    (
        conv2d_backward_input(x.shape(), w, p, g),
        conv2d_backward_weight(x, w.shape(), p, g),
        has_bias.then(|| conv2d_backward_bias(g)),
    )
}
