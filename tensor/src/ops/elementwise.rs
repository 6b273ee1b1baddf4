//! Elementwise unary and broadcasting binary ops, with their gradients.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::dtype::Float;
use crate::layout::{Layout, broadcast_shape, walk};
use crate::node::{Backward, Saved, saved};
use crate::{Tensor, with_dtype};

/// Below this many elements, kernels stay on the calling thread.
pub(crate) const PAR_MIN: usize = 1 << 15;

/// `n` elements made by `fill(q, chunk)` over consecutive chunks of `chunk`
/// elements (the last may be shorter), in parallel, with no zero-fill
/// first: a kernel that writes every element anyway would otherwise pay one
/// more pass over memory (measured: 8 % of the 448x448 training step in
/// `memset`). In test builds the room starts as NaN (`unwritten`).
///
/// # Safety
/// `fill` must write every element of each chunk it is given.
pub(crate) unsafe fn par_fill<T: Float>(
    n: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<T>]) + Sync,
) -> Vec<T> {
    let mut out = Vec::new();
    unwritten(&mut out, n)
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(q, d)| fill(q, d));
    // SAFETY: the capacity is `n`, and the caller's `fill` has initialised
    // all `n` elements (the chunks cover them).
    unsafe { out.set_len(n) };
    out
}

/// Room for `n` elements in the empty `out`, to be written before
/// `out.set_len(n)`. With debug assertions on (the test builds) it is first
/// filled with NaN, so an element a kernel forgot to write shows in its
/// results instead of passing as a stale value that happened to be right.
pub(crate) fn unwritten<T: Float>(out: &mut Vec<T>, n: usize) -> &mut [MaybeUninit<T>] {
    assert!(out.is_empty(), "internal: unwritten takes an empty vector");
    out.reserve_exact(n);
    let spare = &mut out.spare_capacity_mut()[..n];
    if cfg!(debug_assertions) {
        spare.iter_mut().for_each(|v| {
            v.write(T::from_f64(f64::NAN));
        });
    }
    spare
}

/// Runs of at most this many elements are copied (or filled) by
/// `copy_run`, `fill_run` and `write_copied` as fixed-size moves: a slice
/// copy or fill of unknown length is a call to memmove or memset, which on
/// a small map's rows (2-8 elements each) was most of the work (im2col was
/// 62 % of a 4x4 grouped weight gradient).
pub(crate) const SHORT_RUN: usize = 16;

/// `$short` with the constant `N` equal to `$len` where `$len <=
/// SHORT_RUN` (a jump on the length), else `$long`.
macro_rules! by_run_length {
    ($len:expr, |$n:ident| $short:block, $long:block) => {
        by_run_length!(@ $len, $n, $short, $long; 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16)
    };
    (@ $len:expr, $n:ident, $short:block, $long:block; $($k:literal)*) => {
        match $len {
            $($k => {
                const $n: usize = $k;
                $short
            })*
            _ => $long,
        }
    };
}

const _: () = assert!(SHORT_RUN == 16, "by_run_length lists the lengths 0..=16");

/// `dst = src` into room not yet written (`unwritten`); the slice method
/// for it is newer than our minimum Rust.
#[inline(always)]
pub(crate) fn write_copied<T: Copy>(dst: &mut [MaybeUninit<T>], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "internal: write_copied lengths");
    by_run_length!(
        src.len(),
        |N| {
            let d: &mut [MaybeUninit<T>; N] = dst.try_into().expect("length matched");
            let s: &[T; N] = src.try_into().expect("length matched");
            for (d, &v) in d.iter_mut().zip(s) {
                d.write(v);
            }
        },
        {
            // SAFETY: `MaybeUninit<T>` has `T`'s layout, the lengths are equal
            // (asserted), and a shared and a mutable borrow cannot overlap.
            unsafe {
                std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast::<T>(), src.len())
            }
        }
    )
}

/// `dst = src`, a run of unknown length (see `SHORT_RUN`).
#[inline(always)]
pub(crate) fn copy_run<T: Copy>(dst: &mut [T], src: &[T]) {
    by_run_length!(
        dst.len(),
        |N| {
            let d: &mut [T; N] = dst.try_into().expect("length matched");
            *d = src.try_into().expect("copy_run: lengths differ");
        },
        { dst.copy_from_slice(src) }
    )
}

