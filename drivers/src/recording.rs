//! The reference's recording layout (docs/data.md): a writer that keeps
//! per-modality names unique and writes every file atomically (a kill -9
//! loses at most the frame in flight), and a reader with the reference
//! loader's pairing (sorted by time key, paired by rank), sample filter,
//! F/T offset and state sanitation.
//!
//! ```text
//! <stage>/<folder>_<N>/ft_calibration.npy          f32 (6,)   raw F/T offset
//!                      cam/<t>.jpg                  BGR 640x480 JPEG
//!                      ft/<t>.npy                   f32 (6,)   raw F/T
//!                      state/<t>.txt                JSON robot state
//!                      sensel/<t>.npy               f64 (105, 185) counts
//!                      cam_params/<t>.npz           homography, rvec, tvec, imgpts, ids
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::npy::{Array, NpyError, npy_f32, npy_f64, npz_bytes, read_npy, read_npz};

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {msg}")]
    File { path: String, msg: String },
    #[error("{path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Npy(#[from] NpyError),
    #[error("{path}: JPEG encoding")]
    Jpeg {
        path: String,
        #[source]
        source: image::ImageError,
    },
    #[error("{root}: {msg}")]
    Layout { root: String, msg: String },
}

fn ferr(path: &Path, msg: impl std::fmt::Display) -> RecordingError {
    RecordingError::File {
        path: path.display().to_string(),
        msg: msg.to_string(),
    }
}

fn ioerr(path: &Path, source: std::io::Error) -> RecordingError {
    RecordingError::Io {
        path: path.display().to_string(),
        source,
    }
}

pub const MODALITIES: [&str; 5] = ["cam", "ft", "state", "sensel", "cam_params"];

/// The 14 robot-state keys in the loader's `ROBOT_STATES` order.
pub const ROBOT_STATES: [&str; 14] = [
    "lift_effort",
    "arm_effort",
    "roll_effort",
    "pitch_effort",
    "yaw_effort",
    "gripper_effort",
    "x",
    "theta",
    "z",
    "y",
    "roll",
    "pitch",
    "yaw",
    "gripper",
];

/// `'{:.3f}'.format(t).replace('.', '_')` for a time in milliseconds.
pub fn stamp_name(ms: u64) -> String {
    format!("{}_{:03}", ms / 1000, ms % 1000)
}

