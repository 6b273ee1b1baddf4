//! The per-sample image operations of the reference's loader: bilinear
//! resize as torchvision's tensor `Resize` (half-pixel centres, no
//! antialias), the integer bin-map resize (interpolate, round back),
//! `warpPerspective` (bilinear, constant-0 border) and `ColorJitter`.

use tensor::Rng;

/// Source position and weight of each output index along one axis
/// (PyTorch `align_corners=False`).
fn taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let s = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (s - i0 as f64) as f32)
        })
        .collect()
}

/// Bilinear resize of `c` planes of `h x w` to `oh x ow`.
pub fn resize_planes(src: &[f32], c: usize, h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    assert_eq!(src.len(), c * h * w, "resize: buffer is not {c}x{h}x{w}");
    let (ty, tx) = (taps(h, oh), taps(w, ow));
    let mut out = vec![0f32; c * oh * ow];
    for ch in 0..c {
        let p = &src[ch * h * w..(ch + 1) * h * w];
        let o = &mut out[ch * oh * ow..(ch + 1) * oh * ow];
        for (y, &(y0, y1, fy)) in ty.iter().enumerate() {
            for (x, &(x0, x1, fx)) in tx.iter().enumerate() {
                let top = p[y0 * w + x0] * (1.0 - fx) + p[y0 * w + x1] * fx;
                let bot = p[y1 * w + x0] * (1.0 - fx) + p[y1 * w + x1] * fx;
                o[y * ow + x] = top * (1.0 - fy) + bot * fy;
            }
        }
    }
    out
}

/// The reference's resize of an integer class map: cast to float,
/// interpolate bilinearly, round back (half to even, as `torch.round`), so
/// boundary pixels can take intermediate bins (docs/data.md).
pub fn resize_bins(bins: &[u8], h: usize, w: usize, oh: usize, ow: usize) -> Vec<u8> {
    let f: Vec<f32> = bins.iter().map(|&b| b as f32).collect();
    resize_planes(&f, 1, h, w, oh, ow)
        .into_iter()
        .map(|v| v.round_ties_even().clamp(0.0, 255.0) as u8)
        .collect()
}

/// Inverse of a 3x3 row-major matrix (`None` when singular).
pub fn invert3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let inv = nalgebra::Matrix3::from_row_slice(m).try_inverse()?;
    inv.iter().all(|v| v.is_finite()).then(|| {
        // nalgebra stores columns: its transpose's storage is row-major
        inv.transpose().as_slice().try_into().expect("9 entries")
    })
}

/// Applies a homography to a point.
pub fn apply_h(h: &[f64; 9], x: f64, y: f64) -> (f64, f64) {
    let w = h[6] * x + h[7] * y + h[8];
    (
        (h[0] * x + h[1] * y + h[2]) / w,
        (h[3] * x + h[4] * y + h[5]) / w,
    )
}

/// `cv2.warpPerspective(src, H, (ow, oh))`: `H` maps source pixels to
/// output pixels; each output pixel samples the source bilinearly at
/// `H^-1 (x, y)`, taps outside the source counting as 0. `None` when `H`
/// is singular.
pub fn warp_perspective(
    src: &[f32],
    sh: usize,
    sw: usize,
    h: &[f64; 9],
    oh: usize,
    ow: usize,
) -> Option<Vec<f32>> {
    let inv = invert3(h)?;
    let at = |x: isize, y: isize| -> f32 {
        if x < 0 || y < 0 || x >= sw as isize || y >= sh as isize {
            0.0
        } else {
            src[y as usize * sw + x as usize]
        }
    };
    let mut out = vec![0f32; oh * ow];
    for y in 0..oh {
        for x in 0..ow {
            let (sx, sy) = apply_h(&inv, x as f64, y as f64);
            if !sx.is_finite() || !sy.is_finite() || sx < -1.0 || sy < -1.0 {
                continue;
            }
            if sx > sw as f64 || sy > sh as f64 {
                continue;
            }
            let (x0, y0) = (sx.floor() as isize, sy.floor() as isize);
            let (fx, fy) = ((sx - x0 as f64) as f32, (sy - y0 as f64) as f32);
            out[y * ow + x] = (at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx) * (1.0 - fy)
                + (at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx) * fy;
        }
    }
    Some(out)
}

/// `ColorJitter(brightness, contrast, saturation, hue)` as torchvision's:
/// factors uniform in `[1-b, 1+b]` etc., hue shift in `[-hue, hue]`, the
/// four operations in a random order per sample.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Jitter {
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    pub hue: f64,
}

impl Jitter {
    /// The final config's `TRANSFORM: [jitter]`.
    pub fn reference() -> Self {
        Jitter {
            brightness: 0.5,
            contrast: 0.5,
            saturation: 0.5,
            hue: 0.5,
        }
    }

    /// Jitters a `3 x H x W` image in [0, 1] in place. Channel 0 is treated
    /// as red although the images are BGR, as in the reference.
    pub fn apply(&self, img: &mut [f32], rng: &mut Rng) {
        let mut order = [0usize, 1, 2, 3];
        for i in (1..4).rev() {
            order.swap(i, rng.below(i as u64 + 1) as usize);
        }
        let mut factor = |spread: f64| 1.0 + spread * (2.0 * rng.uniform() - 1.0);
        let b = factor(self.brightness);
        let c = factor(self.contrast);
        let s = factor(self.saturation);
        let h = self.hue * (2.0 * rng.uniform() - 1.0);
        let n = img.len() / 3;
        let gray =
            |img: &[f32], i: usize| 0.2989 * img[i] + 0.587 * img[n + i] + 0.114 * img[2 * n + i];
        for op in order {
            match op {
                0 => img
                    .iter_mut()
                    .for_each(|v| *v = (*v * b as f32).clamp(0.0, 1.0)),
                1 => {
                    let mean = (0..n).map(|i| gray(img, i) as f64).sum::<f64>() / n.max(1) as f64;
                    let (f, m) = (c as f32, ((1.0 - c) * mean) as f32);
                    img.iter_mut()
                        .for_each(|v| *v = (*v * f + m).clamp(0.0, 1.0));
                }
                2 => {
                    let f = s as f32;
                    for i in 0..n {
                        let g = gray(img, i) * (1.0 - f);
                        for ch in 0..3 {
                            let v = &mut img[ch * n + i];
                            *v = (*v * f + g).clamp(0.0, 1.0);
                        }
                    }
                }
                _ => {
                    for i in 0..n {
                        let (r, g, bl) = (img[i], img[n + i], img[2 * n + i]);
                        let (hh, ss, vv) = rgb_to_hsv(r, g, bl);
                        let hh = (hh + h as f32).rem_euclid(1.0);
                        let (r, g, bl) = hsv_to_rgb(hh, ss, vv);
                        img[i] = r;
                        img[n + i] = g;
                        img[2 * n + i] = bl;
                    }
                }
            }
        }
    }
}

fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let s = if max > 0.0 { d / max } else { 0.0 };
    let h = if d == 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    (h, s, max)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = h * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match (i as i32).rem_euclid(6) {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hsv_round_trip() {
        let mut rng = Rng::new(3);
        for _ in 0..1000 {
            let (r, g, b) = (
                rng.uniform() as f32,
                rng.uniform() as f32,
                rng.uniform() as f32,
            );
            let (h, s, v) = rgb_to_hsv(r, g, b);
            let (r2, g2, b2) = hsv_to_rgb(h, s, v);
            assert!((r - r2).abs() < 1e-5 && (g - g2).abs() < 1e-5 && (b - b2).abs() < 1e-5);
        }
    }
}
