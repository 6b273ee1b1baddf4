//! Pictures and reports: pressure overlays (the live model's look: kPa ×
//! 255/20 through an inferno colour map, added to the image), F/T bars,
//! training curves (plotters), and the Markdown evaluation report.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use plotters::prelude::*;

use crate::eval::{EvalSet, Example};
use crate::run_dir::RunDir;

static FONT: Once = Once::new();

pub(crate) fn ensure_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
        // the font ships with the crate; failure would be a build defect
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// Kept as the reference's visualisation: 20 kPa saturates.
pub const VIS_MAX_KPA: f32 = 20.0;

/// Matplotlib's inferno at `t` in [0, 1] (clamped), at its 256 levels as
/// an 8-bit colour map (OpenCV's `COLORMAP_INFERNO`) has them: colorous
/// evaluates a spline through matplotlib's 256 samples, which meets every
/// one of them within 1 of 255 (measured over all 256).
pub fn inferno(t: f32) -> [u8; 3] {
    let level = (t.clamp(0.0, 1.0) * 255.0).round() as usize;
    colorous::INFERNO.eval_rational(level, 256).into_array()
}

/// A `3 x S x S` BGR [0, 1] image as RGB.
pub fn to_rgb(image: &[f32], size: usize) -> RgbImage {
    let n = size * size;
    RgbImage::from_fn(size as u32, size as u32, |x, y| {
        let k = y as usize * size + x as usize;
        Rgb([image[2 * n + k], image[n + k], image[k]]
            .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8))
    })
}

/// The image with a pressure map (kPa, same size) added on top.
pub fn overlay(image: &[f32], kpa: &[f32], size: usize) -> RgbImage {
    let mut img = to_rgb(image, size);
    for (k, px) in img.pixels_mut().enumerate() {
        let c = inferno(kpa[k] / VIS_MAX_KPA);
        for (v, add) in px.0.iter_mut().zip(c) {
            *v = v.saturating_add(add);
        }
    }
    img
}

pub(crate) fn upscale(img: &RgbImage, side: u32) -> RgbImage {
    image::imageops::resize(img, side, side, image::imageops::FilterType::Nearest)
}

pub(crate) fn blit(dst: &mut RgbImage, src: &RgbImage, x0: u32, y0: u32) {
    for (x, y, p) in src.enumerate_pixels() {
        if x0 + x < dst.width() && y0 + y < dst.height() {
            dst.put_pixel(x0 + x, y0 + y, *p);
        }
    }
}

pub(crate) fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("PNG encoding")?;
    drivers::recording::write_atomic(path, &bytes)?;
    Ok(())
}

/// Side of an image panel of an example picture.
const PANEL: u32 = 224;

fn draw_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing: {e}")
}

