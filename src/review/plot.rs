//! `--plot DIR`: the review's plots as SVG (plotters' SVG backend; the viewer draws the text,
//! so no font files are needed and the SVG embeds as-is in the HTML report).
//!
//! - `joints.svg`: each joint, commanded against measured over time;
//! - `tip_error.svg`: tip position error over time (bucket mean and maximum);
//! - `lateness.svg`: the wake-up lateness histogram (log counts);
//! - `backbone.svg`: the backbone at chosen times, side (x-z) and front (y-z) projections.
//!
//! Fault events are drawn as red vertical lines on the time plots.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use super::analysis::PlotData;
use super::series::Series;
use super::ReviewError;

const COMMANDED: RGBColor = RGBColor(31, 119, 180);
const MEASURED: RGBColor = RGBColor(255, 127, 14);
const FAULT: RGBColor = RGBColor(214, 39, 40);
const FONT: &str = "sans-serif";

/// Plot names, in report order.
pub const PLOTS: [&str; 4] = ["joints", "tip_error", "lateness", "backbone"];

fn err<E: std::fmt::Display>(plot: &'static str) -> impl Fn(E) -> ReviewError {
    move |e| ReviewError::Plot {
        plot,
        reason: e.to_string(),
    }
}

/// A range with some room, never empty.
fn padded(lo: f64, hi: f64) -> std::ops::Range<f64> {
    let span = hi - lo;
    let pad = if span > 1e-12 {
        span * 0.05
    } else {
        lo.abs().max(1.0) * 0.05
    };
    (lo - pad)..(hi + pad)
}

fn time_range(series: &[&Series], faults: &[f64]) -> std::ops::Range<f64> {
    let mut hi = 0.0f64;
    for s in series {
        if let Some((t, _)) = s.points().last() {
            hi = hi.max(t);
        }
    }
    for &f in faults {
        hi = hi.max(f);
    }
    0.0..hi.max(1e-3)
}

fn value_range(series: &[&Series]) -> (f64, f64) {
    series
        .iter()
        .filter_map(|s| s.range())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (a, b)| {
            (lo.min(a), hi.max(b))
        })
}

fn no_data(area: &DrawingArea<SVGBackend, Shift>, title: &str) -> Result<(), String> {
    area.draw(&Text::new(
        format!("{title}: no data in this window"),
        (20, 30),
        (FONT, 16).into_font(),
    ))
    .map_err(|e| e.to_string())
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// Draws into a fresh white SVG of `size` and returns its text.
fn render(
    plot: &'static str,
    size: (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> Result<(), ReviewError>,
) -> Result<String, ReviewError> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(err(plot))?;
        draw(&root)?;
        root.present().map_err(err(plot))?;
    }
    Ok(svg)
}

/// Joints commanded against measured: one panel per axis, tubes down, translation and rotation
/// across.
pub fn joints_svg(data: &PlotData) -> Result<String, ReviewError> {
    let rows = data.joints.len().div_ceil(2).max(1);
    render("joints", (1200, 40 + 260 * rows as u32), |root| {
        let root = root
            .titled("Joints: commanded vs measured", (FONT, 22))
            .map_err(err("joints"))?;
        if data.joints.is_empty() {
            no_data(&root, "joints").map_err(err("joints"))?;
        }
        let panels = root.split_evenly((rows, 2));
        for (j, area) in data.joints.iter().zip(panels.iter()) {
            let series = [&j.commanded, &j.measured];
            let (lo, hi) = value_range(&series);
            if lo > hi {
                no_data(area, &j.label).map_err(err("joints"))?;
                continue;
            }
            let mut chart = ChartBuilder::on(area)
                .caption(&j.label, (FONT, 16))
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(60)
                .build_cartesian_2d(time_range(&series, &data.faults_s), padded(lo, hi))
                .map_err(err("joints"))?;
            chart
                .configure_mesh()
                .x_desc("time [s]")
                .y_desc(j.unit)
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(err("joints"))?;
            draw_faults(&mut chart, &data.faults_s, padded(lo, hi)).map_err(err("joints"))?;
            chart
                .draw_series(LineSeries::new(
                    j.commanded.points().map(|(t, b)| (t, b.mean())),
                    COMMANDED.stroke_width(2),
                ))
                .map_err(err("joints"))?
                .label("commanded")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], COMMANDED));
            chart
                .draw_series(LineSeries::new(
                    j.measured.points().map(|(t, b)| (t, b.mean())),
                    MEASURED.stroke_width(1),
                ))
                .map_err(err("joints"))?
                .label("measured")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], MEASURED));
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .label_font((FONT, 12))
                .draw()
                .map_err(err("joints"))?;
        }
        Ok(())
    })
}

