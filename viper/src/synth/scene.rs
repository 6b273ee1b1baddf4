//! A recording's scene: the pad plane's pose and homography, the surface's
//! appearance, the light, the fingertips and their presses, drawn from the
//! recording's seed.

use drivers::pressure::{PIXEL_PITCH_M, SENSEL_SHAPE};
use drivers::recording::CamParams;
use tensor::Rng;

use super::geometry::{V3, add, cross, dot, rodrigues, scale, sub};
use super::{Domain, calibration};
use crate::imageops::apply_h;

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
    /// pad plane: origin (cell 0,0), in-plane axes, normal towards the camera
    pub(super) o: V3,
    pub(super) e1: V3,
    pub(super) e2: V3,
    pub(super) n: V3,
    /// pad cells → ideal image pixels
    pub(super) hmat: [f64; 9],
    pub(super) hinv: [f64; 9],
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
        let PadPlane {
            o,
            e1,
            e2,
            n,
            hmat,
            hinv,
        } = PadPlane::place(w, h, tip_y, rng);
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
        Scene {
            domain,
            w,
            h,
            o,
            e1,
            e2,
            n,
            hmat,
            hinv,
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

    pub(super) fn cam_params(&self) -> CamParams {
        let (rows, cols) = SENSEL_SHAPE;
        let corners = [
            (0.0, 0.0),
            (cols as f64, 0.0),
            (cols as f64, rows as f64),
            (0.0, rows as f64),
        ];
        let mut imgpts = [0.0; 8];
        for (k, &(a, b)) in corners.iter().enumerate() {
            let (x, y) = apply_h(&self.hmat, a, b);
            imgpts[2 * k] = x;
            imgpts[2 * k + 1] = y;
        }
        CamParams {
            homography: self.hmat,
            rvec: rodrigues([self.e1, self.e2, scale(self.n, -1.0)]),
            tvec: self.o,
            imgpts,
            ids: (0..6).collect(),
        }
    }
}

/// The pad's plane in the camera frame, and its homography.
struct PadPlane {
    o: V3,
    e1: V3,
    e2: V3,
    n: V3,
    hmat: [f64; 9],
    hinv: [f64; 9],
}

impl PadPlane {
    /// Tilted by 25-40° about x, a little yaw, 13-16 cm away, the pad's
    /// centre under the fingertips (at image row fraction `tip_y`).
    fn place(w: usize, h: usize, tip_y: f64, rng: &mut Rng) -> PadPlane {
        let cal = calibration(w, h);
        let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
        let beta = u(rng, 25f64, 40.0).to_radians();
        let yaw = u(rng, -8f64, 8.0).to_radians();
        let e1 = [yaw.cos(), 0.0, yaw.sin()];
        let e2 = [0.0, beta.sin(), -beta.cos()];
        let e2 = sub(e2, scale(e1, dot(e1, e2)));
        let e2 = scale(e2, 1.0 / dot(e2, e2).sqrt());
        let mut n = cross(e1, e2);
        if n[2] > 0.0 {
            n = scale(n, -1.0); // towards the camera
        }
        let zc = u(rng, 0.13, 0.16);
        // the contact row (just below the tips) on the pad's centre line
        let (uc, vc) = (
            (0.5 + u(rng, -0.03, 0.03)) * w as f64,
            (tip_y - 0.1) * h as f64,
        );
        let ray = [(uc - cal.cx) / cal.fx, (vc - cal.cy) / cal.fy, 1.0];
        let centre = scale(ray, zc);
        let (rows, cols) = SENSEL_SHAPE;
        let p = PIXEL_PITCH_M;
        let o = sub(
            centre,
            add(
                scale(e1, p * cols as f64 / 2.0),
                scale(e2, p * rows as f64 / 2.0 - p * u(rng, -10.0, 10.0)),
            ),
        );
        let kmul = |v: V3| {
            [
                cal.fx * v[0] + cal.cx * v[2],
                cal.fy * v[1] + cal.cy * v[2],
                v[2],
            ]
        };
        let (c1, c2, c3) = (kmul(scale(e1, p)), kmul(scale(e2, p)), kmul(o));
        let hmat = [
            c1[0], c2[0], c3[0], c1[1], c2[1], c3[1], c1[2], c2[2], c3[2],
        ];
        let hinv = crate::imageops::invert3(&hmat).expect("a plane in front of the camera");
        PadPlane {
            o,
            e1,
            e2,
            n,
            hmat,
            hinv,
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