/// One example: the input, the predicted and the true pressure over it with
/// the colour scale, and the true against the predicted F/T (forces and
/// torques on their own axes, values printed).
pub fn example_png(ex: &Example, size: usize, path: &Path) -> Result<()> {
    ensure_font();
    let (w, h) = (3 * PANEL + 40, 36 + PANEL + 52 + 250);
    let mut canvas = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let top = 36;
    blit(
        &mut canvas,
        &upscale(&to_rgb(&ex.image, size), PANEL),
        10,
        top,
    );
    if let Some(p) = &ex.pred_kpa {
        let pred = overlay(&ex.image, p, size);
        blit(&mut canvas, &upscale(&pred, PANEL), PANEL + 20, top);
    }
    if let Some(gt) = &ex.gt_kpa {
        let truth = overlay(&ex.image, gt, size);
        blit(&mut canvas, &upscale(&truth, PANEL), 2 * PANEL + 30, top);
    }
    colour_scale(&mut canvas, PANEL + 20, top + PANEL + 8, 2 * PANEL + 10);
    let mut buf = canvas.into_raw();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let title = ("sans-serif", 14).into_font().color(&BLACK);
        root.draw_text(&format!("{} ({})", ex.name, ex.why), &title, (10, 2))
            .map_err(draw_err)?;
        let gt_title = if ex.gt_kpa.is_some() {
            "true pressure"
        } else {
            "no pressure label (F/T only)"
        };
        let pred_title = if ex.pred_kpa.is_some() {
            "predicted pressure"
        } else {
            "no pressure estimate (F/T network)"
        };
        for (i, t) in ["input", pred_title, gt_title].iter().enumerate() {
            let x = 10 + i as i32 * (PANEL as i32 + 10);
            root.draw_text(t, &title, (x, 18)).map_err(draw_err)?;
        }
        let scale_y = (top + PANEL + 26) as i32;
        let small = ("sans-serif", 12).into_font().color(&BLACK);
        for (kpa, label) in [
            (0.0, "0"),
            (5.0, "5"),
            (10.0, "10"),
            (15.0, "15"),
            (20.0, "20+ kPa"),
        ] {
            let x = (PANEL + 20) as f32 + kpa / VIS_MAX_KPA * (2 * PANEL + 10) as f32;
            // the last label ends at the strip's end
            let shift = if kpa == VIS_MAX_KPA { 56 } else { 4 };
            root.draw_text(label, &small, (x as i32 - shift, scale_y))
                .map_err(draw_err)?;
        }
        let charts = root.margin(top + PANEL + 52, 6, 6, 6);
        let (left, right) = charts.split_horizontally(w / 2);
        ft_chart(
            &left,
            "force (N)",
            ["Fx", "Fy", "Fz"],
            &ex.gt_ft[..3],
            &ex.pred_ft[..3],
        )?;
        ft_chart(
            &right,
            "torque (N·m)",
            ["Tx", "Ty", "Tz"],
            &ex.gt_ft[3..],
            &ex.pred_ft[3..],
        )?;
        root.present().map_err(draw_err)?;
    }
    let img = RgbImage::from_raw(w, h, buf).context("canvas size")?;
    save_png(&img, path)
}

/// The overlay's colours from 0 to `VIS_MAX_KPA` as a strip.
fn colour_scale(img: &mut RgbImage, x0: u32, y0: u32, width: u32) {
    for x in 0..width {
        let c = Rgb(inferno(x as f32 / (width - 1) as f32));
        for y in 0..14 {
            img.put_pixel(x0 + x, y0 + y, c);
        }
    }
}

/// `v`, with values that print as zero printed without a minus sign.
fn no_negative_zero(v: f64) -> f64 {
    if v.abs() < 5e-3 { 0.0 } else { v }
}

/// Three components, true beside predicted, each value printed on its bar.
fn ft_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    names: [&str; 3],
    gt: &[f64],
    pred: &[f64],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let m = pred.iter().chain(gt).fold(1e-3f64, |a, v| a.max(v.abs())) * 1.25;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 15))
        .x_label_area_size(24)
        .y_label_area_size(52)
        // headroom above for the legend
        .build_cartesian_2d(0f64..3.0, -m..1.7 * m)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(7)
        .y_labels(7)
        .x_label_formatter(&|x| {
            // labels at the group centres (i + 0.5)
            if (x.fract() - 0.5).abs() > 1e-6 {
                return String::new();
            }
            names
                .get(*x as usize)
                .map(|s| s.to_string())
                .unwrap_or_default()
        })
        .y_label_formatter(&|v| format!("{:.1}", no_negative_zero(*v)))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(draw_err)?;
    let gt_c = RGBColor(0, 90, 140);
    let pr_c = RGBColor(230, 120, 20);
    for (series, values, colour, dx) in [("true", gt, gt_c, 0.12), ("predicted", pred, pr_c, 0.5)] {
        chart
            .draw_series((0..3).map(|i| {
                let x = i as f64 + dx;
                Rectangle::new([(x, 0.0), (x + 0.38, values[i])], colour.filled())
            }))
            .map_err(draw_err)?
            .label(series)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled()));
        chart
            .draw_series((0..3).map(|i| {
                let v = values[i];
                let y = if v >= 0.0 { v + 0.06 * m } else { v - 0.02 * m };
                let label = format!("{:.2}", no_negative_zero(v));
                Text::new(label, (i as f64 + dx, y), ("sans-serif", 11))
            }))
            .map_err(draw_err)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

