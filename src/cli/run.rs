//! Runs a built policy in several evaluation modes on the same synthetic closed-loop episodes
//! of the road (a [`SyntheticScene`] of camera frames and states, same seeds, same
//! per-(episode, replan) noise), one policy reused across modes.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use candle_core::Device;
use clap::ValueEnum;
use wamachine_policy::{
    run_episode, ActionChunk, EnvStep, Environment, EpisodeStart, Execution, Policy, PolicyOutput, RawObservation,
    SyntheticScene,
};
use wamachine_stateful::{EpisodeReport, Mode, ModeDetails, ModeReport};

/// Where the anticipatory prefix runs (see `wamachine_stateful::Execution`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ExecutionArg {
    /// Inline, between the replans: O2A excludes the prefix (it hides behind the robot's
    /// action execution). Deterministic.
    Sync,
    /// On a worker thread while the actions execute (`--exec-ms` each chunk): O2A includes any
    /// wait for a prefix that is still running.
    Concurrent,
}

impl ExecutionArg {
    pub fn execution(&self) -> Execution {
        match self {
            ExecutionArg::Sync => Execution::Synchronous,
            ExecutionArg::Concurrent => Execution::Concurrent,
        }
    }
}

/// How to run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Replans per episode.
    pub replans: usize,
    pub episodes: u64,
    /// Seed of the synthetic scenes.
    pub seed: u64,
    pub execution: ExecutionArg,
    /// Simulated action execution time per chunk.
    pub exec_ms: f64,
    /// Also compute the native replan of every observation (untimed) for `action_rmse_vs_native`.
    pub compare_native: bool,
    /// Untimed native replans before the measured runs (kernel / allocator warm-up).
    pub warmup: usize,
}

/// The result of one mode.
pub struct ModeRun {
    pub mode: Mode,
    pub episodes: Vec<EpisodeReport>,
    pub seconds: f64,
}

impl ModeRun {
    pub fn report(&self) -> ModeReport {
        ModeReport::aggregate(&self.episodes)
    }

    pub fn details(&self) -> ModeDetails {
        ModeDetails::aggregate(&self.episodes)
    }
}

/// An environment that takes `exec` to execute each chunk (the robot moving).
struct Paced<E> {
    inner: E,
    exec: Duration,
}

impl<E: Environment> Environment for Paced<E> {
    fn reset(&mut self, episode: u64) -> wamachine_policy::Result<EpisodeStart> {
        self.inner.reset(episode)
    }
    fn forecast(&mut self, actions: &ActionChunk) -> Option<RawObservation> {
        self.inner.forecast(actions)
    }
    fn execute(&mut self, actions: &ActionChunk) -> wamachine_policy::Result<EnvStep> {
        if !self.exec.is_zero() {
            std::thread::sleep(self.exec);
        }
        self.inner.execute(actions)
    }
}

/// Runs `modes` in order on `policy` with its device's clock, each mode with its GPU facts on
/// a CUDA device (peak memory, driver-call counts: see `gpu::Tracker`; `None` on the CPU);
/// `tick(mode, replan)` is called after every replan.
pub fn run_modes(
    policy: &mut dyn Policy,
    modes: &[Mode],
    opts: &RunOptions,
    tick: &mut dyn FnMut(Mode, usize),
) -> Result<Vec<(ModeRun, Option<serde_json::Value>)>> {
    let id = policy.id().to_string();
    run(policy, modes, opts, tick).with_context(|| format!("running {id}"))
}

fn run(
    policy: &mut dyn Policy,
    modes: &[Mode],
    opts: &RunOptions,
    tick: &mut dyn FnMut(Mode, usize),
) -> Result<Vec<(ModeRun, Option<serde_json::Value>)>> {
    let device: Device = policy.spec().device.clone();
    let profile = policy.profile().clone();
    let (clock, span_copies) = super::clock::device_clock(&device)?;
    if let Some(clock) = clock {
        policy.set_clock(clock);
    }
    let mut tracker = gpu::Tracker::new(&device, span_copies)?;
    let inputs = policy.inputs().clone();
    let scene = |horizon| SyntheticScene::new(&inputs, opts.seed, horizon);
    if opts.warmup > 0 {
        let mut env = scene(opts.warmup + 1);
        policy.set_profile(profile.clone().with_mode(Mode::Native))?;
        policy.set_execution(Execution::Synchronous);
        policy.set_compare_native(false);
        run_episode(policy, &mut env, u64::MAX, opts.warmup, &mut |_| {}).context("warm-up")?;
    }
    let mut runs = Vec::new();
    for &mode in modes {
        policy.set_profile(profile.clone().with_mode(mode)).with_context(|| format!("mode {}", mode.key()))?;
        policy.set_execution(opts.execution.execution());
        policy.set_compare_native(opts.compare_native && mode != Mode::Native);
        tracker.start()?;
        let started = Instant::now();
        let mut reports = Vec::new();
        let mut env =
            Paced { inner: scene(opts.replans + 1), exec: Duration::from_secs_f64(opts.exec_ms.max(0.0) / 1e3) };
        for e in 0..opts.episodes {
            let mut replan = 0;
            let mut each = |_: &PolicyOutput| {
                replan += 1;
                tick(mode, replan);
            };
            let report = run_episode(policy, &mut env, e, opts.replans, &mut each)
                .with_context(|| format!("mode {}, episode {e}", mode.key()))?;
            reports.push(report);
        }
        let seconds = started.elapsed().as_secs_f64();
        let replans: usize = reports.iter().map(|r| r.records.len()).sum();
        let host_reads = ModeDetails::aggregate(&reports).host_reads_per_replan;
        let gpu = tracker.finish(replans, host_reads, opts.compare_native && mode != Mode::Native)?;
        runs.push((ModeRun { mode, episodes: reports, seconds }, gpu));
    }
    policy.set_profile(profile)?;
    Ok(runs)
}

