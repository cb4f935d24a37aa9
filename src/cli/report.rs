//! The bench JSON (CONVENTIONS "Names") and the result tables.

use candle_core::Device;
use serde_json::{json, Map, Value};
use wamachine_stateful::{CostWeighted, Mode, ModeDetails, ModeReport};

use super::run::ModeRun;

/// `{"model","size","device","dtype","card","modes":{key: ModeReport}}` — exactly these keys;
/// every mode exactly the [`ModeReport`] fields.
pub fn bench_json(model: &str, size: &str, device: &Device, dtype: &str, runs: &[ModeRun]) -> Value {
    let modes: Map<String, Value> = runs.iter().map(|r| (r.mode.key().to_string(), r.report().to_json())).collect();
    json!({
        "model": model,
        "size": size,
        "device": wamachine_core::device::name(device),
        "dtype": dtype,
        "card": card(device),
        "modes": modes,
    })
}

/// The hardware: the GPU's name, or the CPU model with its thread count.
pub fn card(device: &Device) -> String {
    if let Some(gpu) = wamachine_core::device::gpu_name(device) {
        return gpu;
    }
    let threads = std::thread::available_parallelism().map_or(1, usize::from);
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    format!("{cpu} ({threads} threads)")
}

fn ms(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else if v >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn opt_ms(v: Option<f64>) -> String {
    v.map_or("-".into(), ms)
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{:.1}%", 100.0 * x))
}

fn speedup(base: Option<f64>, v: Option<f64>) -> String {
    match (base, v) {
        (Some(b), Some(v)) if v > 0.0 => format!("{:.2}x", b / v),
        _ => "-".into(),
    }
}

fn rmse(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.2e}"))
}

/// A plain text table with right-aligned columns (the first left-aligned).
pub struct Table {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    pub fn new(header: &[&str]) -> Self {
        Self { header: header.iter().map(|s| s.to_string()).collect(), rows: Vec::new() }
    }

    pub fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }
}

impl std::fmt::Display for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.header.len();
        let width = |i: usize| {
            std::iter::once(&self.header).chain(&self.rows).map(|r| r.get(i).map_or(0, |c| c.chars().count())).max()
        };
        let widths: Vec<usize> = (0..n).map(|i| width(i).unwrap_or(0)).collect();
        let line = |f: &mut std::fmt::Formatter<'_>, cells: &[String]| -> std::fmt::Result {
            for (i, w) in widths.iter().enumerate() {
                let c = cells.get(i).map_or("", String::as_str);
                if i == 0 {
                    write!(f, "{c:<w$}")?;
                } else {
                    write!(f, "  {c:>w$}")?;
                }
            }
            writeln!(f)
        };
        line(f, &self.header)?;
        let total: usize = widths.iter().sum::<usize>() + 2 * (n - 1);
        writeln!(f, "{}", "-".repeat(total))?;
        for r in &self.rows {
            line(f, r)?;
        }
        Ok(())
    }
}

fn native_of(runs: &[ModeRun]) -> Option<ModeReport> {
    runs.iter().find(|r| r.mode == Mode::Native).map(ModeRun::report)
}

/// The demo's table: one row per mode.
pub fn demo_table(runs: &[ModeRun]) -> Table {
    let native = native_of(runs);
    let mut t = Table::new(&[
        "mode",
        "replans",
        "DiT ms/replan",
        "O2A ms",
        "speedup DiT",
        "speedup O2A",
        "r_RR",
        "layer-skip",
        "r_OR",
        "coverage",
        "action RMSE vs native",
    ]);
    for run in runs {
        let m = run.report();
        t.row(vec![
            run.mode.key().into(),
            m.replans.to_string(),
            ms(m.gpu_ms_per_replan),
            opt_ms(m.o2a_ms),
            speedup(native.as_ref().map(|n| n.gpu_ms_per_replan), Some(m.gpu_ms_per_replan)),
            speedup(native.as_ref().and_then(|n| n.o2a_ms), m.o2a_ms),
            pct(m.r_rr),
            pct(m.skip_fraction),
            pct(m.r_or),
            pct(m.coverage),
            if run.mode == Mode::Native { "(reference)".into() } else { rmse(m.action_rmse_vs_native) },
        ]);
    }
    t
}