/// `dst = [v; dst.len()]`, a run of unknown length (see `SHORT_RUN`).
#[inline(always)]
pub(crate) fn fill_run<T: Copy>(dst: &mut [T], v: T) {
    by_run_length!(
        dst.len(),
        |N| {
            let d: &mut [T; N] = dst.try_into().expect("length matched");
            *d = [v; N];
        },
        { dst.fill(v) }
    )
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum UnaryOp {
    Neg,
    Exp,
    Log,
    Sqrt,
    Abs,
    Relu,
    Sigmoid,
    Tanh,
    /// x * mul + add
    Affine(f64, f64),
    Powf(f64),
    Clamp(f64, f64),
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
}

/// Applies a unary op to a contiguous slice. The op is matched once, outside
/// the element loop, so every arm is its own vectorisable loop.
fn unary_map<T: Float>(x: &[T], op: UnaryOp) -> Vec<T> {
    match op {
        UnaryOp::Neg => map_slice(x, |v| -v),
        UnaryOp::Exp => map_slice(x, |v| v.exp()),
        UnaryOp::Log => map_slice(x, |v| v.ln()),
        UnaryOp::Sqrt => map_slice(x, |v| v.sqrt()),
        UnaryOp::Abs => map_slice(x, |v| v.abs()),
        UnaryOp::Relu => map_slice(x, |v| if v > T::ZERO { v } else { T::ZERO }),
        UnaryOp::Sigmoid => map_slice(x, |v| T::ONE / (T::ONE + (-v).exp())),
        UnaryOp::Tanh => map_slice(x, |v| v.tanh()),
        UnaryOp::Affine(m, a) => {
            let (m, a) = (T::from_f64(m), T::from_f64(a));
            map_slice(x, move |v| v * m + a)
        }
        UnaryOp::Powf(e) => {
            let e = T::from_f64(e);
            map_slice(x, move |v| v.powf(e))
        }
        UnaryOp::Clamp(lo, hi) => {
            let (lo, hi) = (T::from_f64(lo), T::from_f64(hi));
            map_slice(x, move |v| v.max(lo).min(hi))
        }
    }
}

/// Applies `f` to every element of a contiguous slice, in parallel when large.
pub(crate) fn map_slice<T: Float>(x: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    if x.len() < PAR_MIN {
        return x.iter().map(|&v| f(v)).collect();
    }
    // SAFETY: chunk q of the output and of `x` have the same length, and
    // the zip writes each output element.
    unsafe {
        par_fill(x.len(), PAR_MIN, |q, o| {
            for (o, &i) in o.iter_mut().zip(&x[q * PAR_MIN..]) {
                o.write(f(i));
            }
        })
    }
}

/// `f(a, b)` over two same-length slices.
pub(crate) fn zip_slices<T: Float>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    assert_eq!(a.len(), b.len(), "internal: zip of unequal slices");
    // SAFETY: chunk q of the output, `a` and `b` have the same length, and
    // the zip writes each output element.
    unsafe {
        par_fill(a.len(), PAR_MIN, |q, o| {
            let (a, b) = (&a[q * PAR_MIN..], &b[q * PAR_MIN..]);
            for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                o.write(f(a, b));
            }
        })
    }
}

/// Elements of the trailing dims over which `l` (broadcast to `shape`)
/// stays constant (stride 0), and `l`'s offset of block `q` of them.
fn constant_tail<'a>(l: &'a Layout, shape: &'a [usize]) -> (usize, impl Fn(usize) -> usize + 'a) {
    let t = l.strides.iter().rev().take_while(|&&s| s == 0).count();
    let outer = shape.len() - t;
    let inner = shape[outer..].iter().product();
    let at = move |q: usize| {
        let (mut rem, mut off) = (q, l.offset);
        for d in (0..outer).rev() {
            off += (rem % shape[d]) * l.strides[d];
            rem /= shape[d];
        }
        off
    };
    (inner, at)
}

