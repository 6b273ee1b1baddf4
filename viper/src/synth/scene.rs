//! A recording's scene: the pad plane's pose and homography, the surface's
//! appearance, the light, the fingertips and their presses, drawn from the
//! recording's seed.

use drivers::board::{Board, pad_homography, ray_to_board};
use drivers::camera::CameraCalibration;
use drivers::pressure::SENSEL_SHAPE;
use drivers::recording::CamParams;
use nalgebra::{Matrix3, Rotation3, Vector3};
use tensor::Rng;

use super::lens::calibration;

/// Lab (solid surfaces, the board, full labels) or wild (textures, light,
/// clutter; F/T only for training).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Domain {
    Lab,
    Wild,
}

#[derive(Clone, Copy)]
pub(super) enum Texture {
    Stripes { freq: f64, angle: f64 },
    Checks { size: f64 },
    Marble { freq: f64 },
    Wood { freq: f64, cx: f64, cy: f64 },
}

/// Per-recording scene constants.
pub(super) struct Scene {
    pub(super) domain: Domain,
    pub(super) w: usize,
    pub(super) h: usize,
    /// the camera at `w x h`
    pub(super) cal: CameraCalibration,
    /// the ChArUco board the pad is mounted on, its pose (board → camera),
    /// and whether the frames show it (lab only, as the real data)
    pub(super) board: Board,
    pub(super) pose: BoardPose,
    pub(super) show_board: bool,
    /// the pad's unit column and row axes and its normal towards the camera
    pub(super) e1: Vector3<f64>,
    pub(super) e2: Vector3<f64>,
    pub(super) n: Vector3<f64>,
    /// pad cells → ideal image pixels, as the capture tool computes it from
    /// the board pose, and the 4 projected pad corners
    pub(super) hmat: [f64; 9],
    pub(super) hinv: [f64; 9],
    pub(super) imgpts: [(f64, f64); 4],
    /// the board's brightness relative to the surface's under the light
    pub(super) board_light: f64,
    pub(super) colour: [f64; 3],
    pub(super) colour2: [f64; 3],
    pub(super) texture: Option<Texture>,
    pub(super) cast: [f64; 3],
    pub(super) brightness: f64,
    pub(super) gradient: (f64, f64),
    pub(super) shadow_dir: (f64, f64),
    pub(super) shadow_strength: f64,
    pub(super) shade_gain: f64,
    pub(super) stiffness: f64,
    /// distractors: plane position (mm), radius (mm), colour
    pub(super) clutter: Vec<(f64, f64, f64, [f64; 3])>,
    /// fingertip centres in image fractions (x of each finger, y)
    pub(super) tips: [f64; 2],
    pub(super) tip_y: f64,
    pub(super) offset: [f32; 6],
    pub(super) presses: Vec<Press>,
    pub(super) frames: usize,
    pub(super) noise_seed: u64,
}

/// A board pose: camera point = `r` · board point + `t`.
#[derive(Clone, Copy)]
pub(super) struct BoardPose {
    pub(super) r: Rotation3<f64>,
    pub(super) t: Vector3<f64>,
}

#[derive(Clone, Copy)]
pub(super) struct Press {
    pub(super) depth: f64,
    pub(super) tilt: f64,
    pub(super) shear: (f64, f64),
    pub(super) mu: f64,
}

fn rand_colour(rng: &mut Rng, lo: f64, hi: f64) -> [f64; 3] {
    std::array::from_fn(|_| lo + (hi - lo) * rng.uniform())
}

