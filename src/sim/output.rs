//! CSV files and plots (PNG and SVG) of simulation results.

use super::cases::{Case1Run, CASE2_D_PD};
use super::{Row, Summary};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::fmt::Write as _;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Why results could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// A plot could not be drawn.
    #[error("cannot draw plot {path}: {message}")]
    Plot {
        /// The file.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
}

fn write_file(path: &Path, text: &str) -> Result<(), OutputError> {
    let io = |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = fs::File::create(path).map_err(io)?;
    f.write_all(text.as_bytes()).map_err(io)
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |t| format!("{t:.6}"))
}

/// Header of the per-step time series.
pub const TIMESERIES_HEADER: &str = "t,x1,x2,v1,v2,xi1,xi2,l1,l2,u1,u2,force_n,sinkage_m,k_i,d_i,f_s,f_p1,f_p2,f_pd,gate,x_d,x_v2,x_v1_1,x_v1_2";

fn push_row(s: &mut String, r: &Row) {
    let c = &r.c;
    let _ = writeln!(
        s,
        "{:.4},{:.7},{:.7},{:.6},{:.6},{:.6e},{:.6e},{:.7},{:.7},{:.5},{:.5},{:.5},{:.7},{:.4},{:.4},{:.5},{:.5},{:.5},{:.4},{},{:.7},{:.7},{:.7},{:.7}",
        r.t, r.x[0], r.x[1], r.v[0], r.v[1], r.xi[0], r.xi[1], r.l[0], r.l[1], r.u[0], r.u[1],
        r.force, r.sinkage, c.k_i, c.d_i, c.f_s, c.f_p[0], c.f_p[1], c.f_pd, u8::from(c.gate),
        c.x_d, c.x_v2, c.x_v1[0], c.x_v1[1]
    );
}

/// Writes a time series, keeping every `every`-th step.
pub fn write_timeseries(path: &Path, rows: &[Row], every: usize) -> Result<(), OutputError> {
    let mut s = String::with_capacity(rows.len() / every.max(1) * 200 + 200);
    s.push_str(TIMESERIES_HEADER);
    s.push('\n');
    for r in rows.iter().step_by(every.max(1)) {
        push_row(&mut s, r);
    }
    write_file(path, &s)
}

/// Writes `summary.csv` of a custom run.
pub fn write_summary(path: &Path, s: &Summary) -> Result<(), OutputError> {
    let text = format!(
        "stiffness,d_pd,k_i_init,k_i_final,force_n,sinkage_m,trigger_s\n{},{},{:.6},{:.6},{:.6},{:.7},{}\n",
        s.stiffness,
        s.d_pd,
        s.k_i_init,
        s.k_i_final,
        s.force_n,
        s.sinkage_m,
        opt(s.trigger_s)
    );
    write_file(path, &text)
}