/// The common broadcast of a per-channel (or per-row) value over a dense
/// tensor, e.g. `[N, C, H, W] * [N, C, 1, 1]`: when one side is contiguous
/// over `shape` and the other constant over at least 16 trailing
/// elements, `f` runs over contiguous blocks with that constant, in
/// parallel (the general walk goes element by element). Same `f(a, b)`
/// per element, so the same results.
fn dense_by_blocks<T: Float>(
    a: &[T],
    la: &Layout,
    b: &[T],
    lb: &Layout,
    shape: &[usize],
    f: &(impl Fn(T, T) -> T + Sync),
) -> Option<Vec<T>> {
    let n: usize = shape.iter().product();
    let (ia, ta) = constant_tail(la, shape);
    let (ib, tb) = constant_tail(lb, shape);
    let (dense, inner, swap) = match (la.contiguous_range(), lb.contiguous_range()) {
        (Some(r), _) if ib >= 16 && ia == 1 => (r, ib, false),
        (_, Some(r)) if ia >= 16 && ib == 1 => (r, ia, true),
        _ => return None,
    };
    if n < PAR_MIN || dense.len() != n {
        return None;
    }
    // SAFETY: every chunk is `inner` long (n is a multiple of it) and
    // `src` is too; the zip writes each output element.
    let out = unsafe {
        par_fill(n, inner, |q, o| {
            let src = &if swap { b } else { a }[dense.start + q * inner..][..inner];
            if swap {
                let c = a[ta(q)];
                o.iter_mut().zip(src).for_each(|(o, &v)| {
                    o.write(f(c, v));
                });
            } else {
                let c = b[tb(q)];
                o.iter_mut().zip(src).for_each(|(o, &v)| {
                    o.write(f(v, c));
                });
            }
        })
    };
    Some(out)
}

/// `f(a, b)` over two views broadcast to `shape` (row-major output).
fn broadcast_map<T: Float>(
    a: &[T],
    la: &Layout,
    b: &[T],
    lb: &Layout,
    shape: &[usize],
    f: impl Fn(T, T) -> T + Sync,
) -> Vec<T> {
    let n: usize = shape.iter().product();
    if let Some(out) = dense_by_blocks(a, la, b, lb, shape, &f) {
        return out;
    }
    let mut out = vec![T::ZERO; n];
    if n == 0 {
        return out;
    }
    // split the output along dim 0 so large broadcasts run in parallel
    let rows = if shape.is_empty() { 1 } else { shape[0] };
    let per = n / rows.max(1);
    let fill = |r: usize, o: &mut [T]| {
        let (sub_shape, oa, ob) = if shape.is_empty() {
            (shape, la.offset, lb.offset)
        } else {
            (
                &shape[1..],
                la.offset + r * la.strides[0],
                lb.offset + r * lb.strides[0],
            )
        };
        let (sa, sb) = if shape.is_empty() {
            (&la.strides[..], &lb.strides[..])
        } else {
            (&la.strides[1..], &lb.strides[1..])
        };
        let mut k = 0;
        walk(sub_shape, &[sa, sb], &[oa, ob], |off, len, st| {
            let (mut ia, mut ib) = (off[0], off[1]);
            for o in &mut o[k..k + len] {
                *o = f(a[ia], b[ib]);
                ia += st[0];
                ib += st[1];
            }
            k += len;
        });
    };
    if n >= PAR_MIN && rows > 1 {
        out.par_chunks_mut(per)
            .enumerate()
            .for_each(|(r, o)| fill(r, o));
    } else {
        for r in 0..rows {
            fill(r, &mut out[r * per..(r + 1) * per]);
        }
    }
    out
}

impl Tensor {
    pub(crate) fn unary(&self, op: UnaryOp) -> Tensor {
        let storage = with_dtype!(
            self.dtype(),
            T,
            T::wrap(self.with_contig(|x: &[T]| unary_map(x, op)))
        );
        Tensor::from_result(storage, self.shape(), &[self], |y| Unary {
            op,
            reads: match op.derivative_reads() {
                Reads::Input => Some(saved(self)),
                Reads::Output => Some(saved(y)),
                Reads::Nothing => None,
            },
        })
    }

    fn binary(&self, rhs: &Tensor, op: BinaryOp) -> Tensor {
        assert_eq!(
            self.dtype(),
            rhs.dtype(),
            "{op:?}: dtype mismatch {:?} vs {:?}",
            self.dtype(),
            rhs.dtype()
        );
        let shape = broadcast_shape(self.shape(), rhs.shape()).unwrap_or_else(|| {
            panic!(
                "{op:?}: shapes {:?} and {:?} do not broadcast",
                self.shape(),
                rhs.shape()
            )
        });
        let storage = with_dtype!(self.dtype(), T, {
            let (sa, sb) = (self.storage(), rhs.storage());
            let (da, db) = (T::slice(&sa), T::slice(&sb));
            let same = self.shape() == rhs.shape();
            let (ra, rb) = (
                self.layout().contiguous_range(),
                rhs.layout().contiguous_range(),
            );
            let la = self
                .layout()
                .broadcast_to(&shape)
                .expect("broadcast checked");
            let lb = rhs
                .layout()
                .broadcast_to(&shape)
                .expect("broadcast checked");
            // matched once, outside the element loops
            macro_rules! run {
                ($f:expr) => {
                    match (ra.clone(), rb.clone()) {
                        (Some(ra), Some(rb)) if same => zip_slices(&da[ra], &db[rb], $f),
                        _ => broadcast_map(da, &la, db, &lb, &shape, $f),
                    }
                };
            }
            T::wrap(match op {
                BinaryOp::Add => run!(|a: T, b: T| a + b),
                BinaryOp::Sub => run!(|a: T, b: T| a - b),
                BinaryOp::Mul => run!(|a: T, b: T| a * b),
                BinaryOp::Div => run!(|a: T, b: T| a / b),
            })
        });
        let (na, nb) = (self.requires_grad(), rhs.requires_grad());
        Tensor::from_result(storage, &shape, &[self, rhs], |_| {
            // each operand only where the other's (or its own) gradient reads it
            let (keep_a, keep_b) = match op {
                BinaryOp::Add | BinaryOp::Sub => (false, false),
                BinaryOp::Mul => (nb, na),
                BinaryOp::Div => (nb, true),
            };
            Binary {
                op,
                a: keep_a.then(|| saved(self)),
                b: keep_b.then(|| saved(rhs)),
                a_shape: self.shape().to_vec(),
                b_shape: rhs.shape().to_vec(),
            }
        })
    }

