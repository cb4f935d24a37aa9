//! Binding a profile to a model: the profile's branches, splits, stages and tracks must be the
//! model's, and each track's TR layout is resolved from its spec.

use crate::error::{EngineError, Result};
use crate::model::{BranchSpec, ModelSpec};
use crate::profile::{BranchProfile, Profile, ProfileError};
use crate::trajectory_remap::TrackLayout;

/// Checks a profile against a model and resolves the TR layouts.
pub fn bind_profile(profile: &Profile, spec: &ModelSpec) -> Result<Vec<Vec<TrackLayout>>> {
    profile.validate()?;
    if profile.branch.len() != spec.branches.len()
        || profile.branch.iter().zip(&spec.branches).any(|(p, s)| p.name != s.name)
    {
        return Err(mismatch(
            spec,
            format!(
                "profile branches [{}] vs model branches [{}]",
                names(profile.branch.iter().map(|b| b.name.as_str())),
                names(spec.branches.iter().map(|b| b.name.as_str()))
            ),
        ));
    }
    let layouts = profile
        .branch
        .iter()
        .zip(&spec.branches)
        .map(|(bp, bs)| branch_layouts(bp, bs, spec))
        .collect::<Result<_>>()?;
    if profile.mechanisms.or && !profile.has_prefix() {
        return Err(ProfileError::new("profile.mechanisms.or", "OR is on but no branch has prefix steps").into());
    }
    Ok(layouts)
}

/// The TR layouts of one branch's tracks, once its split, stages and tracks match the model's.
fn branch_layouts(bp: &BranchProfile, bs: &BranchSpec, spec: &ModelSpec) -> Result<Vec<TrackLayout>> {
    let field = |name: &str| format!("profile.branch[{}].{name}", bp.name);
    if bp.split.l != bs.num_layers {
        let message = format!("L = {} but the model has {} layers", bp.split.l, bs.num_layers);
        return Err(ProfileError::new(field("split"), message).into());
    }
    if bp.stages != bs.num_stages {
        let message = format!("{} but the model has {} stages", bp.stages, bs.num_stages);
        return Err(ProfileError::new(field("stages"), message).into());
    }
    if bp.track.len() != bs.tracks.len() || bp.track.iter().zip(&bs.tracks).any(|(p, s)| p.name != s.name) {
        return Err(mismatch(
            spec,
            format!(
                "branch `{}`: profile tracks [{}] vs model tracks [{}]",
                bp.name,
                names(bp.track.iter().map(|t| t.name.as_str())),
                names(bs.tracks.iter().map(|t| t.name.as_str()))
            ),
        ));
    }
    bp.track
        .iter()
        .zip(&bs.tracks)
        .map(|(tp, ts)| {
            if ts.time_axis >= ts.shape.len() {
                let reason = format!("track `{}`: time axis {} of shape {:?}", ts.name, ts.time_axis, ts.shape);
                return Err(mismatch(spec, reason));
            }
            let scope = tp
                .scope
                .resolve(ts.slots())
                .map_err(|m| ProfileError::new(format!("profile.branch[{}].track[{}].scope", bp.name, tp.name), m))?;
            Ok(TrackLayout { time_axis: ts.time_axis, slots: ts.slots(), scope, shift: tp.shift, remap: tp.remap })
        })
        .collect()
}

fn mismatch(spec: &ModelSpec, reason: String) -> EngineError {
    EngineError::Mismatch { model: spec.id.clone(), reason }
}

fn names<'a>(names: impl Iterator<Item = &'a str>) -> String {
    names.collect::<Vec<_>>().join(", ")
}
