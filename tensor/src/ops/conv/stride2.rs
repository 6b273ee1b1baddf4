//! The float32 input gradient of a 3x3 convolution at stride 2 with
//! padding 1 (ResNeXt's downsampling grouped 3x3) in one pass over the
//! output gradient: AVX-512 and AVX2 + FMA tiles, a plain loop elsewhere.
//!
//! Input pixel (2a + r, 2b + s) receives from output pixels (a, b),
//! (a, b + 1), (a + 1, b) and (a + 1, b + 1) only: phase (0, 0) through
//! one tap, (0, 1) and (1, 0) through two, (1, 1) through four. The
//! direct kernel's route runs the phases as four stride-1 forwards of 1,
//! 2, 2 and 4 taps (so its tiles do little work per store) and
//! interleaves their outputs afterwards. Here one register tile holds all
//! four phases of `OB` input channels at `LANES` output columns, fed by
//! four loads per output channel; its phases are interleaved in registers
//! and stored straight into rows 2a and 2a + 1 of the input gradient.
//!
//! Every value is the sum over the group's output channels in order,
//! each channel's taps in the order of (ky, kx), by FMA from zero: the
//! same bits for any thread count and on every instruction set (AVX2's
//! tile holds `LANES / 2` columns of `OB / 2` channels: its 16 registers).

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::Geom;
use super::direct::group_planes;
use crate::dtype::{DType, Float};
use crate::ops::elementwise::unwritten;

/// Output columns per register tile (one zmm of f32).
pub(crate) const LANES: usize = 16;
/// Input channels per register tile (4 phases each: 16 accumulators).
pub(crate) const OB: usize = 4;

/// The nine taps of the four phases into `acc[2r + s]`, in the order
/// every version sums them (see the module comment): `fma(g, t, a)` adds
/// output-gradient value `g` times tap `t = 3 ky + kx` onto `a`.
macro_rules! phase_taps {
    ($fma:expr, [$g00:expr, $g01:expr, $g10:expr, $g11:expr], $acc:expr) => {{
        let fma = $fma;
        let acc = $acc;
        acc[0] = fma($g00, 4, acc[0]);
        acc[1] = fma($g01, 3, acc[1]);
        acc[1] = fma($g00, 5, acc[1]);
        acc[2] = fma($g10, 1, acc[2]);
        acc[2] = fma($g00, 7, acc[2]);
        acc[3] = fma($g11, 0, acc[3]);
        acc[3] = fma($g10, 2, acc[3]);
        acc[3] = fma($g01, 6, acc[3]);
        acc[3] = fma($g00, 8, acc[3]);
    }};
}

/// Whether this kernel computes `geo`'s input gradient (of float32
/// operands): a 3x3 convolution at stride 2, padding 1, dilation 1, not a
/// bf16 one.
pub(crate) fn applies(geo: &Geom) -> bool {
    let shape = (geo.kh, geo.kw, geo.p.stride, geo.p.padding, geo.p.dilation);
    shape == (3, 3, (2, 2), (1, 1), (1, 1)) && !geo.bf16
}

/// The weights of each group as its tiles read them: for every block of
/// `OB` input channels, every output channel, `OB` x 9 taps (a partial
/// last block padded with zeros).
fn tile_weights(w: &[f32], geo: &Geom) -> Vec<f32> {
    let (cg, og, blocks) = (geo.cg, geo.og, geo.cg.div_ceil(OB));
    let mut wp = vec![0.0; geo.g * blocks * og * OB * 9];
    for g in 0..geo.g {
        for blk in 0..blocks {
            for oc in 0..og {
                for t in 0..OB.min(cg - blk * OB) {
                    let src = ((g * og + oc) * cg + blk * OB + t) * 9;
                    let dst = (((g * blocks + blk) * og + oc) * OB + t) * 9;
                    wp[dst..dst + 9].copy_from_slice(&w[src..src + 9]);
                }
            }
        }
    }
    wp
}

/// Where a job's output gradient lies in its buffer: `og` planes of
/// `ho + 1` rows of `wo + 1` values, the last row and column zero (the
/// taps past the map's edge), and room for a tile's loads past the last.
struct Padded {
    pitch: usize,
    plane: usize,
    len: usize,
}

impl Padded {
    fn new(geo: &Geom) -> Padded {
        let (pitch, rows) = (geo.wo + 1, geo.ho + 1);
        Padded {
            pitch,
            plane: pitch * rows,
            len: geo.og * pitch * rows + LANES,
        }
    }
}

/// `geo`'s input gradient (see the module comment) where this kernel
/// computes it (`applies`, float32 operands), else `None`.
pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Option<Vec<T>> {
    if T::DTYPE != DType::F32 || !applies(geo) {
        return None;
    }
    let gx = run(bytemuck::cast_slice(gy), bytemuck::cast_slice(w), geo);
    Some(bytemuck::allocation::cast_vec(gx))
}

