//! `verify`: every golden tensor of `tests/golden/motus` this crate computes, checked against
//! the official code's values (CONVENTIONS.md tolerances).
//!
//! Supported rows: the VLM stage (`vlm.*`: Qwen3-VL from `wamachine-qwen3vl` on the recorded
//! processor output `in.vlm.*`, weights from the checkpoint's `vlm_model.*`), the adapter
//! (`vlm.last_hidden` → `und.h.0`), the text context and group-0 cross K/V, the time embeddings,
//! every stream after every coupled group and inside it (`*.post_attn.l`, `video.post_cross.l`,
//! `dbg.l0.*`), the outputs, the schedules and the 10-step inference. Each stage is fed the
//! golden output of the stage before it (the adapter reads the golden `vlm.last_hidden`). The
//! inputs (`in.*`, `infer.noise_*`, `infer.first_frame`) are marked as inputs: nothing is left
//! unsupported.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::{Golden, Kind, Report, VerifyError};
use wamachine_core::SplitDit;
use wamachine_core::Stream;
use wamachine_solver::{FlowConfig, FlowEuler, SchedulePrecision, Solver, SolverError};

use crate::config::Config;
use crate::group::{Probe, Tap};
use crate::load::load;
use crate::model::MotusInput;
use crate::sampler::MotusSolver;
use crate::vlm::{load_vlm, VlmFeatures};
use wamachine_qwen3vl::verify::{check_forward, RowNames};
use wamachine_qwen3vl::{Grid, Inputs, Probe as VlmProbe};

/// Checkpoint files of a golden folder, in order of preference: the official DeepSpeed layout,
/// then the de-duplicated canonical safetensors.
pub const CHECKPOINT_FILES: [&str; 2] = ["mp_rank_00_model_states.pt", "weights.safetensors"];

