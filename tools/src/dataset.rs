//! `tools dataset check`: validates recordings the way the reference loader
//! will use them, and reports what it would trip over.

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

/// Checks every recording under `roots`.
pub fn check(roots: &[PathBuf]) -> Report {
    let mut r = Report::default();
    let samples = match pair_samples(roots) {
        Ok(s) => s,
        Err(e) => {
            r.problems.push(e.to_string());
            return r;
        }
    };
    r.samples = samples.len();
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
        if let Err(e) = std::fs::metadata(&s.cam) {
            r.problems.push(format!("{}: {e}", s.cam.display()));
        }
    }
    r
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