/// The loader's time key: the stem without `_`, as milliseconds.
pub fn parse_stamp(stem: &str) -> Option<u64> {
    let digits: String = stem.chars().filter(|&c| c != '_').collect();
    if digits.is_empty() || !digits.chars().all(|c| c.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Writes bytes atomically (the project's one rule, `atomic_file`: temp
/// beside it, sync, rename; killed writers' temps go).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RecordingError> {
    atomic_file::write_atomic(path, bytes).map_err(|e| ioerr(path, e))
}

/// The board pose saved with each frame (`None`: no pose, placeholders of -1).
#[derive(Clone, Debug, PartialEq)]
pub struct CamParams {
    pub homography: [f64; 9],
    pub rvec: [f64; 3],
    pub tvec: [f64; 3],
    pub imgpts: [f64; 8],
    pub ids: Vec<i32>,
}

/// `np.savez` of the pose arrays (uncompressed zip of .npy members).
pub fn cam_params_npz(p: Option<&CamParams>) -> Vec<u8> {
    let members: Vec<(&str, Vec<u8>)> = match p {
        Some(p) => {
            let ids: Vec<f64> = p.ids.iter().map(|&i| i as f64).collect();
            vec![
                ("homography", npy_f64(&p.homography, &[3, 3])),
                ("rvec", npy_f64(&p.rvec, &[3, 1])),
                ("tvec", npy_f64(&p.tvec, &[3, 1])),
                ("imgpts", npy_f64(&p.imgpts, &[4, 1, 2])),
                ("ids", npy_f64(&ids, &[ids.len() as u64, 1])),
            ]
        }
        None => vec![
            ("homography", npy_f64(&[-1.0; 9], &[3, 3])),
            ("rvec", npy_f64(&[-1.0; 3], &[3, 1])),
            ("tvec", npy_f64(&[-1.0; 3], &[3, 1])),
            ("imgpts", npy_f64(&[-1.0; 8], &[4, 1, 2])),
            ("ids", npy_f64(&[-1.0; 4], &[4, 1])),
        ],
    };
    npz_bytes(&members)
}

/// One synchronised frame to record.
pub struct FrameRecord<'a> {
    /// BGR, 3 bytes per pixel
    pub bgr: &'a [u8],
    pub width: u32,
    pub height: u32,
    pub t_cam_ms: u64,
    /// raw (not offset-corrected) F/T
    pub ft: [f32; 6],
    pub t_ft_ms: u64,
    /// `None` writes `null`; `Some(None)` writes `{"no_robot_state": null}`
    pub state: Option<Option<BTreeMap<String, f64>>>,
    /// 105 x 185 counts
    pub sensel: &'a [f64],
    pub t_sensel_ms: u64,
    pub cam_params: Option<&'a CamParams>,
    pub t_cam_params_ms: u64,
}

/// Writes one recording folder.
pub struct RecordingWriter {
    pub dir: PathBuf,
    last: BTreeMap<&'static str, u64>,
}

/// JSON like Python's `json.dumps`: `", "` and `": "` separators, NaN/Infinity tokens.
fn py_json_state(s: &Option<Option<BTreeMap<String, f64>>>) -> String {
    match s {
        None => "null".into(),
        Some(None) => "{\"no_robot_state\": null}".into(),
        Some(Some(m)) => {
            let num = |v: f64| {
                if v.is_nan() {
                    "NaN".to_string()
                } else if v.is_infinite() {
                    if v > 0.0 {
                        "Infinity".into()
                    } else {
                        "-Infinity".into()
                    }
                } else {
                    format!("{v:?}")
                }
            };
            let items: Vec<String> = m
                .iter()
                .map(|(k, v)| format!("\"{k}\": {}", num(*v)))
                .collect();
            format!("{{{}}}", items.join(", "))
        }
    }
}

impl RecordingWriter {
    /// Creates `<stage_dir>/<folder>_<N>` (N = existing entries starting
    /// with `folder`) and writes the F/T offset.
    pub fn create(
        stage_dir: &Path,
        folder: &str,
        ft_offset: [f32; 6],
    ) -> Result<Self, RecordingError> {
        std::fs::create_dir_all(stage_dir).map_err(|e| ioerr(stage_dir, e))?;
        let n = std::fs::read_dir(stage_dir)
            .map_err(|e| ioerr(stage_dir, e))?
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(folder))
            .count();
        let dir = stage_dir.join(format!("{folder}_{n}"));
        for m in MODALITIES {
            std::fs::create_dir_all(dir.join(m)).map_err(|e| ioerr(&dir, e))?;
        }
        write_atomic(&dir.join("ft_calibration.npy"), &npy_f32(&ft_offset, &[6]))?;
        Ok(RecordingWriter {
            dir,
            last: BTreeMap::new(),
        })
    }

    /// A unique, strictly increasing time key per modality (bumped by 1 ms on collision).
    fn key(&mut self, modality: &'static str, ms: u64) -> u64 {
        let k = match self.last.get(modality) {
            Some(&prev) if ms <= prev => prev + 1,
            _ => ms,
        };
        self.last.insert(modality, k);
        k
    }

    /// Writes one frame (every file atomically, the camera image last).
    pub fn write(&mut self, f: &FrameRecord) -> Result<(), RecordingError> {
        if f.sensel.len() != 105 * 185 {
            return Err(ferr(
                &self.dir,
                format!(
                    "Sensel frame has {} values, expected 105 x 185",
                    f.sensel.len()
                ),
            ));
        }
        if f.bgr.len() != (f.width * f.height * 3) as usize {
            return Err(ferr(
                &self.dir,
                format!(
                    "image of {} bytes is not {}x{} BGR",
                    f.bgr.len(),
                    f.width,
                    f.height
                ),
            ));
        }
        let t_ft = self.key("ft", f.t_ft_ms);
        let t_state = self.key("state", f.t_ft_ms);
        let t_sensel = self.key("sensel", f.t_sensel_ms);
        let t_par = self.key("cam_params", f.t_cam_params_ms);
        let t_cam = self.key("cam", f.t_cam_ms);
        write_atomic(
            &self
                .dir
                .join("ft")
                .join(format!("{}.npy", stamp_name(t_ft))),
            &npy_f32(&f.ft, &[6]),
        )?;
        write_atomic(
            &self
                .dir
                .join("state")
                .join(format!("{}.txt", stamp_name(t_state))),
            py_json_state(&f.state).as_bytes(),
        )?;
        write_atomic(
            &self
                .dir
                .join("sensel")
                .join(format!("{}.npy", stamp_name(t_sensel))),
            &npy_f64(f.sensel, &[105, 185]),
        )?;
        write_atomic(
            &self
                .dir
                .join("cam_params")
                .join(format!("{}.npz", stamp_name(t_par))),
            &cam_params_npz(f.cam_params),
        )?;
        // JPEG of the BGR frame (the file holds what OpenCV's imwrite would: the colours, not BGR bytes)
        let rgb: Vec<u8> = f
            .bgr
            .chunks_exact(3)
            .flat_map(|p| [p[2], p[1], p[0]])
            .collect();
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 95)
            .encode(&rgb, f.width, f.height, image::ExtendedColorType::Rgb8)
            .map_err(|source| RecordingError::Jpeg {
                path: self.dir.display().to_string(),
                source,
            })?;
        write_atomic(
            &self
                .dir
                .join("cam")
                .join(format!("{}.jpg", stamp_name(t_cam))),
            &jpg,
        )?;
        Ok(())
    }
}