impl Scene {
    pub(super) fn new(domain: Domain, w: usize, h: usize, frames: usize, rng: &mut Rng) -> Scene {
        let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
        let aperture = u(rng, 0.16, 0.21);
        let tip_y = u(rng, 0.6, 0.66);
        let tips = [0.5 - aperture, 0.5 + aperture];
        let board = Board::angled_6x2();
        let PadPlane {
            pose,
            e1,
            e2,
            n,
            hmat,
            hinv,
            imgpts,
        } = PadPlane::place(&board, w, h, tip_y, rng);
        let lab = domain == Domain::Lab;
        let colour = if lab {
            rand_colour(rng, 0.25, 0.95)
        } else {
            rand_colour(rng, 0.1, 0.9)
        };
        let colour2 = rand_colour(rng, 0.1, 0.9);
        let texture = (!lab).then(|| Texture::draw(rng));
        let cast = if lab {
            [1.0; 3]
        } else {
            std::array::from_fn(|_| u(rng, 0.75, 1.25))
        };
        let brightness = if lab {
            u(rng, 0.9, 1.1)
        } else {
            u(rng, 0.55, 1.3)
        };
        let gradient = if lab {
            (0.0, 0.1)
        } else {
            (u(rng, -0.5, 0.5), u(rng, -0.5, 0.5))
        };
        let ang = if lab {
            u(rng, -1.85, -1.3)
        } else {
            u(rng, 0.0, std::f64::consts::TAU)
        };
        let shadow_dir = (ang.cos() * 0.006, ang.sin() * 0.006);
        let shadow_strength = if lab { 0.5 } else { u(rng, 0.25, 0.6) };
        let shade_gain = if lab { 0.8 } else { u(rng, 0.45, 0.7) };
        let stiffness = if lab {
            u(rng, 0.8, 1.4)
        } else {
            u(rng, 0.5, 2.0)
        };
        let clutter = draw_clutter(lab, rng);
        let offset = std::array::from_fn(|i| {
            (if i < 3 {
                u(rng, -5.0, 5.0)
            } else {
                u(rng, -0.3, 0.3)
            }) as f32
        });
        let presses = Press::draw_some(rng);
        let board_light = relative_light(pose.r * Vector3::z(), n);
        Scene {
            domain,
            w,
            h,
            cal: calibration(w, h),
            board,
            pose,
            show_board: lab,
            e1,
            e2,
            n,
            hmat,
            hinv,
            imgpts,
            board_light,
            colour,
            colour2,
            texture,
            cast,
            brightness,
            gradient,
            shadow_dir,
            shadow_strength,
            shade_gain,
            stiffness,
            clutter,
            tips,
            tip_y,
            offset,
            presses,
            frames,
            noise_seed: rng.next_u64(),
        }
    }

    /// Indentation (mm, negative: gap) of each finger, and the press, at frame `t`.
    pub(super) fn indentation(&self, t: usize) -> ([f64; 2], Press) {
        let np = self.presses.len();
        let phase = t as f64 / self.frames.max(1) as f64 * np as f64;
        let k = (phase.floor() as usize).min(np - 1);
        let pr = self.presses[k];
        // approach from 6 mm, press to `depth`, release: a raised cosine
        let s = 0.5 - 0.5 * (std::f64::consts::TAU * phase.fract()).cos();
        let centre = -6.0 + (6.0 + pr.depth) * s;
        ([centre + pr.tilt * s, centre - pr.tilt * s], pr)
    }

    /// The board pose as the capture tool saves it: the pad homography,
    /// Rodrigues rvec and tvec of the board, the projected pad corners and
    /// the board's marker ids.
    pub(super) fn cam_params(&self) -> CamParams {
        CamParams {
            homography: self.hmat,
            rvec: self.pose.r.scaled_axis().into(),
            tvec: self.pose.t.into(),
            imgpts: std::array::from_fn(|i| {
                let p = self.imgpts[i / 2];
                if i % 2 == 0 { p.0 } else { p.1 }
            }),
            ids: (0..self.board.markers().len() as i32).collect(),
        }
    }

    /// The camera-frame point under pad cell coordinates (column, row).
    pub(super) fn pad_point(&self, col: f64, row: f64) -> Vector3<f64> {
        self.pose.r * Vector3::from(self.board.sensel_point(col, row)) + self.pose.t
    }

    /// The board's reflectance seen along the ideal pixel (x, y), if the
    /// board is nearer than the surface there (`surface_t`: the surface's
    /// distance along the same ray, `None` beyond its horizon).
    pub(super) fn board_at(&self, x: f64, y: f64, surface_t: Option<f64>) -> Option<f64> {
        if !self.show_board {
            return None;
        }
        let (t, bx, by) = ray_to_board(&self.pose.r, &self.pose.t, &self.ray(x, y))?;
        if surface_t.is_some_and(|ts| ts < t) {
            return None;
        }
        self.board.reflectance(bx, by)
    }

    /// The surface's distance along the ray of ideal pixel (x, y), `None`
    /// beyond its horizon.
    pub(super) fn surface_t(&self, x: f64, y: f64) -> Option<f64> {
        let t = self.n.dot(&self.pad_point(0.0, 0.0)) / self.n.dot(&self.ray(x, y));
        (t > 0.0).then_some(t)
    }

    /// The viewing ray of ideal pixel (x, y), at unit depth.
    fn ray(&self, x: f64, y: f64) -> Vector3<f64> {
        let c = &self.cal;
        Vector3::new((x - c.cx) / c.fx, (y - c.cy) / c.fy, 1.0)
    }
}

/// Lambert shading of a plane with normal `nb` relative to the surface's
/// (`n`) under the lab's overhead light (from above the camera, ahead).
fn relative_light(nb: Vector3<f64>, n: Vector3<f64>) -> f64 {
    let light = Vector3::new(0.0, -1.0, -0.6).normalize();
    let lambert = |v: Vector3<f64>| 0.4 + 0.6 * v.dot(&light).abs();
    lambert(nb) / lambert(n)
}

