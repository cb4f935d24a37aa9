//! The `[profile]` tables of `models/*.toml` parse, validate and hold the paper's numbers.

use wamachine_stateful::machine::PathKind;
use wamachine_stateful::profile::{KappaReset, PredictedFrame, SlotRange};
use wamachine_stateful::{GateForce, Mechanisms, Mode, Profile};

fn models_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

fn load(id: &str) -> Profile {
    Profile::for_model(models_dir(), id).unwrap_or_else(|e| panic!("models/{id}.toml: {e}"))
}

#[test]
fn every_model_file_parses_and_validates() {
    for id in ["cosmos", "fastwam", "motus"] {
        let p = load(id);
        p.validate().unwrap();
        assert_eq!(p.mechanisms, Mechanisms { tr: true, or: true, rr: true });
        assert_eq!((p.rr.alpha_min, p.rr.alpha_max, p.rr.eps), (1.0, 1.25, 1e-8), "{id}");
        assert_eq!((p.rr.force, p.or.force), (GateForce::Natural, GateForce::Natural));
        assert_eq!(p.or.kappa_reset, KappaReset::EveryRefresh);
        for mode in Mode::ALL {
            let m = p.clone().with_mode(mode);
            assert_eq!((m.mechanisms, m.method), (mode.mechanisms(), mode.method()));
            m.validate().unwrap_or_else(|e| panic!("{id} in mode {}: {e}", mode.key()));
        }
        // The model id at the top of the file matches.
        let text = std::fs::read_to_string(models_dir().join(format!("{id}.toml"))).unwrap();
        let table: toml::Table = toml::from_str(&text).unwrap();
        assert_eq!(table["id"].as_str(), Some(id));
    }
}

#[test]
fn cosmos_profile_is_the_papers() {
    let p = load("cosmos");
    assert_eq!((p.rr.gamma_cos, p.rr.gamma_fit), (0.984, 0.176));
    assert_eq!((p.or.tau, p.or.kappa_max), (0.12, 3));
    let w: Vec<(&str, f64, f64)> = p.or.component.iter().map(|c| (c.name.as_str(), c.weight, c.scale)).collect();
    assert_eq!(w, vec![("state", 0.5, 1.0), ("primary", 0.3, 255.0), ("wrist", 0.2, 255.0)]);
    let b = &p.branch[0];
    assert_eq!(b.layer_split().to_string(), "[0,2)[2,4)[4,24)[24,28)");
    assert_eq!(b.layer_split().layers_on_reuse(), 8);
    assert_eq!((b.stages, b.entry_stage, b.retain_stage), (5, 2, 3));
    assert_eq!((b.steps.first, b.steps.prefix, b.steps.rebound, b.steps.refresh), (5, 1, 2, 3));
    assert_eq!(b.rr_paths, vec![PathKind::First, PathKind::Prefix, PathKind::Refresh]);
    assert_eq!(b.track[0].scope, SlotRange { start: 4, end: None });
    assert_eq!(p.or.predicted_frame, PredictedFrame::Generated);
}

#[test]
fn fastwam_profile_is_the_papers() {
    let p = load("fastwam");
    assert_eq!((p.rr.gamma_cos, p.rr.gamma_fit), (0.80, 0.60));
    assert_eq!((p.or.tau, p.or.kappa_max), (0.1962, 3));
    assert_eq!(p.or.predicted_frame, PredictedFrame::Nearest);
    let (v, a) = (&p.branch[0], &p.branch[1]);
    assert_eq!((v.name.as_str(), a.name.as_str()), ("video", "action"));
    for b in [v, a] {
        assert_eq!(b.layer_split().layers_on_reuse(), 8);
        assert_eq!(b.stages, 10);
    }
    assert_eq!((v.entry_stage, v.retain_stage, v.steps.prefix, v.steps.rebound, v.steps.refresh), (4, 5, 2, 4, 6));
    assert_eq!((a.entry_stage, a.retain_stage, a.steps.prefix, a.steps.rebound, a.steps.refresh), (5, 5, 0, 5, 5));
    assert_eq!((v.track[0].shift, a.track[0].shift), (0, 10));
    assert_eq!(v.track[0].scope, SlotRange { start: 1, end: None });
    assert_eq!(a.track[0].scope, SlotRange::ALL);
    // no_tr keeps the native rebinding stage: 6 anticipatory video calls + 4 under the real one.
    assert_eq!(v.rebind_stage(), 6);
}

#[test]
fn motus_profile_is_the_papers() {
    let p = load("motus");
    assert_eq!((p.rr.gamma_cos, p.rr.gamma_fit), (0.95, 0.40));
    assert_eq!((p.or.tau, p.or.kappa_max), (0.1, 1));
    assert_eq!(p.or.component[1].floor, 1e-3);
    let b = &p.branch[0];
    assert_eq!(b.layer_split().layers_on_reuse(), 11);
    assert_eq!((b.entry_stage, b.retain_stage), (3, 3));
    assert_eq!((b.steps.first, b.steps.prefix, b.steps.rebound, b.steps.refresh), (10, 3, 4, 7));
    assert_eq!(b.rr_paths, vec![PathKind::Prefix]);
    let tracks: Vec<(&str, bool)> = b.track.iter().map(|t| (t.name.as_str(), t.remap)).collect();
    assert_eq!(tracks, vec![("video", false), ("action", true)]);
}

#[test]
fn overrides_on_a_model_file() {
    let mut p = load("fastwam");
    p.apply_overrides([
        "or.force=rate:0.835",
        "rr.force=rate:0.792",
        "branch.action.track.action.shift=2",
        "mode=no_tr",
    ])
    .unwrap();
    assert_eq!(p.or.force, GateForce::Rate(0.835));
    assert_eq!(p.branch[1].track[0].shift, 2);
    assert!(!p.mechanisms.tr && p.mechanisms.or && p.mechanisms.rr);
    let e = p.apply_override("branch.video.steps.prefix=3").unwrap_err();
    assert_eq!(
        e.to_string(),
        "profile.branch[video].steps.rebound: prefix + rebound must equal refresh (6), got 3 + 4"
    );
}
