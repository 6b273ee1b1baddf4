//! batch_norm (1d/2d, train and eval) and group_norm, fused, with
//! closed-form backward. Statistics accumulate in f64.

use rayon::prelude::*;

use std::mem::MaybeUninit;
use std::sync::Arc;

use crate::dtype::Float;
use crate::node::{Backward, Remake, Saved, saved};
use crate::ops::elementwise::{par_fill, unwritten};
use crate::ops::reduce::{sum_and_dot_dev, sum_f64, sum_sq_dev};
use crate::widened;
use crate::{Tensor, with_dtype};

/// (N, C, S) of an `[N, C, *]` tensor.
fn ncs(x: &Tensor, what: &str) -> (usize, usize, usize) {
    assert!(
        x.rank() >= 2,
        "{what}: input must be [N, C, *], got {:?}",
        x.shape()
    );
    let s = x.shape();
    (s[0], s[1], s[2..].iter().product())
}

fn opt_vec<T: Float>(t: Option<&Tensor>, c: usize, what: &str, default: f64) -> Vec<T> {
    match t {
        Some(t) => {
            assert_eq!(
                t.shape(),
                &[c],
                "{what}: parameter shape {:?}, expected [{c}]",
                t.shape()
            );
            t.to_vec::<T>()
        }
        None => vec![T::from_f64(default); c],
    }
}

/// Parameters of [`Tensor::batch_norm`].
#[derive(Clone, Copy, Debug)]
pub struct BatchNormParams {
    pub training: bool,
    pub momentum: f64,
    pub eps: f64,
}

impl Default for BatchNormParams {
    fn default() -> Self {
        BatchNormParams {
            training: false,
            momentum: 0.1,
            eps: 1e-5,
        }
    }
}

impl Tensor {
    /// `F.batch_norm(x, running_mean, running_var, weight, bias, training,
    /// momentum, eps)`. In training mode, batch statistics (biased variance)
    /// normalise and the running statistics, when given, are updated in
    /// place with the unbiased variance.
    pub fn batch_norm(
        &self,
        running_mean: Option<&Tensor>,
        running_var: Option<&Tensor>,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        p: BatchNormParams,
    ) -> Tensor {
        self.batch_norm_impl(running_mean, running_var, weight, bias, p, false)
    }

    /// `relu(batch_norm(..))` as one op: one pass, and the graph keeps one
    /// tensor (the input) where the two ops would keep two.
    ///
    /// Both forms keep no output: the rules that read it (the ReLU mask, a
    /// convolution's weight gradient, a product's) remake it from the input
    /// with the same loop, bit for bit, for one pass over memory each.
    pub fn batch_norm_relu(
        &self,
        running_mean: Option<&Tensor>,
        running_var: Option<&Tensor>,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        p: BatchNormParams,
    ) -> Tensor {
        self.batch_norm_impl(running_mean, running_var, weight, bias, p, true)
    }

