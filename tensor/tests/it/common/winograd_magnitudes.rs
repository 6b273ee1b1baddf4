//! Winograd's transforms on magnitudes, for the error bounds of the
//! Winograd kernels (`ops/conv/winograd.rs`, F(2x2, 3x3), and
//! `ops/conv/winograd4.rs`, F(4x4, 3x3)) on a 3x3 convolution at stride 1,
//! padding 1, one group: the forward's `|Aᵀ| (Σ_c |U| ⊙ |V|) |A|` per
//! output of `x` (n x c x h x w) and `w` (o x c x 3 x 3), with `|U| = |G|
//! |g| |Gᵀ|` and `|V| = |Bᵀ| |d| |B|`, and the weight gradient's `|Gᵀ|
//! (Σ_tiles |dM| ⊙ |V|) |G|` per weight with `|dM| = |A| |dY| |Aᵀ|`. The
//! input gradient's is the forward's on `gy` with the kernel flipped and
//! its channel axes swapped (`flipped`). A value computed through these
//! transforms in floating point is off its exact value by at most the
//! unit roundoff times the longest chain of roundings times these sums.

/// One algorithm's matrices with their entries' magnitudes: `m x m` output
/// tiles from `(m + 2) x (m + 2)` patches.
pub struct Transforms {
    pub m: usize,
    bt: &'static [&'static [f64]],
    g: &'static [[f64; 3]],
    at: &'static [&'static [f64]],
}

/// F(2x2, 3x3) (`winograd.rs`).
pub const F2: Transforms = Transforms {
    m: 2,
    bt: &[
        &[1.0, 0.0, 1.0, 0.0],
        &[0.0, 1.0, 1.0, 0.0],
        &[0.0, 1.0, 1.0, 0.0],
        &[0.0, 1.0, 0.0, 1.0],
    ],
    g: &[
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, 0.5, 0.5],
        [0.0, 0.0, 1.0],
    ],
    at: &[&[1.0, 1.0, 1.0, 0.0], &[0.0, 1.0, 1.0, 1.0]],
};

