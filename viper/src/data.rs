//! Datasets in the reference's recording layout (docs/data.md), with its
//! pairing, sample selection and per-sample pipeline, and a prefetching
//! batch stream.
//!
//! The pressure ground truth is warped by default with the homography saved
//! in `cam_params/*.npz` (the capture tool's estimate from the same image);
//! the reference's loader re-detects the ChArUco board in every image
//! instead, which `pad_pose = "redetect"` does (with the `opencv` feature;
//! the synthetic lab frames show the board as the real ones do).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, sync_channel};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use drivers::camera::{CameraCalibration, Undistorter};
use drivers::npy::read_npz;
use drivers::pressure::{bin_of, counts_to_kpa};
use drivers::recording::{SamplePaths, load_ft, load_sensel, pair_samples, passes_id_filter};
use rayon::prelude::*;
use tensor::{DType, Rng, Tensor};

use crate::imageops::{Jitter, resize_bins, resize_planes, warp_perspective};

/// Train stages jitter; test stages only resize. Both apply the
/// reference's id filter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Train,
    Test,
}

/// Where a pressure label's pad → image homography comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PadPose {
    /// the homography the capture tool saved in `cam_params/` (default)
    #[default]
    Saved,
    /// the ChArUco board re-detected on the raw image, as the reference's
    /// loader does (`preprocess_sensel`); needs the `opencv` feature
    Redetect,
}

impl PadPose {
    /// Refuses what this build cannot do.
    pub fn check(self) -> Result<()> {
        if self == PadPose::Redetect && !cfg!(feature = "opencv") {
            bail!(
                "pad_pose = \"redetect\" needs board detection: build viper with the `opencv` feature \
                 (`cargo build --release -p viper --features opencv`)"
            );
        }
        Ok(())
    }
}

/// How a frame becomes the network's input.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Framing {
    /// undistorted, the whole frame resized to S x S (ViPER, VPEC)
    #[default]
    Square,
    /// VFTS's: the raw frame resized so its short side is S·275/224, then
    /// the S x S crop at its bottom, S·12/224 left of centre (at S = 224:
    /// 640x480 → 366x275, crop at top 51, left 59); no undistortion, as
    /// published (docs/data.md)
    VftsCrop,
}

/// One sample at network resolution.
#[derive(Clone, Debug)]
pub struct Sample {
    /// `3 x S x S`, BGR in [0, 1], undistorted
    pub image: Vec<f32>,
    /// offset-corrected F/T (N, N·m)
    pub ft: [f32; 6],
    /// `S x S` bins, resized as the reference's integer map
    pub bins: Vec<u8>,
    /// `S x S` kPa (bilinear resize of the warped map) for kPa-vs-kPa metrics
    pub kpa: Vec<f32>,
    /// whether a board pose (and so a pressure label) exists
    pub has_pose: bool,
    pub cam: PathBuf,
}

pub struct Dataset {
    pub name: String,
    samples: Vec<SamplePaths>,
    calib: CameraCalibration,
    undist: Mutex<HashMap<(usize, usize), Arc<Undistorter>>>,
    /// the image size of each recording, from its first frame read
    frame_sizes: Mutex<HashMap<PathBuf, (usize, usize)>>,
    pub size: usize,
    pub jitter: Option<Jitter>,
    pad_pose: PadPose,
    framing: Framing,
}

