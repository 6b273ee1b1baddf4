//! The built-in synthetic data: recordings of a two-finger gripper pressing
//! on surfaces, written in the reference's recording layout so the same
//! reader serves synthetic and real data.
//!
//! # Generative model
//! The camera rides on the wrist (as ViPER's), so the fingertips sit at
//! nearly fixed image positions and the world moves. Camera frame: x right,
//! y down, z forward; pinhole intrinsics of the authors' `uc684` camera
//! (scaled to the image size) and its Brown–Conrady distortion.
//! * **Surface**: a plane carrying the pressure pad (185 x 105 cells of
//!   1.25 mm), tilted 25-40° towards the camera, placed per recording so
//!   the pad lies under the fingertips. Its image is a true perspective
//!   view: the pad→image homography is `K [p·e1, p·e2, O]`, saved in
//!   `cam_params/*.npz` with the pose (rvec, tvec) and projected corners.
//! * **Contact**: each fingertip's indentation δ (mm) follows a press
//!   trajectory per recording (approach, press, release; per-press tilt
//!   between the fingers). A pressed tip makes a Hertz-like patch in the
//!   image: an ellipse with semi-axes ∝ √δ and pressure
//!   `p0 √(1 - r²)`, `p0 ∝ stiffness · √δ` (kPa).
//! * **Labels**: the pad's cells sample that pressure (as the Sensel would)
//!   and are saved as counts. The normal force of each finger is the
//!   integral of pressure over the cells (kPa × 1.5625 mm²), along the
//!   surface normal; shear is `μ N` in the plane; torques are the moments
//!   `r × F` of each finger's force about the sensor origin (50 mm ahead of
//!   the camera, on the wrist), `r` the 3-D contact point (ray ∩ plane). F/T files hold
//!   that wrench plus the recording's offset and sensor noise.
//! * **Image cues**: the pressed surface darkens with pressure (an
//!   indentation), a bright rim bulges around it; the tip's rubber pad
//!   flattens and widens with δ; shear displaces the pad; each finger casts
//!   a shadow whose offset from the finger grows with its height above the
//!   surface (so the gap is visible before contact); finger bodies occlude
//!   the surface; image noise and JPEG compression.
//! * **Domains**: *lab* — plain solid-colour surfaces, the pad outline
//!   faintly visible, overhead light, a few untouched distractors, full
//!   labels. *Wild* — procedural textures (stripes, checks, marble, wood)
//!   drawn in plane coordinates, random light direction and strength,
//!   colour casts, brightness gradients, clutter, weaker indentation
//!   shading and varying stiffness; training recordings keep F/T only
//!   (zero Sensel frames, no pose), test recordings keep full labels.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use drivers::camera::CameraCalibration;
use drivers::pressure::{PIXEL_PITCH_M, SENSEL_SHAPE, cell_force_n, counts_to_kpa};
use drivers::recording::{CamParams, FrameRecord, RecordingWriter};
use rayon::prelude::*;
use tensor::Rng;

use crate::imageops::apply_h;

/// The authors' `uc684` intrinsics at 640 x 480 (`calibration_data.npz`).
pub const UC684: CameraCalibration = CameraCalibration {
    fx: 347.360511624918,
    fy: 348.1418915919132,
    cx: 332.31182030160704,
    cy: 244.31440154749117,
    dist: [
        -0.31871189763716096,
        0.118669107218875,
        -0.0006858728630953806,
        0.00012234360828688803,
        -0.021080262697008238,
    ],
};

/// Folders of the reference's `data/` tree that the generator fills.
pub const LAB_TRAIN: &str = "train/solid";
pub const WILD_TRAIN: &str = "weak_train";
pub const LAB_TEST: &str = "final_test_DONT_TOUCH";
pub const WILD_TEST: &str = "final_weak_test_DONT_TOUCH";
pub const CALIBRATION: &str = "calibration_data.npz";