/// The bench's table: the §6 metrics with p50 / p95.
pub fn bench_table(runs: &[ModeRun]) -> Table {
    let native = native_of(runs);
    let mut t = Table::new(&[
        "mode",
        "replans",
        "DiT ms mean",
        "p50",
        "p95",
        "O2A ms mean",
        "p50",
        "p95",
        "DiT x",
        "O2A x",
        "r_RR",
        "skip",
        "r_OR",
        "coverage",
        "layers/replan",
        "RMSE vs native",
    ]);
    for run in runs {
        let m = run.report();
        t.row(vec![
            run.mode.key().into(),
            m.replans.to_string(),
            ms(m.gpu_ms_per_replan),
            ms(m.gpu_ms_p50),
            ms(m.gpu_ms_p95),
            opt_ms(m.o2a_ms),
            opt_ms(m.o2a_ms_p50),
            opt_ms(m.o2a_ms_p95),
            speedup(native.as_ref().map(|n| n.gpu_ms_per_replan), Some(m.gpu_ms_per_replan)),
            speedup(native.as_ref().and_then(|n| n.o2a_ms), m.o2a_ms),
            pct(m.r_rr),
            pct(m.skip_fraction),
            pct(m.r_or),
            pct(m.coverage),
            format!("{:.1}", m.layer_evals_per_replan),
            if run.mode == Mode::Native { "-".into() } else { rmse(m.action_rmse_vs_native) },
        ]);
    }
    t
}

/// Layer evaluations per replan of each branch, in branch order (`120.3, 93.3`).
pub fn branch_layers_line(run: &ModeRun) -> String {
    let d = run.details();
    d.branch_layer_evals_per_replan.iter().map(|v| format!("{v:.1}")).collect::<Vec<_>>().join(", ")
}

/// DiT ms per replan of each branch's step spans and prepare spans, in branch order
/// (`steps 40.1, 9.62; prepare 0.01, 8.60`).
pub fn branch_ms_line(run: &ModeRun) -> String {
    let d = run.details();
    let list = |v: &[f64]| v.iter().map(|&x| ms(x)).collect::<Vec<_>>().join(", ");
    format!("steps {}; prepare {}", list(&d.branch_step_ms_per_replan), list(&d.branch_prepare_ms_per_replan))
}

/// The observation → action road of a mode, per replan: `encode 61.2, DiT 33.1, readout 0.4 ms;
/// beside the actions: ψ 120.5, encode 60.8, DiT 12.0 ms`.
pub fn road_line(run: &ModeRun) -> String {
    let d = run.details();
    let r = d.road;
    let mut line = format!(
        "encode {}, DiT {}, readout {} ms; beside the actions: ψ {}, encode {}, DiT {} ms",
        ms(r.encode_ms),
        ms(r.dit_ms),
        ms(r.readout_ms),
        ms(r.anticipatory_forecast_ms),
        ms(r.anticipatory_encode_ms),
        ms(r.anticipatory_dit_ms)
    );
    if d.vjp_ms_per_replan > 0.0 {
        line.push_str(&format!("; RTC's VJP {} ms (outside the DiT clock)", ms(d.vjp_ms_per_replan)));
    }
    if let Some(f) = d.token_reuse_fraction {
        line.push_str(&format!("; VLA-Cache reused {:.1} % of the token-layers", 100.0 * f));
    }
    line
}

/// The details of the native mode, if it ran.
pub fn native_details(runs: &[ModeRun]) -> Option<ModeDetails> {
    runs.iter().find(|r| r.mode == Mode::Native).map(ModeRun::details)
}

/// The cost-weighted check of a non-native mode against the native run (`None` for native or
/// without one): native's step ms per step layer evaluation of each branch × this mode's step
/// layer evaluations, plus this mode's prepare ms.
pub fn cost_weighted(run: &ModeRun, native: Option<&ModeDetails>) -> Option<CostWeighted> {
    native.filter(|_| run.mode != Mode::Native).and_then(|n| run.details().cost_weighted(n))
}

/// `GPU vs cost-weighted layer evals: +8.1% (…); by branch, steps ×native: ms 0.372x vs layers
/// 0.338x, …`, or `None` (see [`cost_weighted`]).
pub fn cost_weighted_line(run: &ModeRun, native: Option<&ModeDetails>) -> Option<String> {
    let c = cost_weighted(run, native)?;
    let x = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}x"));
    let branches = c
        .branch_step_ms_vs_native
        .iter()
        .zip(&c.branch_step_layers_vs_native)
        .map(|(m, l)| format!("ms {} vs layers {}", x(*m), x(*l)))
        .collect::<Vec<_>>()
        .join(", ");
    Some(format!(
        "GPU vs cost-weighted layer evals: {:+.1}% (expected {} of {} DiT ms/replan); by branch, steps ×native: {branches}",
        100.0 * c.excess,
        ms(c.expected_ms_per_replan),
        ms(c.measured_ms_per_replan),
    ))
}