/// Writes Case 1's CSV files and Figs. 4–6 into `dir`.
pub fn write_case1(dir: &Path, runs: &[Case1Run], every: usize) -> Result<(), OutputError> {
    let mut s = String::from("d_pd,k_i_init,k_i_final,force_n,sinkage_m,trigger_s\n");
    for r in runs {
        let m = &r.summary;
        let _ = writeln!(
            s,
            "{},{:.6},{:.6},{:.6},{:.7},{}",
            m.d_pd,
            m.k_i_init,
            m.k_i_final,
            m.force_n,
            m.sinkage_m,
            opt(m.trigger_s)
        );
    }
    write_file(&dir.join("case1_summary.csv"), &s)?;

    let mut ts = format!("d_pd,{TIMESERIES_HEADER}\n");
    for r in runs {
        for row in r.rows.iter().step_by(every.max(1)) {
            let _ = write!(ts, "{},", r.summary.d_pd);
            push_row(&mut ts, row);
        }
    }
    write_file(&dir.join("case1_timeseries.csv"), &ts)?;

    let series = |f: &dyn Fn(&Row) -> f64| -> Vec<Series> {
        runs.iter()
            .enumerate()
            .map(|(i, r)| Series {
                label: format!("D_pd = {}", r.summary.d_pd),
                points: r.rows.iter().step_by(10).map(|w| (w.t, f(w))).collect(),
                color: palette(i, runs.len()),
                dashed: false,
            })
            .collect()
    };
    let k = runs.first().map_or(0.0, |r| r.summary.stiffness);
    plot(
        &dir.join("fig4_k_i"),
        &format!("Fig. 4: K_i vs time (K = {k} N/m)"),
        ("time [s]", "K_i [N/m]"),
        &series(&|w| w.c.k_i),
    )?;
    plot(
        &dir.join("fig5_contact_force"),
        "Fig. 5: contact force |f_c| vs time",
        ("time [s]", "contact force [N]"),
        &series(&|w| w.force),
    )?;
    let mut fig6 = Vec::new();
    for (i, r) in runs
        .iter()
        .filter(|r| r.summary.d_pd == 0.0 || r.summary.d_pd == 900.0)
        .enumerate()
    {
        for j in 0..2 {
            fig6.push(Series {
                label: format!("x{} (D_pd = {})", j + 1, r.summary.d_pd),
                points: r
                    .rows
                    .iter()
                    .step_by(10)
                    .map(|w| (w.t, w.x[j] * 1e3))
                    .collect(),
                color: if i == 0 {
                    BLUE.to_rgba()
                } else {
                    RED.to_rgba()
                },
                dashed: false,
            });
        }
    }
    if let Some(r) = runs.first() {
        let t_end = r.rows.last().map_or(10.0, |w| w.t);
        let (xm, w) = (r.summary.center, r.summary.width);
        // Object surfaces before contact: x_m ± W/2.
        for (label, y) in [
            ("object surface", (xm + 0.5 * w) * 1e3),
            ("", (xm - 0.5 * w) * 1e3),
        ] {
            fig6.push(Series {
                label: label.into(),
                points: vec![(0.0, y), (t_end, y)],
                color: BLACK.to_rgba(),
                dashed: true,
            });
        }
    }
    plot(
        &dir.join("fig6_finger_positions"),
        "Fig. 6: fingertip positions, D_pd = 0 and 900",
        ("time [s]", "x_j [mm]"),
        &fig6,
    )?;
    // Figs. 4-6 and ξ as stacked panels, each with its own unit.
    let panel = |y_label: &str, f: &dyn Fn(&Row) -> f64, log_y: bool| Panel {
        y_label: y_label.into(),
        series: series(f),
        log_y,
    };
    plot_panels(
        &dir.join("case1_panels"),
        &format!("Case 1 (K = {k} N/m): K_i, contact force, finger 1, ξ1 per D_pd"),
        "time [s]",
        &[
            panel("K_i [N/m]", &|w| w.c.k_i, false),
            panel("contact force [N]", &|w| w.force, false),
            panel("x1 [mm]", &|w| w.x[0] * 1e3, false),
            panel("O-RLI ξ1 (log)", &|w| w.xi[0], true),
        ],
    )
}

/// Writes Case 2's CSV file and Figs. 7–9 into `dir`.
pub fn write_case2(dir: &Path, runs: &[Summary]) -> Result<(), OutputError> {
    let mut s = String::from("stiffness,d_pd,k_i_final,force_n,sinkage_m\n");
    for m in runs {
        let _ = writeln!(
            s,
            "{},{},{:.6},{:.6},{:.7}",
            m.stiffness, m.d_pd, m.k_i_final, m.force_n, m.sinkage_m
        );
    }
    write_file(&dir.join("case2_summary.csv"), &s)?;
    let series = |f: &dyn Fn(&Summary) -> f64| -> Vec<Series> {
        CASE2_D_PD
            .iter()
            .enumerate()
            .map(|(i, &d)| Series {
                label: format!("D_pd = {d}"),
                points: runs
                    .iter()
                    .filter(|m| m.d_pd == d)
                    .map(|m| (m.stiffness, f(m)))
                    .collect(),
                color: palette(i, CASE2_D_PD.len()),
                dashed: false,
            })
            .collect()
    };
    plot(
        &dir.join("fig7_k_i_vs_stiffness"),
        "Fig. 7: steady-state K_i vs object stiffness",
        ("object stiffness K [N/m]", "K_i [N/m]"),
        &series(&|m| m.k_i_final),
    )?;
    plot(
        &dir.join("fig8_force_vs_stiffness"),
        "Fig. 8: steady-state contact force vs object stiffness",
        ("object stiffness K [N/m]", "contact force [N]"),
        &series(&|m| m.force_n),
    )?;
    plot(
        &dir.join("fig9_sinkage_vs_stiffness"),
        "Fig. 9: steady-state sinkage vs object stiffness",
        ("object stiffness K [N/m]", "sinkage ΔW [mm]"),
        &series(&|m| m.sinkage_m * 1e3),
    )
}

/// One line of a plot.
pub struct Series {
    /// Legend text ("" for none).
    pub label: String,
    /// (x, y) points.
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub color: RGBAColor,
    /// Dashed line.
    pub dashed: bool,
}

fn palette(i: usize, n: usize) -> RGBAColor {
    let h = i as f64 / n.max(1) as f64 * 0.8;
    HSLColor(h, 0.8, 0.45).to_rgba()
}

/// One panel of a stacked plot: its own quantity, unit and y axis.
pub struct Panel {
    /// Y axis description with its unit, e.g. `"force [N]"`.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// Logarithmic y axis (for ξ, which spans decades).
    pub log_y: bool,
}

