//! The bench plot (SVG): per-replan DiT time and O2A latency of every mode (top), and the
//! acceptance timeline of the stateful run (bottom): the path each replan took (Observation
//! Rebinding outcome) and its Residual Rescaling acceptance.

use std::path::Path;

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use wamachine_stateful::{Mode, ReplanPath, ReplanRecord};

use super::run::ModeRun;

const NATIVE: RGBColor = RGBColor(80, 80, 80);

pub fn mode_color(mode: Mode) -> RGBColor {
    match mode {
        Mode::Native => NATIVE,
        Mode::Stateful => RGBColor(31, 119, 180),
        Mode::NoTr => RGBColor(255, 127, 14),
        Mode::NoOr => RGBColor(44, 160, 44),
        Mode::NoRr => RGBColor(148, 103, 189),
        Mode::RtiDp => RGBColor(214, 39, 40),
        Mode::Rtc => RGBColor(140, 86, 75),
        Mode::VlaCache => RGBColor(227, 119, 194),
        Mode::Bac => RGBColor(23, 190, 207),
    }
}

fn path_style(path: ReplanPath) -> (RGBColor, &'static str) {
    match path {
        ReplanPath::First => (RGBColor(120, 120, 120), "first (native)"),
        ReplanPath::AcceptedPrefix => (RGBColor(44, 160, 44), "prefix accepted"),
        ReplanPath::RejectedPrefix => (RGBColor(214, 39, 40), "prefix rejected"),
        ReplanPath::ForcedRefresh => (RGBColor(255, 127, 14), "forced refresh (κ = κ_max)"),
        ReplanPath::Refresh => (RGBColor(31, 119, 180), "refresh (no prefix)"),
        ReplanPath::Fallback => (BLACK, "non-finite fallback"),
    }
}

fn records(run: &ModeRun) -> Vec<&ReplanRecord> {
    run.episodes.iter().flat_map(|e| &e.records).collect()
}

/// Draws the plot into `path` (SVG).
pub fn draw(path: &Path, title: &str, runs: &[ModeRun]) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", path.display());
    let root = SVGBackend::new(path, (1100, 760)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (top, bottom) = root.split_vertically(470);

    // ---- top: per-replan DiT time (solid) and O2A (dashed)
    let n = runs.iter().map(|r| records(r).len()).max().unwrap_or(0).max(1);
    let ymax = runs
        .iter()
        .flat_map(records)
        .flat_map(|r| [r.gpu_ms, r.o2a_ms.unwrap_or(0.0)])
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.1;
    let mut chart = ChartBuilder::on(&top)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..ymax)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("replan")
        .y_desc("ms per replan")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    for run in runs {
        let color = mode_color(run.mode);
        let bold = matches!(run.mode, Mode::Native | Mode::Stateful);
        let width = if bold { 3 } else { 1 };
        let recs = records(run);
        let dit: Vec<(f64, f64)> = recs.iter().enumerate().map(|(i, r)| (i as f64, r.gpu_ms)).collect();
        chart
            .draw_series(LineSeries::new(dit.clone(), color.stroke_width(width)))
            .map_err(|e| err(&e))?
            .label(format!("{} DiT", run.mode.key()))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(width)));
        if bold {
            chart.draw_series(dit.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(|e| err(&e))?;
            let o2a: Vec<(f64, f64)> =
                recs.iter().enumerate().filter_map(|(i, r)| r.o2a_ms.map(|v| (i as f64, v))).collect();
            if !o2a.is_empty() {
                chart
                    .draw_series(DashedLineSeries::new(o2a, 6, 4, color.stroke_width(2)))
                    .map_err(|e| err(&e))?
                    .label(format!("{} O2A", run.mode.key()))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 8, y)], color.stroke_width(2)));
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| err(&e))?;

    // ---- bottom: acceptance timeline of the stateful run
    let stateful =
        runs.iter().find(|r| r.mode == Mode::Stateful).or_else(|| runs.iter().find(|r| r.mode != Mode::Native));
    let caption = match stateful {
        Some(r) => format!("acceptance timeline ({}): replan path (OR) and per-replan RR acceptance", r.mode.key()),
        None => "acceptance timeline: no stateful mode in this run".to_string(),
    };
    let mut chart = ChartBuilder::on(&bottom)
        .caption(caption, ("sans-serif", 16))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), -0.05f64..1.3f64)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("replan")
        .y_desc("RR accepted / attempts")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| if *y > 1.001 { String::new() } else { format!("{y:.1}") })
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    if let Some(run) = stateful {
        let recs = records(run);
        let rr: Vec<(f64, f64)> = recs
            .iter()
            .enumerate()
            .filter(|(_, r)| r.rr_attempts() > 0)
            .map(|(i, r)| (i as f64, r.rr_accepts() as f64 / r.rr_attempts() as f64))
            .collect();
        let rr_color = mode_color(run.mode);
        chart
            .draw_series(LineSeries::new(rr.clone(), rr_color.stroke_width(1)))
            .map_err(|e| err(&e))?
            .label("RR acceptance")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], rr_color.stroke_width(2)));
        chart.draw_series(rr.iter().map(|&p| Circle::new(p, 3, rr_color.filled()))).map_err(|e| err(&e))?;
        let mut seen = Vec::new();
        for (i, r) in recs.iter().enumerate() {
            let (color, label) = path_style(r.path);
            let marker = TriangleMarker::new((i as f64, 1.18), 7, color.filled());
            let series = chart.draw_series(std::iter::once(marker)).map_err(|e| err(&e))?;
            if !seen.contains(&r.path) {
                seen.push(r.path);
                series.label(label).legend(move |(x, y)| TriangleMarker::new((x + 10, y), 6, color.filled()));
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
