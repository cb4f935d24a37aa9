//! The task as a [`wamachine_stateful::ObservationSource`], so the stateful runtime's
//! [`wamachine_stateful::Episode`] driver can run closed-loop episodes on it.
//!
//! Observation fields (f32 tensors on the source's device):
//!
//! | field | shape | values |
//! |---|---|---|
//! | [`FIELD_PRIMARY`] | `[3, S, S]` | third-person camera, 0..255 (camera units, unrounded) |
//! | [`FIELD_WRIST`] | `[3, S, S]` | agent-centred camera, 0..255 |
//! | [`FIELD_STATE`] | `[4]` | proprio: position, velocity / v_max, each in [−1, 1] (already the dataset range) |
//! | [`FIELD_CONTEXT`] | `[CONTEXT_TOKENS, CONTEXT_DIM]` | the instruction's fixed one-hot "text embedding", zero-padded |
//!
//! | [`FIELD_LATENTS`] | `[1, C, T_c, H, W]` | with a codec ([`SimSource::with_codec`]): the tiny model's conditioning latents |
//!
//! The names are those the Cosmos adapter ([`wamachine_cosmos::CosmosPolicy`]) reads.
//! An [`wamachine_stateful::ActionChunk`] is read as `[n, 2]` row-major (time-major) actions in
//! [−1, 1]; the first `min(n, chunk)` are executed, stopping at success or the step limit.

use candle_core::{Device, Tensor};
use wamachine_stateful::{
    ActionChunk, EngineError, FieldSpec, Observation as RtObservation, ObservationSource, SourceStep,
};

use crate::config::TaskConfig;
use crate::policy::EpisodeOutcome;
use crate::tiny::latent::LatentCodec;
use crate::tiny::runtime::conditioning_latents;
use crate::world::{EpisodeSpec, Observation, Split, World, ACTION_DIM, CONTEXT_DIM, CONTEXT_TOKENS, PROPRIO_DIM};

pub const FIELD_PRIMARY: &str = "primary";
pub const FIELD_WRIST: &str = "wrist";
pub const FIELD_STATE: &str = "state";
pub const FIELD_LATENTS: &str = "latents";
pub const FIELD_CONTEXT: &str = "context";

/// The fields a [`SimSource`] produces, with their shapes.
pub fn field_specs(cfg: &TaskConfig) -> Vec<FieldSpec> {
    let s = cfg.image_size;
    vec![
        FieldSpec::new(FIELD_PRIMARY, [3, s, s]),
        FieldSpec::new(FIELD_WRIST, [3, s, s]),
        FieldSpec::new(FIELD_STATE, [PROPRIO_DIM]),
        FieldSpec::new(FIELD_CONTEXT, [CONTEXT_TOKENS, CONTEXT_DIM]),
    ]
}

fn tensor_err(e: candle_core::Error) -> EngineError {
    EngineError::Tensor { during: "sim observation".into(), source: e }
}

/// The runtime observation of a task observation; `index` is the replan it starts. With a
/// codec, the conditioning latents are added.
pub fn to_runtime(
    obs: &Observation,
    index: u64,
    device: &Device,
    codec: Option<&LatentCodec>,
) -> Result<RtObservation, EngineError> {
    let s = obs.image.size();
    let image = |img: &crate::render::Image| {
        Tensor::from_vec(img.data().iter().map(|v| v * 255.0).collect::<Vec<f32>>(), (3, s, s), device)
    };
    let build = || -> candle_core::Result<RtObservation> {
        let base = RtObservation::new(index);
        let base = match codec {
            Some(c) => base.with(FIELD_LATENTS, conditioning_latents(c, c.condition(obs), device)?),
            None => base,
        };
        Ok(base
            .with(FIELD_PRIMARY, image(&obs.image)?)
            .with(FIELD_WRIST, image(&obs.wrist)?)
            .with(FIELD_STATE, Tensor::from_slice(&obs.proprio, PROPRIO_DIM, device)?)
            .with(FIELD_CONTEXT, Tensor::from_vec(obs.goal.context_tokens(), (CONTEXT_TOKENS, CONTEXT_DIM), device)?))
    };
    build().map_err(tensor_err)
}

/// Closed-loop episodes of the task for the runtime: episode index `i` of the driver is
/// episode `first + i` of `split` ([`EpisodeSpec::of`]).
pub struct SimSource {
    cfg: TaskConfig,
    split: Split,
    first: u64,
    device: Device,
    world: Option<World>,
    replan: u64,
    frozen_forecast: bool,
    codec: Option<LatentCodec>,
    outcomes: Vec<EpisodeOutcome>,
}

impl SimSource {
    pub fn new(cfg: TaskConfig, split: Split, first: u64, device: Device) -> Self {
        Self {
            cfg,
            split,
            first,
            device,
            world: None,
            replan: 0,
            frozen_forecast: false,
            codec: None,
            outcomes: Vec::new(),
        }
    }

    /// Also answer [`ObservationSource::forecast`] with the frozen-world prediction (targets
    /// where they are, no wind: what the current observation alone implies). Off by default:
    /// the model's own ψ is the paper's setting.
    pub fn with_frozen_forecast(mut self, on: bool) -> Self {
        self.frozen_forecast = on;
        self
    }

    /// Also encode every observation into the tiny model's conditioning latents.
    pub fn with_codec(mut self, codec: LatentCodec) -> Self {
        self.codec = Some(codec);
        self
    }

    pub fn config(&self) -> &TaskConfig {
        &self.cfg
    }

