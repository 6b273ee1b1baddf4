//! 2-D convolution (NCHW input, OIHW weight) with stride, padding, dilation
//! and groups; forward and backward to input, weight and bias.
//!
//! Two kernels: im2col + faer GEMM over tiles of output rows (dense and 1x1
//! convolutions), and a direct kernel for grouped convolutions with few
//! channels per group (ResNeXt's 3x3 g32), where a GEMM with M = 4 would
//! waste the micro-kernel.

mod direct;
mod im2col;
mod shifted;

use crate::backprop::Op;
use crate::dtype::Float;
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

/// Every size a convolution kernel needs.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kernel {
    Direct,
    Shifted,
    Im2col,
}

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
        }
    }
    pub fn k(&self) -> usize {
        self.cg * self.kh * self.kw
    }
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.p.stride == (1, 1) && self.p.padding == (0, 0)
    }
    fn kernel(&self) -> Kernel {
        if self.g > 1 && self.og <= direct::MAX_OG {
            // a GEMM with M = og would waste the micro-kernel
            Kernel::Direct
        } else if self.p.stride == (1, 1) && !self.is_pointwise() {
            Kernel::Shifted
        } else {
            Kernel::Im2col
        }
    }
}

impl Tensor {
    /// 2-D convolution, PyTorch's `F.conv2d(x, w, b, stride, padding, dilation, groups)`.
    pub fn conv2d(&self, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Tensor {
        assert_eq!(self.dtype(), w.dtype(), "conv2d: dtype mismatch");
        let geo = Geom::new(self.shape(), w.shape(), p);
        if let Some(b) = b {
            assert_eq!(
                b.shape(),
                &[geo.o],
                "conv2d: bias shape {:?}, expected [{}]",
                b.shape(),
                geo.o
            );
        }
        let storage = with_dtype!(self.dtype(), T, {
            let mut out = self.with_contig(|xs: &[T]| {
                w.with_contig(|ws: &[T]| match geo.kernel() {
                    Kernel::Direct => direct::forward(xs, ws, &geo),
                    Kernel::Shifted => shifted::forward(xs, ws, &geo),
                    Kernel::Im2col => im2col::forward(xs, ws, &geo),
                })
            });
            if let Some(b) = b {
                add_bias(&mut out, &b.to_vec::<T>(), geo.ho * geo.wo);
            }
            T::wrap(out)
        });
        let mut inputs = vec![self, w];
        inputs.extend(b);
        Tensor::from_result(storage, &[geo.n, geo.o, geo.ho, geo.wo], &inputs, || {
            Op::Conv2d {
                x: self.clone(),
                w: w.clone(),
                b: b.cloned(),
                p,
            }
        })
    }
}

/// A gradient kernel: (output gradient, weight or input, geometry) -> gradient.
type Bwd<T> = fn(&[T], &[T], &Geom) -> Vec<T>;

fn add_bias<T: Float>(out: &mut [T], b: &[T], plane: usize) {
    use rayon::prelude::*;
    let o = b.len();
    out.par_chunks_mut(plane).enumerate().for_each(|(i, c)| {
        let v = b[i % o];
        c.iter_mut().for_each(|x| *x += v);
    });
}

fn kernels<T: Float>(geo: &Geom) -> (Bwd<T>, Bwd<T>) {
    match geo.kernel() {
        // on maps of <= 8x8 the direct weight gradient is mostly overhead;
        // the batch-wide product (K = n*p) wins there
        Kernel::Direct if im2col::batched(geo) && geo.ho * geo.wo <= 64 => {
            (direct::backward_input, im2col::backward_weight)
        }
        Kernel::Direct => (direct::backward_input, direct::backward_weight),
        // small maps: the batch-wide products
        Kernel::Shifted if im2col::batched(geo) => {
            (im2col::backward_input, im2col::backward_weight)
        }
        Kernel::Shifted => (shifted::backward_input, shifted::backward_weight),
        Kernel::Im2col => (im2col::backward_input, im2col::backward_weight),
    }
}

/// Gradient of `conv2d` with respect to its input (of shape `x_shape`).
pub fn conv2d_backward_input(
    x_shape: &[usize],
    w: &Tensor,
    p: &Conv2dParams,
    g: &Tensor,
) -> Tensor {
    let geo = Geom::new(x_shape, w.shape(), *p);
    let gx = with_dtype!(w.dtype(), T, {
        g.with_contig(|gs: &[T]| {
            w.with_contig(|ws: &[T]| T::wrap(kernels::<T>(&geo).0(gs, ws, &geo)))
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
    let geo = Geom::new(x.shape(), w_shape, *p);
    let gw = with_dtype!(x.dtype(), T, {
        g.with_contig(|gs: &[T]| {
            x.with_contig(|xs: &[T]| T::wrap(kernels::<T>(&geo).1(gs, xs, &geo)))
        })
    });
    Tensor::new_contig(gw, w_shape)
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
