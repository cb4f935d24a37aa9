//! The WAMachine profile of a reacher Motus model (`motus.toml` of its folder): Motus's profile
//! (docs/specs/wamachine-profiles.md §3–§5, `models/motus.toml`) with the layer split scaled from
//! L = 30 to the model's depth (the road's fit, `wamachine_policy::build::scale_split`), the
//! action remap shifted by the actions the task executes per replan, and the OR score on the
//! image alone.

use wamachine_policy::build::scale_split;

use crate::config::TaskConfig;
use crate::motus::spec::MotusSpec;

/// Motus's split `q, s, e` at L = 30 (probe [2,7), middle [7,26), tail [26,30)).
const SPLIT_AT_30: [usize; 3] = [2, 7, 26];

/// The profile file (`[profile]` table) of a model of `spec` on `task`.
pub fn profile_toml(spec: &MotusSpec, task: &TaskConfig) -> Result<String, String> {
    spec.validate(task)?;
    let ([q, s, e], l) = (SPLIT_AT_30, spec.num_layers);
    let (q, s, e) = scale_split(q, s, e, 30, l)
        .ok_or_else(|| format!("a probe/middle/tail split needs at least 4 layer groups, not {l}"))?;
    let (shift, horizon, stride) = (task.chunk, spec.action_horizon, spec.frame_stride);
    Ok(format!(
        r#"# The reacher Motus model (crates/sim/src/motus): its WAMachine profile ([profile], parsed by
# `wamachine_stateful::Profile::from_file`), written by `motus::profile::profile_toml`.
# Motus's profile (docs/specs/wamachine-profiles.md §3–§5, models/motus.toml) with the layer split
# [2,7)/[7,26)/[26,30) of L = 30 scaled to L = {l}, the action remap shifted by the {shift} actions
# executed per replan (of {horizon}; on RoboTwin Motus executes all 16, so no shift), and the OR score
# on the image alone (the reacher's actions are velocity commands: the chunk predicts no next state,
# where RoboTwin's absolute joint targets do). Not tuned on this model.
id = "motus"

[profile.mechanisms]
tr = true
or = true
rr = true

[profile.rr]             # §3; joint execution: video, action and und each get their own α and
gamma_cos = 0.95         # gate, the middle is skipped only if all three pass
gamma_fit = 0.40
alpha_min = 1.0
alpha_max = 1.25
eps = 1e-8
force = "natural"
reset_on_rebind = false

[profile.or]             # §5
tau = 0.1
kappa_max = 1
force = "natural"
kappa_reset = "every_refresh"
predicted_frame = "nearest"     # ψ: the latent frame at the next observation (step {shift} = frame {frame}), which "last" is on RoboTwin
component = [
  # primary + wrist side by side, RGB in [0, 1] (the model's input scale)
  {{ name = "image", weight = 1.0, scale = 1.0, floor = 0.0 }},
]

[[profile.branch]]       # one joint branch (coupled layer groups), video + action latents
name = "joint"
split = {{ q = {q}, s = {s}, e = {e}, L = {l} }}    # {reuse} layer groups evaluated on reuse
stages = 10
entry_stage = 3          # σ = 0.7
retain_stage = 3         # source and entry σ ≈ 0.7
steps = {{ first = 10, prefix = 3, rebound = 4, refresh = 7 }}
rr_paths = ["prefix"]    # RR only on the accepted-prefix path, after its first full step
track = [
  {{ name = "video", remap = false, shift = 0, scope = "1.." }},   # video from fresh noise
  # the {shift} executed actions drop off the front; the uncovered tail {tail}..{horizon} gets fresh noise
  {{ name = "action", remap = true, shift = {shift}, scope = ".." }},
]
"#,
        frame = shift / stride,
        reuse = s + (l - e),
        tail = horizon - shift,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use wamachine_stateful::Profile;

    #[test]
    fn the_split_scales_and_the_action_remap_shifts_by_the_executed_chunk() {
        // the shipped folder's file is this text (`trainer::tests`)
        let task = TaskConfig::reacher();
        let text = profile_toml(&MotusSpec::shipped(), &task).unwrap();
        let profile = Profile::from_model_toml(&text).unwrap();
        let joint = profile.branch("joint").unwrap();
        assert_eq!((joint.split.q, joint.split.s, joint.split.e, joint.split.l), (2, 7, 26, 30));
        assert_eq!((joint.track[1].name.as_str(), joint.track[1].shift), ("action", 8));
        assert!(text.contains("# 11 layer groups evaluated on reuse"));
        assert!(profile_toml(&MotusSpec { num_layers: 3, ..MotusSpec::shipped() }, &task).is_err());
    }
}
