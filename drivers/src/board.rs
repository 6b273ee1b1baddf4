//! The reference's ChArUco boards (docs/data.md) and
//! the pure-Rust part of the registration: marker object points in the
//! legacy (OpenCV < 4.6) layout, the Sensel rectangle in the board frame,
//! and the pad → undistorted-image homography from a board pose. Marker
//! detection and pose estimation are in `vision` (feature `opencv`).

use crate::pressure::SENSEL_SHAPE;

/// Sensel active area (m).
pub const SENSEL_W: f64 = 0.235;
pub const SENSEL_H: f64 = 0.135;

#[derive(Clone, Debug, PartialEq)]
pub struct Board {
    pub squares_x: usize,
    pub squares_y: usize,
    pub square: f64,
    pub marker: f64,
    /// Sensel placement: origin (x, y) and z in the board frame, tilt about x
    pub sensel_origin: (f64, f64),
    pub sensel_z: f64,
    pub phi_deg: f64,
}

impl Board {
    /// `angled_6x2`, the board of every ViPER config.
    pub fn angled_6x2() -> Self {
        Board {
            squares_x: 6,
            squares_y: 2,
            square: 0.04,
            marker: 0.0308,
            sensel_origin: (0.0, 0.062),
            sensel_z: -0.06425,
            phi_deg: -45.0,
        }
    }
    pub fn angled_6x2_90() -> Self {
        Board {
            sensel_origin: (0.005, 0.01),
            sensel_z: -0.14325,
            phi_deg: -90.0,
            ..Board::angled_6x2()
        }
    }
    pub fn default_5x3() -> Self {
        Board {
            squares_x: 5,
            squares_y: 3,
            square: 0.033295,
            marker: 0.02535,
            sensel_origin: (-0.035, 0.157),
            sensel_z: 0.00375,
            phi_deg: 0.0,
        }
    }

    /// Marker ids and their corners (TL, TR, BR, BL) in the board frame, in
    /// the legacy layout: rows from the top, squares with `y % 2 == x % 2`
    /// skipped.
    pub fn markers(&self) -> Vec<(u32, [[f64; 3]; 4])> {
        let (s, m) = (self.square, self.marker);
        let d = (s - m) / 2.0;
        let mut out = Vec::new();
        for y in (0..self.squares_y).rev() {
            for x in 0..self.squares_x {
                if y % 2 == x % 2 {
                    continue;
                }
                let tl = [x as f64 * s + d, y as f64 * s + d + m, 0.0];
                let c = [
                    tl,
                    [tl[0] + m, tl[1], 0.0],
                    [tl[0] + m, tl[1] - m, 0.0],
                    [tl[0], tl[1] - m, 0.0],
                ];
                out.push((out.len() as u32, c));
            }
        }
        out
    }

    /// The Sensel rectangle's corners in the board frame, in the order that
    /// corresponds to Sensel (col, row) = (0,105), (185,105), (185,0), (0,0).
    pub fn sensel_corners(&self) -> [[f64; 3]; 4] {
        let (ox, oy, z) = (self.sensel_origin.0, self.sensel_origin.1, self.sensel_z);
        let p = [
            [ox + SENSEL_W, oy + SENSEL_H, z],
            [ox, oy + SENSEL_H, z],
            [ox, oy, z],
            [ox + SENSEL_W, oy, z],
        ];
        p.map(|q| self.tilt(q))
    }

    /// The board-frame point under Sensel cell coordinates (column, row).
    pub fn sensel_point(&self, col: f64, row: f64) -> [f64; 3] {
        let (rows, cols) = (SENSEL_SHAPE.0 as f64, SENSEL_SHAPE.1 as f64);
        let (ox, oy) = self.sensel_origin;
        self.tilt([
            ox + SENSEL_W * (1.0 - col / cols),
            oy + SENSEL_H * (row / rows),
            self.sensel_z,
        ])
    }

    /// The row vector times `R_x(phi)`: `(x, y c + z s, -y s + z c)`.
    fn tilt(&self, q: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.phi_deg.to_radians().sin_cos();
        [q[0], q[1] * c + q[2] * s, -q[1] * s + q[2] * c]
    }
}

/// Rotation matrix (row-major) of a Rodrigues vector.
pub fn rodrigues(r: [f64; 3]) -> [[f64; 3]; 3] {
    let th = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    if th < 1e-12 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let k = r.map(|v| v / th);
    let (s, c) = th.sin_cos();
    let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let id = if i == j { 1.0 } else { 0.0 };
            c * id + s * kx[i][j] + (1.0 - c) * k[i] * k[j]
        })
    })
}

/// Pinhole projection without distortion (`projectPoints` with zero
/// coefficients): into the undistorted image, which keeps `K`.
pub fn project(k: &[f64; 9], rvec: [f64; 3], tvec: [f64; 3], p: [f64; 3]) -> Option<(f64, f64)> {
    let r = rodrigues(rvec);
    let x: [f64; 3] =
        std::array::from_fn(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + tvec[i]);
    if x[2] <= 0.0 {
        return None; // behind the camera
    }
    Some((
        k[0] * x[0] / x[2] + k[1] * x[1] / x[2] + k[2],
        k[4] * x[1] / x[2] + k[5],
    ))
}

/// The homography (row-major, `h33 = 1`) taking 4 source points to 4
/// destination points (the exact DLT `findHomography` gives for 4 points).
pub fn homography_4(src: [(f64, f64); 4], dst: [(f64, f64); 4]) -> Option<[f64; 9]> {
    // unknowns h11..h32; two equations per correspondence
    let mut a = [[0f64; 9]; 8];
    for (i, (&(x, y), &(u, v))) in src.iter().zip(&dst).enumerate() {
        a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
        a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
    }
    // Gaussian elimination with partial pivoting on the 8 x 8 system
    for col in 0..8 {
        let piv = (col..8).max_by(|&p, &q| a[p][col].abs().total_cmp(&a[q][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None; // three collinear points
        }
        a.swap(col, piv);
        for row in 0..8 {
            if row != col {
                let f = a[row][col] / a[col][col];
                let pivot_row = a[col];
                for (x, p) in a[row][col..].iter_mut().zip(&pivot_row[col..]) {
                    *x -= f * p;
                }
            }
        }
    }
    let h: Vec<f64> = (0..8).map(|i| a[i][8] / a[i][i]).collect();
    Some([h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0])
}

/// A homography (row-major) and the 4 projected pad corners.
pub type PadProjection = ([f64; 9], [(f64, f64); 4]);

/// The Sensel → undistorted-image homography and the 4 projected corners
/// (`imgpts`) for a board pose, as the capture code computes them.
pub fn pad_homography(
    k: &[f64; 9],
    board: &Board,
    rvec: [f64; 3],
    tvec: [f64; 3],
) -> Option<PadProjection> {
    let (rows, cols) = (SENSEL_SHAPE.0 as f64, SENSEL_SHAPE.1 as f64);
    let c = board.sensel_corners();
    let img = [
        project(k, rvec, tvec, c[0])?,
        project(k, rvec, tvec, c[1])?,
        project(k, rvec, tvec, c[2])?,
        project(k, rvec, tvec, c[3])?,
    ];
    let src = [(0.0, rows), (cols, rows), (cols, 0.0), (0.0, 0.0)];
    Some((homography_4(src, img)?, img))
}
