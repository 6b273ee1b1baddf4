//! The simulated demo's camera: one lab scene at any indentation.

use std::path::Path;

use anyhow::Result;
use drivers::camera::CameraCalibration;
use drivers::recording::RecordingWriter;
use tensor::Rng;

use super::lens::distortion_map;
use super::render::{Frame, write_frame};
use super::scene::{Domain, Scene};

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
        let distort = distortion_map(&scene.cal, width, height);
        LiveScene { scene, distort }
    }

    pub fn calibration(&self) -> CameraCalibration {
        self.scene.cal.clone()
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
