//! BAC's calibration on the road ([`wamachine_stateful::baselines::bac`]): native replans of a
//! policy's model on an environment's episodes, every layer's residual recorded at every step
//! and accumulated into one [`Calibration`] per branch, from which the Adaptive Caching
//! Scheduler and the Bubbling Union give each layer's update stages.

use std::ops::Range;

use wamachine_stateful::baselines::bac::Calibration;
use wamachine_stateful::{Engine, Mode};

use crate::adapter::Adapter;
use crate::episode::{EnvStep, Environment};
use crate::error::Result;
use crate::policy::{Policy, WamPolicy};

/// The calibration of every branch over `episodes` of `env`, at most `max_replans` replans
/// each; the actions of the native replans drive the episodes.
pub fn bac_calibration<A: Adapter>(
    policy: &mut WamPolicy<A>,
    env: &mut dyn Environment,
    episodes: Range<u64>,
    max_replans: usize,
) -> Result<Vec<Calibration>> {
    let branches = policy.spec().branches.len();
    let mut calibration = vec![Calibration::default(); branches];
    let profile = policy.profile().clone().with_mode(Mode::Native);
    for episode in episodes {
        let start = env.reset(episode)?;
        let adapter = policy.adapter_for(&start.instruction)?;
        let mut engine = Engine::new(adapter, profile.clone())?;
        engine.begin_episode(episode, policy.seed());
        let mut raw = start.observation;
        for replan in 0..max_replans {
            let observation = engine.model().preprocess(&raw, replan as u64)?;
            let (chunk, residuals) = engine.calibrate_bac(&observation, replan)?;
            for (c, r) in calibration.iter_mut().zip(&residuals) {
                c.add(r);
            }
            match env.execute(&chunk)? {
                EnvStep::Next(next) => raw = next,
                EnvStep::Done { .. } => break,
            }
        }
    }
    Ok(calibration)
}
