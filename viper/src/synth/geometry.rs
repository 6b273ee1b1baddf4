//! The 3-vector helpers and the rotation-vector conversion of the scene.

pub(super) type V3 = [f64; 3];
pub(super) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub(super) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(super) fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub(super) fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(super) fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Rodrigues vector of a rotation matrix given by its columns.
pub(super) fn rodrigues(c: [V3; 3]) -> V3 {
    let r = |i: usize, j: usize| c[j][i];
    let cos = ((r(0, 0) + r(1, 1) + r(2, 2) - 1.0) / 2.0).clamp(-1.0, 1.0);
    let th = cos.acos();
    if th < 1e-9 {
        return [0.0; 3];
    }
    let k = th / (2.0 * th.sin());
    [
        (r(2, 1) - r(1, 2)) * k,
        (r(0, 2) - r(2, 0)) * k,
        (r(1, 0) - r(0, 1)) * k,
    ]
}
