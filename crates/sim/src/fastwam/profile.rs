//! The WAMachine profile of a reacher Fast-WAM model (`fastwam.toml` of its folder): the
//! Fast-WAM-IDM profile (docs/specs/wamachine-profiles.md §3–§5, `models/fastwam.toml`) with the
//! layer split scaled from L = 30 to the model's depth (the road's fit,
//! `wamachine_policy::build::scale_split`) and the action remap shifted by the actions the task
//! executes per replan.

use wamachine_policy::build::scale_split;

use crate::config::TaskConfig;
use crate::fastwam::spec::FastWamSpec;

/// The Fast-WAM split `q, s, e` at L = 30 (probe [2,4), middle [4,26), tail [26,30)).
const SPLIT_AT_30: [usize; 3] = [2, 4, 26];

/// The profile file (`[profile]` table) of a model of `spec` on `task`.
pub fn profile_toml(spec: &FastWamSpec, task: &TaskConfig) -> Result<String, String> {
    spec.validate(task)?;
    let ([q, s, e], l) = (SPLIT_AT_30, spec.num_layers);
    let (q, s, e) = scale_split(q, s, e, 30, l)
        .ok_or_else(|| format!("a probe/middle/tail split needs at least 4 layers, not {l}"))?;
    let pixels = task.image_size * task.image_size;
    let (shift, horizon, stride) = (task.chunk, spec.action_horizon, spec.frame_stride);
    Ok(format!(
        r#"# The reacher Fast-WAM model (crates/sim/src/fastwam): its WAMachine profile ([profile], parsed by
# `wamachine_stateful::Profile::from_file`), written by `fastwam::profile::profile_toml`.
# The Fast-WAM-IDM profile (docs/specs/wamachine-profiles.md §3–§5, models/fastwam.toml) with the
# layer split [2,4)/[4,26)/[26,30) of L = 30 scaled to L = {l}, and the action remap shifted by the
# {shift} actions executed per replan (of {horizon}). Not tuned on this model.
id = "fastwam"

[profile.mechanisms]
tr = true
or = true
rr = true

[profile.rr]             # §3; independent execution: each branch decides on its own
gamma_cos = 0.80
gamma_fit = 0.60
alpha_min = 1.0
alpha_max = 1.25
eps = 1e-8
force = "natural"
reset_on_rebind = false

[profile.or]             # §5
tau = 0.1962
kappa_max = 3
force = "natural"
kappa_reset = "every_refresh"
predicted_frame = "nearest"     # ψ: the latent frame at the next observation (step {shift} = frame {frame})
component = [
  # primary + wrist RGB in [−1, 1], weighted by pixel count ({side} × {side} each)
  {{ name = "primary", weight = {pixels}.0, scale = 1.0, floor = 0.0 }},
  {{ name = "wrist", weight = {pixels}.0, scale = 1.0, floor = 0.0 }},
]

[[profile.branch]]       # video branch first …
name = "video"
split = {{ q = {q}, s = {s}, e = {e}, L = {l} }}
stages = 10
entry_stage = 4          # b0: σ_4 ≈ 0.88235
retain_stage = 5         # r:  σ_5 ≈ 0.83333
steps = {{ first = 10, prefix = 2, rebound = 4, refresh = 6 }}
rr_paths = ["first", "prefix", "refresh"]
track = [
  # no shift, as Fast-WAM's video; frame 0 is the observation
  {{ name = "video", remap = true, shift = 0, scope = "1.." }},
]

[[profile.branch]]       # … then the action branch, conditioned on the prefill of the final video
name = "action"
split = {{ q = {q}, s = {s}, e = {e}, L = {l} }}
stages = 10
entry_stage = 5          # σ_5 ≈ 0.83333
retain_stage = 5
steps = {{ first = 10, prefix = 0, rebound = 5, refresh = 5 }}
rr_paths = ["first", "prefix", "refresh"]
track = [
  # the {shift} executed actions drop off the front; the uncovered tail {tail}..{horizon} gets fresh noise
  {{ name = "action", remap = true, shift = {shift}, scope = ".." }},
]
"#,
        frame = shift / stride,
        side = task.image_size,
        tail = horizon - shift,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use wamachine_stateful::Profile;

    #[test]
    fn the_action_remap_shifts_by_the_executed_chunk() {
        // the shipped folder's file is this text (`trainer::tests`)
        let text = profile_toml(&FastWamSpec::shipped(), &TaskConfig::reacher()).unwrap();
        let profile = Profile::from_model_toml(&text).unwrap();
        assert_eq!(profile.branch("action").unwrap().track[0].shift, 8);
    }
}
