//! `viper infer`: the network in inference mode on an image, a folder of
//! images, a recording (its `cam/` frames) or a stream of paths on stdin;
//! writes pressure overlay PNGs and one JSON line of F/T per image.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use drivers::camera::{CameraCalibration, Undistorter};
use indicatif::ProgressBar;
use nn::{Ctx, Viper};
use tensor::{DType, Tensor, no_grad};

use crate::data::{read_bgr, to_network_input};
use crate::eval::argmax_bins;
use crate::metrics::{BIN_VALUES_KPA, CONTACT_KPA};

pub struct InferOptions {
    pub weights: PathBuf,
    /// a file, a folder, `-` for paths on stdin, or `camera:SPEC` for live
    /// frames (`camera:synthetic`, `camera:/dev/video0` with the `v4l` feature)
    pub input: PathBuf,
    /// live frames to process (0: until stopped)
    pub frames: u64,
    pub out: PathBuf,
    pub calibration: Option<PathBuf>,
    pub size: Option<usize>,
    pub batch: usize,
    pub quiet: bool,
    /// of the network's products (BatchNorm is folded into the float32
    /// weights first, then they are rounded)
    pub precision: crate::network::Precision,
}

/// Images under `dir`: its `cam/` frames (a recording or a tree of them)
/// when it has any, else its own image files; sorted.
pub fn collect_images(dir: &Path) -> Result<Vec<PathBuf>> {
    fn walk(d: &Path, cams: &mut Vec<PathBuf>) -> Result<()> {
        for e in std::fs::read_dir(d).with_context(|| format!("{}: cannot list", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                walk(&p, cams)?;
            } else if drivers::camera::is_image_file(&p)
                && p.parent()
                    .and_then(|q| q.file_name())
                    .is_some_and(|n| n == "cam")
            {
                cams.push(p);
            }
        }
        Ok(())
    }
    let mut cams = Vec::new();
    walk(dir, &mut cams)?;
    if cams.is_empty() {
        for e in
            std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))?
        {
            let p = e?.path();
            if p.is_file() && drivers::camera::is_image_file(&p) {
                cams.push(p);
            }
        }
    }
    cams.sort();
    Ok(cams)
}

struct Runner {
    model: Viper,
    size: usize,
    calib: Option<CameraCalibration>,
    undist: Option<((usize, usize), Undistorter)>,
    out: PathBuf,
    jsonl: std::fs::File,
    written: usize,
}

/// One image to run: a name for the JSON line, BGR bytes and size.
struct Item {
    name: String,
    bgr: Vec<u8>,
    w: usize,
    h: usize,
}

impl Runner {
    fn prepare(&mut self, it: &Item) -> Vec<f32> {
        let (w, h) = (it.w, it.h);
        let bgr = match &self.calib {
            Some(c) => {
                if self.undist.as_ref().is_none_or(|(s, _)| *s != (w, h)) {
                    self.undist = Some(((w, h), Undistorter::new(c, w, h)));
                }
                let (_, u) = self.undist.as_ref().expect("set above");
                u.apply(&it.bgr, 3)
            }
            None => it.bgr.clone(),
        };
        to_network_input(&bgr, w, h, self.size)
    }

    fn run(&mut self, paths: &[PathBuf]) -> Result<()> {
        let mut items = Vec::with_capacity(paths.len());
        for p in paths {
            let (bgr, w, h) = read_bgr(p)?;
            items.push(Item {
                name: p.display().to_string(),
                bgr,
                w,
                h,
            });
        }
        self.run_items(&items, false)
    }