fn read_csv(path: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path)
        .map(|t| {
            t.lines()
                .skip(1)
                .map(|l| l.split(',').map(str::to_string).collect())
                .collect()
        })
        .unwrap_or_default()
}

/// `training_curves.png` from the run's CSV logs: loss terms per step and
/// the validation metrics per epoch.
pub fn plot_training(run: &RunDir) -> Result<PathBuf> {
    ensure_font();
    let rows = read_csv(&run.train_log());
    let val = read_csv(&run.val_log());
    let (w, h) = (1100u32, 450u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let (left, right) = root.split_horizontally(600);
        loss_chart(&left, &rows)?;
        validation_chart(&right, &val)?;
        root.present()
            .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
    }
    let path = run.curves();
    save_png(
        &RgbImage::from_raw(w, h, buf).context("canvas size")?,
        &path,
    )?;
    Ok(path)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A CSV field as a number.
fn field(r: &[String], i: usize) -> Option<f64> {
    r.get(i).and_then(|v| v.parse::<f64>().ok())
}

/// The weighted loss terms per step, on a log scale.
fn loss_chart(left: &Area, rows: &[Vec<String>]) -> Result<()> {
    let f = |r: &Vec<String>, i: usize| field(r, i);
    let series: Vec<(&str, usize, RGBColor)> = vec![
        ("total", 5, RGBColor(0, 0, 0)),
        ("pressure", 6, RGBColor(200, 50, 50)),
        ("F/T (full)", 7, RGBColor(50, 120, 200)),
        ("F/T (weak)", 8, RGBColor(50, 180, 120)),
        ("domain", 9, RGBColor(160, 80, 200)),
    ];
    let all: Vec<f64> = rows
        .iter()
        .flat_map(|r| series.iter().filter_map(|s| f(r, s.1)))
        .filter(|v| *v > 0.0)
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = if all.is_empty() {
        (1e-3, 1.0)
    } else {
        (lo * 0.8, hi * 1.25)
    };
    let mut chart = ChartBuilder::on(left)
        .caption("training loss terms (weighted)", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..rows.len().max(1) as f64, (lo..hi).log_scale())
        .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
    chart
        .configure_mesh()
        .x_desc("step")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
    for (name, col, colour) in &series {
        let pts: Vec<(f64, f64)> = rows
            .iter()
            .enumerate()
            .filter_map(|(i, r)| f(r, *col).filter(|v| *v > 0.0).map(|v| (i as f64, v)))
            .collect();
        if pts.is_empty() {
            continue;
        }
        let c = *colour;
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(1)))
            .map_err(|e| anyhow::anyhow!("drawing: {e}"))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], c));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;

    Ok(())
}