/// The pad's pose in the camera frame, from the board's, and its homography.
struct PadPlane {
    pose: BoardPose,
    e1: Vector3<f64>,
    e2: Vector3<f64>,
    n: Vector3<f64>,
    hmat: [f64; 9],
    hinv: [f64; 9],
    imgpts: [(f64, f64); 4],
}

impl PadPlane {
    /// Tilted by 25-40° about x, a little yaw, 13-16 cm away, the pad's
    /// centre under the fingertips (at image row fraction `tip_y`); the
    /// board where its mount puts it, beyond the pad's row 0.
    fn place(board: &Board, w: usize, h: usize, tip_y: f64, rng: &mut Rng) -> PadPlane {
        let cal = calibration(w, h);
        let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
        let beta = u(rng, 25f64, 40.0).to_radians();
        let yaw = u(rng, -8f64, 8.0).to_radians();
        let e1 = Vector3::new(yaw.cos(), 0.0, yaw.sin());
        let e2 = Vector3::new(0.0, beta.sin(), -beta.cos());
        let e2 = (e2 - e1 * e1.dot(&e2)).normalize();
        let e3 = e1.cross(&e2);
        // the pad's axes in the board frame; the rotation takes them onto e1, e2
        let (rows, cols) = (SENSEL_SHAPE.0 as f64, SENSEL_SHAPE.1 as f64);
        let p0 = Vector3::from(board.sensel_point(0.0, 0.0));
        let a1 = (Vector3::from(board.sensel_point(1.0, 0.0)) - p0).normalize();
        let a2 = (Vector3::from(board.sensel_point(0.0, 1.0)) - p0).normalize();
        let r = Rotation3::from_matrix_unchecked(
            Matrix3::from_columns(&[e1, e2, e3])
                * Matrix3::from_columns(&[a1, a2, a1.cross(&a2)]).transpose(),
        );
        let zc = u(rng, 0.13, 0.16);
        // the contact row (just below the tips) on the pad's centre line
        let (uc, vc) = (
            (0.5 + u(rng, -0.03, 0.03)) * w as f64,
            (tip_y - 0.1) * h as f64,
        );
        let centre = Vector3::new((uc - cal.cx) / cal.fx, (vc - cal.cy) / cal.fy, 1.0) * zc;
        let pad_centre = board.sensel_point(cols / 2.0, rows / 2.0 - u(rng, -10.0, 10.0));
        let t = centre - r * Vector3::from(pad_centre);
        let k = [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0];
        let (hmat, imgpts) = pad_homography(&k, board, r.scaled_axis().into(), t.into())
            .expect("a pad in front of the camera");
        let hinv = crate::imageops::invert3(&hmat).expect("a plane in front of the camera");
        // towards the camera: against the rays that see it
        let n = if e3.z > 0.0 { -e3 } else { e3 };
        PadPlane {
            pose: BoardPose { r, t },
            e1,
            e2,
            n,
            hmat,
            hinv,
            imgpts,
        }
    }
}

impl Texture {
    /// One of the wild domain's procedural textures.
    fn draw(rng: &mut Rng) -> Texture {
        let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
        match rng.below(4) {
            0 => Texture::Stripes {
                freq: u(rng, 0.05, 0.3),
                angle: u(rng, 0.0, std::f64::consts::PI),
            },
            1 => Texture::Checks {
                size: u(rng, 6.0, 30.0),
            },
            2 => Texture::Marble {
                freq: u(rng, 0.03, 0.12),
            },
            _ => Texture::Wood {
                freq: u(rng, 0.1, 0.4),
                cx: u(rng, -100.0, 300.0),
                cy: u(rng, -100.0, 200.0),
            },
        }
    }
}

/// Untouched distractors on the plane: position (mm), radius (mm), colour.
fn draw_clutter(lab: bool, rng: &mut Rng) -> Vec<(f64, f64, f64, [f64; 3])> {
    let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
    let n_clutter = if lab { rng.below(3) } else { 2 + rng.below(5) };
    (0..n_clutter)
        .map(|_| {
            (
                u(rng, -60.0, 290.0),
                u(rng, -150.0, 30.0),
                u(rng, 8.0, 30.0),
                rand_colour(rng, 0.0, 1.0),
            )
        })
        .collect()
}

impl Press {
    /// A recording's 2-4 presses.
    fn draw_some(rng: &mut Rng) -> Vec<Press> {
        let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
        let n_press = 2 + rng.below(3) as usize;
        (0..n_press)
            .map(|_| Press {
                depth: u(rng, 1.0, 5.0),
                tilt: u(rng, -2.5, 2.5),
                shear: {
                    let a = u(rng, 0.0, std::f64::consts::TAU);
                    (a.cos(), a.sin())
                },
                mu: u(rng, 0.0, 0.4),
            })
            .collect()
    }
}