    pub fn add(&self, rhs: &Tensor) -> Tensor {
        self.binary(rhs, BinaryOp::Add)
    }
    pub fn sub(&self, rhs: &Tensor) -> Tensor {
        self.binary(rhs, BinaryOp::Sub)
    }
    pub fn mul(&self, rhs: &Tensor) -> Tensor {
        self.binary(rhs, BinaryOp::Mul)
    }
    pub fn div(&self, rhs: &Tensor) -> Tensor {
        self.binary(rhs, BinaryOp::Div)
    }
    pub fn neg(&self) -> Tensor {
        self.unary(UnaryOp::Neg)
    }
    pub fn exp(&self) -> Tensor {
        self.unary(UnaryOp::Exp)
    }
    /// Natural logarithm.
    pub fn log(&self) -> Tensor {
        self.unary(UnaryOp::Log)
    }
    pub fn sqrt(&self) -> Tensor {
        self.unary(UnaryOp::Sqrt)
    }
    pub fn abs(&self) -> Tensor {
        self.unary(UnaryOp::Abs)
    }
    pub fn relu(&self) -> Tensor {
        self.unary(UnaryOp::Relu)
    }
    pub fn sigmoid(&self) -> Tensor {
        self.unary(UnaryOp::Sigmoid)
    }
    pub fn tanh(&self) -> Tensor {
        self.unary(UnaryOp::Tanh)
    }
    /// `x ^ e` for a scalar exponent.
    pub fn powf(&self, e: f64) -> Tensor {
        self.unary(UnaryOp::Powf(e))
    }
    pub fn sqr(&self) -> Tensor {
        self.mul(self)
    }
    /// Clamps into `[lo, hi]` (use infinities for one-sided clamps).
    pub fn clamp(&self, lo: f64, hi: f64) -> Tensor {
        self.unary(UnaryOp::Clamp(lo, hi))
    }
    /// `x * mul + add`.
    pub fn affine(&self, mul: f64, add: f64) -> Tensor {
        self.unary(UnaryOp::Affine(mul, add))
    }
    pub fn add_scalar(&self, v: f64) -> Tensor {
        self.affine(1.0, v)
    }
    pub fn mul_scalar(&self, v: f64) -> Tensor {
        self.affine(v, 0.0)
    }
    pub fn sub_scalar(&self, v: f64) -> Tensor {
        self.affine(1.0, -v)
    }
    pub fn div_scalar(&self, v: f64) -> Tensor {
        self.affine(1.0 / v, 0.0)
    }
}

// ---- gradient rules ----

/// What a unary op's derivative is computed from.
enum Reads {
    Input,
    Output,
    Nothing,
}

impl UnaryOp {
    fn derivative_reads(self) -> Reads {
        use UnaryOp::*;
        match self {
            Log | Abs | Powf(_) | Clamp(..) => Reads::Input,
            Exp | Sqrt | Relu | Sigmoid | Tanh => Reads::Output,
            Neg | Affine(..) => Reads::Nothing,
        }
    }
}

/// The input or the output, as the op's derivative reads.
struct Unary {
    op: UnaryOp,
    reads: Option<Saved>,
}
impl Backward for Unary {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let v = self.reads.as_ref().map(Saved::get);
        vec![Some(unary_backward(self.op, v.as_ref(), g))]
    }
}

