//! `viper export`: what the network sees and what it is trained against,
//! per sample, as NumPy files, with an index (JSON lines), so the pipeline
//! can feed other tools and its metrics can be checked elsewhere.
//!
//! Per sample `k` of a split, in `OUT/<split>/`:
//! `<k>_input.npy` (float32 `3 x S x S`, BGR in [0, 1], undistorted and
//! resized: the network's input), `<k>_ft.npy` (float32 6, offset-corrected
//! N and N·m), and with a pressure label `<k>_bins.npy` (uint8 `S x S`, bin
//! indices 0-8) and `<k>_kpa.npy` (float32 `S x S`); with `--weights`,
//! `<k>_logits.npy` (float32 `9 x S x S`), `<k>_pred_bins.npy` (uint8) and
//! `<k>_pred_ft.npy` (float32 6). `OUT/index.jsonl` has a line per sample.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use drivers::npy::npy;
use nn::{Ctx, Viper};
use tensor::{DType, no_grad};

use crate::data::{Dataset, Sample, Stage};
use crate::eval::argmax_bins;

/// What to export.
pub struct ExportOptions {
    /// the splits: (name, folders)
    pub sets: Vec<(String, Vec<PathBuf>)>,
    pub calibration: PathBuf,
    pub size: usize,
    pub weights: Option<PathBuf>,
    pub pad_pose: crate::data::PadPose,
    pub out: PathBuf,
    pub quiet: bool,
}

/// One line of `index.jsonl`.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct IndexEntry {
    pub split: String,
    pub index: usize,
    /// the camera image the sample was made from
    pub sample: PathBuf,
    /// its recording folder's name
    pub recording: String,
    pub has_pose: bool,
    /// kind (`input`, `ft`, `bins`, ...) -> file, relative to the index
    pub files: std::collections::BTreeMap<String, String>,
}

/// Writes every sample of every set; returns the index entries.
pub fn run(o: &ExportOptions) -> Result<Vec<IndexEntry>> {
    let model = match &o.weights {
        Some(w) => Some(crate::forward::load_model(w, DType::F32)?.0),
        None => None,
    };
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    let mut index = Vec::new();
    for (name, folders) in &o.sets {
        let ds = Dataset::open(name, folders, &o.calibration, Stage::Test, o.size, None)?
            .with_pad_pose(o.pad_pose)?;
        let dir = o.out.join(name);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        let bar = if o.quiet {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(ds.len() as u64).with_prefix(format!("export {name}"))
        };
        for i in 0..ds.len() {
            let s = ds.load(i, 0)?;
            index.push(export_sample(&s, name, i, &dir, o.size, model.as_ref())?);
            bar.inc(1);
        }
        bar.finish_and_clear();
    }
    let mut lines = Vec::new();
    for e in &index {
        serde_json::to_writer(&mut lines, e)?;
        lines.write_all(b"\n")?;
    }
    drivers::recording::write_atomic(&o.out.join("index.jsonl"), &lines)?;
    Ok(index)
}

fn export_sample(
    s: &Sample,
    split: &str,
    i: usize,
    dir: &Path,
    size: usize,
    model: Option<&Viper>,
) -> Result<IndexEntry> {
    let (sz, px) = (size as u64, size * size);
    let mut files = std::collections::BTreeMap::new();
    let mut put = |kind: &str, bytes: Vec<u8>| -> Result<()> {
        let name = format!("{i:06}_{kind}.npy");
        drivers::recording::write_atomic(&dir.join(&name), &bytes)?;
        files.insert(kind.to_string(), format!("{split}/{name}"));
        Ok(())
    };
    put("input", npy(&s.image, &[3, sz, sz]))?;
    put("ft", npy(&s.ft, &[6]))?;
    if s.has_pose {
        put("bins", npy(&s.bins, &[sz, sz]))?;
        put("kpa", npy(&s.kpa, &[sz, sz]))?;
    }
    if let Some(m) = model {
        let x = tensor::Tensor::from_vec(s.image.clone(), &[1, 3, size, size]);
        let out = no_grad(|| m.forward(&x, 0.0, &mut Ctx::eval()));
        let logits: Vec<f32> = out.seg.to_vec_f64().iter().map(|&v| v as f32).collect();
        let bins: Vec<u8> = argmax_bins(&out.seg).iter().map(|&b| b as u8).collect();
        let ft: Vec<f32> = out.ft.to_vec_f64().iter().map(|&v| v as f32).collect();
        debug_assert_eq!(bins.len(), px);
        put("logits", npy(&logits, &[9, sz, sz]))?;
        put("pred_bins", npy(&bins, &[sz, sz]))?;
        put("pred_ft", npy(&ft, &[6]))?;
    }
    let recording = s
        .cam
        .parent()
        .and_then(Path::parent)
        .and_then(Path::file_name)
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    Ok(IndexEntry {
        split: split.to_string(),
        index: i,
        sample: s.cam.clone(),
        recording,
        has_pose: s.has_pose,
        files,
    })
}