fn draw_faults<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    faults: &[f64],
    y: std::ops::Range<f64>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    for &f in faults {
        chart.draw_series(LineSeries::new(
            [(f, y.start), (f, y.end)],
            FAULT.mix(0.6).stroke_width(1),
        ))?;
    }
    Ok(())
}

/// Tip position error over time: the mean of each time bucket, with its maximum shaded.
pub fn tip_error_svg(data: &PlotData) -> Result<String, ReviewError> {
    render("tip_error", (1200, 360), |root| {
        let s = &data.tip_error;
        let Some((_, hi)) = s.range() else {
            no_data(root, "tip error").map_err(err("tip_error"))?;
            return Ok(());
        };
        let y = 0.0..(hi * 1.08).max(1e-6);
        let mut chart = ChartBuilder::on(root)
            .caption("Tip position error |target - measured|", (FONT, 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .build_cartesian_2d(time_range(&[s], &data.faults_s), y.clone())
            .map_err(err("tip_error"))?;
        chart
            .configure_mesh()
            .x_desc("time [s]")
            .y_desc("mm")
            .draw()
            .map_err(err("tip_error"))?;
        draw_faults(&mut chart, &data.faults_s, y).map_err(err("tip_error"))?;
        chart
            .draw_series(AreaSeries::new(
                s.points().map(|(t, b)| (t, b.max)),
                0.0,
                MEASURED.mix(0.25),
            ))
            .map_err(err("tip_error"))?
            .label("max per bucket")
            .legend(|(x, y)| {
                Rectangle::new([(x, y - 5), (x + 18, y + 5)], MEASURED.mix(0.25).filled())
            });
        chart
            .draw_series(LineSeries::new(
                s.points().map(|(t, b)| (t, b.mean())),
                MEASURED.stroke_width(2),
            ))
            .map_err(err("tip_error"))?
            .label("mean per bucket")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], MEASURED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font((FONT, 12))
            .draw()
            .map_err(err("tip_error"))?;
        Ok(())
    })
}

/// Histogram bins of the lateness plot.
const LATENESS_BINS: usize = 80;

/// Wake-up lateness histogram, log counts, with the p50/p99/p99.9 marked.
pub fn lateness_svg(data: &PlotData) -> Result<String, ReviewError> {
    render("lateness", (1200, 400), |root| {
        let v = &data.lateness_us;
        if v.is_empty() {
            no_data(root, "lateness").map_err(err("lateness"))?;
            return Ok(());
        }
        let (lo, hi) = (v[0].min(0.0), v[v.len() - 1]);
        let width = ((hi - lo) / LATENESS_BINS as f64).max(1e-3);
        let mut counts = [0u64; LATENESS_BINS];
        for &x in v {
            let i = (((x - lo) / width) as usize).min(LATENESS_BINS - 1);
            counts[i] += 1;
        }
        let top = counts.iter().copied().max().unwrap_or(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(format!("Wake-up lateness, {} cycles", v.len()), (FONT, 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .build_cartesian_2d(
                lo..(lo + width * LATENESS_BINS as f64),
                (0.8f64..top * 2.0).log_scale(),
            )
            .map_err(err("lateness"))?;
        chart
            .configure_mesh()
            .x_desc("lateness [us]")
            .y_desc("cycles")
            .draw()
            .map_err(err("lateness"))?;
        chart
            .draw_series(
                counts
                    .iter()
                    .enumerate()
                    .filter(|(_, &c)| c > 0)
                    .map(|(i, &c)| {
                        let x0 = lo + i as f64 * width;
                        Rectangle::new(
                            [(x0, 0.8), (x0 + width * 0.95, c as f64)],
                            COMMANDED.filled(),
                        )
                    }),
            )
            .map_err(err("lateness"))?;
        // Labels at staggered heights (log axis) so close percentiles stay readable.
        for (q, name, height) in [
            (0.5, "p50", 1.5),
            (0.99, "p99", 0.45),
            (0.999, "p99.9", 0.14),
        ] {
            let x = super::analysis::percentile(v, q);
            chart
                .draw_series(LineSeries::new(
                    [(x, 0.8), (x, top * 2.0)],
                    FAULT.mix(0.7).stroke_width(1),
                ))
                .map_err(err("lateness"))?;
            chart
                .draw_series(std::iter::once(Text::new(
                    format!(" {name} {x:.0} us"),
                    (x, (top * height).max(1.0)),
                    (FONT, 13).into_font().color(&FAULT),
                )))
                .map_err(err("lateness"))?;
        }
        Ok(())
    })
}

/// A colour from early (blue) to late (red) for the `k`-th of `n` shapes.
fn ramp(k: usize, n: usize) -> RGBColor {
    let f = if n <= 1 {
        0.0
    } else {
        k as f64 / (n - 1) as f64
    };
    RGBColor(
        (40.0 + 200.0 * f) as u8,
        (90.0 + 40.0 * (1.0 - (2.0 * f - 1.0).abs())) as u8,
        (220.0 - 190.0 * f) as u8,
    )
}

/// The backbone at the chosen times: side view (x against z) and front view (y against z), one
/// colour per time, thicker for outer tubes.
pub fn backbone_svg(data: &PlotData) -> Result<String, ReviewError> {
    render("backbone", (1200, 560), |root| {
        let root = root
            .titled("Backbone shape (from /cannula/backbone)", (FONT, 22))
            .map_err(err("backbone"))?;
        let points = || {
            data.shapes
                .iter()
                .flat_map(|s| s.tubes.iter().flatten())
                .filter(|p| p.iter().all(|v| v.is_finite()))
        };
        if points().next().is_none() {
            no_data(&root, "backbone").map_err(err("backbone"))?;
            return Ok(());
        }
        let (mut zlo, mut zhi, mut lat) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        for p in points() {
            zlo = zlo.min(p[2]);
            zhi = zhi.max(p[2]);
            lat = lat.max(p[0].abs()).max(p[1].abs());
        }
        // Same scale on both axes so curvature reads true.
        let z = padded(zlo, zhi);
        let half = ((z.end - z.start) / 2.0).max(lat * 1.1);
        let panels = root.split_evenly((1, 2));
        for (axis, (area, name)) in panels.iter().zip(["x", "y"]).enumerate() {
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!(
                        "{} projection ({name} against z)",
                        if axis == 0 { "side" } else { "front" }
                    ),
                    (FONT, 16),
                )
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(55)
                .build_cartesian_2d(z.clone(), -half..half)
                .map_err(err("backbone"))?;
            chart
                .configure_mesh()
                .x_desc("z [mm]")
                .y_desc(format!("{name} [mm]"))
                .draw()
                .map_err(err("backbone"))?;
            let n = data.shapes.len();
            for (k, shape) in data.shapes.iter().enumerate() {
                let colour = ramp(k, n);
                for (i, tube) in shape.tubes.iter().enumerate() {
                    // Innermost tube first: outer tubes are drawn thicker.
                    let width = 1 + i as u32;
                    let s = chart
                        .draw_series(LineSeries::new(
                            tube.iter()
                                .filter(|p| p.iter().all(|v| v.is_finite()))
                                .map(|p| (p[2], p[axis])),
                            colour.stroke_width(width),
                        ))
                        .map_err(err("backbone"))?;
                    if i == 0 && axis == 0 {
                        s.label(format!("t = {:.2} s", shape.t_s))
                            .legend(move |(x, y)| {
                                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(3))
                            });
                    }
                }
            }
            if axis == 0 {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperLeft)
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK.mix(0.3))
                    .label_font((FONT, 12))
                    .draw()
                    .map_err(err("backbone"))?;
            }
        }
        Ok(())
    })
}

/// Every plot as `(name, svg)`, in [`PLOTS`] order.
pub fn all_svgs(data: &PlotData) -> Result<Vec<(&'static str, String)>, ReviewError> {
    Ok(vec![
        ("joints", joints_svg(data)?),
        ("tip_error", tip_error_svg(data)?),
        ("lateness", lateness_svg(data)?),
        ("backbone", backbone_svg(data)?),
    ])
}

/// Writes every plot into `dir` as `NAME.svg`; returns the paths.
pub fn write_all(data: &PlotData, dir: &Path) -> Result<Vec<PathBuf>, ReviewError> {
    std::fs::create_dir_all(dir).map_err(|source| ReviewError::Write {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut out = Vec::new();
    for (name, svg) in all_svgs(data)? {
        let path = dir.join(format!("{name}.svg"));
        std::fs::write(&path, svg).map_err(|source| ReviewError::Write {
            path: path.clone(),
            source,
        })?;
        out.push(path);
    }
    Ok(out)
}