/// `backward_input` on float32 slices: one job per (image, group).
fn run(gy: &[f32], w: &[f32], geo: &Geom) -> Vec<f32> {
    let wp = tile_weights(w, geo);
    let pad = Padded::new(geo);
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    let len = geo.n * geo.c * hw;
    let mut gx = Vec::new();
    unwritten(&mut gx, len)
        .par_chunks_mut(geo.cg * hw)
        .enumerate()
        .for_each_init(
            // zeroed once where rayon makes a job's buffer: the jobs write
            // only the map's rows, never the padding
            || vec![0.0f32; pad.len],
            |buf, (ng, dst)| {
                let (n, g) = (ng / geo.g, ng % geo.g);
                let src = group_planes(gy, (n, g), (geo.o, geo.og), plane);
                for (oc, rows) in src.chunks_exact(plane.max(1)).enumerate() {
                    for (a, row) in rows.chunks_exact(geo.wo.max(1)).enumerate() {
                        let at = oc * pad.plane + a * pad.pitch;
                        buf[at..at + geo.wo].copy_from_slice(row);
                    }
                }
                let blocks = geo.cg.div_ceil(OB);
                let wg = &wp[g * blocks * geo.og * OB * 9..][..blocks * geo.og * OB * 9];
                job(buf, wg, &pad, geo, dst);
            },
        );
    // SAFETY: the capacity is `len`, and every job's cg x h x w chunk was
    // written whole by `job` (rows 2a and 2a + 1 for every a < ho cover
    // the h rows, 2 * LANES columns per tile from 2b for b = 0, LANES,
    // ... < wo cover the w columns).
    unsafe { gx.set_len(len) };
    gx
}

/// One (image, group)'s input gradient into `dst` (cg planes of h x w).
fn job(buf: &[f32], wg: &[f32], pad: &Padded, geo: &Geom, dst: &mut [MaybeUninit<f32>]) {
    assert!(
        buf.len() >= pad.len && dst.len() == geo.cg * geo.h * geo.w,
        "internal: stride-2 job buffers"
    );
    #[cfg(target_arch = "x86_64")]
    match crate::isa::active() {
        // SAFETY: `active` returns Avx512 only where the CPU has AVX-512F;
        // the buffers' lengths, checked above, are what its loads and
        // stores rely on.
        crate::isa::Isa::Avx512 => return unsafe { rows_avx512(buf, wg, pad, geo, dst) },
        // SAFETY: as above, with AVX2 and FMA.
        crate::isa::Isa::Avx2 => return unsafe { rows_avx2(buf, wg, pad, geo, dst) },
        crate::isa::Isa::Scalar => {}
    }
    rows_plain(buf, wg, pad, geo, dst);
}

/// The tiles' sums one value at a time, in their order.
fn rows_plain(buf: &[f32], wg: &[f32], pad: &Padded, geo: &Geom, dst: &mut [MaybeUninit<f32>]) {
    let (h, w, og) = (geo.h, geo.w, geo.og);
    for ci in 0..geo.cg {
        let (blk, t) = (ci / OB, ci % OB);
        for a in 0..geo.ho {
            for b in 0..geo.wo {
                let mut acc = [0.0f32; 4];
                for oc in 0..og {
                    let at = oc * pad.plane + a * pad.pitch + b;
                    let [g00, g01, g10, g11] =
                        [0, 1, pad.pitch, pad.pitch + 1].map(|d| buf[at + d]);
                    let k = &wg[((blk * og + oc) * OB + t) * 9..][..9];
                    phase_taps!(
                        |g: f32, t: usize, a: f32| g.mul_add(k[t], a),
                        [g00, g01, g10, g11],
                        &mut acc
                    );
                }
                for (r, s) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let (y, x) = (2 * a + r, 2 * b + s);
                    if y < h && x < w {
                        dst[(ci * h + y) * w + x].write(acc[2 * r + s]);
                    }
                }
            }
        }
    }
}

