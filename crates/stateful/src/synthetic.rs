//! A deterministic synthetic environment for tests and CPU runs: observations that drift
//! smoothly, actions that nudge them, and a forecast of the next observation with a
//! controllable error — small on most replans, large on a seeded fraction — so both the accept
//! and the reject path of Observation Rebinding are exercised.
//!
//! Field `f` at replan t: `base_f + A·(cos(ωt)·u_f + sin(ωt)·v_f) + g·c_t`, where `base`, `u`,
//! `v` are standard-normal tensors drawn per episode, and `c_t` is the running sum of the mean
//! of every executed action chunk (each clipped to [−1, 1]) (so closed-loop runs see their own actions). The forecast of
//! replan t+1 is the true next observation plus `e·η`, η standard normal, with e the small
//! error or (with probability `bad_forecast_prob`) the large one.

use candle_core::{Device, Tensor};

use crate::engine::ActionChunk;
use crate::episode::{ObservationSource, SourceStep};
use crate::error::{EngineError, Result};
use crate::model::{FieldSpec, ModelSpec, Observation};
use crate::noise::{hash_keys, uniform};
use wamachine_solver::SeededNoise;

/// Settings of [`SyntheticEnv`].
#[derive(Clone, Debug)]
pub struct SyntheticConfig {
    pub fields: Vec<FieldSpec>,
    pub seed: u64,
    /// Replans per episode.
    pub horizon: usize,
    /// ω: radians per replan.
    pub speed: f64,
    /// A.
    pub amplitude: f64,
    /// g: effect of the mean executed action on every field.
    pub action_gain: f64,
    /// Standard deviation of the forecast error on a good replan.
    pub forecast_error: f64,
    /// … on a bad one.
    pub bad_forecast_error: f64,
    pub bad_forecast_prob: f64,
    pub device: Device,
}

impl SyntheticConfig {
    /// Defaults for a model's observation fields.
    pub fn for_model(spec: &ModelSpec) -> Self {
        Self::new(spec.observation.clone(), spec.device.clone())
    }

    /// Defaults for `fields` on `device`: seed 7, 12 replans, ω 0.15, A 0.5, g 0.01, forecast
    /// error 0.01 on good replans and 1.0 on a bad 30 %.
    pub fn new(fields: Vec<FieldSpec>, device: Device) -> Self {
        Self {
            fields,
            seed: 7,
            horizon: 12,
            speed: 0.15,
            amplitude: 0.5,
            action_gain: 0.01,
            forecast_error: 0.01,
            bad_forecast_error: 1.0,
            bad_forecast_prob: 0.3,
            device,
        }
    }
}

/// The synthetic environment.
pub struct SyntheticEnv {
    config: SyntheticConfig,
    episode: u64,
    t: u64,
    drift: f64,
    base: Vec<(Tensor, Tensor, Tensor)>,
}

impl SyntheticEnv {
    pub fn new(config: SyntheticConfig) -> Self {
        Self { config, episode: 0, t: 0, drift: 0.0, base: Vec::new() }
    }

    pub fn config(&self) -> &SyntheticConfig {
        &self.config
    }

    /// The observation at replan `t` with accumulated action drift `drift`.
    fn observation_at(&self, t: u64, drift: f64) -> Result<Observation> {
        let w = self.config.speed * t as f64;
        let a = self.config.amplitude;
        let build = || -> candle_core::Result<Observation> {
            let mut obs = Observation::new(t);
            for (f, (base, u, v)) in self.config.fields.iter().zip(&self.base) {
                let x = (base + (u.affine(a * w.cos(), 0.0)? + v.affine(a * w.sin(), 0.0)?)?)?
                    .affine(1.0, self.config.action_gain * drift)?;
                obs.insert(f.name.clone(), x);
            }
            Ok(obs)
        };
        build().map_err(tensor_err)
    }

    /// The mean of a chunk, clipped to [−1, 1] (so a diverging policy cannot blow the scene up).
    fn chunk_mean(actions: &ActionChunk) -> f64 {
        if actions.values.is_empty() {
            0.0
        } else {
            (actions.values.iter().map(|v| f64::from(*v)).sum::<f64>() / actions.values.len() as f64).clamp(-1.0, 1.0)
        }
    }
}

fn tensor_err(e: candle_core::Error) -> EngineError {
    EngineError::Tensor { during: "synthetic environment".into(), source: e }
}

impl ObservationSource for SyntheticEnv {
    fn reset(&mut self, episode: u64) -> Result<Observation> {
        self.episode = episode;
        self.t = 0;
        self.drift = 0.0;
        let mut noise = SeededNoise::new(hash_keys(&[self.config.seed, episode, 0xba5e]));
        let mut draw = |shape: &[usize]| {
            noise
                .standard_normal(shape, &self.config.device)
                .map_err(|e| EngineError::Usage(format!("synthetic noise: {e}")))
        };
        let mut base = Vec::new();
        for f in &self.config.fields {
            base.push((draw(&f.shape)?, draw(&f.shape)?, draw(&f.shape)?));
        }
        self.base = base;
        self.observation_at(0, 0.0)
    }

    fn forecast(&mut self, actions: &ActionChunk) -> Option<Observation> {
        let next = self.t + 1;
        let drift = self.drift + Self::chunk_mean(actions);
        let truth = self.observation_at(next, drift).ok()?;
        let keys = [self.config.seed, self.episode, next, 0xf0ca];
        let bad = uniform(&keys) < self.config.bad_forecast_prob;
        let e = if bad { self.config.bad_forecast_error } else { self.config.forecast_error };
        let mut noise = SeededNoise::new(hash_keys(&keys));
        let mut predicted = Observation::new(next);
        for (name, x) in truth.fields() {
            let eta = noise.standard_normal(x.shape().clone(), &self.config.device).ok()?;
            predicted.insert(name, (x + eta.affine(e, 0.0).ok()?).ok()?);
        }
        Some(predicted)
    }

    fn execute(&mut self, actions: &ActionChunk) -> Result<SourceStep> {
        self.t += 1;
        self.drift += Self::chunk_mean(actions);
        if self.t as usize >= self.config.horizon {
            return Ok(SourceStep::Done { success: None });
        }
        Ok(SourceStep::Next(self.observation_at(self.t, self.drift)?))
    }
}
