//! Elementwise chains of the network as one pass over memory each.
//!
//! `gate_add_relu`: the tail of an SE bottleneck, `relu(h * gate + short)`
//! with a per-(image, channel) gate. As three ops it reads and writes the
//! activation three times forward and again backward; here once each way.
//! The arithmetic is the three ops' (a product rounded, then a sum rounded),
//! so results are the same bit for bit.

use rayon::prelude::*;

use crate::dtype::Float;
use crate::node::{Backward, Saved, saved};
use crate::ops::elementwise::par_fill;
use crate::ops::reduce::LANES;
use crate::{Tensor, with_dtype};

impl Tensor {
    /// `relu(self * gate + short)`: `self` and `short` are `[N, C, *]`,
    /// `gate` is `[N, C, 1, ..]` (one value per image and channel).
    pub fn gate_add_relu(&self, gate: &Tensor, short: &Tensor) -> Tensor {
        let s = self.shape();
        assert!(
            s.len() >= 2 && short.shape() == s,
            "gate_add_relu: input {s:?} and shortcut {:?} must be the same [N, C, *] shape",
            short.shape()
        );
        assert!(
            gate.numel() == s[0] * s[1] && gate.dim(0) == s[0] && gate.dim(1) == s[1],
            "gate_add_relu: gate {:?} must be [N, C, 1..] for input {s:?}",
            gate.shape()
        );
        assert!(
            self.dtype() == gate.dtype() && self.dtype() == short.dtype(),
            "gate_add_relu: dtypes differ"
        );
        let plane: usize = s[2..].iter().product();
        let storage = with_dtype!(self.dtype(), T, {
            let (h, g, r) = (self.contig::<T>(), gate.contig::<T>(), short.contig::<T>());
            // SAFETY: chunk i is plane i (`plane` long), as are the zipped
            // ranges of `h` and `r`: each element is written.
            T::wrap(unsafe {
                par_fill(h.len(), plane, |i, o| {
                    let (hp, rp) = (&h[i * plane..], &r[i * plane..]);
                    let gi = g[i];
                    for ((o, &hv), &rv) in o.iter_mut().zip(hp).zip(rp) {
                        o.write((hv * gi + rv).max(T::ZERO));
                    }
                })
            })
        });
        Tensor::from_result(storage, s, &[self, gate, short], |z| GateAddRelu {
            h: saved(self),
            gate: saved(gate),
            z: saved(z),
        })
    }
}

/// The input (a BatchNorm's output is remade, not kept), the gate, and the
/// output (its ReLU mask).
struct GateAddRelu {
    h: Saved,
    gate: Saved,
    z: Saved,
}

impl Backward for GateAddRelu {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        let (h, gate, z) = (self.h.get(), self.gate.get(), self.z.get());
        let shape = h.shape().to_vec();
        let (dh, dgate, dshort) = with_dtype!(g.dtype(), T, {
            let (hs, gs, zs, dy) = (
                h.contig::<T>(),
                gate.contig::<T>(),
                z.contig::<T>(),
                g.contig::<T>(),
            );
            let (dh, dgate, dshort) = gate_add_relu_backward(&hs, &gs, &zs, &dy, needs);
            (dh.map(T::wrap), dgate.map(T::wrap), dshort.map(T::wrap))
        });
        vec![
            dh.map(|d| Tensor::new_contig(d, &shape)),
            dgate.map(|d| Tensor::new_contig(d, gate.shape())),
            dshort.map(|d| Tensor::new_contig(d, &shape)),
        ]
    }
}

type Grads<T> = (Option<Vec<T>>, Option<Vec<T>>, Option<Vec<T>>);

/// One pass per plane: the masked gradient `m = dy * (z > 0)` is the
/// shortcut's, `m * gate` the input's, and `Σ m * h` (f64 lanes) the gate's.
fn gate_add_relu_backward<T: Float>(
    h: &[T],
    gate: &[T],
    z: &[T],
    dy: &[T],
    needs: &[bool],
) -> Grads<T> {
    let plane = h.len() / gate.len().max(1);
    let masked = |zv: T, d: T| if zv > T::ZERO { d } else { T::ZERO };
    let dshort = needs[2].then(|| {
        // SAFETY: chunk i is plane i, as are the zipped ranges of `z` and
        // `dy`: each element is written.
        unsafe {
            par_fill(dy.len(), plane, |i, o| {
                for ((o, &zv), &d) in o.iter_mut().zip(&z[i * plane..]).zip(&dy[i * plane..]) {
                    o.write(masked(zv, d));
                }
            })
        }
    });
    let dh = needs[0].then(|| {
        // SAFETY: as for `dshort`.
        unsafe {
            par_fill(dy.len(), plane, |i, o| {
                let gi = gate[i];
                for ((o, &zv), &d) in o.iter_mut().zip(&z[i * plane..]).zip(&dy[i * plane..]) {
                    o.write(masked(zv, d) * gi);
                }
            })
        }
    });
    let dgate = needs[1].then(|| {
        (0..gate.len())
            .into_par_iter()
            .map(|i| {
                let r = i * plane..(i + 1) * plane;
                T::from_f64(masked_dot(&z[r.clone()], &dy[r.clone()], &h[r]))
            })
            .collect()
    });
    (dh, dgate, dshort)
}

/// Σ (z > 0 ? dy * h : 0) in f64, in `LANES` partial sums.
fn masked_dot<T: Float>(z: &[T], dy: &[T], h: &[T]) -> f64 {
    let term = |zv: T, d: T, hv: T| if zv > T::ZERO { (d * hv).to_f64() } else { 0.0 };
    let mut acc = [0f64; LANES];
    let (zc, dc, hc) = (
        z.chunks_exact(LANES),
        dy.chunks_exact(LANES),
        h.chunks_exact(LANES),
    );
    let tail = zc.remainder().len();
    for ((zc, dc), hc) in zc.zip(dc).zip(hc) {
        for l in 0..LANES {
            acc[l] += term(zc[l], dc[l], hc[l]);
        }
    }
    let n = z.len() - tail;
    let rest: f64 = (n..z.len()).map(|j| term(z[j], dy[j], h[j])).sum();
    acc.iter().sum::<f64>() + rest
}