/// Builds the model of `golden` (its `config.json` and checkpoint, strictly, f32 on the CPU),
/// runs every computation the goldens record that this crate supports and checks it.
pub fn verify(golden: &Golden, report: &mut Report) -> Result<(), VerifyError> {
    let cfg = Config::from_golden_json(golden.config()).map_err(|e| VerifyError::Config(e.to_string()))?;
    let path = CHECKPOINT_FILES
        .iter()
        .map(|f| golden.dir().join(f))
        .find(|p| p.exists())
        .unwrap_or_else(|| golden.dir().join(CHECKPOINT_FILES[1]));
    let model = load(&cfg, &path, DType::F32, &Device::Cpu)?;
    let get = |name: &str| golden.tensor(name).cloned();
    use Kind::{SingleCall, Trajectory};

    // VLM stage: Qwen3-VL (bf16-rounded rotary frequencies, as `cfg.vlm`) on the recorded
    // processor output
    let vlm_model = load_vlm(&cfg.vlm, &path, DType::F32, &Device::Cpu)?;
    let vlm_inputs = Inputs {
        input_ids: get("in.vlm.input_ids")?,
        attention_mask: Some(get("in.vlm.attention_mask")?),
        pixel_values: Some(get("in.vlm.pixel_values")?),
        image_grid_thw: Grid::from_tensor(&get("in.vlm.image_grid_thw")?)?,
    };
    check_forward(golden, report, &vlm_model, &vlm_inputs, &VLM_ROWS)?;

    // VLM stage output → adapter → und stream before group 0
    let vlm = VlmFeatures::new(get("vlm.last_hidden")?)?;
    let und0 = model.und_input(&vlm)?;
    report.check(golden, "und.h.0", &und0, SingleCall)?;

    // text context and the cached cross-attention K/V
    let text = Arc::new(model.text_context(&get("in.t5_emb")?)?);
    report.check(golden, "ctx", text.context(), SingleCall)?;
    let kv = text.cross_kv(0)?;
    report.check(golden, "dbg.l0.cross_k", &kv.k.transpose(1, 2)?, SingleCall)?;
    report.check(golden, "dbg.l0.cross_v", &kv.v.transpose(1, 2)?, SingleCall)?;

    // one joint forward, group by group
    let video = get("in.video_latent")?;
    let cond = model.condition(&vlm, text, &get("in.state")?, &get("in.cond_latent")?, video.dim(2)?)?;
    let t = f64::from(get("in.t_scaled")?.flatten_all()?.to_vec1::<f32>()?[0]);
    let input = MotusInput { video, action: get("in.action_latent")?, t_video: t, t_action: t };
    let (mut h, ctx) = model.embed(&input, &cond)?;
    let (lv, la) = (h.get(Stream::Video)?.dim(1)?, h.get(Stream::Action)?.dim(1)?);
    for (name, time, tokens) in [("video", ctx.video(), lv), ("action", ctx.action(), la)] {
        // the official code broadcasts the one row over the tokens
        let e = time.embedding();
        let p = time.projection();
        report.check(
            golden,
            &format!("{name}.t_emb"),
            &e.unsqueeze(1)?.broadcast_as((1, tokens, e.dim(1)?))?,
            SingleCall,
        )?;
        report.check(
            golden,
            &format!("{name}.t_proj"),
            &p.unsqueeze(1)?.broadcast_as((1, tokens, 6, p.dim(2)?))?,
            SingleCall,
        )?;
    }
    report.check(golden, "video.h.0", h.get(Stream::Video)?, SingleCall)?;
    report.check(golden, "action.h.0", h.get(Stream::Action)?, SingleCall)?;
    for l in 0..model.num_layers() {
        let mut tap = GoldenTap::default();
        h = model.blocks_tapped(h, l..l + 1, &ctx, &cond, &mut tap)?;
        for (name, tensor) in tap.rows {
            if golden.tensor(&name).is_ok() {
                report.check(golden, &name, &tensor, SingleCall)?;
            }
        }
        for (name, stream) in [("video", Stream::Video), ("action", Stream::Action), ("und", Stream::Und)] {
            report.check(golden, &format!("{name}.h.{}", l + 1), h.get(stream)?, SingleCall)?;
        }
    }
    let out = model.output(h, &ctx, &cond)?;
    report.check(golden, "out.video_velocity", &out.video, SingleCall)?;
    report.check(golden, "out.action_pred_full", &out.action_tokens, SingleCall)?;
    report.check(golden, "out.action_velocity", &out.action, SingleCall)?;

    // schedules: the goldens' float32 one and the official bf16 deployment's
    let solver = MotusSolver::new(FlowConfig::motus(), &cond).map_err(solver_error)?;
    check_schedule(golden, report, solver.video(), "sched.t", "sched.dt", None)?;
    let bf16 =
        FlowEuler::new(FlowConfig::motus().with_precision(SchedulePrecision::Bf16Linspace)).map_err(solver_error)?;
    check_schedule(golden, report, &bf16, "sched.bf16.t", "sched.bf16.dt", Some("sched.bf16.t_scaled"))?;

    // the 10-step inference from the recorded noise
    let start = solver.start(&get("infer.noise_video")?, &get("infer.noise_action")?, 0).map_err(solver_error)?;
    let mut steps = Vec::new();
    let end = solver
        .run(&model, &cond, start, |state, out| steps.push((state.clone(), out.clone())))
        .map_err(solver_error)?;
    for (k, (state, out)) in steps.iter().enumerate() {
        report.check(golden, &format!("infer.video_latent.{k}"), state.video.latent(), Trajectory)?;
        report.check(golden, &format!("infer.action_latent.{k}"), state.action.latent(), Trajectory)?;
        let t = solver.input(state).map_err(solver_error)?.t_video;
        report.check(golden, &format!("infer.t_scaled.{k}"), &Tensor::new(&[t], &Device::Cpu)?, SingleCall)?;
        report.check(golden, &format!("infer.video_velocity.{k}"), &out.video, Trajectory)?;
        report.check(golden, &format!("infer.action_velocity.{k}"), &out.action, Trajectory)?;
    }
    let n = steps.len();
    let (video, actions) = solver.sample(&end).map_err(solver_error)?;
    report.check(golden, &format!("infer.video_latent.{n}"), &video, Trajectory)?;
    report.check(golden, &format!("infer.action_latent.{n}"), &actions, Trajectory)?;
    report.check(golden, "infer.actions", &actions, Trajectory)?;
    // what was fed rather than computed (`vlm.last_hidden` stays with the VLM's own rows)
    for name in ["in.t5_emb", "in.video_latent", "in.state", "in.cond_latent", "in.t_scaled", "in.action_latent"] {
        report.input(golden, name)?;
    }
    for name in ["in.vlm.input_ids", "in.vlm.attention_mask", "in.vlm.pixel_values", "in.vlm.image_grid_thw"] {
        report.input(golden, name)?;
    }
    // the first frame only reaches the (stubbed) VAE encoder, whose output `in.cond_latent` is fed
    for name in ["infer.noise_video", "infer.noise_action", "infer.first_frame"] {
        report.input(golden, name)?;
    }
    Ok(())
}