/// GPU bookkeeping of a run: candle's small-upload cache on while the modes run (without it
/// every strided or broadcast op's dims upload waits for the stream to drain; set
/// `WAMACHINE_PARAM_CACHE=0` to measure without), the memory pool kept across synchronizations,
/// and per mode the pool's peak and the driver calls (inside the DiT spans, and in all).
mod gpu {
    use anyhow::Result;
    use candle_core::Device;
    use serde_json::Value;

    use super::super::clock::SpanCopies;

    /// Whether the small-upload cache is wanted (`WAMACHINE_PARAM_CACHE` unset or not `0`).
    pub fn param_cache_wanted() -> bool {
        std::env::var("WAMACHINE_PARAM_CACHE").map_or(true, |v| v != "0" && v != "off")
    }

    #[cfg(feature = "cuda")]
    pub struct Tracker {
        device: Device,
        spans: Option<SpanCopies>,
        start: Option<wamachine_core::cuda::CopyCounts>,
        param_cache: Option<wamachine_core::cuda::ParamCache>,
    }

    #[cfg(feature = "cuda")]
    impl Tracker {
        pub fn new(device: &Device, spans: Option<SpanCopies>) -> Result<Self> {
            let mut param_cache = None;
            if device.is_cuda() {
                wamachine_core::cuda::keep_pool_memory(device)?;
                if param_cache_wanted() {
                    param_cache = Some(wamachine_core::cuda::param_cache(device)?);
                }
            }
            Ok(Self { device: device.clone(), spans, start: None, param_cache })
        }

        /// Before a mode: resets the pool's peak and the counters.
        pub fn start(&mut self) -> Result<()> {
            if self.device.is_cuda() {
                self.device.synchronize()?;
                wamachine_core::cuda::reset_peak_memory(&self.device)?;
                if let Some(s) = &self.spans {
                    s.take();
                }
                self.start = wamachine_core::cuda::copy_counts();
            }
            Ok(())
        }

        /// After a mode of `replans` replans: the JSON of its peak memory and driver calls (beside
        /// the engine's own count of its gate/result reads, `host_reads`).
        pub fn finish(&mut self, replans: usize, host_reads: f64, with_reference: bool) -> Result<Option<Value>> {
            use serde_json::json;
            if !self.device.is_cuda() {
                return Ok(None);
            }
            self.device.synchronize()?;
            let mem = wamachine_core::cuda::memory(&self.device)?;
            let per = |c: &wamachine_core::cuda::CopyCounts| {
                let n = replans.max(1) as f64;
                json!({
                    "htod": c.htod as f64 / n, "htod_bytes": c.htod_bytes as f64 / n,
                    "dtoh": c.dtoh as f64 / n, "dtoh_bytes": c.dtoh_bytes as f64 / n,
                    "dtod": c.dtod as f64 / n, "other_memcpy": c.other as f64 / n,
                    "syncs": c.syncs as f64 / n, "launches": c.launches as f64 / n,
                    "graph_launches": c.graph_launches as f64 / n,
                    "graph_launch_host_us": c.graph_launch_ns as f64 / 1e3 / c.graph_launches.max(1) as f64,
                })
            };
            let spans = self.spans.as_ref().and_then(SpanCopies::take);
            let total = match (self.start.take(), wamachine_core::cuda::copy_counts()) {
                (Some(a), Some(b)) => Some(b.since(&a)),
                _ => None,
            };
            Ok(Some(json!({
                "param_cache": self.param_cache.is_some(),
                "peak_pool_used_bytes": mem.peak_used_bytes,
                "peak_pool_reserved_bytes": mem.peak_reserved_bytes,
                "device_used_bytes": mem.device_used_bytes,
                "device_total_bytes": mem.device_total_bytes,
                "driver_calls_counted": spans.is_some(),
                "per_replan_inside_dit_spans": spans.as_ref().map(per),
                "per_replan_total": total.as_ref().map(per),
                "total_includes_untimed_native_reference": with_reference,
                "engine_host_reads_per_replan": host_reads,
            })))
        }
    }

    #[cfg(not(feature = "cuda"))]
    pub struct Tracker;

    #[cfg(not(feature = "cuda"))]
    impl Tracker {
        pub fn new(_device: &Device, _spans: Option<SpanCopies>) -> Result<Self> {
            let _ = param_cache_wanted;
            Ok(Self)
        }
        pub fn start(&mut self) -> Result<()> {
            Ok(())
        }
        pub fn finish(&mut self, _replans: usize, _host_reads: f64, _with_reference: bool) -> Result<Option<Value>> {
            Ok(None)
        }
    }
}
