//! Browsing a recording (`tools view`): for every k-th frame a PNG with the
//! undistorted camera image under its pressure label (the Sensel frame
//! warped by the saved board homography, as training sees it), the F/T
//! reading and the robot state; plus `ft.png`, the six F/T channels over the
//! whole recording with the shown frames marked, and an `index.md`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use image::{Rgb, RgbImage};
use plotters::prelude::*;

use crate::data::{Dataset, Stage};
use crate::report::{blit, ensure_font, overlay, save_png, upscale};
use drivers::recording::{ROBOT_STATES, load_state, parse_stamp};

pub struct ViewOptions {
    pub recording: PathBuf,
    pub calibration: PathBuf,
    pub out: PathBuf,
    /// every k-th frame gets a picture
    pub every: usize,
    /// network resolution the label is shown at (a multiple of 32)
    pub size: usize,
}

#[derive(Debug)]
pub struct ViewSummary {
    pub frames: usize,
    pub pictures: Vec<PathBuf>,
    pub plot: PathBuf,
    pub index: PathBuf,
}

const FT_NAMES: [&str; 6] = ["Fx", "Fy", "Fz", "Tx", "Ty", "Tz"];

pub fn view(o: &ViewOptions) -> Result<ViewSummary> {
    if o.every == 0 {
        bail!("--every 0: expected a positive frame step");
    }
    let ds = Dataset::open(
        "recording",
        std::slice::from_ref(&o.recording),
        &o.calibration,
        Stage::Test,
        o.size,
        None,
    )?;
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    ensure_font();
    let bar = indicatif::ProgressBar::new(ds.len() as u64);
    let mut ft_all = Vec::with_capacity(ds.len());
    let mut t_all = Vec::with_capacity(ds.len());
    let mut pictures = Vec::new();
    let mut index = format!(
        "# {}\n\n{} frames; every {} shown. Pressure: the Sensel frame warped by the saved board pose (kPa, inferno, 0-20).\n\n![F/T](ft.png)\n\n",
        o.recording.display(),
        ds.len(),
        o.every
    );
    let t0 = stamp_s(&ds.paths(0).cam);
    for i in 0..ds.len() {
        let s = ds.load(i, 0)?;
        let t = stamp_s(&ds.paths(i).cam).zip(t0).map(|(t, t0)| t - t0);
        ft_all.push(s.ft);
        t_all.push(t.unwrap_or(i as f64));
        if i % o.every == 0 {
            let state = load_state(&ds.paths(i).state)?;
            let name = format!("frame_{i:05}.png");
            let path = o.out.join(&name);
            frame_png(&s, &state, i, t, o.size, &path)?;
            let _ = writeln!(
                index,
                "- frame {i} ({}): ![{name}]({name})",
                s.cam.display()
            );
            pictures.push(path);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let plot = o.out.join("ft.png");
    ft_plot(&t_all, &ft_all, o.every, &plot)?;
    let index_path = o.out.join("index.md");
    drivers::recording::write_atomic(&index_path, index.as_bytes())?;
    Ok(ViewSummary {
        frames: ds.len(),
        pictures,
        plot,
        index: index_path,
    })
}

/// Seconds of a recording file's time stamp (`<s>_<ms>` names).
fn stamp_s(p: &Path) -> Option<f64> {
    parse_stamp(p.file_stem()?.to_str()?).map(|ms| ms as f64 / 1000.0)
}

fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing: {e:?}")
}

fn frame_png(
    s: &crate::data::Sample,
    state: &[f64; 14],
    i: usize,
    t: Option<f64>,
    size: usize,
    path: &Path,
) -> Result<()> {
    let side = 384u32;
    let (w, h) = (side + 330, side + 20);
    let mut canvas = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    blit(
        &mut canvas,
        &upscale(&overlay(&s.image, &s.kpa, size), side),
        10,
        10,
    );
    let max_kpa = s.kpa.iter().fold(0f32, |a, &v| a.max(v));
    let contact = s.kpa.iter().filter(|&&v| v >= 1.0).count();
    let mut lines = vec![
        format!(
            "frame {i}{}",
            t.map(|t| format!("  t = {t:.2} s")).unwrap_or_default()
        ),
        if s.has_pose {
            format!("pressure: max {max_kpa:.1} kPa, {contact} px >= 1 kPa")
        } else {
            "pressure: no board pose (F/T only)".into()
        },
        String::new(),
        "F/T (offset removed)".into(),
    ];
    for (k, n) in FT_NAMES.iter().enumerate() {
        let unit = if k < 3 { "N" } else { "N m" };
        lines.push(format!("  {n} {:>9.3} {unit}", s.ft[k]));
    }
    lines.push(String::new());
    lines.push("robot state".into());
    for (k, n) in ROBOT_STATES.iter().enumerate() {
        lines.push(format!("  {n:<18} {:>8.4}", state[k]));
    }
    let mut buf = canvas.into_raw();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let font = ("sans-serif", 13).into_font().color(&BLACK);
        for (k, l) in lines.iter().enumerate() {
            root.draw_text(l, &font, (side as i32 + 22, 12 + 14 * k as i32))
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    save_png(&RgbImage::from_raw(w, h, buf).context("canvas size")?, path)
}

fn ft_plot(t: &[f64], ft: &[[f32; 6]], every: usize, path: &Path) -> Result<()> {
    let (w, h) = (1000u32, 520u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let (top, bottom) = root.split_vertically(h / 2);
        let t_max = t.iter().fold(1e-3f64, |a, &v| a.max(v));
        let colours = [
            RGBColor(200, 50, 50),
            RGBColor(50, 150, 50),
            RGBColor(50, 80, 200),
        ];
        for (area, base, title) in [(&top, 0usize, "force (N)"), (&bottom, 3, "torque (N m)")] {
            let m = ft
                .iter()
                .flat_map(|f| f[base..base + 3].iter())
                .fold(1e-3f32, |a, v| a.max(v.abs())) as f64
                * 1.1;
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 14))
                .margin(8)
                .x_label_area_size(25)
                .y_label_area_size(50)
                .build_cartesian_2d(0f64..t_max, -m..m)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc("s")
                .label_style(("sans-serif", 11))
                .draw()
                .map_err(draw_err)?;
            for (k, c) in colours.iter().enumerate() {
                let pts: Vec<(f64, f64)> = t
                    .iter()
                    .zip(ft)
                    .map(|(&x, f)| (x, f[base + k] as f64))
                    .collect();
                let c = *c;
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                    .map_err(draw_err)?
                    .label(FT_NAMES[base + k])
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], c));
            }
            // the frames that have a picture
            chart
                .draw_series(
                    t.iter()
                        .step_by(every)
                        .map(|&x| PathElement::new(vec![(x, -m), (x, -m * 0.9)], BLACK.mix(0.5))),
                )
                .map_err(draw_err)?;
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 11))
                .draw()
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    save_png(&RgbImage::from_raw(w, h, buf).context("canvas size")?, path)
}