impl Dataset {
    /// Opens the recordings under `roots` (each walked recursively).
    pub fn open(
        name: &str,
        roots: &[PathBuf],
        calibration: &Path,
        stage: Stage,
        size: usize,
        jitter: Option<Jitter>,
    ) -> Result<Self> {
        if roots.is_empty() {
            bail!("{name}: no data folder given");
        }
        for r in roots {
            if !r.is_dir() {
                bail!("{name}: data folder {} does not exist", r.display());
            }
        }
        if size == 0 || !size.is_multiple_of(32) {
            bail!("image size {size}: expected a positive multiple of 32");
        }
        let calib = CameraCalibration::from_npz(calibration)
            .with_context(|| format!("{name}: camera calibration"))?;
        let all = pair_samples(roots).with_context(|| format!("{name}: pairing recordings"))?;
        let mut samples = Vec::with_capacity(all.len());
        for s in all {
            if passes_id_filter(&s.cam_params)? {
                samples.push(s);
            }
        }
        if samples.is_empty() {
            bail!(
                "{name}: no samples under {}",
                roots
                    .iter()
                    .map(|r| r.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        Ok(Dataset {
            name: name.to_string(),
            samples,
            calib,
            undist: Mutex::new(HashMap::new()),
            frame_sizes: Mutex::new(HashMap::new()),
            size,
            jitter: if stage == Stage::Train { jitter } else { None },
            pad_pose: PadPose::Saved,
            framing: Framing::Square,
        })
    }

    /// The network input of another framing (the labels stay S x S maps
    /// of the whole undistorted frame).
    pub fn with_framing(mut self, f: Framing) -> Self {
        self.framing = f;
        self
    }

    /// Labels from the saved homography or a re-detected board.
    pub fn with_pad_pose(mut self, p: PadPose) -> Result<Self> {
        p.check()?;
        self.pad_pose = p;
        Ok(self)
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
    pub fn paths(&self, i: usize) -> &SamplePaths {
        &self.samples[i]
    }

    fn undistorter(&self, w: usize, h: usize) -> Arc<Undistorter> {
        let mut m = self.undist.lock().unwrap_or_else(|e| e.into_inner());
        m.entry((w, h))
            .or_insert_with(|| Arc::new(Undistorter::new(&self.calib, w, h)))
            .clone()
    }

    /// A recording's frames share one size (a frame of another camera or
    /// mode would be undistorted with the wrong maps).
    fn check_frame_size(&self, cam: &Path, w: usize, h: usize) -> Result<()> {
        let recording = cam.parent().and_then(Path::parent).unwrap_or(cam);
        let mut m = self.frame_sizes.lock().unwrap_or_else(|e| e.into_inner());
        let &mut (w0, h0) = m.entry(recording.to_path_buf()).or_insert((w, h));
        if (w, h) != (w0, h0) {
            bail!(
                "{}: the image is {w}x{h}, the other frames of {} are {w0}x{h0}",
                cam.display(),
                recording.display()
            );
        }
        Ok(())
    }

    /// Loads sample `i`; `seed` draws its colour jitter.
    pub fn load(&self, i: usize, seed: u64) -> Result<Sample> {
        let p = &self.samples[i];
        let ft = load_ft(&p.ft)?;
        let (bgr, w, h) = read_bgr(&p.cam)?;
        self.check_frame_size(&p.cam, w, h)?;
        let s = self.size;
        let mut image = match self.framing {
            Framing::Square => to_network_input(&self.undistorter(w, h).apply(&bgr, 3), w, h, s),
            Framing::VftsCrop => vfts_input(&bgr, w, h, s),
        };
        if let Some(j) = &self.jitter {
            j.apply(&mut image, &mut Rng::new(seed));
        }
        let (kpa_full, has_pose) = self.pressure(p, &bgr, w, h)?;
        let bins_full: Vec<u8> = kpa_full.iter().map(|&v| bin_of(v as f64) as u8).collect();
        Ok(Sample {
            image,
            ft: ft.map(|v| v as f32),
            bins: resize_bins(&bins_full, h, w, s, s),
            kpa: resize_planes(&kpa_full, 1, h, w, s, s),
            has_pose,
            cam: p.cam.clone(),
        })
    }

    /// kPa in the undistorted `w x h` image (zeros without a board pose);
    /// `bgr` is the raw frame, for re-detection.
    fn pressure(
        &self,
        p: &SamplePaths,
        bgr: &[u8],
        w: usize,
        h: usize,
    ) -> Result<(Vec<f32>, bool)> {
        let hmat = match self.pad_pose {
            PadPose::Saved => self.saved_homography(p)?,
            PadPose::Redetect => self.redetected_homography(&p.cam, bgr, w, h)?,
        };
        let Some(hmat) = hmat else {
            return Ok((vec![0.0; w * h], false));
        };
        let sensel = load_sensel(&p.sensel)?;
        let kpa: Vec<f32> = sensel
            .data
            .iter()
            .map(|&c| counts_to_kpa(c) as f32)
            .collect();
        let (sh, sw) = (sensel.shape[0], sensel.shape[1]);
        let warped = warp_perspective(&kpa, sh, sw, &hmat, h, w)
            .with_context(|| format!("{}: the homography is singular", p.cam_params.display()))?;
        Ok((warped, true))
    }

    #[cfg(feature = "opencv")]
    fn redetected_homography(
        &self,
        cam: &Path,
        bgr: &[u8],
        w: usize,
        h: usize,
    ) -> Result<Option<[f64; 9]>> {
        use drivers::vision::{BoardDetector, CornerRefinement};
        // the reference's detector: unrefined marker corners, as its labels
        let det = BoardDetector::new(
            &drivers::board::Board::angled_6x2(),
            &self.calib,
            CornerRefinement::Reference,
        )?;
        let found = det
            .register(bgr, w as u32, h as u32)
            .with_context(|| format!("{}: board detection", cam.display()))?;
        Ok(found.map(|(_, (hm, _))| hm))
    }

    #[cfg(not(feature = "opencv"))]
    fn redetected_homography(
        &self,
        _cam: &Path,
        _bgr: &[u8],
        _w: usize,
        _h: usize,
    ) -> Result<Option<[f64; 9]>> {
        PadPose::Redetect.check()?;
        Ok(None)
    }

    /// The saved `cam_params` homography (`None`: the capture saw no board).
    fn saved_homography(&self, p: &SamplePaths) -> Result<Option<[f64; 9]>> {
        let npz = read_npz(&p.cam_params)?;
        let hm = npz
            .get("homography")
            .with_context(|| format!("{}: no `homography` array", p.cam_params.display()))?;
        if hm.data.len() != 9 {
            bail!(
                "{}: `homography` has shape {:?}, expected [3, 3]",
                p.cam_params.display(),
                hm.shape
            );
        }
        if hm.data.iter().all(|&v| v == -1.0) {
            return Ok(None);
        }
        Ok(Some(std::array::from_fn(|i| hm.data[i])))
    }
}

/// Reads an image file as interleaved BGR bytes (OpenCV's order, which the
/// reference's network sees), with its width and height.
pub fn read_bgr(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let (bgr, w, h) = drivers::source::read_bgr(path)?;
    Ok((bgr, w as usize, h as usize))
}

/// Interleaved BGR bytes → `3 x S x S` planes in [0, 1] (the test-stage
/// transform: `/255`, bilinear resize).
pub fn to_network_input(bgr: &[u8], w: usize, h: usize, size: usize) -> Vec<f32> {
    resize_planes(&bgr_planes(bgr, w, h), 3, h, w, size, size)
}

/// Interleaved BGR bytes → `3 x h x w` planes in [0, 1].
fn bgr_planes(bgr: &[u8], w: usize, h: usize) -> Vec<f32> {
    let mut planes = vec![0f32; 3 * w * h];
    for (k, px) in bgr.chunks_exact(3).enumerate() {
        for c in 0..3 {
            planes[c * w * h + k] = px[c] as f32 / 255.0;
        }
    }
    planes
}

/// Interleaved BGR bytes → VFTS's `3 x S x S` input ([`Framing::VftsCrop`]).
pub fn vfts_input(bgr: &[u8], w: usize, h: usize, size: usize) -> Vec<f32> {
    let short = (size * 275).div_ceil(224).max(size);
    // torchvision's Resize(int): the long side is int(short * long / short_in)
    let (rh, rw) = if h <= w {
        (short, (short * w / h).max(size))
    } else {
        ((short * h / w).max(size), short)
    };
    let big = resize_planes(&bgr_planes(bgr, w, h), 3, h, w, rh, rw);
    let top = rh - size;
    let left = (rw / 2).saturating_sub(size * 124 / 224).min(rw - size);
    let mut out = Vec::with_capacity(3 * size * size);
    for c in 0..3 {
        for y in top..top + size {
            let row = (c * rh + y) * rw + left;
            out.extend_from_slice(&big[row..row + size]);
        }
    }
    out
}

/// A batch of samples as tensors.
pub struct Batch {
    /// `B x 3 x S x S`
    pub images: Tensor,
    /// `B x 6`
    pub ft: Tensor,
    pub bins: Vec<usize>,
    pub samples: Vec<Sample>,
}

impl Batch {
    pub fn from_samples(samples: Vec<Sample>, size: usize) -> Batch {
        let b = samples.len();
        let mut img = Vec::with_capacity(b * 3 * size * size);
        let mut ft = Vec::with_capacity(b * 6);
        let mut bins = Vec::with_capacity(b * size * size);
        for s in &samples {
            img.extend_from_slice(&s.image);
            ft.extend_from_slice(&s.ft);
            bins.extend(s.bins.iter().map(|&v| v as usize));
        }
        Batch {
            images: Tensor::from_vec(img, &[b, 3, size, size]),
            ft: Tensor::from_vec(ft, &[b, 6]),
            bins,
            samples,
        }
    }
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.images.dim(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn to_dtype(&self, dt: DType) -> (Tensor, Tensor) {
        (self.images.to_dtype(dt), self.ft.to_dtype(dt))
    }
}

/// Loads a list of indices in parallel; bad samples are an error, or with
/// `skip_bad` are dropped and counted.
pub fn load_many(
    ds: &Dataset,
    idx: &[(usize, u64)],
    skip_bad: bool,
    skipped: &Mutex<Vec<String>>,
) -> Result<Vec<Sample>> {
    let res: Vec<Result<Sample>> = idx.par_iter().map(|&(i, s)| ds.load(i, s)).collect();
    let mut out = Vec::with_capacity(res.len());
    for r in res {
        match r {
            Ok(s) => out.push(s),
            Err(e) if skip_bad => skipped
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .push(format!("{e:#}")),
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// How each step's batch is cut: into `ranks × accumulate` pieces, the
/// same way whatever the rank count, so that 2 ranks × 1 piece and 1 rank ×
/// 2 pieces see the same samples with the same jitter. Rank `r` owns pieces
/// `r·accumulate ..`; each piece is one forward and backward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Split {
    pub rank: usize,
    pub ranks: usize,
    pub accumulate: usize,
}

impl Split {
    /// One piece on one rank: the whole batch at once.
    pub const WHOLE: Split = Split {
        rank: 0,
        ranks: 1,
        accumulate: 1,
    };

    /// The global piece numbers of this rank, in order.
    pub fn piece_numbers(&self) -> std::ops::Range<usize> {
        self.rank * self.accumulate..(self.rank + 1) * self.accumulate
    }

    /// The sample range of global piece `p` of an `n`-sample batch. Pieces
    /// get at least two samples where the batch has them (BatchNorm over
    /// one sample of the heads' `[N, C]` features is undefined), so a
    /// short batch (the end of a pass) fills fewer pieces; the others are
    /// empty.
    pub fn piece(&self, p: usize, n: usize) -> std::ops::Range<usize> {
        let total = self.ranks * self.accumulate;
        let filled = if n < 2 { n } else { total.min(n / 2) };
        if p < filled {
            p * n / filled..(p + 1) * n / filled
        } else {
            0..0
        }
    }
}

/// One step's share of one rank: its pieces (`None` where a piece is
/// empty).
pub struct StepBatch {
    pub pieces: Vec<Option<Batch>>,
}

/// An endless stream of shuffled batches over one dataset (a new shuffle
/// each time it runs out, like re-creating a PyTorch DataLoader iterator;
/// no `drop_last`, but a last batch of one sample is skipped), loaded two
/// steps ahead on a background thread. Every
/// rank draws the same order and jitter; each loads only its own pieces.
pub struct BatchStream {
    rx: Receiver<Result<StepBatch>>,
    pub skipped: Arc<Mutex<Vec<String>>>,
}

impl BatchStream {
    /// `seed` fixes the order and the jitter of every batch.
    pub fn new(ds: Arc<Dataset>, batch: usize, seed: u64, skip_bad: bool, split: Split) -> Self {
        let (tx, rx) = sync_channel(2);
        let skipped = Arc::new(Mutex::new(Vec::new()));
        let sk = skipped.clone();
        // its own threads: a step waiting for its batch on the one worker of
        // a one-thread pool would otherwise hold the thread the loading needs
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(rayon::current_num_threads())
            .thread_name(|i| format!("loader-{i}"))
            .build();
        std::thread::spawn(move || {
            let pool = match pool {
                Ok(p) => p,
                Err(e) => {
                    let _ = tx.send(Err(anyhow::anyhow!(
                        "cannot start the data loader's threads: {e}"
                    )));
                    return;
                }
            };
            let mut rng = Rng::new(seed);
            let n = ds.len();
            loop {
                let mut order: Vec<usize> = (0..n).collect();
                for i in (1..n).rev() {
                    order.swap(i, rng.below(i as u64 + 1) as usize);
                }
                // a last chunk of one sample is left out: BatchNorm cannot
                // train on it (the reference's loader would raise there)
                for chunk in order.chunks(batch).filter(|c| c.len() >= 2) {
                    let idx: Vec<(usize, u64)> =
                        chunk.iter().map(|&i| (i, rng.next_u64())).collect();
                    let r = pool.install(|| load_pieces(&ds, &idx, split, skip_bad, &sk));
                    let stop = r.is_err();
                    if tx.send(r).is_err() || stop {
                        return;
                    }
                }
            }
        });
        BatchStream { rx, skipped }
    }

    pub fn next_step(&self) -> Result<StepBatch> {
        self.rx.recv().context("the data loader thread stopped")?
    }
}

/// Loads this rank's pieces of one step's drawn `(index, seed)` list.
fn load_pieces(
    ds: &Dataset,
    idx: &[(usize, u64)],
    split: Split,
    skip_bad: bool,
    skipped: &Mutex<Vec<String>>,
) -> Result<StepBatch> {
    let mut pieces = Vec::with_capacity(split.accumulate);
    for p in split.piece_numbers() {
        let range = split.piece(p, idx.len());
        if range.is_empty() {
            pieces.push(None);
            continue;
        }
        let s = load_many(ds, &idx[range], skip_bad, skipped)?;
        if s.is_empty() {
            bail!("{}: every sample of a batch failed to load", ds.name)
        }
        pieces.push(Some(Batch::from_samples(s, ds.size)));
    }
    Ok(StepBatch { pieces })
}