/// The replan paths taken, e.g. `first 1, accepted_prefix 7, rejected_prefix 3, forced_refresh 1`.
pub fn paths_line(run: &ModeRun) -> String {
    let d = run.details();
    d.paths.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

/// `{"model","device","card","modes":{key: facts}}`: the GPU facts of each mode (peak memory,
/// driver calls; `gpu[i]` belongs to `runs[i]`), beside the CONVENTIONS bench JSON.
///
/// Each mode also gets its layer evaluations and DiT ms per replan by branch, its road
/// (`road_ms_per_replan`, [`wamachine_stateful::Road`]) and, for a mode
/// other than native when native ran, the cost-weighted check (`gpu_vs_cost_weighted_layers` =
/// measured / expected − 1, see [`cost_weighted`]).
pub fn gpu_json(model: &str, device: &Device, runs: &[ModeRun], gpu: &[Option<Value>]) -> Value {
    let native = native_details(runs);
    let modes: Map<String, Value> = runs
        .iter()
        .zip(gpu)
        .map(|(r, g)| {
            let mut g = g.clone().unwrap_or(Value::Null);
            if let Value::Object(m) = &mut g {
                let d = r.details();
                m.insert("branch_layer_evals_per_replan".into(), json!(d.branch_layer_evals_per_replan));
                m.insert("branch_step_layer_evals_per_replan".into(), json!(d.branch_step_layer_evals_per_replan));
                m.insert("branch_step_ms_per_replan".into(), json!(d.branch_step_ms_per_replan));
                m.insert("branch_prepare_ms_per_replan".into(), json!(d.branch_prepare_ms_per_replan));
                m.insert("road_ms_per_replan".into(), json!(d.road));
                m.insert("vjp_ms_per_replan".into(), json!(d.vjp_ms_per_replan));
                m.insert("token_reuse_fraction".into(), json!(d.token_reuse_fraction));
                if let Some(c) = cost_weighted(r, native.as_ref()) {
                    m.insert("gpu_vs_cost_weighted_layers".into(), json!(c.excess));
                    m.insert("cost_weighted_expected_ms_per_replan".into(), json!(c.expected_ms_per_replan));
                    m.insert("branch_step_ms_vs_native".into(), json!(c.branch_step_ms_vs_native));
                    m.insert("branch_step_layers_vs_native".into(), json!(c.branch_step_layers_vs_native));
                }
            }
            (r.mode.key().to_string(), g)
        })
        .collect();
    json!({ "model": model, "device": wamachine_core::device::name(device), "card": card(device), "modes": modes })
}

/// One line per mode with its GPU facts (nothing on the CPU).
pub fn gpu_lines(runs: &[ModeRun], gpu: &[Option<Value>]) -> String {
    let mut out = String::new();
    for (run, g) in runs.iter().zip(gpu) {
        let Some(g) = g else { continue };
        let gib = |k: &str| g[k].as_u64().map_or("-".into(), |b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64));
        let calls = |k: &str| {
            let c = &g[k];
            if c.is_null() {
                return "not counted (no interposer)".to_string();
            }
            let f = |n: &str| c[n].as_f64().unwrap_or(f64::NAN);
            format!(
                "{:.1} HtoD + {:.1} DtoH ({:.0} B) + {:.1} other memcpy, {:.1} syncs, {:.0} launches, {:.0} graph launches ({:.1} µs host each)",
                f("htod"),
                f("dtoh"),
                f("dtoh_bytes"),
                f("other_memcpy"),
                f("syncs"),
                f("launches"),
                f("graph_launches"),
                f("graph_launch_host_us")
            )
        };
        out.push_str(&format!(
            "  {:<8} GPU: peak pool {} (reserved {}), device used {}; param cache {}; per replan inside DiT spans: {}; per replan in all{}: {}; engine gate/result reads per replan {}\n",
            run.mode.key(),
            gib("peak_pool_used_bytes"),
            gib("peak_pool_reserved_bytes"),
            gib("device_used_bytes"),
            g["param_cache"],
            calls("per_replan_inside_dit_spans"),
            if g["total_includes_untimed_native_reference"].as_bool() == Some(true) {
                " (incl. the untimed native reference replan)"
            } else {
                ""
            },
            calls("per_replan_total"),
            g["engine_host_reads_per_replan"].as_f64().map_or("-".into(), |v| format!("{v:.1}")),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use wamachine_stateful::{BranchCounters, EpisodeReport, ReplanPath, ReplanRecord};

    use super::*;

    /// A mode of one replan with per-branch step ms, prepare ms and step layers (dense).
    fn mode(mode: Mode, step_ms: [f64; 2], prepare_ms: [f64; 2], dense: [usize; 2]) -> ModeRun {
        let record = ReplanRecord {
            replan: 0,
            path: ReplanPath::First,
            gpu_ms: step_ms.iter().chain(&prepare_ms).sum(),
            gpu_ms_foreground: step_ms.iter().chain(&prepare_ms).sum(),
            gpu_ms_anticipatory: 0.0,
            gpu_ms_step_by_branch: step_ms.to_vec(),
            gpu_ms_prepare_by_branch: prepare_ms.to_vec(),
            o2a_ms: None,
            encode_ms: 0.0,
            readout_ms: 0.0,
            anticipatory_forecast_ms: 0.0,
            anticipatory_encode_ms: 0.0,
            layer_evals: dense[0] + dense[1] + 30,
            branches: (0..2)
                .map(|b| BranchCounters {
                    dense_layers: dense[b],
                    prepare_calls: 1,
                    prepare_layers: 30 * b,
                    ..Default::default()
                })
                .collect(),
            prefix_started: false,
            prefix_used: false,
            or_score: None,
            kappa: 0,
            host_reads: 0,
            non_finite: vec![],
            action_rmse_vs_native: None,
            unconsumed_prefix: false,
            prefix_wait_ms: 0.0,
            vjp_ms: 0.0,
        };
        let episode = EpisodeReport {
            episode: 0,
            records: vec![record],
            trace: vec![],
            action_sq_err: 0.0,
            action_count: 0,
            success: None,
        };
        ModeRun { mode, episodes: vec![episode], seconds: 0.0 }
    }

    #[test]
    fn gpu_json_and_lines_split_by_branch_with_the_cost_weighted_check() {
        // Native: video 0.3 ms per step layer, action 0.1; stateful: half the video layers at the
        // native cost, a third of the action layers at 20 % more per layer.
        let runs = [
            mode(Mode::Native, [90.0, 30.0], [0.0, 9.0], [300, 300]),
            mode(Mode::Stateful, [45.0, 12.0], [0.0, 9.0], [150, 100]),
        ];
        let gpu = [Some(json!({})), Some(json!({}))];
        let j = gpu_json("fastwam", &Device::Cpu, &runs, &gpu);
        let (n, s) = (&j["modes"]["native"], &j["modes"]["stateful"]);
        assert_eq!(n["branch_step_ms_per_replan"], json!([90.0, 30.0]));
        assert_eq!(n["branch_prepare_ms_per_replan"], json!([0.0, 9.0]));
        assert!(
            n["road_ms_per_replan"]["encode_ms"].is_number()
                && n["road_ms_per_replan"]["anticipatory_dit_ms"].is_number()
        );
        assert_eq!(n["branch_step_layer_evals_per_replan"], json!([300.0, 300.0]));
        assert_eq!(n["branch_layer_evals_per_replan"], json!([300.0, 330.0]));
        assert!(n.get("gpu_vs_cost_weighted_layers").is_none(), "native is the reference");
        // expected 150 × 0.3 + 100 × 0.1 + 9 = 64 ms, measured 66 ms
        let expected = 150.0 * 0.3 + 100.0 * 0.1 + 9.0;
        assert!((s["cost_weighted_expected_ms_per_replan"].as_f64().unwrap() - expected).abs() < 1e-9, "{s}");
        let excess = s["gpu_vs_cost_weighted_layers"].as_f64().unwrap();
        assert!((excess - (66.0 / expected - 1.0)).abs() < 1e-12, "{s}");
        assert_eq!(s["branch_step_ms_vs_native"], json!([0.5, 0.4]));
        let layers: Vec<f64> = serde_json::from_value(s["branch_step_layers_vs_native"].clone()).unwrap();
        assert!((layers[0] - 0.5).abs() < 1e-12 && (layers[1] - 1.0 / 3.0).abs() < 1e-12);

        assert_eq!(branch_ms_line(&runs[1]), "steps 45.0, 12.0; prepare 0.00, 9.00");
        let native = native_details(&runs);
        assert_eq!(cost_weighted_line(&runs[0], native.as_ref()), None);
        assert_eq!(cost_weighted_line(&runs[1], None), None);
        assert_eq!(
            cost_weighted_line(&runs[1], native.as_ref()).unwrap(),
            "GPU vs cost-weighted layer evals: +3.1% (expected 64.0 of 66.0 DiT ms/replan); by branch, steps ×native: \
             ms 0.500x vs layers 0.500x, ms 0.400x vs layers 0.333x"
        );
        // On the CPU (no GPU facts) the modes stay null.
        let cpu = gpu_json("fastwam", &Device::Cpu, &runs, &[None, None]);
        assert!(cpu["modes"]["stateful"].is_null());
    }
}
