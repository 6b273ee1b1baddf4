//! Element types: the `Element` trait of what a tensor can store, the
//! `Float` trait every arithmetic kernel is generic over, and the
//! type-erased `Storage` a tensor owns.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

use crate::bf16::Bf16;

/// The element type of a tensor. f32 is what the network runs in; f64 is
/// what gradient checks and parity references run in; bf16 is storage for
/// the operands of mixed-precision products (`ops/mixed.rs`): conversions,
/// views, copies and those products take it, arithmetic does not.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F64,
    BF16,
}

impl DType {
    pub fn size_in_bytes(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F64 => 8,
            DType::BF16 => 2,
        }
    }
}

/// What a tensor can store: the glue to and from the type-erased [`Storage`].
pub trait Element: Copy + Send + Sync + Debug + 'static + bytemuck::Pod {
    const DTYPE: DType;
    fn wrap(v: Vec<Self>) -> Storage;
    fn slice(s: &Storage) -> &[Self];
    fn slice_mut(s: &mut Storage) -> &mut [Self];
}

/// Floating-point element: the operations arithmetic kernels need.
pub trait Float:
    Element
    + Default
    + PartialOrd
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + faer::traits::ComplexField
{
    const ZERO: Self;
    const ONE: Self;
    const NEG_INFINITY: Self;
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
    fn from_usize(v: usize) -> Self {
        Self::from_f64(v as f64)
    }
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    fn tanh(self) -> Self;
    fn powf(self, e: Self) -> Self;
    fn floor(self) -> Self;
    fn is_nan(self) -> bool;
    /// `self * a + b` with a single rounding (compiles to an FMA instruction
    /// inside the kernels' `target_feature` regions).
    fn mul_add(self, a: Self, b: Self) -> Self;
    fn max(self, o: Self) -> Self {
        if o > self || o.is_nan() { o } else { self }
    }
    fn min(self, o: Self) -> Self {
        if o < self || o.is_nan() { o } else { self }
    }
}

macro_rules! impl_element {
    ($t:ty, $variant:ident) => {
        impl Element for $t {
            const DTYPE: DType = DType::$variant;
            fn wrap(v: Vec<Self>) -> Storage {
                Storage::$variant(v)
            }
            fn slice(s: &Storage) -> &[Self] {
                match s {
                    Storage::$variant(v) => v,
                    other => panic!(
                        "internal dtype mismatch: expected {:?}, storage holds {:?}",
                        DType::$variant,
                        other.dtype()
                    ),
                }
            }
            fn slice_mut(s: &mut Storage) -> &mut [Self] {
                let held = s.dtype();
                match s {
                    Storage::$variant(v) => v,
                    _ => panic!(
                        "internal dtype mismatch: expected {:?}, storage holds {:?}",
                        DType::$variant,
                        held
                    ),
                }
            }
        }
    };
}
impl_element!(f32, F32);
impl_element!(f64, F64);
impl_element!(Bf16, BF16);

macro_rules! impl_float {
    ($t:ty) => {
        impl Float for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const NEG_INFINITY: Self = <$t>::NEG_INFINITY;
            #[inline(always)]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline(always)]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            #[inline(always)]
            fn powf(self, e: Self) -> Self {
                <$t>::powf(self, e)
            }
            #[inline(always)]
            fn floor(self) -> Self {
                <$t>::floor(self)
            }
            #[inline(always)]
            fn is_nan(self) -> bool {
                <$t>::is_nan(self)
            }
            #[inline(always)]
            fn mul_add(self, a: Self, b: Self) -> Self {
                <$t>::mul_add(self, a, b)
            }
        }
    };
}
impl_float!(f32);
impl_float!(f64);

/// A tensor's owned, contiguous buffer. Views share one `Storage` through an
/// `Arc` and differ only in their [`crate::Layout`].
#[derive(Clone, Debug)]
pub enum Storage {
    F32(Vec<f32>),
    F64(Vec<f64>),
    BF16(Vec<Bf16>),
}

impl Storage {
    pub fn dtype(&self) -> DType {
        match self {
            Storage::F32(_) => DType::F32,
            Storage::F64(_) => DType::F64,
            Storage::BF16(_) => DType::BF16,
        }
    }
    pub fn len(&self) -> usize {
        match self {
            Storage::F32(v) => v.len(),
            Storage::F64(v) => v.len(),
            Storage::BF16(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Runs a generic arithmetic body with `$T` bound to the [`Float`] type of
/// `$dtype`. bf16 has no arithmetic: an op reached with a bf16 tensor
/// panics, naming the way out (as it does for a shape mismatch).
#[macro_export]
#[doc(hidden)]
macro_rules! with_dtype {
    ($dtype:expr, $T:ident, $body:expr) => {
        match $dtype {
            $crate::DType::F32 => {
                #[allow(unused_imports)]
                use $crate::Element as _;
                type $T = f32;
                $body
            }
            $crate::DType::F64 => {
                #[allow(unused_imports)]
                use $crate::Element as _;
                type $T = f64;
                $body
            }
            $crate::DType::BF16 => panic!(
                "this op takes f32 or f64 tensors, not bf16 (only conversions, views and the \
                 products of ops/mixed.rs take bf16: convert with to_dtype(DType::F32))"
            ),
        }
    };
}

/// Runs a body that only moves elements with `$T` bound to the
/// [`Element`] type of `$dtype` (any dtype).
#[macro_export]
#[doc(hidden)]
macro_rules! with_element {
    ($dtype:expr, $T:ident, $body:expr) => {
        match $dtype {
            $crate::DType::F32 => {
                #[allow(unused_imports)]
                use $crate::Element as _;
                type $T = f32;
                $body
            }
            $crate::DType::F64 => {
                #[allow(unused_imports)]
                use $crate::Element as _;
                type $T = f64;
                $body
            }
            $crate::DType::BF16 => {
                #[allow(unused_imports)]
                use $crate::Element as _;
                type $T = $crate::bf16::Bf16;
                $body
            }
        }
    };
}
