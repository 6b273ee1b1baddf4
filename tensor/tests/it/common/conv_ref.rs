//! The convolution written as the definition's seven loops, in f64: the
//! forward and its adjoints (input, weight and bias gradients), with
//! nothing shared with the kernels under test.

use tensor::Conv2dParams;

/// Sizes of one convolution: input NCHW, weight OIHW.
#[derive(Clone, Copy, Debug)]
pub struct Shapes {
    pub x: [usize; 4],
    pub w: [usize; 4],
    pub p: Conv2dParams,
}

impl Shapes {
    pub fn out(&self) -> [usize; 4] {
        let [n, _, h, wd] = self.x;
        let [o, _, kh, kw] = self.w;
        let p = self.p;
        let ho = (h + 2 * p.padding.0 - p.dilation.0 * (kh - 1) - 1) / p.stride.0 + 1;
        let wo = (wd + 2 * p.padding.1 - p.dilation.1 * (kw - 1) - 1) / p.stride.1 + 1;
        [n, o, ho, wo]
    }

    /// Calls `f(out_index, x_index, w_index)` for every multiply-add of the
    /// convolution (taps in the padding skipped).
    fn each_tap(&self, mut f: impl FnMut(usize, usize, usize)) {
        let [n, c, h, wd] = self.x;
        let [o, cg, kh, kw] = self.w;
        let [_, _, ho, wo] = self.out();
        let p = self.p;
        let og = o / p.groups;
        for ni in 0..n {
            for oc in 0..o {
                let gi = oc / og;
                for oy in 0..ho {
                    for ox in 0..wo {
                        let oi = ((ni * o + oc) * ho + oy) * wo + ox;
                        for ci in 0..cg {
                            let ic = gi * cg + ci;
                            for ky in 0..kh {
                                let iy = (oy * p.stride.0 + ky * p.dilation.0) as isize
                                    - p.padding.0 as isize;
                                if iy < 0 || iy >= h as isize {
                                    continue;
                                }
                                for kx in 0..kw {
                                    let ix = (ox * p.stride.1 + kx * p.dilation.1) as isize
                                        - p.padding.1 as isize;
                                    if ix < 0 || ix >= wd as isize {
                                        continue;
                                    }
                                    let xi = ((ni * c + ic) * h + iy as usize) * wd + ix as usize;
                                    let wi = ((oc * cg + ci) * kh + ky) * kw + kx;
                                    f(oi, xi, wi);
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    pub fn forward(&self, x: &[f64], w: &[f64], b: Option<&[f64]>) -> Vec<f64> {
        let out = self.out();
        let plane = out[2] * out[3];
        let mut y: Vec<f64> = (0..out.iter().product())
            .map(|i| b.map_or(0.0, |b| b[(i / plane) % out[1]]))
            .collect();
        self.each_tap(|oi, xi, wi| y[oi] += x[xi] * w[wi]);
        y
    }

    /// (input gradient, weight gradient, bias gradient) for output gradient `gy`.
    pub fn backward(&self, x: &[f64], w: &[f64], gy: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut gx = vec![0.0; x.len()];
        let mut gw = vec![0.0; w.len()];
        self.each_tap(|oi, xi, wi| {
            gx[xi] += gy[oi] * w[wi];
            gw[wi] += gy[oi] * x[xi];
        });
        let out = self.out();
        let plane = out[2] * out[3];
        let mut gb = vec![0.0; out[1]];
        for (i, g) in gy.iter().enumerate() {
            gb[(i / plane) % out[1]] += g;
        }
        (gx, gw, gb)
    }
}