/// `rows_avx512` on AVX2: tiles of `LANES / 2` columns and `OB / 2`
/// channels (8 accumulators and 4 loads of 16 registers).
///
/// # Safety
/// AVX2 and FMA must be available; otherwise as `rows_avx512`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(
    buf: &[f32],
    wg: &[f32],
    pad: &Padded,
    geo: &Geom,
    dst: &mut [MaybeUninit<f32>],
) {
    use std::arch::x86_64::*;
    const L: usize = LANES / 2;
    const B: usize = OB / 2;
    let (h, w, og, cg) = (geo.h, geo.w, geo.og, geo.cg);
    let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let out = dst.as_mut_ptr().cast::<f32>();
    for a in 0..geo.ho {
        for b in (0..geo.wo).step_by(L) {
            let cols = (w - 2 * b).min(2 * L);
            let m_lo = _mm256_cmpgt_epi32(_mm256_set1_epi32(cols.min(L) as i32), iota);
            let m_hi = _mm256_cmpgt_epi32(_mm256_set1_epi32((cols - cols.min(L)) as i32), iota);
            for half in 0..cg.div_ceil(B) {
                let (blk, t0) = (half * B / OB, half * B % OB);
                let mut acc = [[_mm256_setzero_ps(); 4]; B];
                for oc in 0..og {
                    let at = oc * pad.plane + a * pad.pitch + b;
                    // SAFETY: as in `rows_avx512`, with half the lanes.
                    let [g00, g01, g10, g11] = [0, 1, pad.pitch, pad.pitch + 1]
                        .map(|d| unsafe { _mm256_loadu_ps(buf.as_ptr().add(at + d)) });
                    let kb = &wg[((blk * og + oc) * OB + t0) * 9..][..B * 9];
                    for (t, acc) in acc.iter_mut().enumerate() {
                        let k = |i: usize| _mm256_set1_ps(kb[t * 9 + i]);
                        phase_taps!(
                            |g, t, a| _mm256_fmadd_ps(g, k(t), a),
                            [g00, g01, g10, g11],
                            acc
                        );
                    }
                }
                for (t, acc) in acc.iter().enumerate().take(cg - half * B) {
                    for r in 0..2.min(h - 2 * a) {
                        let (p, q) = (acc[2 * r], acc[2 * r + 1]);
                        let (ul, uh) = (_mm256_unpacklo_ps(p, q), _mm256_unpackhi_ps(p, q));
                        let row = ((half * B + t) * h + 2 * a + r) * w + 2 * b;
                        // SAFETY: as in `rows_avx512`: the masks keep the
                        // columns from 2b below w.
                        unsafe {
                            let v = _mm256_permute2f128_ps::<0x20>(ul, uh);
                            _mm256_maskstore_ps(out.add(row), m_lo, v);
                            if cols > L {
                                let v = _mm256_permute2f128_ps::<0x31>(ul, uh);
                                _mm256_maskstore_ps(out.add(row + L), m_hi, v);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The tiles of one job: for every output row `a` and every `LANES`
/// output columns from `b`, every block of `OB` input channels.
///
/// # Safety
/// AVX-512F must be available; `buf` holds `pad.len` values laid out as
/// `Padded` says for `geo`, `wg` a group's `tile_weights`, and `dst` the
/// group's cg x h x w input gradient.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rows_avx512(
    buf: &[f32],
    wg: &[f32],
    pad: &Padded,
    geo: &Geom,
    dst: &mut [MaybeUninit<f32>],
) {
    use std::arch::x86_64::*;
    let (h, w, og, cg) = (geo.h, geo.w, geo.og, geo.cg);
    // the interleave of p and q: p0 q0 p1 q1 ... p7 q7, then p8 q8 ... p15 q15
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let out = dst.as_mut_ptr().cast::<f32>();
    for a in 0..geo.ho {
        for b in (0..geo.wo).step_by(LANES) {
            // input columns 2b.. of this tile inside the map (b < wo, so
            // 2b < w: h and w are 2 ho or 2 ho - 1 at this geometry)
            let cols = (w - 2 * b).min(2 * LANES);
            let m_lo = ((1u32 << cols.min(LANES)) - 1) as __mmask16;
            let m_hi = ((1u32 << (cols - cols.min(LANES))) - 1) as __mmask16;
            for blk in 0..cg.div_ceil(OB) {
                // acc[t][2r + s]: phase (r, s) of the block's input channel t
                let mut acc = [[_mm512_setzero_ps(); 4]; OB];
                for oc in 0..og {
                    let at = oc * pad.plane + a * pad.pitch + b;
                    // SAFETY: a < ho, b < wo, so the furthest lane read,
                    // row a + 1 and column b + LANES of plane oc < og,
                    // is below og * plane + LANES = pad.len <= buf.len().
                    let [g00, g01, g10, g11] = [0, 1, pad.pitch, pad.pitch + 1]
                        .map(|d| unsafe { _mm512_loadu_ps(buf.as_ptr().add(at + d)) });
                    let kb = &wg[(blk * og + oc) * OB * 9..][..OB * 9];
                    for (t, acc) in acc.iter_mut().enumerate() {
                        let k = |i: usize| _mm512_set1_ps(kb[t * 9 + i]);
                        phase_taps!(
                            |g, t, a| _mm512_fmadd_ps(g, k(t), a),
                            [g00, g01, g10, g11],
                            acc
                        );
                    }
                }
                for (t, acc) in acc.iter().enumerate().take(cg - blk * OB) {
                    for r in 0..2.min(h - 2 * a) {
                        let (p, q) = (acc[2 * r], acc[2 * r + 1]);
                        let row = ((blk * OB + t) * h + 2 * a + r) * w + 2 * b;
                        // SAFETY: channel blk * OB + t < cg and row 2a + r < h
                        // of dst (cg x h x w), the masks keep the columns
                        // from 2b below w.
                        unsafe {
                            let v = _mm512_permutex2var_ps(p, lo, q);
                            _mm512_mask_storeu_ps(out.add(row), m_lo, v);
                            if m_hi != 0 {
                                let v = _mm512_permutex2var_ps(p, hi, q);
                                _mm512_mask_storeu_ps(out.add(row + LANES), m_hi, v);
                            }
                        }
                    }
                }
            }
        }
    }
}