    fn batch_norm_impl(
        &self,
        running_mean: Option<&Tensor>,
        running_var: Option<&Tensor>,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        p: BatchNormParams,
        relu: bool,
    ) -> Tensor {
        let (n, c, s) = ncs(self, "batch_norm");
        let m = n * s;
        let (storage, mean_t, invstd_t, remake, relu_mask) = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            let (mean, invstd): (Vec<f64>, Vec<f64>) = if p.training {
                assert!(
                    m > 1,
                    "batch_norm: expected more than 1 value per channel when training, got input {:?}",
                    self.shape()
                );
                let stats: Vec<(f64, f64)> = (0..c)
                    .into_par_iter()
                    .map(|ci| channel_stats_wide(&x, (n, c, s), ci))
                    .collect();
                if let (Some(rm), Some(rv)) = (running_mean, running_var) {
                    let (rmv, rvv) = (rm.to_vec_f64(), rv.to_vec_f64());
                    let nm: Vec<f64> = rmv
                        .iter()
                        .zip(&stats)
                        .map(|(r, st)| (1.0 - p.momentum) * r + p.momentum * st.0)
                        .collect();
                    let nv: Vec<f64> = rvv
                        .iter()
                        .zip(&stats)
                        .map(|(r, st)| {
                            (1.0 - p.momentum) * r + p.momentum * st.1 * m as f64 / (m - 1) as f64
                        })
                        .collect();
                    rm.set_data(&Tensor::from_f64s(&nm, &[c], rm.dtype()));
                    rv.set_data(&Tensor::from_f64s(&nv, &[c], rv.dtype()));
                }
                stats
                    .iter()
                    .map(|&(mu, var)| (mu, 1.0 / (var + p.eps).sqrt()))
                    .unzip()
            } else {
                let rm = running_mean.expect("batch_norm: eval mode needs running_mean");
                let rv = running_var.expect("batch_norm: eval mode needs running_var");
                assert_eq!(
                    rm.shape(),
                    &[c],
                    "batch_norm: running_mean shape {:?}, expected [{c}]",
                    rm.shape()
                );
                assert_eq!(
                    rv.shape(),
                    &[c],
                    "batch_norm: running_var shape {:?}, expected [{c}]",
                    rv.shape()
                );
                (
                    rm.to_vec_f64(),
                    rv.to_vec_f64()
                        .iter()
                        .map(|v| 1.0 / (v + p.eps).sqrt())
                        .collect(),
                )
            };
            let w = opt_vec::<T>(weight, c, "batch_norm", 1.0);
            let b = opt_vec::<T>(bias, c, "batch_norm", 0.0);
            // y = x * scale + shift per channel
            let scale: Vec<T> = (0..c).map(|ci| T::from_f64(invstd[ci]) * w[ci]).collect();
            let shift: Vec<T> = (0..c)
                .map(|ci| b[ci] - T::from_f64(mean[ci]) * scale[ci])
                .collect();
            let out = affine_channels(&x, &scale, &shift, s, relu);
            let mask = relu.then(|| Affine::keep(&scale, &shift));
            let remake = remake_affine(self, scale, shift, s, relu);
            let dt = self.dtype();
            (
                T::wrap(out),
                Tensor::from_f64s(&mean, &[c], dt),
                Tensor::from_f64s(&invstd, &[c], dt),
                remake,
                mask,
            )
        });
        let mut inputs = vec![self];
        inputs.extend(weight);
        inputs.extend(bias);
        Tensor::from_result(storage, self.shape(), &inputs, |_| Norm {
            kind: NormKind::Batch {
                training: p.training,
            },
            x: saved(self),
            w: weight.map(saved),
            has_bias: bias.is_some(),
            mean: mean_t,
            invstd: invstd_t,
            relu_mask,
        })
        .remade_by(remake)
    }

    /// `F.group_norm(x, groups, weight, bias, eps)`.
    pub fn group_norm(
        &self,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Tensor {
        self.group_norm_impl(groups, weight, bias, eps, false)
    }

    /// `relu(group_norm(..))` as one op (see [`Tensor::batch_norm_relu`]).
    pub fn group_norm_relu(
        &self,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Tensor {
        self.group_norm_impl(groups, weight, bias, eps, true)
    }

    fn group_norm_impl(
        &self,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
        relu: bool,
    ) -> Tensor {
        let (n, c, s) = ncs(self, "group_norm");
        assert!(
            groups > 0 && c % groups == 0,
            "group_norm: {groups} groups do not divide {c} channels"
        );
        let cg = c / groups;
        let gsz = cg * s;
        let (storage, mean_t, invstd_t, remake, relu_mask) = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            let w = opt_vec::<T>(weight, c, "group_norm", 1.0);
            let b = opt_vec::<T>(bias, c, "group_norm", 0.0);
            let stats: Vec<(f64, f64)> = x
                .par_chunks(gsz.max(1))
                .map(|xs| {
                    // a group is one contiguous run, as one channel of one plane
                    let (mean, var) = channel_stats_wide(xs, (1, 1, xs.len()), 0);
                    (mean, 1.0 / (var + eps).sqrt())
                })
                .collect();
            // y = x * scale + shift per (image, channel) plane
            let (scale, shift): (Vec<T>, Vec<T>) = (0..n * c)
                .map(|i| {
                    let ci = i % c;
                    let (mean, invstd) = stats[(i / c) * groups + ci / cg];
                    let scale = T::from_f64(invstd) * w[ci];
                    (scale, b[ci] - T::from_f64(mean) * scale)
                })
                .unzip();
            let out = affine_channels(&x, &scale, &shift, s, relu);
            let mask = relu.then(|| Affine::keep(&scale, &shift));
            let remake = remake_affine(self, scale, shift, s, relu);
            let dt = self.dtype();
            let (mean, invstd): (Vec<f64>, Vec<f64>) = stats.into_iter().unzip();
            (
                T::wrap(out),
                Tensor::from_f64s(&mean, &[n * groups], dt),
                Tensor::from_f64s(&invstd, &[n * groups], dt),
                remake,
                mask,
            )
        });
        let mut inputs = vec![self];
        inputs.extend(weight);
        inputs.extend(bias);
        Tensor::from_result(storage, self.shape(), &inputs, |_| Norm {
            kind: NormKind::Group { groups },
            x: saved(self),
            w: weight.map(saved),
            has_bias: bias.is_some(),
            mean: mean_t,
            invstd: invstd_t,
            relu_mask,
        })
        .remade_by(remake)
    }
}

