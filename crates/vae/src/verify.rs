//! [`verify`]: recomputes every golden row of a `vae21` / `vae22` folder and records it.
//!
//! Per case (`f1.` one frame, `fm.` nine frames):
//! - the whole `encode` from `x` and the whole `decode` from `dec.z` are trajectory rows
//!   (`enc.mu`, `enc.logvar`, `z`, `dec.out`, `dec.out_clamped`);
//! - `{case}.z.resumed` (cases of 9 or more frames): the encode of frames `0..5` resumed over
//!   the rest ([`WanVae::encode_prefix`] / [`WanVae::encode_resume`]), against the golden
//!   `{case}.z`, a trajectory row;
//! - every recorded stage (`enc.patchify`, `enc.conv1`, `enc.downsamples.*`, `enc.middle.*`,
//!   `enc.head`, `enc.moments`, `dec.z_denorm`, `dec.conv2`, `dec.conv1`, `dec.middle.*`,
//!   `dec.upsamples.*`, `dec.head`) is a single-call row: the stage run once on the golden
//!   output of the stage before it, over all frames at once.
//!
//! The pure inputs `x` and `dec.z` are marked as inputs.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use wamachine_core::golden::{Golden, Kind, Report, VerifyError};

use crate::config::{Config, Version};
use crate::rearrange::patchify;
use crate::trace::Trace;
use crate::vae::{to_frames, to_official, LoadError, WanVae};

/// Builds the golden model from `golden.config()` and the folder's checkpoint, runs every
/// recorded computation in f32 on the CPU and checks each golden tensor.
pub fn verify(golden: &Golden, report: &mut Report) -> Result<(), VerifyError> {
    let cfg = Config::from_golden_json(golden.config()).map_err(|e| VerifyError::Config(e.to_string()))?;
    let vae = load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu)?;
    let cases: Vec<String> =
        golden.names().into_iter().filter_map(|n| n.strip_suffix(".x")).map(str::to_string).collect();
    for case in &cases {
        check_encode(golden, report, &vae, case)?;
        check_resumed(golden, report, &vae, case)?;
        check_decode(golden, report, &vae, case)?;
    }
    Ok(())
}

/// The model of a golden folder: the official-layout `checkpoint.pth` when present, else
/// `weights.safetensors` (same values), loaded strictly.
pub fn load_golden(dir: &Path, cfg: &Config, dtype: DType, device: &Device) -> Result<WanVae, VerifyError> {
    let official = dir.join("checkpoint.pth");
    let path = if official.exists() { official } else { dir.join("weights.safetensors") };
    WanVae::load(cfg, path, dtype, device).map_err(|e| match e {
        LoadError::Config(e) => VerifyError::Config(e.to_string()),
        LoadError::Checkpoint(e) => VerifyError::Checkpoint(e),
    })
}

fn traced<'a>(trace: &'a Trace, name: &str) -> Result<&'a Tensor, VerifyError> {
    trace
        .get(name)
        .ok_or_else(|| VerifyError::Model(candle_core::Error::Msg(format!("stage `{name}` was not recorded"))))
}

/// Runs `stages` one by one, each on the golden output of the previous one (frame-major).
fn check_stages<'a>(
    golden: &Golden,
    report: &mut Report,
    prefix: &str,
    mut input: Tensor,
    stages: impl Iterator<Item = (&'a str, &'a dyn Module)>,
) -> Result<Tensor, VerifyError> {
    for (name, stage) in stages {
        let row = format!("{prefix}.{name}");
        report.check(golden, &row, &to_official(&stage.forward(&input)?)?, Kind::SingleCall)?;
        input = to_frames(golden.tensor(&row)?)?;
    }
    Ok(input)
}

fn check_encode(golden: &Golden, report: &mut Report, vae: &WanVae, case: &str) -> Result<(), VerifyError> {
    let x = golden.tensor(&format!("{case}.x"))?;
    report.input(golden, &format!("{case}.x"))?;
    let mut trace = Trace::new();
    vae.encode_traced(x, &mut trace)?;
    for name in ["enc.mu", "enc.logvar", "z"] {
        report.check(golden, &format!("{case}.{name}"), traced(&trace, name)?, Kind::Trajectory)?;
    }
    let mut input = to_frames(x)?;
    if vae.config().version == Version::Wan22 {
        let row = format!("{case}.enc.patchify");
        report.check(golden, &row, &to_official(&patchify(&input, vae.config().patch_size())?)?, Kind::SingleCall)?;
        input = to_frames(golden.tensor(&row)?)?;
    }
    let features = check_stages(golden, report, &format!("{case}.enc"), input, vae.encoder().stages())?;
    let moments = to_official(&vae.conv1().forward(&features)?)?;
    report.check(golden, &format!("{case}.enc.moments"), &moments, Kind::SingleCall)?;
    Ok(())
}

/// Pixel frames of the resumed encode's prefix: frame 0 and the first chunk (Cosmos Policy's
/// blank frame and proprio slot).
const RESUME_PREFIX: usize = 5;

fn check_resumed(golden: &Golden, report: &mut Report, vae: &WanVae, case: &str) -> Result<(), VerifyError> {
    let x = golden.tensor(&format!("{case}.x"))?;
    let t = x.dim(2)?;
    if t <= RESUME_PREFIX {
        return Ok(());
    }
    let (head, state) = vae.encode_prefix(&x.narrow(2, 0, RESUME_PREFIX)?)?;
    let (rest, _) = vae.encode_resume(&state, &x.narrow(2, RESUME_PREFIX, t - RESUME_PREFIX)?)?;
    let z = Tensor::cat(&[head, rest], 2)?;
    report.check_as(golden, &format!("{case}.z.resumed"), &format!("{case}.z"), &z, Kind::Trajectory)?;
    Ok(())
}

fn check_decode(golden: &Golden, report: &mut Report, vae: &WanVae, case: &str) -> Result<(), VerifyError> {
    let z = golden.tensor(&format!("{case}.dec.z"))?;
    report.input(golden, &format!("{case}.dec.z"))?;
    let mut trace = Trace::new();
    vae.decode_traced(z, &mut trace)?;
    for name in ["dec.out", "dec.out_clamped"] {
        report.check(golden, &format!("{case}.{name}"), traced(&trace, name)?, Kind::Trajectory)?;
    }
    let row = format!("{case}.dec.z_denorm");
    report.check(golden, &row, &vae.denormalize(z)?, Kind::SingleCall)?;
    let row2 = format!("{case}.dec.conv2");
    let conv2 = vae.conv2().forward(&to_frames(golden.tensor(&row)?)?)?;
    report.check(golden, &row2, &to_official(&conv2)?, Kind::SingleCall)?;
    check_stages(golden, report, &format!("{case}.dec"), to_frames(golden.tensor(&row2)?)?, vae.decoder().stages())?;
    Ok(())
}