/// One sample as the loader pairs it.
#[derive(Clone, Debug)]
pub struct SamplePaths {
    pub cam: PathBuf,
    pub ft: PathBuf,
    pub state: PathBuf,
    pub sensel: PathBuf,
    pub cam_params: PathBuf,
}

/// Files of every modality under `roots` (recursive, classified by parent
/// directory name), each sorted by time key, paired by rank.
pub fn pair_samples(roots: &[PathBuf]) -> Result<Vec<SamplePaths>, RecordingError> {
    let mut lists: BTreeMap<&str, Vec<(u64, PathBuf)>> =
        MODALITIES.iter().map(|m| (*m, Vec::new())).collect();
    fn walk(
        dir: &Path,
        lists: &mut BTreeMap<&str, Vec<(u64, PathBuf)>>,
    ) -> Result<(), RecordingError> {
        for e in std::fs::read_dir(dir).map_err(|e| ioerr(dir, e))? {
            let p = e.map_err(|e| ioerr(dir, e))?.path();
            if p.is_dir() {
                walk(&p, lists)?;
                continue;
            }
            let parent = p
                .parent()
                .and_then(|d| d.file_name())
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            let Some(list) = lists.get_mut(parent.as_str()) else {
                continue;
            };
            if p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            {
                continue; // a temp file of an interrupted write
            }
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            let key = parse_stamp(&stem)
                .ok_or_else(|| ferr(&p, "file name is not a time stamp like 1678312345_123"))?;
            list.push((key, p));
        }
        Ok(())
    }
    for r in roots {
        walk(r, &mut lists)?;
    }
    for l in lists.values_mut() {
        l.sort();
    }
    let counts: Vec<(&str, usize)> = lists.iter().map(|(m, l)| (*m, l.len())).collect();
    if counts.windows(2).any(|w| w[0].1 != w[1].1) {
        let root = roots
            .iter()
            .map(|r| r.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        return Err(RecordingError::Layout {
            root,
            msg: format!(
                "modalities have different file counts: {counts:?} (an interrupted recording? `tools dataset repair` trims the frame in flight)"
            ),
        });
    }
    let n = counts.first().map_or(0, |c| c.1);
    let take = |m: &str, i: usize| lists[m][i].1.clone();
    Ok((0..n)
        .map(|i| SamplePaths {
            cam: take("cam", i),
            ft: take("ft", i),
            state: take("state", i),
            sensel: take("sensel", i),
            cam_params: take("cam_params", i),
        })
        .collect())
}

/// The reference's sample filter for full-label stages: more than 3 id rows.
pub fn passes_id_filter(cam_params: &Path) -> Result<bool, RecordingError> {
    let a = read_npz(cam_params)?;
    let ids = a
        .get("ids")
        .ok_or_else(|| ferr(cam_params, "no `ids` array"))?;
    Ok(ids.shape.first().copied().unwrap_or(0) > 3)
}

/// Raw F/T minus the folder's `ft_calibration.npy` (from `ft/`'s parent).
pub fn load_ft(ft: &Path) -> Result<[f64; 6], RecordingError> {
    let raw = read_npy(ft)?;
    let cal_path = ft
        .parent()
        .and_then(|d| d.parent())
        .map(|d| d.join("ft_calibration.npy"))
        .ok_or_else(|| ferr(ft, "no recording folder"))?;
    let off = read_npy(&cal_path)?;
    for (a, p) in [(&raw, ft), (&off, cal_path.as_path())] {
        if a.data.len() != 6 {
            return Err(ferr(p, format!("{} values, expected 6", a.data.len())));
        }
    }
    Ok(std::array::from_fn(|i| raw.data[i] - off.data[i]))
}

/// The 14-vector of a state file with the loader's sanitation: anything
/// that is not a finite float of magnitude <= 100 (integers included) is 0.
pub fn load_state(path: &Path) -> Result<[f64; 14], RecordingError> {
    let text = std::fs::read_to_string(path).map_err(|e| ioerr(path, e))?;
    parse_state(&text).map_err(|e| ferr(path, e))
}

/// The 14-vector of a state file's text (see [`load_state`]).
pub fn parse_state(text: &str) -> Result<[f64; 14], String> {
    // Python's json writes NaN/Infinity tokens, which JSON lacks
    let text = text
        .replace("-Infinity", "null")
        .replace("Infinity", "null")
        .replace("NaN", "null");
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("not JSON: {e}"))?;
    let mut out = [0.0; 14];
    if let serde_json::Value::Object(m) = v {
        for (i, k) in ROBOT_STATES.iter().enumerate() {
            if let Some(serde_json::Value::Number(n)) = m.get(*k)
                && n.is_f64()
            {
                let x = n.as_f64().unwrap_or(0.0);
                out[i] = if x.is_finite() && x.abs() <= 100.0 {
                    x
                } else {
                    0.0
                };
            }
        }
    }
    Ok(out)
}

