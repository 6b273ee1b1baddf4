//! `tools calibrate`: chessboard camera calibration into the reference's
//! `calibration_data.npz` (`mtx` 3x3, `dist` 1x5, float64). Needs the
//! `opencv` feature; without it the command says how to get it.

use std::path::Path;

/// `"9x6"` → (9, 6): inner corners per row and per column.
pub fn parse_pattern(s: &str) -> anyhow::Result<(u32, u32)> {
    let bad = || anyhow::anyhow!("--pattern {s:?}: expected COLSxROWS inner corners, e.g. 9x6");
    let (c, r) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let c: u32 = c.trim().parse().map_err(|_| bad())?;
    let r: u32 = r.trim().parse().map_err(|_| bad())?;
    anyhow::ensure!(
        c >= 2 && r >= 2,
        "--pattern {s:?}: a chessboard needs at least 2x2 inner corners"
    );
    Ok((c, r))
}

/// What a calibration run reports.
#[derive(Debug)]
pub struct Summary {
    pub rms: f64,
    /// `calibresult.png` beside the output, as the reference's script writes it
    pub preview: Option<std::path::PathBuf>,
    pub used: usize,
    pub rejected: Vec<String>,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub dist: [f64; 5],
}

#[cfg(feature = "opencv")]
pub fn calibrate(images: &Path, pattern: &str, output: &Path) -> anyhow::Result<Summary> {
    let pattern = parse_pattern(pattern)?;
    let files = drivers::vision::calibration_images(images)?;
    let c = drivers::vision::calibrate_chessboard(&files, pattern)?;
    drivers::recording::write_atomic(output, &c.calibration.to_npz())?;
    let k = &c.calibration;
    // the last view undistorted with the alpha = 1 matrix, cropped to its ROI
    let last = c.used.last().expect("a calibration uses at least 3 views");
    let (bgr, w, h) = drivers::vision::calibration_preview(k, last)?;
    let rgb: Vec<u8> = bgr
        .chunks_exact(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    let img = image::RgbImage::from_raw(w, h, rgb).expect("w x h x 3 bytes");
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    let preview = output
        .parent()
        .unwrap_or(Path::new("."))
        .join("calibresult.png");
    drivers::recording::write_atomic(&preview, &png)?;
    Ok(Summary {
        rms: c.rms,
        preview: Some(preview),
        used: c.used.len(),
        rejected: c.rejected.iter().map(|p| p.display().to_string()).collect(),
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        dist: k.dist,
    })
}

#[cfg(not(feature = "opencv"))]
pub fn calibrate(images: &Path, pattern: &str, output: &Path) -> anyhow::Result<Summary> {
    let _ = (images, output);
    parse_pattern(pattern)?;
    anyhow::bail!(
        "this `tools` was built without the `opencv` feature, which chessboard detection needs: \
         install Debian's libopencv-dev libopencv-contrib-dev clang libclang-dev and rebuild with \
         `cargo build --release -p tools --features opencv`"
    )
}