/// F(4x4, 3x3) at points 0, ±1, ±2, ∞ (`winograd4.rs`).
pub const F4: Transforms = Transforms {
    m: 4,
    bt: &[
        &[4.0, 0.0, 5.0, 0.0, 1.0, 0.0],
        &[0.0, 4.0, 4.0, 1.0, 1.0, 0.0],
        &[0.0, 4.0, 4.0, 1.0, 1.0, 0.0],
        &[0.0, 2.0, 1.0, 2.0, 1.0, 0.0],
        &[0.0, 2.0, 1.0, 2.0, 1.0, 0.0],
        &[0.0, 4.0, 0.0, 5.0, 0.0, 1.0],
    ],
    g: &[
        [1.0 / 4.0, 0.0, 0.0],
        [1.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0],
        [1.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ],
    at: &[
        &[1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
        &[0.0, 1.0, 1.0, 2.0, 2.0, 0.0],
        &[0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
        &[0.0, 1.0, 1.0, 8.0, 8.0, 1.0],
    ],
};

type Square = Vec<Vec<f64>>;

impl Transforms {
    fn a(&self) -> usize {
        self.m + 2
    }

    /// `|Bᵀ| |d| |B|` of the padded patch of tile (ty, tx) of `plane` (h x w).
    fn patch(&self, plane: &[f64], (h, w): (usize, usize), (ty, tx): (usize, usize)) -> Square {
        let (m, a) = (self.m, self.a());
        let d = |i: usize, j: usize| {
            let (y, x) = ((m * ty + i).wrapping_sub(1), (m * tx + j).wrapping_sub(1));
            if y < h && x < w {
                plane[y * w + x].abs()
            } else {
                0.0
            }
        };
        let bt = self.bt;
        (0..a)
            .map(|p| {
                (0..a)
                    .map(|q| {
                        (0..a)
                            .map(|i| (0..a).map(|j| bt[p][i] * d(i, j) * bt[q][j]).sum::<f64>())
                            .sum()
                    })
                    .collect()
            })
            .collect()
    }

    /// `|G| |g| |Gᵀ|` of one 3x3 kernel.
    fn kernel(&self, k: &[f64]) -> Square {
        let (a, g) = (self.a(), self.g);
        (0..a)
            .map(|p| {
                (0..a)
                    .map(|q| {
                        (0..3)
                            .map(|i| {
                                (0..3)
                                    .map(|j| g[p][i] * k[3 * i + j].abs() * g[q][j])
                                    .sum::<f64>()
                            })
                            .sum()
                    })
                    .collect()
            })
            .collect()
    }

    /// `f(image, ty, tx, |V| of each channel)` for every tile of `x`
    /// (n x c x h x w).
    fn each_tile(
        &self,
        x: &[f64],
        [n, c, h, wd]: [usize; 4],
        mut f: impl FnMut(usize, usize, usize, &[Square]),
    ) {
        for img in 0..n {
            for ty in 0..h.div_ceil(self.m) {
                for tx in 0..wd.div_ceil(self.m) {
                    let vs: Vec<_> = (0..c)
                        .map(|ci| {
                            self.patch(&x[(img * c + ci) * h * wd..][..h * wd], (h, wd), (ty, tx))
                        })
                        .collect();
                    f(img, ty, tx, &vs);
                }
            }
        }
    }

    pub fn forward(&self, x: &[f64], w: &[f64], [n, c, h, wd]: [usize; 4], o: usize) -> Vec<f64> {
        let (m, a, at) = (self.m, self.a(), self.at);
        let mut y = vec![0.0; n * o * h * wd];
        let us: Vec<Square> = (0..o * c)
            .map(|k| self.kernel(&w[9 * k..9 * k + 9]))
            .collect();
        self.each_tile(x, [n, c, h, wd], |img, ty, tx, vs| {
            for oc in 0..o {
                let mut mm = vec![vec![0.0; a]; a];
                for (ci, v) in vs.iter().enumerate() {
                    let u = &us[oc * c + ci];
                    for p in 0..a {
                        for q in 0..a {
                            mm[p][q] += u[p][q] * v[p][q];
                        }
                    }
                }
                for (r, row) in at.iter().enumerate() {
                    for (s, col) in at.iter().enumerate() {
                        let (yy, xx) = (m * ty + r, m * tx + s);
                        if yy < h && xx < wd {
                            y[((img * o + oc) * h + yy) * wd + xx] = (0..a)
                                .map(|i| (0..a).map(|j| row[i] * mm[i][j] * col[j]).sum::<f64>())
                                .sum();
                        }
                    }
                }
            }
        });
        y
    }

    pub fn weight(&self, gy: &[f64], x: &[f64], [n, c, h, wd]: [usize; 4], o: usize) -> Vec<f64> {
        let (m, a, at, g) = (self.m, self.a(), self.at, self.g);
        let mut du = vec![vec![vec![0.0; a]; a]; o * c];
        self.each_tile(x, [n, c, h, wd], |img, ty, tx, vs| {
            for oc in 0..o {
                // |dM| = |A| |dY| |Aᵀ| of the tile's output gradient
                let dy = |r: usize, s: usize| {
                    let (yy, xx) = (m * ty + r, m * tx + s);
                    if yy < h && xx < wd {
                        gy[((img * o + oc) * h + yy) * wd + xx].abs()
                    } else {
                        0.0
                    }
                };
                let dm: Square = (0..a)
                    .map(|i| {
                        (0..a)
                            .map(|j| {
                                (0..m)
                                    .map(|r| {
                                        (0..m).map(|s| at[r][i] * dy(r, s) * at[s][j]).sum::<f64>()
                                    })
                                    .sum()
                            })
                            .collect()
                    })
                    .collect();
                for (ci, v) in vs.iter().enumerate() {
                    let d = &mut du[oc * c + ci];
                    for i in 0..a {
                        for j in 0..a {
                            d[i][j] += dm[i][j] * v[i][j];
                        }
                    }
                }
            }
        });
        du.iter()
            .flat_map(|d| {
                (0..9).map(move |t| {
                    let (p, q) = (t / 3, t % 3);
                    (0..a)
                        .map(|i| (0..a).map(|j| g[i][p] * d[i][j] * g[j][q]).sum::<f64>())
                        .sum()
                })
            })
            .collect()
    }
}

/// `w` (o x c x 3 x 3) flipped, channel axes swapped: c x o x 3 x 3.
pub fn flipped(w: &[f64], o: usize, c: usize) -> Vec<f64> {
    let mut f = vec![0.0; w.len()];
    for oc in 0..o {
        for ci in 0..c {
            for t in 0..9 {
                f[(ci * o + oc) * 9 + 8 - t] = w[(oc * c + ci) * 9 + t];
            }
        }
    }
    f
}