#[derive(Clone, Debug)]
pub struct SynthOptions {
    pub width: usize,
    pub height: usize,
    pub frames_per_recording: usize,
    /// recordings in lab train, wild train, lab test, wild test
    pub recordings: [usize; 4],
    pub seed: u64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            width: 640,
            height: 480,
            frames_per_recording: 50,
            recordings: [16, 16, 4, 8],
            seed: 0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Domain {
    Lab,
    Wild,
}

/// What one split holds.
#[derive(Clone, Debug)]
pub struct SplitSummary {
    pub folder: String,
    pub recordings: usize,
    pub frames: usize,
    pub contact_frames: usize,
}

/// The camera of the synthetic data at `width x height`.
pub fn calibration(width: usize, height: usize) -> CameraCalibration {
    let (sx, sy) = (width as f64 / 640.0, height as f64 / 480.0);
    CameraCalibration {
        fx: UC684.fx * sx,
        fy: UC684.fy * sy,
        cx: UC684.cx * sx,
        cy: UC684.cy * sy,
        dist: UC684.dist,
    }
}

type V3 = [f64; 3];
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Rodrigues vector of a rotation matrix given by its columns.
fn rodrigues(c: [V3; 3]) -> V3 {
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

#[derive(Clone, Copy)]
enum Texture {
    Stripes { freq: f64, angle: f64 },
    Checks { size: f64 },
    Marble { freq: f64 },
    Wood { freq: f64, cx: f64, cy: f64 },
}

/// Per-recording scene constants.
struct Scene {
    domain: Domain,
    w: usize,
    h: usize,
    /// pad plane: origin (cell 0,0), in-plane axes, normal towards the camera
    o: V3,
    e1: V3,
    e2: V3,
    n: V3,
    /// pad cells → ideal image pixels
    hmat: [f64; 9],
    hinv: [f64; 9],
    colour: [f64; 3],
    colour2: [f64; 3],
    texture: Option<Texture>,
    cast: [f64; 3],
    brightness: f64,
    gradient: (f64, f64),
    shadow_dir: (f64, f64),
    shadow_strength: f64,
    shade_gain: f64,
    stiffness: f64,
    /// distractors: plane position (mm), radius (mm), colour
    clutter: Vec<(f64, f64, f64, [f64; 3])>,
    /// fingertip centres in image fractions (x of each finger, y)
    tips: [f64; 2],
    tip_y: f64,
    offset: [f32; 6],
    presses: Vec<Press>,
    frames: usize,
    noise_seed: u64,
}

#[derive(Clone, Copy)]
struct Press {
    depth: f64,
    tilt: f64,
    shear: (f64, f64),
    mu: f64,
}

fn rand_colour(rng: &mut Rng, lo: f64, hi: f64) -> [f64; 3] {
    std::array::from_fn(|_| lo + (hi - lo) * rng.uniform())
}

impl Scene {
    fn new(domain: Domain, w: usize, h: usize, frames: usize, rng: &mut Rng) -> Scene {
        let cal = calibration(w, h);
        let u = |rng: &mut Rng, a: f64, b: f64| a + (b - a) * rng.uniform();
        let aperture = u(rng, 0.16, 0.21);
        let tip_y = u(rng, 0.6, 0.66);
        let tips = [0.5 - aperture, 0.5 + aperture];
        // the plane: tilted by beta about x, a little yaw, pad centre under the tips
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
        let lab = domain == Domain::Lab;
        let colour = if lab {
            rand_colour(rng, 0.25, 0.95)
        } else {
            rand_colour(rng, 0.1, 0.9)
        };
        let colour2 = rand_colour(rng, 0.1, 0.9);
        let texture = if lab {
            None
        } else {
            Some(match rng.below(4) {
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
            })
        };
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
        let n_clutter = if lab { rng.below(3) } else { 2 + rng.below(5) };
        let clutter = (0..n_clutter)
            .map(|_| {
                (
                    u(rng, -60.0, 290.0),
                    u(rng, -150.0, 30.0),
                    u(rng, 8.0, 30.0),
                    rand_colour(rng, 0.0, 1.0),
                )
            })
            .collect();
        let offset = std::array::from_fn(|i| {
            (if i < 3 {
                u(rng, -5.0, 5.0)
            } else {
                u(rng, -0.3, 0.3)
            }) as f32
        });
        let n_press = 2 + rng.below(3) as usize;
        let presses = (0..n_press)
            .map(|_| Press {
                depth: u(rng, 1.0, 5.0),
                tilt: u(rng, -2.5, 2.5),
                shear: {
                    let a = u(rng, 0.0, std::f64::consts::TAU);
                    (a.cos(), a.sin())
                },
                mu: u(rng, 0.0, 0.4),
            })
            .collect();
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
    fn indentation(&self, t: usize) -> ([f64; 2], Press) {
        let np = self.presses.len();
        let phase = t as f64 / self.frames.max(1) as f64 * np as f64;
        let k = (phase.floor() as usize).min(np - 1);
        let pr = self.presses[k];
        // approach from 6 mm, press to `depth`, release: a raised cosine
        let s = 0.5 - 0.5 * (std::f64::consts::TAU * phase.fract()).cos();
        let centre = -6.0 + (6.0 + pr.depth) * s;
        ([centre + pr.tilt * s, centre - pr.tilt * s], pr)
    }
}

/// A fingertip's contact at one frame (image pixels).
struct Contact {
    cx: f64,
    cy: f64,
    a: f64,
    b: f64,
    p0: f64,
}

impl Contact {
    fn pressure(&self, x: f64, y: f64) -> f64 {
        let r2 = ((x - self.cx) / self.a).powi(2) + ((y - self.cy) / self.b).powi(2);
        if r2 >= 1.0 {
            0.0
        } else {
            self.p0 * (1.0 - r2).sqrt()
        }
    }
}

/// A fingertip's rubber pad in the image: centre x, y, radii x, y, and
/// how far its far edge is flattened.
type Pad = (f64, f64, f64, f64, f64);

/// One rendered frame with its labels.
struct Frame {
    bgr: Vec<u8>,
    /// 105 x 185 counts
    sensel: Vec<f64>,
    /// offset-free wrench
    wrench: [f64; 6],
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Cheap smooth value noise for the marble and wood textures.
fn noise(x: f64, y: f64) -> f64 {
    (x * 0.071 + (y * 0.043).sin() * 2.0).sin() * 0.5
        + (y * 0.053 + (x * 0.031).cos() * 3.0).sin() * 0.3
        + ((x + y) * 0.11).sin() * 0.2
}

impl Scene {
    fn render(&self, t: usize, distort: &[(f32, f32)]) -> Frame {
        let (delta, press) = self.indentation(t);
        self.render_pressed(delta, press, t as u64, distort)
    }

    /// The frame with the fingertips `delta` mm into the surface (negative:
    /// above it); `noise_key` seeds the sensor noise.
    fn render_pressed(
        &self,
        delta: [f64; 2],
        press: Press,
        noise_key: u64,
        distort: &[(f32, f32)],
    ) -> Frame {
        let (contacts, pads) = self.contacts(delta, press);
        let (sensel, wrench) = self.sensel_and_wrench(&contacts, press);
        let ideal = self.ideal_image(&contacts, &pads, delta);
        let mut rng = Rng::new(self.noise_seed ^ noise_key.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        Frame {
            bgr: self.through_lens(&ideal, distort, &mut rng),
            sensel,
            wrench,
        }
    }

    /// The fingertips' contact patches and their pads in the image
    /// (centre x, y, radii x, y, flattening).
    fn contacts(&self, delta: [f64; 2], press: Press) -> (Vec<Contact>, [Pad; 2]) {
        let (w, h) = (self.w as f64, self.h as f64);
        let mut contacts = Vec::new();
        let mut pads = [(0.0, 0.0, 0.0, 0.0, 0.0); 2];
        for f in 0..2 {
            let d = delta[f].max(0.0);
            let shear_n = press.mu * self.stiffness * d.sqrt() * 10.0;
            let (dx, dy) = (
                (press.shear.0 * shear_n * 0.003).clamp(-0.04, 0.04),
                (press.shear.1 * shear_n * 0.002).clamp(-0.03, 0.03),
            );
            let px = (self.tips[f] + dx) * w;
            let py = (self.tip_y + dy) * h;
            let rx = 0.12 * w * (1.0 + 0.03 * d);
            let ry = 0.07 * h;
            let flat = 0.006 * h * d;
            pads[f] = (px, py, rx, ry, flat);
            if d > 0.0 {
                contacts.push(Contact {
                    cx: px,
                    // the tip's far edge touches the surface, beyond the pad as seen
                    cy: py - ry + flat - 0.03 * h * d.sqrt(),
                    a: 0.07 * w * d.sqrt(),
                    b: 0.05 * h * d.sqrt(),
                    p0: 4.0 * self.stiffness * d.sqrt(),
                });
            }
        }
        (contacts, pads)
    }

    /// The pad's cells sample the pressure: the Sensel frame (counts) and
    /// the offset-free wrench of the patches.
    fn sensel_and_wrench(&self, contacts: &[Contact], press: Press) -> (Vec<f64>, [f64; 6]) {
        let (rows, cols) = SENSEL_SHAPE;
        let mut sensel = vec![0.0; rows * cols];
        let mut wrench = [0.0; 6];
        let origin = [0.0, 0.0, 0.05];
        for c in contacts {
            let mut normal = 0.0;
            let (mut mx, mut my, mut mw) = (0.0, 0.0, 0.0);
            for r in 0..rows {
                for col in 0..cols {
                    let (x, y) = apply_h(&self.hmat, col as f64 + 0.5, r as f64 + 0.5);
                    let p = c.pressure(x, y);
                    if p > 0.0 {
                        sensel[r * cols + col] += p / counts_to_kpa(1.0);
                        let f = cell_force_n(p);
                        normal += f;
                        mx += f * (col as f64 + 0.5);
                        my += f * (r as f64 + 0.5);
                        mw += f;
                    }
                }
            }
            if mw == 0.0 {
                continue; // the patch fell outside the pad
            }
            let p = PIXEL_PITCH_M;
            let point = add(
                self.o,
                add(scale(self.e1, p * mx / mw), scale(self.e2, p * my / mw)),
            );
            let shear = scale(
                add(scale(self.e1, press.shear.0), scale(self.e2, press.shear.1)),
                press.mu * normal,
            );
            let force = add(scale(self.n, normal), shear);
            let torque = cross(sub(point, origin), force);
            for i in 0..3 {
                wrench[i] += force[i];
                wrench[3 + i] += torque[i];
            }
        }
        (sensel, wrench)
    }

    /// The ideal (undistorted) image, RGB in [0, 1].
    fn ideal_image(&self, contacts: &[Contact], pads: &[Pad; 2], delta: [f64; 2]) -> Vec<[f64; 3]> {
        let (w, h) = (self.w as f64, self.h as f64);
        let (rows, cols) = SENSEL_SHAPE;
        let pressure = |x: f64, y: f64| contacts.iter().map(|c| c.pressure(x, y)).sum::<f64>();
        let lab = self.domain == Domain::Lab;
        let pad_quad = [
            apply_h(&self.hmat, 0.0, 0.0),
            apply_h(&self.hmat, cols as f64, 0.0),
            apply_h(&self.hmat, cols as f64, rows as f64),
            apply_h(&self.hmat, 0.0, rows as f64),
        ];
        let inside_quad = |x: f64, y: f64| {
            (0..4).all(|i| {
                let (a, b) = (pad_quad[i], pad_quad[(i + 1) % 4]);
                (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0) >= 0.0
            })
        };
        let (iw, ih) = (self.w, self.h);
        let mut ideal = vec![[0f64; 3]; iw * ih];
        ideal.par_chunks_mut(iw).enumerate().for_each(|(v, row)| {
            for (u, out) in row.iter_mut().enumerate() {
                let (x, y) = (u as f64 + 0.5, v as f64 + 0.5);
                let hw = self.hinv[6] * x + self.hinv[7] * y + self.hinv[8];
                let mut c = if hw <= 0.0 {
                    [0.55, 0.55, 0.6] // beyond the horizon: a wall
                } else {
                    let (sx, sy) = apply_h(&self.hinv, x, y);
                    let (mx, my) = (sx * 1.25, sy * 1.25); // plane mm
                    let mut c = match self.texture {
                        None => self.colour,
                        Some(tex) => {
                            let t = match tex {
                                Texture::Stripes { freq, angle } => {
                                    0.5 + 0.5 * ((mx * angle.cos() + my * angle.sin()) * freq).sin()
                                }
                                Texture::Checks { size } => {
                                    (((mx / size).floor() + (my / size).floor()) as i64)
                                        .rem_euclid(2) as f64
                                }
                                Texture::Marble { freq } => {
                                    0.5 + 0.5 * ((mx + 40.0 * noise(mx, my)) * freq).sin()
                                }
                                Texture::Wood { freq, cx, cy } => {
                                    let r = ((mx - cx).powi(2) + (my - cy).powi(2)).sqrt();
                                    0.5 + 0.5 * ((r + 6.0 * noise(mx, my)) * freq).sin()
                                }
                            };
                            std::array::from_fn(|i| {
                                self.colour[i] * (1.0 - t) + self.colour2[i] * t
                            })
                        }
                    };
                    if lab && inside_quad(x, y) {
                        c = c.map(|v| v * 0.93);
                    }
                    for &(cxm, cym, r, col) in &self.clutter {
                        let d = ((mx - cxm).powi(2) + (my - cym).powi(2)).sqrt();
                        if d < r {
                            c = col;
                        }
                    }
                    c
                };
                // indentation: darker with pressure, a bright bulging rim
                let p = pressure(x, y);
                let mut rim = 0.0f64;
                for ct in contacts {
                    let r2 = ((x - ct.cx) / (ct.a * 1.25)).powi(2)
                        + ((y - ct.cy) / (ct.b * 1.25)).powi(2);
                    if r2 < 1.0 {
                        rim = rim.max(smoothstep(0.6, 0.8, r2) * (1.0 - smoothstep(0.9, 1.0, r2)));
                    }
                }
                let shade = 1.0 - self.shade_gain * (p / 30.0).min(1.0).sqrt();
                c = c.map(|v| (v * shade + 0.25 * self.shade_gain * rim).min(1.0));
                // shadows of the fingertips, offset by their height above the surface
                for (f, &(px, py, rx, ry, _)) in pads.iter().enumerate() {
                    let gap = (-delta[f]).max(0.0) + 2.0;
                    let (sx, sy) = (
                        px + self.shadow_dir.0 * gap * w,
                        py + self.shadow_dir.1 * gap * h + 0.3 * ry,
                    );
                    let r2 = ((x - sx) / (rx * 1.05)).powi(2) + ((y - sy) / (ry * 1.1)).powi(2);
                    let s = 1.0 - smoothstep(0.7, 1.3, r2);
                    c = c.map(|v| v * (1.0 - self.shadow_strength * s));
                }
                // lighting
                let g = self.brightness
                    * (1.0 + self.gradient.0 * (x / w - 0.5) + self.gradient.1 * (y / h - 0.5));
                c = std::array::from_fn(|i| c[i] * g * self.cast[i]);
                // finger bodies (from the bottom edge up to the tips) and rubber pads
                for &(px, py, rx, ry, flat) in pads {
                    let fy = y / h;
                    let body_half =
                        0.5 * rx * (0.7 + 0.6 * ((fy - py / h) / (1.0 - py / h)).max(0.0));
                    if y > py && (x - px).abs() < body_half {
                        let edge = 1.0 - ((x - px).abs() / body_half).powi(2);
                        c = [0.32 + 0.15 * edge; 3].map(|v| v * (0.8 + 0.2 * self.brightness));
                    }
                    let r2 = ((x - px) / rx).powi(2) + ((y - py) / ry).powi(2);
                    if r2 < 1.0 && y > py - ry + flat {
                        let hl = (1.0 - r2).sqrt();
                        c = [0.1 + 0.12 * hl, 0.1 + 0.12 * hl, 0.12 + 0.14 * hl];
                    }
                }
                *out = c;
            }
        });
        ideal
    }

    /// The camera's distortion and sensor noise: each raw pixel sees the
    /// ideal image at its undistorted position; BGR bytes.
    fn through_lens(&self, ideal: &[[f64; 3]], distort: &[(f32, f32)], rng: &mut Rng) -> Vec<u8> {
        let (w, h) = (self.w as f64, self.h as f64);
        let (iw, ih) = (self.w, self.h);
        let mut bgr = vec![0u8; iw * ih * 3];
        for (i, &(ux, uy)) in distort.iter().enumerate() {
            let (x, y) = (ux as f64 - 0.5, uy as f64 - 0.5);
            if x < -0.5 || y < -0.5 || x > w - 0.5 || y > h - 0.5 {
                continue;
            }
            let (x0, y0) = (x.floor().max(0.0) as usize, y.floor().max(0.0) as usize);
            let (x1, y1) = ((x0 + 1).min(iw - 1), (y0 + 1).min(ih - 1));
            let (fx, fy) = (
                (x - x0 as f64).clamp(0.0, 1.0),
                (y - y0 as f64).clamp(0.0, 1.0),
            );
            for ch in 0..3 {
                let v = (ideal[y0 * iw + x0][ch] * (1.0 - fx) + ideal[y0 * iw + x1][ch] * fx)
                    * (1.0 - fy)
                    + (ideal[y1 * iw + x0][ch] * (1.0 - fx) + ideal[y1 * iw + x1][ch] * fx) * fy;
                let v = v + 0.01 * rng.normal();
                // BGR bytes
                bgr[i * 3 + 2 - ch] = (v * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
        bgr
    }

    fn cam_params(&self) -> CamParams {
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

/// The raw-pixel → ideal-pixel map of the camera's distortion.
/// A lab scene rendered at any indentation of its fingertips: the camera
/// of the simulated robot demo (`viper demo --simulate`), and the
/// recording a network for it is trained on.
pub struct LiveScene {
    scene: Scene,
    distort: Vec<(f32, f32)>,
}

impl LiveScene {
    /// The scene of `seed` (a lab scene as the generator's) at `width x height`.
    pub fn new(width: usize, height: usize, seed: u64) -> LiveScene {
        let mut rng = Rng::new(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ 0x4C49_5645);
        let scene = Scene::new(Domain::Lab, width, height, 1, &mut rng);
        let distort = distortion_map(&calibration(width, height), width, height);
        LiveScene { scene, distort }
    }

    pub fn calibration(&self) -> CameraCalibration {
        calibration(self.scene.w, self.scene.h)
    }

    pub fn size(&self) -> (usize, usize) {
        (self.scene.w, self.scene.h)
    }

    /// The raw (distorted) BGR frame and the offset-free wrench with both
    /// fingertips `depth_mm` into the surface (negative: above it);
    /// `noise_key` seeds the sensor noise.
    pub fn frame(&self, depth_mm: f64, noise_key: u64) -> (Vec<u8>, [f64; 6]) {
        let fr = self.pressed(depth_mm, noise_key);
        (fr.bgr, fr.wrench)
    }

    fn pressed(&self, depth_mm: f64, noise_key: u64) -> Frame {
        let press = self.scene.presses[0];
        self.scene
            .render_pressed([depth_mm; 2], press, noise_key, &self.distort)
    }

    /// A fully labelled recording under `dir`, a frame per depth (mm).
    pub fn write_recording(&self, dir: &Path, depths: &[f64]) -> Result<()> {
        let mut writer = RecordingWriter::create(dir, "live", self.scene.offset)?;
        let params = self.scene.cam_params();
        for (t, &d) in depths.iter().enumerate() {
            let fr = self.pressed(d, t as u64);
            let ms = 1_700_000_000_000 + 40 * t as u64;
            write_frame(&mut writer, &self.scene, &fr, t, ms, Some(&params))?;
        }
        Ok(())
    }
}

/// Writes one rendered frame: the image, the F/T reading (the wrench plus
/// sensor noise and the recording's offset), the robot state, and with
/// `params` (labelled frames) the Sensel frame and the board pose; without,
/// an empty pad and no pose.
fn write_frame(
    writer: &mut RecordingWriter,
    scene: &Scene,
    fr: &Frame,
    t: usize,
    ms: u64,
    params: Option<&CamParams>,
) -> Result<()> {
    let zeros = vec![0.0; SENSEL_SHAPE.0 * SENSEL_SHAPE.1];
    let mut nrng = Rng::new(scene.noise_seed.wrapping_add(t as u64 * 7919));
    let ft: [f32; 6] = std::array::from_fn(|i| {
        let sd = if i < 3 { 0.05 } else { 0.002 };
        (fr.wrench[i] + sd * nrng.normal()) as f32 + scene.offset[i]
    });
    let state: std::collections::BTreeMap<String, f64> = [
        (
            "gripper".to_string(),
            100.0 * (scene.tips[1] - scene.tips[0]),
        ),
        ("x".to_string(), 0.0),
        ("lift_effort".to_string(), 0.0),
    ]
    .into_iter()
    .collect();
    writer.write(&FrameRecord {
        bgr: &fr.bgr,
        width: scene.w as u32,
        height: scene.h as u32,
        t_cam_ms: ms,
        ft,
        t_ft_ms: ms + 3,
        state: Some(Some(state)),
        sensel: if params.is_some() { &fr.sensel } else { &zeros },
        t_sensel_ms: ms + 5,
        cam_params: params,
        t_cam_params_ms: ms + 8,
    })?;
    Ok(())
}

fn distortion_map(cal: &CameraCalibration, w: usize, h: usize) -> Vec<(f32, f32)> {
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (u, v) = cal.undistort_pixel((i % w) as f64, (i / w) as f64);
            (u as f32 + 0.5, v as f32 + 0.5)
        })
        .collect()
}

/// Creates `root`, which must be empty or absent.
fn new_root(root: &Path) -> Result<()> {
    if root.exists()
        && std::fs::read_dir(root)
            .with_context(|| format!("{}: cannot list", root.display()))?
            .next()
            .is_some()
    {
        bail!(
            "{}: exists and is not empty; choose a new folder for the synthetic data",
            root.display()
        );
    }
    std::fs::create_dir_all(root).with_context(|| format!("{}: cannot create", root.display()))
}

/// The training data of the simulated demo's scene (`LiveScene` of `seed`):
/// `frames` labelled frames with the fingertips from 6 mm above the surface
/// to 6 mm into it, in the lab train folder, and as many between them in
/// the lab test folder, with the camera's calibration.
pub fn generate_live(
    root: &Path,
    width: usize,
    height: usize,
    frames: usize,
    seed: u64,
) -> Result<()> {
    if width < 32 || height < 32 || frames < 2 {
        bail!("live scene {width}x{height}, {frames} frames: expected at least 32x32 and 2 frames");
    }
    new_root(root)?;
    let scene = LiveScene::new(width, height, seed);
    drivers::recording::write_atomic(&root.join(CALIBRATION), &scene.calibration().to_npz())?;
    let step = 12.0 / (frames - 1) as f64;
    let depths: Vec<f64> = (0..frames).map(|k| -6.0 + step * k as f64).collect();
    scene.write_recording(&root.join(LAB_TRAIN), &depths)?;
    let between: Vec<f64> = depths[1..].iter().map(|d| d - step / 2.0).collect();
    scene.write_recording(&root.join(LAB_TEST), &between)
}

/// Writes the synthetic data set under `root` (which must be empty or
/// absent). `progress` is called once per finished recording.
pub fn generate(
    root: &Path,
    opts: &SynthOptions,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SplitSummary>> {
    if opts.width < 32 || opts.height < 32 {
        bail!(
            "image size {}x{}: expected at least 32x32",
            opts.width,
            opts.height
        );
    }
    if opts.frames_per_recording == 0 {
        bail!("frames per recording: expected at least 1");
    }
    new_root(root)?;
    let cal = calibration(opts.width, opts.height);
    drivers::recording::write_atomic(&root.join(CALIBRATION), &cal.to_npz())?;
    let distort = distortion_map(&cal, opts.width, opts.height);
    let splits = [
        (LAB_TRAIN, Domain::Lab, true, "lab"),
        (WILD_TRAIN, Domain::Wild, false, "wild"),
        (LAB_TEST, Domain::Lab, true, "lab"),
        (WILD_TEST, Domain::Wild, true, "wild"),
    ];
    let mut summaries = Vec::new();
    for (si, &(folder, domain, labelled, prefix)) in splits.iter().enumerate() {
        let dir: PathBuf = root.join(folder);
        let mut jobs = Vec::new();
        for k in 0..opts.recordings[si] {
            let mut rng = Rng::new(
                opts.seed
                    .wrapping_mul(0x2545_F491_4F6C_DD1D)
                    .wrapping_add((si as u64) << 32 | k as u64),
            );
            let scene = Scene::new(
                domain,
                opts.width,
                opts.height,
                opts.frames_per_recording,
                &mut rng,
            );
            let writer = RecordingWriter::create(&dir, prefix, scene.offset)?;
            jobs.push((scene, writer, k));
        }
        let counts: Vec<Result<(usize, usize)>> = jobs
            .into_par_iter()
            .map(|(scene, mut writer, k)| {
                let mut contact = 0;
                let t0 = 1_700_000_000_000u64 + (si as u64 * 1000 + k as u64) * 10_000_000;
                let params = scene.cam_params();
                for t in 0..scene.frames {
                    let fr = scene.render(t, &distort);
                    let fmag = fr.wrench[..3].iter().map(|v| v * v).sum::<f64>().sqrt();
                    contact += (fmag > 0.0) as usize;
                    let ms = t0 + 40 * t as u64;
                    write_frame(&mut writer, &scene, &fr, t, ms, labelled.then_some(&params))?;
                }
                progress();
                Ok((scene.frames, contact))
            })
            .collect();
        let mut s = SplitSummary {
            folder: folder.to_string(),
            recordings: opts.recordings[si],
            frames: 0,
            contact_frames: 0,
        };
        for c in counts {
            let (f, c) = c?;
            s.frames += f;
            s.contact_frames += c;
        }
        summaries.push(s);
    }
    Ok(summaries)
}