/// d(op)/dx · g, elementwise, from `v`: the input or the output as
/// [`UnaryOp::derivative_reads`] says (none for linear ops).
pub(crate) fn unary_backward(op: UnaryOp, v: Option<&Tensor>, g: &Tensor) -> Tensor {
    let storage = with_dtype!(g.dtype(), T, {
        let gs = g.contig::<T>();
        // the op is matched once; each arm is a plain loop over slices
        macro_rules! with_v {
            ($f:expr) => {
                v.expect("the rule saved what the derivative reads")
                    .with_contig(|vs: &[T]| zip_slices(vs, &gs, $f))
            };
        }
        let r = match op {
            UnaryOp::Neg => map_slice(&gs, |g| -g),
            UnaryOp::Exp => with_v!(|y: T, g: T| g * y),
            UnaryOp::Log => with_v!(|x: T, g: T| g / x),
            UnaryOp::Sqrt => with_v!(|y: T, g: T| g / (y + y)),
            UnaryOp::Abs => with_v!(|x: T, g: T| if x > T::ZERO {
                g
            } else if x < T::ZERO {
                -g
            } else {
                T::ZERO
            }),
            UnaryOp::Relu => with_v!(|y: T, g: T| if y > T::ZERO { g } else { T::ZERO }),
            UnaryOp::Sigmoid => with_v!(|y: T, g: T| g * y * (T::ONE - y)),
            UnaryOp::Tanh => with_v!(|y: T, g: T| g * (T::ONE - y * y)),
            UnaryOp::Affine(m, _) => {
                let m = T::from_f64(m);
                map_slice(&gs, move |g| g * m)
            }
            UnaryOp::Powf(e) => {
                let (e, e1) = (T::from_f64(e), T::from_f64(e - 1.0));
                with_v!(move |x: T, g: T| g * e * x.powf(e1))
            }
            UnaryOp::Clamp(lo, hi) => {
                let (lo, hi) = (T::from_f64(lo), T::from_f64(hi));
                with_v!(move |x: T, g: T| if x >= lo && x <= hi { g } else { T::ZERO })
            }
        };
        T::wrap(r)
    });
    Tensor::new_contig(storage, g.shape())
}

/// The operands the gradients read (see `binary`), and both shapes (the
/// gradients, at the broadcast shape, are summed back to each).
struct Binary {
    op: BinaryOp,
    a: Option<Saved>,
    b: Option<Saved>,
    a_shape: Vec<usize>,
    b_shape: Vec<usize>,
}
impl Backward for Binary {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        let kept = "the rule saved what the gradient reads";
        let (a, b) = (
            self.a.as_ref().map(Saved::get),
            self.b.as_ref().map(Saved::get),
        );
        let a = || a.as_ref().expect(kept);
        let b = || b.as_ref().expect(kept);
        let (ga, gb) = match self.op {
            BinaryOp::Add => (needs[0].then(|| g.clone()), needs[1].then(|| g.clone())),
            BinaryOp::Sub => (needs[0].then(|| g.clone()), needs[1].then(|| g.neg())),
            BinaryOp::Mul => (needs[0].then(|| g.mul(b())), needs[1].then(|| g.mul(a()))),
            BinaryOp::Div => (
                needs[0].then(|| g.div(b())),
                needs[1].then(|| g.mul(a()).div(&b().mul(b())).neg()),
            ),
        };
        vec![
            ga.map(|t| t.sum_to(&self.a_shape)),
            gb.map(|t| t.sum_to(&self.b_shape)),
        ]
    }
}

macro_rules! impl_std_op {
    ($trait:ident, $method:ident) => {
        impl std::ops::$trait<&Tensor> for &Tensor {
            type Output = Tensor;
            fn $method(self, rhs: &Tensor) -> Tensor {
                Tensor::$method(self, rhs)
            }
        }
        impl std::ops::$trait<Tensor> for Tensor {
            type Output = Tensor;
            fn $method(self, rhs: Tensor) -> Tensor {
                Tensor::$method(&self, &rhs)
            }
        }
        impl std::ops::$trait<&Tensor> for Tensor {
            type Output = Tensor;
            fn $method(self, rhs: &Tensor) -> Tensor {
                Tensor::$method(&self, rhs)
            }
        }
    };
}
impl_std_op!(Add, add);
impl_std_op!(Sub, sub);
impl_std_op!(Mul, mul);
impl_std_op!(Div, div);

impl std::ops::Neg for &Tensor {
    type Output = Tensor;
    fn neg(self) -> Tensor {
        Tensor::neg(self)
    }
}