/// The golden names of the VLM stage (rows the goldens do not record are skipped).
const VLM_ROWS: RowNames = RowNames {
    position_ids: "vlm.position_ids",
    rope_deltas: "vlm.rope_deltas",
    visual_pos_mask: "vlm.visual_pos_mask",
    last_hidden: "vlm.last_hidden",
    probe: |p| match p {
        VlmProbe::ImageEmbeds => "vlm.image_embeds".into(),
        VlmProbe::Deepstack(j) => format!("vlm.deepstack.{j}"),
        VlmProbe::InputsEmbeds => "vlm.inputs_embeds".into(),
        other => format!("vlm.unrecorded.{other:?}"),
    },
};

/// σ per stage (with the final 0), the Euler step sizes and optionally `1000·σ` for every σ.
fn check_schedule(
    golden: &Golden,
    report: &mut Report,
    solver: &FlowEuler,
    t: &str,
    dt: &str,
    t_scaled: Option<&str>,
) -> Result<(), VerifyError> {
    let schedule = solver.schedule();
    let cpu = &Device::Cpu;
    report.check(golden, t, &Tensor::new(schedule.sigmas(), cpu)?, Kind::SingleCall)?;
    report.check(golden, dt, &Tensor::new(solver.step_sizes(), cpu)?, Kind::SingleCall)?;
    if let Some(name) = t_scaled {
        // the last entry belongs to σ_N = 0, which no network call sees: 1000·0
        let mut scaled = schedule.time_inputs().to_vec();
        scaled.extend(schedule.sigmas()[schedule.num_stages()..].iter().map(|s| 1000.0 * s));
        report.check(golden, name, &Tensor::new(scaled.as_slice(), cpu)?, Kind::SingleCall)?;
    }
    Ok(())
}

fn solver_error(e: SolverError) -> VerifyError {
    match e {
        SolverError::Candle(e) => VerifyError::Model(e),
        other => VerifyError::Model(candle_core::Error::Msg(other.to_string())),
    }
}

/// Collects the in-group tensors under their golden names (head layout `[B, L, heads, d]`).
#[derive(Default)]
struct GoldenTap {
    rows: Vec<(String, Tensor)>,
}

impl Tap for GoldenTap {
    fn record(&mut self, l: usize, probe: Probe, tensor: &Tensor) -> candle_core::Result<()> {
        let heads = |name: &str| (format!("dbg.l{l}.{name}"), true);
        let (name, head_layout) = match probe {
            Probe::VideoPostAttn => (format!("video.post_attn.{l}"), false),
            Probe::ActionPostAttn => (format!("action.post_attn.{l}"), false),
            Probe::UndPostAttn => (format!("und.post_attn.{l}"), false),
            Probe::VideoPostCross => (format!("video.post_cross.{l}"), false),
            Probe::JointQ => heads("joint_q"),
            Probe::JointK => heads("joint_k"),
            Probe::JointV => heads("joint_v"),
            Probe::JointOut => heads("joint_attn_out"),
            Probe::CrossQ => heads("cross_q"),
            Probe::CrossOut => heads("cross_attn_out"),
        };
        let tensor = if head_layout { tensor.transpose(1, 2)? } else { tensor.clone() };
        self.rows.push((name, tensor));
        Ok(())
    }
}
