//! `tools dataset check`: validates recordings the way the reference loader
//! will use them, and reports what it would trip over.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use drivers::recording::{load_ft, load_sensel, load_state, pair_samples, passes_id_filter};

/// What a check found.
#[derive(Debug, Default)]
pub struct Report {
    pub samples: usize,
    /// frames the full-label stages drop (1-3 detected markers)
    pub filtered_out: usize,
    /// frames saved without a board pose (placeholder arrays)
    pub placeholders: usize,
    pub problems: Vec<String>,
}

/// The camera calibration a dataset is read with: the file named, else
/// `calibration_data.npz` in a root or a folder above it (where configs
/// point `camera_calibration`).
pub fn find_calibration(roots: &[PathBuf], named: Option<&Path>) -> Result<PathBuf, String> {
    if let Some(p) = named {
        return Ok(p.to_path_buf());
    }
    for root in roots {
        for dir in root.ancestors() {
            let p = dir.join("calibration_data.npz");
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    Err(format!(
        "no calibration_data.npz in {} or a folder above (the camera calibration training reads; name it with --calibration)",
        roots
            .iter()
            .map(|r| r.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    ))
}

/// Checks every recording under `roots` and the camera calibration.
pub fn check(roots: &[PathBuf], calibration: Option<&Path>) -> Report {
    let mut r = Report::default();
    match find_calibration(roots, calibration) {
        Ok(p) => {
            if let Err(e) = drivers::camera::CameraCalibration::from_npz(&p) {
                r.problems.push(e.to_string());
            }
        }
        Err(e) => r.problems.push(e),
    }
    let samples = match pair_samples(roots) {
        Ok(s) => s,
        Err(e) => {
            r.problems.push(e.to_string());
            return r;
        }
    };
    r.samples = samples.len();
    let mut sizes = HashMap::new();
    for s in &samples {
        if let Err(e) = load_ft(&s.ft) {
            r.problems.push(e.to_string());
        }
        if let Err(e) = load_state(&s.state) {
            r.problems.push(e.to_string());
        }
        if let Err(e) = load_sensel(&s.sensel) {
            r.problems.push(e.to_string());
        }
        match passes_id_filter(&s.cam_params) {
            Ok(false) => r.filtered_out += 1,
            Ok(true) => {
                if is_placeholder(&s.cam_params) {
                    r.placeholders += 1;
                }
            }
            Err(e) => r.problems.push(e.to_string()),
        }
        check_image(&s.cam, &mut sizes, &mut r.problems);
    }
    r
}

/// Decodes a camera image as training will, and checks its size against
/// the first image of its recording.
fn check_image(
    cam: &Path,
    sizes: &mut HashMap<PathBuf, (u32, u32, PathBuf)>,
    problems: &mut Vec<String>,
) {
    let (_, w, h) = match drivers::source::read_bgr(cam) {
        Ok(img) => img,
        Err(e) => return problems.push(e.to_string()),
    };
    let recording = cam
        .parent()
        .and_then(Path::parent)
        .unwrap_or(cam)
        .to_path_buf();
    let (w0, h0, first) = sizes
        .entry(recording)
        .or_insert_with(|| (w, h, cam.to_path_buf()));
    if (w, h) != (*w0, *h0) {
        problems.push(format!(
            "{}: {w}x{h}, but {} of the same recording is {w0}x{h0}",
            cam.display(),
            first.display()
        ));
    }
}

fn is_placeholder(p: &Path) -> bool {
    drivers::npy::read_npz(p)
        .ok()
        .and_then(|a| {
            a.get("homography")
                .map(|h| h.data.iter().all(|&v| v == -1.0))
        })
        .unwrap_or(false)
}
