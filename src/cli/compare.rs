//! What `eval --mode compare` adds to the report: each mode's costs beside the DiT clock (RTC's
//! vector–Jacobian products, VLA-Cache's reused token-layers, the actions executed per replan)
//! and the trade-off plot — DiT speedup over native against success, one point per mode with
//! its 95 % Wilson interval (a hand-written SVG).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use serde_json::{json, Map, Value};
use wamachine_sim::paired::wilson;
use wamachine_sim::tiny::eval::ModeResult;

use super::plot::mode_color;
use super::run::ModeRun;

/// Actions executed per replan over a mode's episodes.
fn actions_per_replan(r: &ModeResult) -> Option<f64> {
    let (steps, replans) = r.outcomes.iter().fold((0, 0), |(s, n), o| (s + o.steps, n + o.replans));
    (replans > 0).then(|| steps as f64 / replans as f64)
}

/// `{mode: {vjp_ms_per_replan, token_reuse_fraction, actions_per_replan}}`.
pub fn costs_json(results: &[ModeResult]) -> Value {
    let modes: Map<String, Value> = results
        .iter()
        .map(|r| {
            let cell = json!({
                "vjp_ms_per_replan": r.details.vjp_ms_per_replan,
                "token_reuse_fraction": r.details.token_reuse_fraction,
                "actions_per_replan": actions_per_replan(r),
            });
            (r.mode.clone(), cell)
        })
        .collect();
    Value::Object(modes)
}

/// `actions/replan 1.0; VJP 12.3 ms/replan (beside the DiT clock); reused token-layers 21.4 %`.
pub fn costs_line(r: &ModeResult) -> String {
    let mut line = format!("actions/replan {}", actions_per_replan(r).map_or("-".into(), |a| format!("{a:.2}")));
    if r.details.vjp_ms_per_replan > 0.0 {
        let _ = write!(line, "; VJP {:.2} ms/replan (beside the DiT clock)", r.details.vjp_ms_per_replan);
    }
    if let Some(f) = r.details.token_reuse_fraction {
        let _ = write!(line, "; reused token-layers {:.1} %", 100.0 * f);
    }
    line
}

/// The trade-off SVG: x = native DiT ms per replan / the mode's, y = success with its interval.
pub fn tradeoff_svg(path: &Path, title: &str, results: &[ModeResult], runs: &[ModeRun]) -> Result<()> {
    let native = results.iter().find(|r| r.mode == "native").map(|r| r.report.gpu_ms_per_replan);
    let points: Vec<(String, f64, f64, f64, f64, plotters::style::RGBColor)> = results
        .iter()
        .zip(runs)
        .filter_map(|(r, run)| {
            let speedup = native? / r.report.gpu_ms_per_replan.max(1e-12);
            let wins = r.outcomes.iter().filter(|o| o.success).count();
            let w = wilson(wins, r.outcomes.len())?;
            let rate = wins as f64 / r.outcomes.len() as f64;
            Some((r.mode.clone(), speedup, rate, w.lo, w.hi, mode_color(run.mode)))
        })
        .collect();
    let (width, height, left, right, top, bottom) = (720.0, 480.0, 70.0, 30.0, 50.0, 60.0);
    let x_max = points.iter().map(|p| p.1).fold(1.0f64, f64::max) * 1.15;
    let y_min = (points.iter().map(|p| p.3).fold(1.0f64, f64::min) - 0.05).clamp(0.0, 0.9);
    let (pw, ph) = (width - left - right, height - top - bottom);
    let tenth = |v: f64| (v * 10.0).round() / 10.0;
    let x = |v: f64| tenth(left + v / x_max * pw);
    let y = |v: f64| tenth(top + (1.0 - (v - y_min) / (1.0 - y_min)) * ph);
    let mut svg = String::new();
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(svg, r#"<rect width="{width}" height="{height}" fill="white"/>"#);
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="24" text-anchor="middle" font-size="14">{}</text>"#,
        width / 2.0,
        escape(title)
    );
    // axes, grid and ticks
    let _ =
        writeln!(svg, r##"<g stroke="#888" fill="none"><rect x="{left}" y="{top}" width="{pw}" height="{ph}"/></g>"##);
    let steps = 5;
    for i in 0..=steps {
        let vx = x_max * i as f64 / steps as f64;
        let vy = y_min + (1.0 - y_min) * i as f64 / steps as f64;
        let _ = writeln!(svg, r##"<line x1="{0}" y1="{top}" x2="{0}" y2="{1}" stroke="#eee"/>"##, x(vx), top + ph);
        let _ = writeln!(svg, r##"<line x1="{left}" y1="{0}" x2="{1}" y2="{0}" stroke="#eee"/>"##, y(vy), left + pw);
        let _ = writeln!(svg, r#"<text x="{}" y="{}" text-anchor="middle">{vx:.2}×</text>"#, x(vx), top + ph + 18.0);
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="end">{:.0} %</text>"#,
            left - 6.0,
            y(vy) + 4.0,
            100.0 * vy
        );
    }
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">DiT time speedup over native (native ms / mode ms per replan)</text>"#,
        left + pw / 2.0,
        height - 18.0
    );
    let _ = writeln!(
        svg,
        r#"<text transform="translate(18,{}) rotate(-90)" text-anchor="middle">success (95 % Wilson interval)</text>"#,
        top + ph / 2.0
    );
    let _ = writeln!(
        svg,
        r##"<line x1="{0}" y1="{top}" x2="{0}" y2="{1}" stroke="#bbb" stroke-dasharray="4 3"/>"##,
        x(1.0),
        top + ph
    );
    // labels beside their points, right of them unless that leaves the plot, moved past the
    // labels already placed down (about 6.5 px per character, 14 px per line)
    let mut placed: Vec<(f64, f64, f64)> = Vec::new();
    for (name, sx, rate, lo, hi, c) in &points {
        let color = format!("rgb({},{},{})", c.0, c.1, c.2);
        let (cx, cy) = (x(*sx), y(*rate));
        let label = format!("{name} ({sx:.2}×, {:.1} %)", 100.0 * rate);
        let w = 6.5 * label.chars().count() as f64;
        let (lx, anchor) = if cx + 9.0 + w > width - right { (cx - 9.0, "end") } else { (cx + 9.0, "start") };
        let left_edge = if anchor == "end" { lx - w } else { lx };
        let mut ly = cy - 8.0;
        while placed.iter().any(|&(a, b, yy)| left_edge < b && a < left_edge + w && (yy - ly).abs() < 14.0) {
            ly += 14.0;
        }
        placed.push((left_edge, left_edge + w, ly));
        let (lo, hi) = (y(*lo), y(*hi));
        let _ = writeln!(svg, r#"<line x1="{cx}" y1="{lo}" x2="{cx}" y2="{hi}" stroke="{color}" stroke-width="2"/>"#);
        let _ = writeln!(svg, r#"<circle cx="{cx}" cy="{cy}" r="6" fill="{color}"/>"#);
        let _ = writeln!(svg, r#"<text x="{lx}" y="{ly}" text-anchor="{anchor}" fill="{color}">{label}</text>"#);
    }
    svg.push_str("</svg>\n");
    std::fs::write(path, svg).with_context(|| format!("writing {}", path.display()))
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}