/// A Sensel frame (105 x 185 counts).
pub fn load_sensel(path: &Path) -> Result<Array, RecordingError> {
    let a = read_npy(path)?;
    if a.shape != [105, 185] {
        return Err(ferr(
            path,
            format!("shape {:?}, expected [105, 185]", a.shape),
        ));
    }
    Ok(a)
}

/// Trims what a killed [`RecordingWriter`] can leave in one recording
/// folder: temp files of interrupted writes, and the files of the frame in
/// flight (written before its camera image, which comes last), and the
/// modality folders a writer killed while creating the recording did not
/// make yet. Returns the files removed; an error if the folder is short of
/// something else.
pub fn repair(dir: &Path) -> Result<Vec<PathBuf>, RecordingError> {
    let mut removed = Vec::new();
    let mut lists: BTreeMap<&str, Vec<(u64, PathBuf)>> = BTreeMap::new();
    for m in MODALITIES {
        let d = dir.join(m);
        let mut l = Vec::new();
        if !d.exists() {
            // killed while the recording was being created: no frame was
            // written yet; the folder is made so the layout is whole
            std::fs::create_dir_all(&d).map_err(|e| ioerr(&d, e))?;
        }
        for e in std::fs::read_dir(&d).map_err(|e| ioerr(&d, e))? {
            let p = e.map_err(|e| ioerr(&d, e))?.path();
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            if name.starts_with('.') {
                std::fs::remove_file(&p).map_err(|e| ioerr(&p, e))?;
                removed.push(p);
                continue;
            }
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            let key =
                parse_stamp(&stem).ok_or_else(|| ferr(&p, "file name is not a time stamp"))?;
            l.push((key, p));
        }
        l.sort();
        lists.insert(m, l);
    }
    let frames = lists["cam"].len();
    for (m, l) in &lists {
        if l.len() < frames {
            return Err(RecordingError::Layout {
                root: dir.display().to_string(),
                msg: format!(
                    "{m} has {} files for {frames} camera frames: not an interrupted write",
                    l.len()
                ),
            });
        }
        if l.len() > frames + 1 {
            return Err(RecordingError::Layout {
                root: dir.display().to_string(),
                msg: format!(
                    "{m} has {} files for {frames} camera frames: more than one frame in flight",
                    l.len()
                ),
            });
        }
        for (_, p) in &l[frames..] {
            std::fs::remove_file(p).map_err(|e| ioerr(p, e))?;
            removed.push(p.clone());
        }
    }
    Ok(removed)
}
