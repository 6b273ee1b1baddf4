//! One frame of a scene: the fingertips' contact patches, the Sensel frame
//! and the wrench they make, the ideal image, then the lens and the noise;
//! and a frame's files in a recording.

use anyhow::Result;
use drivers::pressure::{SENSEL_SHAPE, cell_force_n, counts_to_kpa};
use drivers::recording::{CamParams, FrameRecord, RecordingWriter};
use nalgebra::Vector3;
use rayon::prelude::*;
use tensor::Rng;

use super::scene::{Domain, Press, Scene, Texture};
use crate::imageops::apply_h;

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
pub(super) struct Frame {
    pub(super) bgr: Vec<u8>,
    /// 105 x 185 counts
    pub(super) sensel: Vec<f64>,
    /// offset-free wrench
    pub(super) wrench: [f64; 6],
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl Texture {
    /// The mix between the surface's two colours at plane point (mm).
    fn value(self, mx: f64, my: f64) -> f64 {
        match self {
            Texture::Stripes { freq, angle } => {
                0.5 + 0.5 * ((mx * angle.cos() + my * angle.sin()) * freq).sin()
            }
            Texture::Checks { size } => {
                (((mx / size).floor() + (my / size).floor()) as i64).rem_euclid(2) as f64
            }
            Texture::Marble { freq } => 0.5 + 0.5 * ((mx + 40.0 * noise(mx, my)) * freq).sin(),
            Texture::Wood { freq, cx, cy } => {
                let r = (mx - cx).hypot(my - cy);
                0.5 + 0.5 * ((r + 6.0 * noise(mx, my)) * freq).sin()
            }
        }
    }
}

/// Cheap smooth value noise for the marble and wood textures.
fn noise(x: f64, y: f64) -> f64 {
    (x * 0.071 + (y * 0.043).sin() * 2.0).sin() * 0.5
        + (y * 0.053 + (x * 0.031).cos() * 3.0).sin() * 0.3
        + ((x + y) * 0.11).sin() * 0.2
}

impl Scene {
    pub(super) fn render(&self, t: usize, distort: &[(f32, f32)]) -> Frame {
        let (delta, press) = self.indentation(t);
        self.render_pressed(delta, press, t as u64, distort)
    }

    /// The frame with the fingertips `delta` mm into the surface (negative:
    /// above it); `noise_key` seeds the sensor noise.
    pub(super) fn render_pressed(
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
        let origin = Vector3::new(0.0, 0.0, 0.05);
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
            let point = self.pad_point(mx / mw, my / mw);
            let shear = (self.e1 * press.shear.0 + self.e2 * press.shear.1) * (press.mu * normal);
            let force = self.n * normal + shear;
            let torque = (point - origin).cross(&force);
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
        let (iw, ih) = (self.w, self.h);
        let mut ideal = vec![[0f64; 3]; iw * ih];
        ideal.par_chunks_mut(iw).enumerate().for_each(|(v, row)| {
            for (u, out) in row.iter_mut().enumerate() {
                // OpenCV's convention, as `K`'s: pixel (u, v) is centred on (u, v)
                let (x, y) = (u as f64, v as f64);
                let (board, cover) = self.board_coverage(x, y);
                // the board, where it stands in front of the surface
                let paper = (0.06 + 0.86 * board) * self.board_light;
                let mut c = if cover == 1.0 {
                    [paper; 3] // nothing of the surface shows
                } else {
                    let behind = match self.surface_t(x, y) {
                        None => [0.55, 0.55, 0.6], // beyond the horizon: a wall
                        Some(_) => self.indented(self.surface_colour(x, y), contacts, x, y),
                    };
                    behind.map(|v| v * (1.0 - cover) + paper * cover)
                };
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
                *out = self.fingers(c, pads, x, y);
            }
        });
        ideal
    }

    /// The board's mean reflectance over a 3 x 3 grid inside the ideal pixel
    /// (x, y) and the share of the grid where the board is in front of the
    /// surface: its printed edges come out anti-aliased.
    fn board_coverage(&self, x: f64, y: f64) -> (f64, f64) {
        if !self.show_board {
            return (0.0, 0.0);
        }
        let (mut sum, mut hits) = (0.0, 0);
        for k in 0..9 {
            let (sx, sy) = (
                x + (k % 3) as f64 / 3.0 - 1.0 / 3.0,
                y + (k / 3) as f64 / 3.0 - 1.0 / 3.0,
            );
            if let Some(r) = self.board_at(sx, sy, self.surface_t(sx, sy)) {
                sum += r;
                hits += 1;
            }
        }
        if hits == 0 {
            (0.0, 0.0)
        } else {
            (sum / hits as f64, hits as f64 / 9.0)
        }
    }

    /// The surface's own colour at ideal pixel (x, y) in front of the
    /// horizon: its texture, the pad's faint outline (lab), the distractors.
    fn surface_colour(&self, x: f64, y: f64) -> [f64; 3] {
        let (sx, sy) = apply_h(&self.hinv, x, y);
        let (mx, my) = (sx * 1.25, sy * 1.25); // plane mm
        let mut c = match self.texture {
            None => self.colour,
            Some(tex) => {
                let t = tex.value(mx, my);
                std::array::from_fn(|i| self.colour[i] * (1.0 - t) + self.colour2[i] * t)
            }
        };
        let (rows, cols) = (SENSEL_SHAPE.0 as f64, SENSEL_SHAPE.1 as f64);
        if self.domain == Domain::Lab && (0.0..cols).contains(&sx) && (0.0..rows).contains(&sy) {
            c = c.map(|v| v * 0.93);
        }
        for &(cxm, cym, r, col) in &self.clutter {
            if (mx - cxm).hypot(my - cym) < r {
                c = col;
            }
        }
        c
    }

    /// The indentation: darker with pressure, a bright bulging rim.
    fn indented(&self, c: [f64; 3], contacts: &[Contact], x: f64, y: f64) -> [f64; 3] {
        let p = contacts.iter().map(|c| c.pressure(x, y)).sum::<f64>();
        let mut rim = 0.0f64;
        for ct in contacts {
            let r2 = ((x - ct.cx) / (ct.a * 1.25)).powi(2) + ((y - ct.cy) / (ct.b * 1.25)).powi(2);
            if r2 < 1.0 {
                rim = rim.max(smoothstep(0.6, 0.8, r2) * (1.0 - smoothstep(0.9, 1.0, r2)));
            }
        }
        let shade = 1.0 - self.shade_gain * (p / 30.0).min(1.0).sqrt();
        c.map(|v| (v * shade + 0.25 * self.shade_gain * rim).min(1.0))
    }

    /// The finger bodies (from the bottom edge up to the tips) and their
    /// rubber pads, over everything else.
    fn fingers(&self, mut c: [f64; 3], pads: &[Pad; 2], x: f64, y: f64) -> [f64; 3] {
        let h = self.h as f64;
        for &(px, py, rx, ry, flat) in pads {
            let fy = y / h;
            let body_half = 0.5 * rx * (0.7 + 0.6 * ((fy - py / h) / (1.0 - py / h)).max(0.0));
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
        c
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
}

/// Writes one rendered frame: the image, the F/T reading (the wrench plus
/// sensor noise and the recording's offset), the robot state, and with
/// `params` (labelled frames) the Sensel frame and the board pose; without,
/// an empty pad and no pose.
pub(super) fn write_frame(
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
