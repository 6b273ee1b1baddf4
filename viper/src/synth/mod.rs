//! The built-in synthetic data: recordings of a two-finger gripper pressing
//! on surfaces, written in the reference's recording layout so the same
//! reader serves synthetic and real data.
//!
//! # Generative model
//! The camera rides on the wrist (as ViPER's), so the fingertips sit at
//! nearly fixed image positions and the world moves. Camera frame: x right,
//! y down, z forward; pinhole intrinsics of the authors' `uc684` camera
//! (scaled to the image size) and its Brown–Conrady distortion.
//! * **Surface**: a plane carrying the pressure pad (185 x 105 cells over
//!   the Sensel's 235 x 135 mm), tilted 25-40° towards the camera, placed
//!   per recording so the pad lies under the fingertips. The pad is mounted
//!   on the authors' `angled_6x2` ChArUco board (`drivers::board`), which
//!   stands beyond the pad's row 0 at the mount's 45°; the board's pose
//!   follows from the pad's. `cam_params/*.npz` holds what the capture tool
//!   saves: the board's rvec, tvec, its marker ids, and the pad→image
//!   homography and corners that pose gives (`pad_homography`).
//! * **Board**: drawn in lab frames only, as the real data: each ideal
//!   pixel's ray meets the board plane; where that is nearer than the
//!   surface the printed sheet (black squares, DICT_4X4_1000 markers, white
//!   margin; 3 x 3 samples per pixel) replaces the surface, lit by the
//!   same light (Lambert shading relative to the surface's), darkened by
//!   the fingertips' shadows, hidden by the fingers, then through the lens.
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
use drivers::recording::RecordingWriter;
use rayon::prelude::*;
use tensor::Rng;

mod lens;
mod live;
mod render;
mod scene;

use lens::distortion_map;
pub use lens::{UC684, calibration};
pub use live::LiveScene;
use render::write_frame;
pub use scene::Domain;
use scene::Scene;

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

/// What one split holds.
#[derive(Clone, Debug)]
pub struct SplitSummary {
    pub folder: String,
    pub recordings: usize,
    pub frames: usize,
    pub contact_frames: usize,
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