/// The same loop as the forward's, again, for rules that read the output.
fn remake_affine<T: Float>(
    x: &Tensor,
    scale: Vec<T>,
    shift: Vec<T>,
    s: usize,
    relu: bool,
) -> Remake {
    let (x, shape) = (x.detach(), x.shape().to_vec());
    Arc::new(move || {
        let y = x.with_contig(|xs: &[T]| affine_channels(xs, &scale, &shift, s, relu));
        Tensor::new_contig(T::wrap(y), &shape)
    })
}

/// `x * scale + shift` (then ReLU) over `[N, C, S]` planes of `s`, with
/// one scale and shift per channel (`C` of them) or per plane (`N * C`).
fn affine_channels<T: Float>(x: &[T], scale: &[T], shift: &[T], s: usize, relu: bool) -> Vec<T> {
    let c = scale.len();
    // SAFETY: chunk i of the output and of `x` have the same length (`s`,
    // the last possibly shorter alike), and the zip writes each element.
    unsafe {
        par_fill(x.len(), s, |i, o| {
            affine_plane_wide(o, &x[i * s..], (scale[i % c], shift[i % c]), relu);
        })
    }
}

/// Mean and biased variance of channel `ci` of `x` ([N, C, S]), in f64.
#[inline(always)]
fn channel_stats<T: Float>(x: &[T], ncs: (usize, usize, usize), ci: usize) -> (f64, f64) {
    let (n, c, s) = ncs;
    let plane = |ni: usize| &x[(ni * c + ci) * s..(ni * c + ci + 1) * s];
    let m = (n * s) as f64;
    let mut sum = 0f64;
    for ni in 0..n {
        sum += sum_f64(plane(ni));
    }
    let mean = sum / m;
    let mut sq = 0f64;
    for ni in 0..n {
        sq += sum_sq_dev(plane(ni), mean);
    }
    (mean, sq / m)
}

/// `o = x * sc + sh` (then ReLU) over one plane.
#[inline(always)]
fn affine_plane<T: Float>(o: &mut [MaybeUninit<T>], x: &[T], (sc, sh): (T, T), relu: bool) {
    if relu {
        for (o, &v) in o.iter_mut().zip(x) {
            o.write((v * sc + sh).max(T::ZERO));
        }
    } else {
        for (o, &v) in o.iter_mut().zip(x) {
            o.write(v * sc + sh);
        }
    }
}

widened!(channel_stats_wide = channel_stats, (x: &[T], ncs: (usize, usize, usize), ci: usize) -> (f64, f64));
widened!(affine_plane_wide = affine_plane, (o: &mut [MaybeUninit<T>], x: &[T], aff: (T, T), relu: bool));