    /// The spec of driver episode `episode`.
    pub fn spec(&self, episode: u64) -> EpisodeSpec {
        EpisodeSpec::of(self.split, self.first + episode)
    }

    /// The world of the current episode.
    pub fn world(&self) -> Option<&World> {
        self.world.as_ref()
    }

    /// Outcomes of the finished episodes, in order.
    pub fn outcomes(&self) -> &[EpisodeOutcome] {
        &self.outcomes
    }

    fn actions(chunk: &ActionChunk) -> Result<Vec<[f32; ACTION_DIM]>, EngineError> {
        if chunk.values.is_empty() || !chunk.values.len().is_multiple_of(ACTION_DIM) {
            return Err(EngineError::Usage(format!(
                "sim: an action chunk of {} values is not a non-empty [n, {ACTION_DIM}] array",
                chunk.values.len()
            )));
        }
        Ok(chunk.values.chunks(ACTION_DIM).map(|a| [a[0], a[1]]).collect())
    }
}

impl ObservationSource for SimSource {
    fn reset(&mut self, episode: u64) -> Result<RtObservation, EngineError> {
        let world = World::new(&self.cfg, self.spec(episode)).map_err(|e| EngineError::Usage(e.to_string()))?;
        self.replan = 0;
        let obs = to_runtime(&world.observe(), 0, &self.device, self.codec.as_ref())?;
        self.world = Some(world);
        Ok(obs)
    }

    fn forecast(&mut self, actions: &ActionChunk) -> Option<RtObservation> {
        if !self.frozen_forecast {
            return None;
        }
        let mut belief = self.world.as_ref()?.frozen();
        for a in Self::actions(actions).ok()?.into_iter().take(self.cfg.chunk) {
            belief.step(a);
        }
        to_runtime(&belief.observe(), self.replan + 1, &self.device, self.codec.as_ref()).ok()
    }

    fn execute(&mut self, actions: &ActionChunk) -> Result<SourceStep, EngineError> {
        let actions = Self::actions(actions)?;
        let world = self.world.as_mut().ok_or_else(|| EngineError::Usage("sim: execute before reset".into()))?;
        for a in actions.into_iter().take(self.cfg.chunk) {
            if world.step(a).done {
                break;
            }
        }
        self.replan += 1;
        if world.done() {
            self.outcomes.push(EpisodeOutcome {
                spec: world.spec(),
                success: world.success(),
                steps: world.step_index(),
                replans: self.replan as usize,
                final_distance: world.goal_distance(),
            });
            return Ok(SourceStep::Done { success: Some(world.success()) });
        }
        Ok(SourceStep::Next(to_runtime(&world.observe(), self.replan, &self.device, self.codec.as_ref())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{run_episode, Expert};

    fn chunk_of(actions: &[[f32; 2]], replan: usize) -> ActionChunk {
        let values: Vec<f32> = actions.iter().flatten().copied().collect();
        let tensor = Tensor::from_slice(&values, (actions.len(), 2), &Device::Cpu).unwrap();
        ActionChunk { replan, shape: vec![actions.len(), 2], values, tensor }
    }

    #[test]
    fn source_replays_the_sim_rollout() {
        // Driving the source with the expert's chunks gives the same episode as run_episode.
        let cfg = TaskConfig::reacher();
        let mut source = SimSource::new(cfg.clone(), Split::Heldout, 5, Device::Cpu);
        for episode in 0..4 {
            let spec = source.spec(episode);
            let reference = run_episode(&cfg, spec, &mut Expert::default()).unwrap();
            let mut obs = source.reset(episode).unwrap();
            let mut replans = 0;
            loop {
                let w = source.world().unwrap();
                // The runtime observation carries what the task observation does.
                let proprio: Vec<f32> = obs.get(FIELD_STATE).unwrap().to_vec1().unwrap();
                assert_eq!(proprio, w.proprio().to_vec());
                let img: Vec<f32> = obs.get(FIELD_PRIMARY).unwrap().flatten_all().unwrap().to_vec1().unwrap();
                assert_eq!(img.len(), 3 * cfg.image_size * cfg.image_size);
                assert!((img[0] - w.render_primary().data()[0] * 255.0).abs() < 1e-3);
                let plan =
                    Expert::default().plan(&cfg, w.agent_position(), w.agent_velocity(), w.target_position(spec.goal));
                replans += 1;
                match source.execute(&chunk_of(&plan, replans)).unwrap() {
                    SourceStep::Next(next) => obs = next,
                    SourceStep::Done { success } => {
                        assert_eq!(success, Some(reference.success));
                        break;
                    }
                }
            }
            assert_eq!(source.outcomes().last().unwrap(), &reference);
            assert_eq!(replans, reference.replans);
        }
    }

    #[test]
    fn malformed_chunks_are_rejected_and_forecast_is_opt_in() {
        let cfg = TaskConfig::reacher();
        let mut source = SimSource::new(cfg.clone(), Split::Train, 0, Device::Cpu);
        source.reset(0).unwrap();
        let bad = ActionChunk {
            replan: 0,
            shape: vec![3],
            values: vec![0.0; 3],
            tensor: Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
        };
        assert!(source.execute(&bad).is_err());
        let still = chunk_of(&[[0.0, 0.0]; 8], 0);
        assert!(source.forecast(&still).is_none());
        let mut source = source.with_frozen_forecast(true);
        let predicted = source.forecast(&still).unwrap();
        assert_eq!(predicted.index, 1);
        assert_eq!(predicted.fields().count(), field_specs(&cfg).len());
    }
}
