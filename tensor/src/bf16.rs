//! bfloat16: the top half of an IEEE float32 (sign, 8 exponent bits, 7
//! fraction bits). It has float32's range at 8 bits of precision, so a
//! float32 becomes one by rounding its low 16 bits away and goes back by
//! appending 16 zero bits (exactly). Tensors store it ([`crate::DType::BF16`])
//! as the operands of the mixed-precision products (`ops/mixed.rs`).

use std::mem::MaybeUninit;

/// One bfloat16 value, as its 16 bits.
#[derive(Clone, Copy, Default, PartialEq, Eq, Hash, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(transparent)]
pub struct Bf16(pub u16);

impl Bf16 {
    /// The nearest bfloat16, ties to even (as `vcvtneps2bf16` and PyTorch's
    /// `.to(torch.bfloat16)`). Values beyond the largest finite bfloat16
    /// round to infinity; a NaN stays a NaN (made quiet, sign kept).
    #[inline(always)]
    pub fn from_f32(v: f32) -> Bf16 {
        Bf16(round_bits(v.to_bits()) as u16)
    }

    /// The float32 of the same value (exact).
    #[inline(always)]
    pub fn to_f32(self) -> f32 {
        f32::from_bits((self.0 as u32) << 16)
    }
}

/// The bits of the bfloat16 nearest the float32 of bits `b` (see
/// [`Bf16::from_f32`]), in the low half.
#[inline(always)]
pub(crate) fn round_bits(b: u32) -> u32 {
    // adding 0x7fff (+1 when the kept part is odd) carries into the kept
    // half exactly when the dropped half is above the tie (or at it with an
    // odd kept part); an exponent carry gives the next binade or infinity,
    // as it should. Branch-free (a select), so that loops vectorise.
    let rounded = b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16;
    let nan = (b & 0x7fff_ffff) > 0x7f80_0000;
    if nan { (b >> 16) | 0x0040 } else { rounded }
}

impl std::fmt::Debug for Bf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}bf16", self.to_f32())
    }
}

/// `src` rounded to bfloat16 (see [`Bf16::from_f32`]).
pub fn round_slice(src: &[f32]) -> Vec<Bf16> {
    convert(src, Bf16::from_f32)
}

/// `src` widened to float32 (exact).
pub fn widen_slice(src: &[Bf16]) -> Vec<f32> {
    convert(src, Bf16::to_f32)
}

/// `f` of each element, in parallel parts of `CHUNK`, each a plain loop
/// (which vectorises, for the widest vectors `isa::active` allows)
/// straight into the new vector (no zero-fill first).
fn convert<S: Copy + Sync, D: Send>(src: &[S], f: impl Fn(S) -> D + Sync) -> Vec<D> {
    use rayon::prelude::*;
    let mut out = Vec::with_capacity(src.len());
    out.spare_capacity_mut()[..src.len()]
        .par_chunks_mut(CHUNK)
        .zip(src.par_chunks(CHUNK))
        .for_each(|(d, s)| convert_part(d, s, &f));
    // SAFETY: the capacity is src.len(), and the chunks, which cover it,
    // wrote every element.
    unsafe { out.set_len(src.len()) };
    out
}

/// `d[i] = f(s[i])`, built for AVX-512 or AVX2 where `isa::active` says
/// so (the baseline build's loop is SSE2: a conversion of 16M values ran at
/// 3-4 GB/s there).
fn convert_part<S: Copy, D>(d: &mut [MaybeUninit<D>], s: &[S], f: &impl Fn(S) -> D) {
    #[inline(always)]
    fn each<S: Copy, D>(d: &mut [MaybeUninit<D>], s: &[S], f: &impl Fn(S) -> D) {
        for (d, &s) in d.iter_mut().zip(s) {
            d.write(f(s));
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2")]
        fn wide<S: Copy, D>(d: &mut [MaybeUninit<D>], s: &[S], f: &impl Fn(S) -> D) {
            each(d, s, f)
        }
        #[target_feature(enable = "avx2")]
        fn avx2<S: Copy, D>(d: &mut [MaybeUninit<D>], s: &[S], f: &impl Fn(S) -> D) {
            each(d, s, f)
        }
        match crate::isa::active() {
            crate::isa::Isa::Avx512 if std::arch::is_x86_feature_detected!("avx512bw") => {
                // SAFETY: `active` returns Avx512 only where the CPU has
                // AVX-512 F and VL (and AVX2); BW is checked here.
                return unsafe { wide(d, s, f) };
            }
            // SAFETY: `active` returns Avx2 only where the CPU has AVX2.
            crate::isa::Isa::Avx2 => return unsafe { avx2(d, s, f) },
            _ => {}
        }
    }
    each(d, s, f)
}

/// Elements per parallel part of a conversion.
const CHUNK: usize = 1 << 15;

/// `v` rounded to the nearest bfloat16 and widened back: what a product of
/// bfloat16 operands sees of a float32.
#[inline(always)]
pub fn round_f32(v: f32) -> f32 {
    Bf16::from_f32(v).to_f32()
}