// ---- gradient rule ----

#[derive(Clone, Copy)]
enum NormKind {
    /// `training`: the statistics were the batch's (their gradient flows)
    Batch {
        training: bool,
    },
    Group {
        groups: usize,
    },
}

/// The forward's `scale` and `shift` (per channel, or per plane for the
/// group norm) where a ReLU was fused on: the backward remakes the ReLU's
/// mask from the input, `x * scale + shift > 0`, the forward's own
/// expression (so the same mask to the bit), instead of remaking the
/// output and masking the gradient in passes of their own.
struct Affine {
    scale: Tensor,
    shift: Tensor,
}

impl Affine {
    fn keep<T: Float>(scale: &[T], shift: &[T]) -> Affine {
        let t = |v: &[T]| Tensor::new_contig(T::wrap(v.to_vec()), &[v.len()]);
        Affine {
            scale: t(scale),
            shift: t(shift),
        }
    }
}

/// Whether a fused ReLU lets the gradient at input `x` through (always,
/// without one): `x * sc + sh > 0`, as the forward computed it.
#[inline(always)]
fn through<T: Float, const RELU: bool>(x: T, sc: T, sh: T) -> bool {
    !RELU || x * sc + sh > T::ZERO
}

/// Both norms: the input, the weight, the statistics used, and the
/// affine map when a ReLU was fused onto it.
struct Norm {
    kind: NormKind,
    x: Saved,
    w: Option<Saved>,
    has_bias: bool,
    mean: Tensor,
    invstd: Tensor,
    relu_mask: Option<Affine>,
}
impl Backward for Norm {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let (x, w) = (&self.x.get(), self.w.as_ref().map(Saved::get));
        let (gx, gw, gb) = self.grads(x, w.as_ref(), g);
        let mut v = vec![Some(gx)];
        if w.is_some() {
            v.push(Some(gw));
        }
        if self.has_bias {
            v.push(Some(gb));
        }
        v
    }
}

impl Norm {
    /// (dx, dweight, dbias) of either norm, with or without its ReLU.
    fn grads(&self, x: &Tensor, w: Option<&Tensor>, g: &Tensor) -> (Tensor, Tensor, Tensor) {
        let (n, c, s) = ncs(x, "norm");
        let (gx, gw, gb) = with_dtype!(x.dtype(), T, {
            let a = Grads {
                x: &x.contig::<T>(),
                g: &g.contig::<T>(),
                w: &opt_vec::<T>(w, c, "norm", 1.0),
                mean: &self.mean.to_vec_f64(),
                invstd: &self.invstd.to_vec_f64(),
                ncs: (n, c, s),
            };
            let aff = self
                .relu_mask
                .as_ref()
                .map(|r| (r.scale.to_vec::<T>(), r.shift.to_vec::<T>()));
            let aff = aff.as_ref().map(|(sc, sh)| (&sc[..], &sh[..]));
            let (gx, gw, gb) = match (self.kind, aff) {
                (NormKind::Batch { training }, aff) => batch_norm_grads(&a, aff, training),
                (NormKind::Group { groups }, Some((sc, sh))) => {
                    group_norm_grads::<T, true>(&a, sc, sh, groups)
                }
                (NormKind::Group { groups }, None) => {
                    group_norm_grads::<T, false>(&a, &[], &[], groups)
                }
            };
            (T::wrap(gx), T::wrap(gw), T::wrap(gb))
        });
        (
            Tensor::new_contig(gx, x.shape()),
            Tensor::new_contig(gw, &[c]),
            Tensor::new_contig(gb, &[c]),
        )
    }
}

/// What both norms' gradients read: the input, the output gradient, the
/// weight, the statistics (per channel or per (image, group)) and (N, C, S).
struct Grads<'a, T> {
    x: &'a [T],
    g: &'a [T],
    w: &'a [T],
    mean: &'a [f64],
    invstd: &'a [f64],
    ncs: (usize, usize, usize),
}