/// The validation metrics per epoch, a colour per set.
fn validation_chart(right: &Area, val: &[Vec<String>]) -> Result<()> {
    let f = |r: &Vec<String>, i: usize| field(r, i);
    let epochs = val.iter().filter_map(|r| f(r, 0)).fold(0f64, f64::max) + 1.0;
    let mut chart = ChartBuilder::on(right)
        .caption("validation", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(-0.5f64..epochs - 0.5, 0f64..1.0)
        .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
    let sets: Vec<String> = {
        let mut s: Vec<String> = val.iter().filter_map(|r| r.get(1).cloned()).collect();
        s.dedup();
        s.sort();
        s.dedup();
        s
    };
    let palette = [RGBColor(200, 50, 50), RGBColor(50, 120, 200)];
    for (si, set) in sets.iter().enumerate() {
        for (metric, col, dashed) in [("vol IoU", 3, false), ("contact acc", 4, true)] {
            let pts: Vec<(f64, f64)> = val
                .iter()
                .filter(|r| r.get(1) == Some(set))
                .filter_map(|r| Some((f(r, 0)?, f(r, col)?)))
                .collect();
            let c = palette[si % 2];
            let style = if dashed {
                c.mix(0.5).stroke_width(2)
            } else {
                c.stroke_width(2)
            };
            chart
                .draw_series(LineSeries::new(pts.clone(), style))
                .map_err(|e| anyhow::anyhow!("drawing: {e}"))?
                .label(format!("{set}: {metric}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], style));
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(|e| anyhow::anyhow!("drawing: {e}"))?;
    Ok(())
}

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

/// The Markdown tables of one evaluated set (pressure, when it has labels,
/// then F/T), the model beside the zero guesser.
pub fn metrics_table(s: &EvalSet, paper_sample: bool) -> String {
    let mut t = String::new();
    if s.pressure.labelled() {
        t.push_str(&pressure_table(s, paper_sample));
        t.push('\n');
    }
    t.push_str(&force_table(s));
    t
}

/// The pressure metrics: kPa against kPa and as the released evaluator
/// (both scoring frames without a board pose as empty maps), and, when
/// there are such frames, kPa against kPa over the posed frames only.
fn pressure_table(s: &EvalSet, paper_sample: bool) -> String {
    let (m, z) = (&s.pressure, &s.zero_pressure);
    let unposed = m.kpa.images() - m.kpa_posed.images();
    let mut cols = vec![
        ("kPa vs kPa", &m.kpa, &z.kpa),
        ("released evaluator", &m.released, &z.released),
    ];
    if unposed > 0 {
        cols.push(("kPa vs kPa, posed frames only", &m.kpa_posed, &z.kpa_posed));
    }
    let mut t = String::new();
    let sample = if paper_sample {
        "the released evaluator's sample"
    } else {
        "every frame"
    };
    let _ = writeln!(
        t,
        "Pressure ({sample}; {} of {} frames have no board pose{}):\n",
        unposed,
        m.kpa.images(),
        if unposed > 0 {
            ", scored as empty true maps as the released evaluator does, and left out in the last column"
        } else {
            ""
        }
    );
    let head: Vec<String> = cols.iter().map(|c| c.0.to_string()).collect();
    let zero: Vec<String> = cols
        .iter()
        .map(|c| format!("zero guesser, {}", c.0))
        .collect();
    let _ = writeln!(
        t,
        "| metric | {} | {} |\n|---|{}",
        head.join(" | "),
        zero.join(" | "),
        "---|".repeat(2 * cols.len())
    );
    type Metric = fn(&crate::metrics::PressureMetrics) -> String;
    let rows: [(&str, Metric); 6] = [
        ("contact accuracy, % (any pixel > 1 kPa)", |p| {
            pct(p.contact_accuracy())
        }),
        ("volumetric IoU, %", |p| pct(p.volumetric_iou())),
        ("log volumetric IoU, %", |p| pct(p.log_volumetric_iou())),
        ("contact IoU, % (mean of contact / no-contact)", |p| {
            pct(p.contact_iou())
        }),
        ("MSE, kPa²", |p| format!("{:.3}", p.mse())),
        ("MAE, kPa", |p| format!("{:.3}", p.mae())),
    ];
    for (name, f) in rows {
        let model: Vec<String> = cols.iter().map(|c| f(c.1)).collect();
        let zero: Vec<String> = cols.iter().map(|c| f(c.2)).collect();
        let _ = writeln!(
            t,
            "| {name} | {} | {} |",
            model.join(" | "),
            zero.join(" | ")
        );
    }
    t
}

/// The F/T metrics (every frame), the model beside the zero guesser.
fn force_table(s: &EvalSet) -> String {
    let mut t = String::new();
    if !s.ft_trained() {
        t.push_str(
            "These weights' F/T head was not trained (its loss weights were 0, as VPEC's): \
             the F/T figures are those of its initialisation.\n\n",
        );
    }
    let _ = writeln!(t, "| F/T metric | model | zero guesser |\n|---|---|---|");
    let mut row = |name: &str, a: String, b: String| {
        let _ = writeln!(t, "| {name} | {a} | {b} |");
    };
    let (f, fz) = (&s.force, &s.zero_force);
    row(
        "weak contact accuracy, % (‖F‖ > 3 N)",
        f.weak_contact_accuracy().map_or("–".into(), pct),
        fz.weak_contact_accuracy().map_or("–".into(), pct),
    );
    row(
        "RMSE force, N (pooled over Fx, Fy, Fz)",
        format!("{:.3}", f.rmse_force()),
        format!("{:.3}", fz.rmse_force()),
    );
    row(
        "RMSE torque, N·m (pooled over Tx, Ty, Tz)",
        format!("{:.4}", f.rmse_torque()),
        format!("{:.4}", fz.rmse_torque()),
    );
    let (mf, mt) = f.rmse_magnitudes();
    let (zf, zt) = fz.rmse_magnitudes();
    row(
        "RMSE of ‖F‖, N / of ‖T‖, N·m",
        format!("{mf:.3} / {mt:.4}"),
        format!("{zf:.3} / {zt:.4}"),
    );
    let comp = |v: [f64; 6]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    row(
        "RMSE per component (Fx, Fy, Fz, Tx, Ty, Tz)",
        comp(f.rmse_components()),
        comp(fz.rmse_components()),
    );
    t
}

/// The paper's Table I: per network, on the fully labelled test set
/// (`full`) contact accuracy and volumetric IoU (kPa vs kPa, and as the
/// released evaluator), on the weakly labelled one (`weak`) the contact
/// accuracy (‖F‖ > 3 N against the predicted pressure) and the F/T RMSEs;
/// "–" where a network does not estimate it (or its weights did not train
/// it: VPEC's F/T head) or the set is missing. The zero guesser closes it.
pub fn table_one(rows: &[(String, &[EvalSet])], full: &str, weak: &str) -> String {
    let mut t = format!(
        "| method | {full}: contact acc. % | {full}: vol. IoU % (kPa vs kPa) | {full}: vol. IoU % (released evaluator) \
         | {weak}: contact acc. % (‖F‖ > 3 N) | {weak}: RMSE_F (N) | {weak}: RMSE_T (N·m) |\n|---|---|---|---|---|---|---|\n"
    );
    fn find<'a>(sets: &'a [EvalSet], name: &str) -> Option<&'a EvalSet> {
        sets.iter().find(|s| s.name == name)
    }
    for (label, sets) in rows {
        let (f, w) = (find(sets, full), find(sets, weak));
        let pressure = f.filter(|s| s.pressure_trained()).map(|s| &s.pressure);
        let contact = w.filter(|s| s.pressure_trained()).map(|s| &s.force);
        let ft = w.filter(|s| s.ft_trained()).map(|s| &s.force);
        t.push_str(&table_one_row(label, pressure, contact, ft));
    }
    if let Some((_, sets)) = rows.first() {
        let (f, w) = (find(sets, full), find(sets, weak));
        let zf = w.map(|s| &s.zero_force);
        t.push_str(&table_one_row(
            "zero guesser",
            f.map(|s| &s.zero_pressure),
            zf,
            zf,
        ));
    }
    t
}

fn table_one_row(
    label: &str,
    pressure: Option<&crate::eval::PressureScores>,
    contact: Option<&crate::metrics::ForceMetrics>,
    ft: Option<&crate::metrics::ForceMetrics>,
) -> String {
    let dash = || "–".to_string();
    let (acc, iou, rel) = match pressure.filter(|p| p.labelled()) {
        Some(p) => (
            pct(p.kpa.contact_accuracy()),
            pct(p.kpa.volumetric_iou()),
            pct(p.released.volumetric_iou()),
        ),
        None => (dash(), dash(), dash()),
    };
    let wacc = contact
        .and_then(|m| m.weak_contact_accuracy())
        .map_or_else(dash, pct);
    let (rf, rt) = ft.map_or_else(
        || (dash(), dash()),
        |m| {
            (
                format!("{:.3}", m.rmse_force()),
                format!("{:.4}", m.rmse_torque()),
            )
        },
    );
    format!("| {label} | {acc} | {iou} | {rel} | {wacc} | {rf} | {rt} |\n")
}

/// Writes `report.md` and its pictures under `dir`.
pub fn write_report(
    dir: &Path,
    title: &str,
    intro: &str,
    sets: &[EvalSet],
    paper_sample: bool,
) -> Result<PathBuf> {
    let pics = dir.join("report_images");
    std::fs::create_dir_all(&pics).with_context(|| format!("{}: cannot create", pics.display()))?;
    let mut md = format!("# {title}\n\n{intro}\n\n");
    if dir.join("training_curves.png").exists() {
        md.push_str("## Training\n\n![training curves](training_curves.png)\n\n");
    }
    for s in sets {
        let _ = writeln!(
            md,
            "## {} ({} images, {} with a board pose)\n",
            s.name,
            s.images,
            s.pressure.kpa_posed.images()
        );
        if !s.skipped.is_empty() {
            let _ = writeln!(
                md,
                "{} samples could not be read and were skipped; first: `{}`\n",
                s.skipped.len(),
                s.skipped[0]
            );
        }
        md.push_str(&metrics_table(s, paper_sample));
        md.push('\n');
        for (k, ex) in s.examples.iter().enumerate() {
            let name = format!("{}_{k}.png", s.name);
            example_png(ex, s.size, &pics.join(&name))?;
            let _ = writeln!(md, "![{} ({})](report_images/{name})\n", ex.name, ex.why);
        }
    }
    let path = dir.join("report.md");
    drivers::recording::write_atomic(&path, md.as_bytes())?;
    Ok(path)
}

/// Writes the report of an evaluation into `o.out` (`report.md` and its
/// pictures) and returns its path.
pub fn write_evaluation(
    o: &crate::eval::EvalOptions,
    ev: &crate::eval::Evaluation,
    title: &str,
    intro: &str,
) -> Result<PathBuf> {
    let (sets, size) = (&ev.sets, ev.size);
    std::fs::create_dir_all(&o.out)
        .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", o.out.display()))?;
    let sample = if o.paper_compatible {
        "Sample: 1000 images per set drawn with replacement (seeded), as the released stand-alone evaluator."
    } else {
        "Sample: every image of each set."
    };
    let products = match o.precision {
        crate::network::Precision::F32 => "float32",
        crate::network::Precision::Bf16 => {
            "products (convolutions, matrix products) in bf16 with float32 sums"
        }
    };
    let intro = format!(
        "{intro}\n\nWeights: `{}`; network input {size}x{size}; {products}. {sample}\n\n\
         Metrics: volumetric IoU = Σ min / Σ max over all pixels of the set; \
         contact = any pixel above 1 kPa; weak contact = ‖F‖ > 3 N; RMSEs pooled over components. \
         \"kPa vs kPa\" compares predicted bin values with the true kPa map; \
         \"released evaluator\" reproduces the authors' evaluator, whose ground truth is the bin \
         index (0-8) compared with predicted kPa (which is how the paper's volumetric IoUs were very \
         likely computed); both score a frame without a board pose against an empty map, as that \
         evaluator does. The zero guesser predicts no pressure and zero F/T.",
        o.weights.display()
    );
    let path = write_report(&o.out, title, &intro, sets, o.paper_compatible)?;
    if !o.quiet {
        eprintln!("report: {}", path.display());
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    /// Matplotlib's own inferno table at levels 0, 64, 128, 192 and 255,
    /// within one level, and clamping outside [0, 1].
    #[test]
    fn inferno_is_matplotlibs() {
        let table = [
            (0, [0x00, 0x00, 0x04]),
            (64, [0x57, 0x10, 0x6e]),
            (128, [0xbc, 0x37, 0x54]),
            (192, [0xf9, 0x8e, 0x09]),
            (255, [0xfc, 0xff, 0xa4]),
        ];
        for (level, want) in table {
            let got = super::inferno(level as f32 / 255.0);
            for (g, w) in got.iter().zip(want) {
                assert!(
                    g.abs_diff(w) <= 1,
                    "level {level}: {got:?}, matplotlib {want:?}"
                );
            }
        }
        assert_eq!(super::inferno(-3.0), super::inferno(0.0));
        assert_eq!(super::inferno(7.0), super::inferno(1.0));
    }
}