/// Draws `series` into `<stem>.png` and `<stem>.svg` (one panel).
pub fn plot(
    stem: &Path,
    title: &str,
    axes: (&str, &str),
    series: &[Series],
) -> Result<(), OutputError> {
    let panel = Panel {
        y_label: axes.1.to_string(),
        series: series
            .iter()
            .map(|s| Series {
                label: s.label.clone(),
                points: s.points.clone(),
                color: s.color,
                dashed: s.dashed,
            })
            .collect(),
        log_y: false,
    };
    plot_panels(stem, title, axes.0, &[panel])
}

/// Draws `panels` stacked (shared x axis, each with its own y axis and
/// unit) into `<stem>.png` and `<stem>.svg`.
pub fn plot_panels(
    stem: &Path,
    title: &str,
    x_label: &str,
    panels: &[Panel],
) -> Result<(), OutputError> {
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let size = (
        1000,
        if panels.len() <= 1 {
            640
        } else {
            120 + 260 * panels.len() as u32
        },
    );
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_panels(&root, title, x_label, panels).map_err(|message| OutputError::Plot {
            path: png.clone(),
            message,
        })?;
    }
    let root = SVGBackend::new(&svg, size).into_drawing_area();
    draw_panels(&root, title, x_label, panels).map_err(|message| OutputError::Plot {
        path: svg.clone(),
        message,
    })
}

fn draw_panels<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    panels: &[Panel],
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(e)?;
    // One x range for all panels.
    let (mut x0, mut x1) = (f64::MAX, f64::MIN);
    for &(x, _) in panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter()))
    {
        x0 = x0.min(x);
        x1 = x1.max(x);
    }
    if x0 > x1 {
        (x0, x1) = (0.0, 1.0);
    }
    let x1 = x1.max(x0 + 1e-9);
    let areas = root.split_evenly((panels.len().max(1), 1));
    let labels = |p: &Panel| p.series.iter().map(|s| s.label.clone()).collect::<Vec<_>>();
    for (i, (area, p)) in areas.iter().zip(panels).enumerate() {
        // A legend repeated from the panel above is left out.
        let legend = i == 0 || labels(p) != labels(&panels[i - 1]);
        let last = i + 1 == panels.len();
        let xl = if last { x_label } else { "" };
        let pts = p.series.iter().flat_map(|s| s.points.iter());
        let (mut y0, mut y1) = (f64::MAX, f64::MIN);
        for &(_, y) in pts.filter(|(_, y)| y.is_finite() && (!p.log_y || *y > 0.0)) {
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if y0 > y1 {
            (y0, y1) = if p.log_y { (0.1, 1.0) } else { (0.0, 1.0) };
        }
        if p.log_y {
            let (lo, hi) = (y0 * 0.8, (y1 * 1.25).max(y0 * 1.01));
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(if last { 44 } else { 24 })
                .y_label_area_size(80)
                .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
                .map_err(e)?;
            chart
                .configure_mesh()
                .x_desc(xl)
                .y_desc(p.y_label.as_str())
                // Label the decades only; the minor lines stay unlabelled.
                .y_label_formatter(&|v| {
                    let d = v.log10();
                    if (d - d.round()).abs() < 1e-6 {
                        format!("{v:.0e}")
                    } else {
                        String::new()
                    }
                })
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(e)?;
            draw_lines(&mut chart, &p.series, legend, |y| y > 0.0).map_err(e)?;
        } else {
            let pad = ((y1 - y0) * 0.05).max(1e-9);
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(if last { 44 } else { 24 })
                .y_label_area_size(80)
                .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
                .map_err(e)?;
            chart
                .configure_mesh()
                .x_desc(xl)
                .y_desc(p.y_label.as_str())
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(e)?;
            draw_lines(&mut chart, &p.series, legend, f64::is_finite).map_err(e)?;
        }
    }
    root.present().map_err(e)
}

/// The lines of one panel and their legend (points failing `keep` are left out).
fn draw_lines<'a, DB, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>,
    series: &[Series],
    legend: bool,
    keep: impl Fn(f64) -> bool,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>>
where
    DB: DrawingBackend + 'a,
    Y: Ranged<ValueType = f64>,
{
    let mut labelled = false;
    for s in series {
        let style = ShapeStyle::from(s.color).stroke_width(2);
        let pts = s.points.iter().copied().filter(|p| keep(p.1));
        let drawn = if s.dashed {
            chart.draw_series(DashedLineSeries::new(pts, 8, 6, style))?
        } else {
            chart.draw_series(LineSeries::new(pts, style))?
        };
        if legend && !s.label.is_empty() {
            labelled = true;
            let c = s.color;
            drawn.label(s.label.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
            });
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
    }
    Ok(())
}