/// (dx, dweight, dbias) of the batch norm; with `relu` = (scale, shift)
/// per channel, of the fused norm + ReLU.
fn batch_norm_grads<T: Float>(
    a: &Grads<'_, T>,
    relu: Option<(&[T], &[T])>,
    training: bool,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (n, c, s) = a.ncs;
    let m = (n * s) as f64;
    let (mu, is) = (a.mean, a.invstd);
    let aff = |ci: usize| relu.map(|(sc, sh)| (sc[ci], sh[ci]));
    // per channel: sum(dy), sum(dy * xhat)
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let (sd, sdx) = channel_grad_sums_wide(a.g, a.x, a.ncs, ci, mu[ci], aff(ci));
            (sd, sdx * is[ci])
        })
        .collect();
    // SAFETY: chunk i is plane i (`s` long) and so are the zipped
    // ranges of `x` and `g`: each element is written.
    let gx = unsafe {
        par_fill(a.x.len(), s, |i, o| {
            let ci = i % c;
            let r = i * s..(i + 1) * s;
            let p = PlaneDx {
                k: a.w[ci].to_f64() * is[ci],
                w: 1.0,
                mu: mu[ci],
                is: is[ci],
                means: training.then(|| (sums[ci].0 / m, sums[ci].1 / m)),
            };
            plane_dx_wide(o, &a.x[r.clone()], &a.g[r], p, aff(ci));
        })
    };
    let gw = sums.iter().map(|s| T::from_f64(s.1)).collect();
    let gb = sums.iter().map(|s| T::from_f64(s.0)).collect();
    (gx, gw, gb)
}

/// Σ dy and Σ dy (x - mean) over channel `ci`'s planes, dy through the
/// fused ReLU where `aff` holds its (scale, shift).
#[inline(always)]
fn channel_grad_sums<T: Float>(
    g: &[T],
    x: &[T],
    ncs: (usize, usize, usize),
    ci: usize,
    mean: f64,
    aff: Option<(T, T)>,
) -> (f64, f64) {
    let (n, c, s) = ncs;
    let mut sums = (0f64, 0f64);
    for ni in 0..n {
        let r = (ni * c + ci) * s..(ni * c + ci + 1) * s;
        let (d, dx) = match aff {
            Some((sc, sh)) => {
                let keep = |x: T| through::<T, true>(x, sc, sh);
                sum_and_dot_dev(&g[r.clone()], &x[r], mean, keep)
            }
            None => sum_and_dot_dev(&g[r.clone()], &x[r], mean, |_| true),
        };
        sums.0 += d;
        sums.1 += dx;
    }
    sums
}

/// What one plane's dx, `k (w dy - md - xhat mdx)`, needs: the batch
/// norm's `k` = weight x invstd with `w` = 1, the group norm's `k` =
/// invstd with `w` its channel's weight (its means are the group's, of
/// dy w); the mean and invstd, and in training the means (md, mdx) of
/// Σ w dy and Σ w dy xhat (in eval: `k w dy`).
#[derive(Clone, Copy)]
struct PlaneDx {
    k: f64,
    w: f64,
    mu: f64,
    is: f64,
    means: Option<(f64, f64)>,
}

/// dx of one plane of the batch norm, dy through the fused ReLU where
/// `aff` holds its (scale, shift).
#[inline(always)]
fn plane_dx<T: Float>(o: &mut [MaybeUninit<T>], x: &[T], g: &[T], p: PlaneDx, aff: Option<(T, T)>) {
    match aff {
        Some((sc, sh)) => plane_dx_kept(o, x, g, p, |x: T| through::<T, true>(x, sc, sh)),
        None => plane_dx_kept(o, x, g, p, |_| true),
    }
}

