//! Direct grouped convolution (placeholder: routes to im2col until the
//! vectorised kernel lands).

use super::{im2col, Geom};
use crate::dtype::Float;

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    im2col::forward(x, w, geo)
}
pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    im2col::backward_input(gy, w, geo)
}
pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    im2col::backward_weight(gy, x, geo)
}