    /// `live`: the overlay goes to `overlays/live.png`, replaced each frame.
    fn run_items(&mut self, items: &[Item], live: bool) -> Result<()> {
        let s = self.size;
        let mut imgs = Vec::with_capacity(items.len() * 3 * s * s);
        let mut inputs = Vec::new();
        for it in items {
            let v = self.prepare(it);
            imgs.extend_from_slice(&v);
            inputs.push(v);
        }
        let x = Tensor::from_vec(imgs, &[items.len(), 3, s, s]);
        let out = no_grad(|| self.model.forward(&x, 1.0, &mut Ctx::eval()));
        let bins = argmax_bins(&out.seg);
        let ft = out.ft.to_vec_f64();
        let hw = s * s;
        for (k, it) in items.iter().enumerate() {
            let kpa: Vec<f32> = bins[k * hw..(k + 1) * hw]
                .iter()
                .map(|&b| BIN_VALUES_KPA[b] as f32)
                .collect();
            let max = kpa.iter().fold(0f32, |a, &v| a.max(v));
            let f: Vec<f64> = ft[k * 6..k * 6 + 6].to_vec();
            let fmag = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            let name = if live {
                "live.png".to_string()
            } else {
                let stem = Path::new(&it.name)
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_else(|| "image".into());
                format!("{:06}_{stem}.png", self.written)
            };
            let img = crate::report::overlay(&inputs[k], &kpa, s);
            let mut bytes = Vec::new();
            img.write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )?;
            drivers::recording::write_atomic(&self.out.join("overlays").join(&name), &bytes)?;
            let line = serde_json::json!({
                "image": it.name,
                "ft": f,
                "force_n": fmag,
                "contact": max as f64 > CONTACT_KPA,
                "max_kpa": max,
                "contact_pixels": kpa.iter().filter(|&&v| v as f64 > CONTACT_KPA).count(),
                "overlay": format!("overlays/{name}"),
                "t_ms": drivers::source::now_ms(),
            });
            writeln!(self.jsonl, "{line}")?;
            self.written += 1;
        }
        self.jsonl.flush()?;
        Ok(())
    }
}

/// Runs inference; returns the number of images processed.
pub fn run(o: &InferOptions) -> Result<usize> {
    o.precision.run(|| infer(o))
}

fn infer(o: &InferOptions) -> Result<usize> {
    if o.batch == 0 {
        bail!("--batch 0: expected at least 1");
    }
    let (mut model, trained) = crate::forward::load_model(&o.weights, DType::F32)?;
    model.fold_batchnorm();
    let size = o.size.or(trained).unwrap_or(448);
    if size == 0 || !size.is_multiple_of(32) {
        bail!("--size {size}: expected a positive multiple of 32");
    }
    let calib = o
        .calibration
        .as_ref()
        .map(CameraCalibration::from_npz)
        .transpose()?;
    if calib.is_none() {
        eprintln!(
            "viper infer: warning: no --calibration, so frames reach the network distorted; it was trained on undistorted ones (pass the camera's calibration_data.npz)"
        );
    }
    std::fs::create_dir_all(o.out.join("overlays"))
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    let jpath = o.out.join("predictions.jsonl");
    let jsonl = std::fs::File::create(&jpath)
        .with_context(|| format!("{}: cannot create", jpath.display()))?;
    let mut r = Runner {
        model,
        size,
        calib,
        undist: None,
        out: o.out.clone(),
        jsonl,
        written: 0,
    };
    if let Some(spec) = o.input.to_str().and_then(|t| t.strip_prefix("camera:")) {
        // live: one frame at a time, newest overlay in overlays/live.png
        let mut cam =
            drivers::source::open::open_camera(spec).with_context(|| format!("camera:{spec}"))?;
        let mut k = 0u64;
        while o.frames == 0 || k < o.frames {
            let f = cam.grab()?;
            r.run_items(
                &[Item {
                    name: format!("camera:{spec}#{k}"),
                    bgr: f.bgr,
                    w: f.width as usize,
                    h: f.height as usize,
                }],
                true,
            )?;
            k += 1;
        }
        return Ok(r.written);
    }
    if o.input.as_os_str() == "-" {
        // streaming: one path per line, one JSON line out as soon as it is done
        for line in std::io::stdin().lock().lines() {
            let line = line.context("reading paths from stdin")?;
            let p = line.trim();
            if !p.is_empty() {
                r.run(&[PathBuf::from(p)])?;
            }
        }
        return Ok(r.written);
    }
    let paths = if o.input.is_dir() {
        collect_images(&o.input)?
    } else if o.input.is_file() {
        vec![o.input.clone()]
    } else {
        bail!("{}: no such file or folder", o.input.display());
    };
    if paths.is_empty() {
        bail!("{}: holds no .jpg or .png images", o.input.display());
    }
    let bar = if o.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(paths.len() as u64)
    };
    for chunk in paths.chunks(o.batch) {
        r.run(chunk)?;
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(r.written)
}