#[inline(always)]
fn plane_dx_kept<T: Float>(
    o: &mut [MaybeUninit<T>],
    x: &[T],
    g: &[T],
    p: PlaneDx,
    keep: impl Fn(T) -> bool,
) {
    let kept = |gv: T, xv: T| if keep(xv) { gv.to_f64() } else { 0.0 };
    let elems = o.iter_mut().zip(x).zip(g);
    match p.means {
        Some((md, mdx)) => {
            for ((o, &xv), &gv) in elems {
                let xhat = (xv.to_f64() - p.mu) * p.is;
                o.write(T::from_f64(p.k * (kept(gv, xv) * p.w - md - xhat * mdx)));
            }
        }
        None => {
            for ((o, &xv), &gv) in elems {
                o.write(T::from_f64(p.k * (kept(gv, xv) * p.w)));
            }
        }
    }
}

widened!(channel_grad_sums_wide = channel_grad_sums, (g: &[T], x: &[T], ncs: (usize, usize, usize), ci: usize, mean: f64, aff: Option<(T, T)>) -> (f64, f64));
widened!(plane_dx_wide = plane_dx, (o: &mut [MaybeUninit<T>], x: &[T], g: &[T], p: PlaneDx, aff: Option<(T, T)>));

/// (dx, dweight, dbias) of the group norm; with `RELU`, of the fused
/// norm + ReLU, `scale` and `shift` per (image, channel) plane. The same
/// two passes per plane as the batch norm's (the sums, then dx), with the
/// group's means of dy w and dy w xhat in place of a channel's.
fn group_norm_grads<T: Float, const RELU: bool>(
    a: &Grads<'_, T>,
    scale: &[T],
    shift: &[T],
    groups: usize,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (_, c, s) = a.ncs;
    let cg = c / groups;
    let gsz = cg * s;
    let aff = |p: usize| RELU.then(|| (scale[p], shift[p]));
    let mut gx = Vec::new();
    // per (n, c): sum(dy), sum(dy * xhat) for the parameter gradients
    let per_nc: Vec<Vec<(f64, f64)>> = unwritten(&mut gx, a.x.len())
        .par_chunks_mut(gsz.max(1))
        .enumerate()
        .map(|(ng, o)| {
            let (m, k) = (a.mean[ng], a.invstd[ng]);
            let plane = |pl: usize| ng * gsz + pl * s..ng * gsz + (pl + 1) * s;
            let weight = |pl: usize| a.w[(ng % groups) * cg + pl].to_f64();
            let pc: Vec<(f64, f64)> = (0..cg)
                .map(|pl| {
                    let r = plane(pl);
                    let (x, g) = (&a.x[r.clone()], &a.g[r]);
                    let p = ng * cg + pl;
                    let (d, dx) = channel_grad_sums_wide(g, x, (1, 1, s), 0, m, aff(p));
                    (d, dx * k)
                })
                .collect();
            // mean(dxhat), mean(dxhat * xhat) over the group, dxhat = dy w
            let (mut md, mut mdx) = (0f64, 0f64);
            for (pl, &(d, dx)) in pc.iter().enumerate() {
                md += d * weight(pl);
                mdx += dx * weight(pl);
            }
            let means = Some((md / gsz as f64, mdx / gsz as f64));
            for pl in 0..cg {
                let r = plane(pl);
                let (x, g) = (&a.x[r.clone()], &a.g[r]);
                let p = PlaneDx {
                    k,
                    w: weight(pl),
                    mu: m,
                    is: k,
                    means,
                };
                plane_dx_wide(&mut o[pl * s..(pl + 1) * s], x, g, p, aff(ng * cg + pl));
            }
            pc
        })
        .collect();
    // SAFETY: the chunks (whole groups, `x.len()` a multiple of `gsz`) are
    // the group's `cg` planes, each written whole by `plane_dx_wide`.
    unsafe { gx.set_len(a.x.len()) };
    let mut gw = vec![0f64; c];
    let mut gb = vec![0f64; c];
    for (ng, pc) in per_nc.iter().enumerate() {
        let gi = ng % groups;
        for (j, &(d, dx)) in pc.iter().enumerate() {
            gb[gi * cg + j] += d;
            gw[gi * cg + j] += dx;
        }
    }
    let cv = |v: Vec<f64>| -> Vec<T> { v.into_iter().map(T::from_f64).collect() };
    (gx, cv(gw), cv(gb))
}
