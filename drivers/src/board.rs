//! The reference's ChArUco boards (docs/data.md) and
//! the pure-Rust part of the registration: marker object points in the
//! legacy (OpenCV < 4.6) layout, the Sensel rectangle in the board frame,
//! and the pad → undistorted-image homography from a board pose. Marker
//! detection and pose estimation are in `vision` (feature `opencv`).

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use crate::pressure::SENSEL_SHAPE;

/// Sensel active area (m).
pub const SENSEL_W: f64 = 0.235;
pub const SENSEL_H: f64 = 0.135;

/// White paper around a printed board's squares (m).
pub const PAPER_MARGIN: f64 = 0.008;

/// The first markers of OpenCV's `DICT_4X4_1000` in their first rotation:
/// the 4 x 4 bits row by row, most significant first, 1 white (enough for
/// the boards here: at most 7 markers).
pub const DICT_4X4_CODES: [u16; 10] = [
    0xB532, 0x0F9A, 0x332D, 0x9946, 0x549E, 0x79CD, 0x9E2E, 0xC4F2, 0xFEDA, 0xCF56,
];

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

    /// The printed sheet's reflectance at board point (x, y) (m, board
    /// frame): 0 black, 1 white. Legacy layout: black squares where
    /// `y % 2 == x % 2`, a DICT_4X4_1000 marker centred in each white one
    /// (one black border cell around its 4 x 4 bits), white paper
    /// [`PAPER_MARGIN`] wide around the squares; `None` beyond the sheet.
    pub fn reflectance(&self, bx: f64, by: f64) -> Option<f64> {
        let (s, m) = (self.square, self.marker);
        let (w, h) = (self.squares_x as f64 * s, self.squares_y as f64 * s);
        let mg = PAPER_MARGIN;
        if bx < -mg || by < -mg || bx >= w + mg || by >= h + mg {
            return None;
        }
        if bx < 0.0 || by < 0.0 || bx >= w || by >= h {
            return Some(1.0);
        }
        let (x, y) = ((bx / s) as usize, (by / s) as usize);
        if y % 2 == x % 2 {
            return Some(0.0);
        }
        // the marker's id: white squares numbered from the top row, left to right
        let whites_above: usize = (y + 1..self.squares_y)
            .map(|yy| (0..self.squares_x).filter(|&xx| yy % 2 != xx % 2).count())
            .sum();
        let id = whites_above + (0..x).filter(|&xx| y % 2 != xx % 2).count();
        let d = (s - m) / 2.0;
        let (lx, top) = (bx - (x as f64 * s + d), (y as f64 * s + d + m) - by);
        if lx < 0.0 || top < 0.0 || lx >= m || top >= m {
            return Some(1.0);
        }
        let (col, row) = ((lx / m * 6.0) as usize, (top / m * 6.0) as usize);
        if col == 0 || row == 0 || col >= 5 || row >= 5 {
            return Some(0.0); // the marker's black border
        }
        let code = DICT_4X4_CODES.get(id).copied()?;
        let bit = 15 - ((row - 1) * 4 + (col - 1));
        Some(((code >> bit) & 1) as f64)
    }

    /// The row vector times `R_x(phi)`: `(x, y c + z s, -y s + z c)`.
    fn tilt(&self, q: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.phi_deg.to_radians().sin_cos();
        [q[0], q[1] * c + q[2] * s, -q[1] * s + q[2] * c]
    }
}

/// Pinhole projection without distortion (`projectPoints` with zero
/// coefficients): into the undistorted image, which keeps `K`.
pub fn project(k: &[f64; 9], rvec: [f64; 3], tvec: [f64; 3], p: [f64; 3]) -> Option<(f64, f64)> {
    let x =
        Rotation3::from_scaled_axis(Vector3::from(rvec)) * Vector3::from(p) + Vector3::from(tvec);
    if x.z <= 0.0 {
        return None; // behind the camera
    }
    let h = Matrix3::from_row_slice(k) * x;
    Some((h.x / h.z, h.y / h.z))
}

/// The homography (row-major, `h33 = 1`) taking 4 source points to 4
/// destination points (the exact DLT `findHomography` gives for 4 points);
/// `None` when three of either set are collinear.
pub fn homography_4(src: [(f64, f64); 4], dst: [(f64, f64); 4]) -> Option<[f64; 9]> {
    // unknowns h11..h32; two equations per correspondence
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for (i, (&(x, y), &(u, v))) in src.iter().zip(&dst).enumerate() {
        let rows = [
            ([x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y], u),
            ([0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y], v),
        ];
        for (k, (row, rhs)) in rows.into_iter().enumerate() {
            a.row_mut(2 * i + k).copy_from_slice(&row);
            b[2 * i + k] = rhs;
        }
    }
    let lu = a.full_piv_lu();
    // a collinear triple leaves a (numerically) zero pivot
    let pivots = lu.u().diagonal().abs();
    if pivots.min() <= 1e-12 * pivots.max() {
        return None;
    }
    let h = lu.solve(&b)?;
    Some([h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0])
}

/// Where the camera ray through the origin with direction `ray` meets the
/// plane of a board at pose (`r`, `t`: camera point = r · board point + t):
/// the distance along the ray (in units of `ray`) and the board-frame
/// point (x, y). `None` when the plane is behind the camera or edge-on.
pub fn ray_to_board(
    r: &Rotation3<f64>,
    t: &Vector3<f64>,
    ray: &Vector3<f64>,
) -> Option<(f64, f64, f64)> {
    let n = r * Vector3::z(); // the board's normal in the camera frame
    let d = n.dot(t) / n.dot(ray);
    if !(d > 0.0 && d.is_finite()) {
        return None;
    }
    let q = r.inverse() * (ray * d - t);
    Some((d, q.x, q.y))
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

/// A raw (distorted) BGR view of a board at a known pose, for tests of
/// the registration: every pixel is traced back through the lens model to
/// the board plane and shaded from the legacy layout ([`Board::reflectance`]),
/// 4x4 supersampled.
#[cfg(feature = "test-support")]
pub fn render_board_view(
    cal: &crate::camera::CameraCalibration,
    board: &Board,
    rvec: [f64; 3],
    tvec: [f64; 3],
    width: u32,
    height: u32,
) -> Vec<u8> {
    let (r, t) = (
        Rotation3::from_scaled_axis(Vector3::from(rvec)),
        Vector3::from(tvec),
    );
    // white paper beyond the sheet, as on a printed board on a white desk
    let shade = |ray: Vector3<f64>| {
        let (bx, by) = ray_to_board(&r, &t, &ray).map_or((-1.0, -1.0), |(_, x, y)| (x, y));
        255.0 * board.reflectance(bx, by).unwrap_or(1.0)
    };
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            let mut acc = 0.0;
            for sy in 0..4 {
                for sx in 0..4 {
                    let (pu, pv) = (
                        u as f64 + (sx as f64 - 1.5) / 4.0,
                        v as f64 + (sy as f64 - 1.5) / 4.0,
                    );
                    let (uu, vv) = cal.undistort_pixel(pu, pv);
                    acc += shade(Vector3::new(
                        (uu - cal.cx) / cal.fx,
                        (vv - cal.cy) / cal.fy,
                        1.0,
                    ));
                }
            }
            let g = (acc / 16.0).round() as u8;
            out[(v * w + u) * 3..][..3].fill(g);
        }
    }
    out
}
