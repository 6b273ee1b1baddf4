//! bfloat16: the top half of an IEEE float32 (sign, 8 exponent bits, 7
//! fraction bits). It has float32's range at 8 bits of precision, so a
//! float32 becomes one by rounding its low 16 bits away and goes back by
//! appending 16 zero bits (exactly). Tensors store it ([`crate::DType::BF16`])
//! as the operands of the mixed-precision products (`ops/mixed.rs`).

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
        let b = v.to_bits();
        if v.is_nan() {
            return Bf16((b >> 16) as u16 | 0x0040);
        }
        // adding 0x7fff (+1 when the kept part is odd) carries into the
        // kept half exactly when the dropped half is above the tie (or at
        // it with an odd kept part); an exponent carry gives the next
        // binade or infinity, as it should
        let odd = (b >> 16) & 1;
        Bf16((b.wrapping_add(0x7fff + odd) >> 16) as u16)
    }

    /// The float32 of the same value (exact).
    #[inline(always)]
    pub fn to_f32(self) -> f32 {
        f32::from_bits((self.0 as u32) << 16)
    }
}

impl std::fmt::Debug for Bf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}bf16", self.to_f32())
    }
}

/// `src` rounded to bfloat16 (see [`Bf16::from_f32`]).
pub fn round_slice(src: &[f32]) -> Vec<Bf16> {
    use rayon::prelude::*;
    src.par_iter()
        .with_min_len(CHUNK)
        .map(|&s| Bf16::from_f32(s))
        .collect()
}

/// `src` widened to float32 (exact).
pub fn widen_slice(src: &[Bf16]) -> Vec<f32> {
    use rayon::prelude::*;
    src.par_iter()
        .with_min_len(CHUNK)
        .map(|s| s.to_f32())
        .collect()
}

/// Elements per parallel part of a conversion.
const CHUNK: usize = 1 << 15;

/// `v` rounded to the nearest bfloat16 and widened back: what a product of
/// bfloat16 operands sees of a float32.
#[inline(always)]
pub fn round_f32(v: f32) -> f32 {
    Bf16::from_f32(v).to_f32()
}
