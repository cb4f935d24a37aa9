//! The tiny model under the stateful runtime: the Cosmos adapter
//! ([`wamachine_cosmos::CosmosPolicy`]) over the trained denoiser, with the tiny model's
//! latent codec standing in for the VAE (the observation's `latents` field) and for ψ (the
//! predicted next observation, from the generated future frames).
//!
//! ψ of a final sample: `latents` = the code of a black image, the future proprio, the
//! generated future wrist and primary frames (the predicted conditioning latents, used as they
//! are, no decode/encode round trip); `state` = the future proprio read out of its frame
//! (clamped to [−1, 1]); `primary` / `wrist` = the decoded future frames in 0..255 (for the OR
//! score, as Cosmos compares VAE-decoded predictions with the camera images).

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use wamachine_cosmos::stateful::CosmosPolicy;
use wamachine_cosmos::{CosmosDit, Denoiser};
use wamachine_stateful::{BranchSample, ModelError, ModelResult, Observation as RtObservation};

use crate::source::{FIELD_CONTEXT, FIELD_LATENTS, FIELD_PRIMARY, FIELD_STATE, FIELD_WRIST};
use crate::tiny::latent::LatentCodec;
use crate::tiny::policy::{weights_path, ModelFile};
use crate::world::{Goal, CONTEXT_DIM, CONTEXT_TOKENS, PROPRIO_DIM};

/// A loaded tiny model: the denoiser, its codec and its file.
#[derive(Clone)]
pub struct TinyModel {
    denoiser: Denoiser,
    codec: LatentCodec,
    file: ModelFile,
}

impl TinyModel {
    pub fn new(denoiser: Denoiser, file: ModelFile) -> Self {
        let cfg = denoiser.dit().config().clone();
        let codec = LatentCodec::new(&cfg, &file.tiny, file.task.image_size, file.stats.clone());
        Self { denoiser, codec, file }
    }

    /// Loads a model folder (`config.json` + `weights.safetensors`, strict official key set).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, crate::PolicyError> {
        let file = ModelFile::read(dir)?;
        let cfg = file.tiny.cosmos_config(&file.task);
        let dit = CosmosDit::load(&cfg, weights_path(dir), DType::F32, device)?;
        Ok(Self::new(Denoiser::new(dit), file))
    }

    pub fn denoiser(&self) -> &Denoiser {
        &self.denoiser
    }

    pub fn codec(&self) -> &LatentCodec {
        &self.codec
    }

    pub fn file(&self) -> &ModelFile {
        &self.file
    }

    /// The text context `[1, CONTEXT_TOKENS, CONTEXT_DIM]` of a goal.
    pub fn text(&self, goal: Goal) -> candle_core::Result<Tensor> {
        Tensor::from_vec(goal.context_tokens(), (1, CONTEXT_TOKENS, CONTEXT_DIM), self.denoiser.dit().device())
    }

    /// The Cosmos adapter for one episode's instruction, with this model's ψ.
    pub fn policy(&self, goal: Goal) -> candle_core::Result<CosmosPolicy> {
        let s = self.file.task.image_size;
        let codec = self.codec.clone();
        let forecaster =
            Box::new(move |samples: &[BranchSample], current: &RtObservation| forecast(&codec, samples, current));
        Ok(CosmosPolicy::new(self.denoiser.clone(), self.text(goal)?, [3, s, s]).with_forecaster(forecaster))
    }
}

/// The `[1, C, T_c, H, W]` conditioning latents of a `[C, T, H, W]` sample buffer.
pub fn conditioning_latents(codec: &LatentCodec, buf: Vec<f32>, device: &Device) -> candle_core::Result<Tensor> {
    let tc = codec.layout().conditioning_frames;
    Tensor::from_vec(buf, codec.shape(1), device)?.narrow(2, 0, tc)?.contiguous()
}

fn image_255(codec: &LatentCodec, frame: &[f32], device: &Device) -> candle_core::Result<Tensor> {
    let img = codec.decode_image(frame);
    let s = img.size();
    Tensor::from_vec(img.into_data().into_iter().map(|v| v * 255.0).collect::<Vec<f32>>(), (3, s, s), device)
}

/// ψ (module docs).
fn forecast(
    codec: &LatentCodec,
    samples: &[BranchSample],
    current: &RtObservation,
) -> ModelResult<Option<RtObservation>> {
    let sample = samples
        .first()
        .and_then(|b| b.tracks.first())
        .ok_or_else(|| ModelError::msg("tiny ψ: no final sample"))?
        .to_dtype(DType::F32)?;
    let device = sample.device().clone();
    let l = codec.layout();
    let (Some(fp), Some(fw), Some(fq)) = (l.future_proprio_frame, l.future_wrist_frame, l.future_primary_frame) else {
        return Ok(None);
    };
    let buf = sample.flatten_all()?.to_vec1::<f32>()?;
    let state: Vec<f32> = l
        .read_future_proprio(&sample)?
        .map(|p| p.flatten_all().and_then(|p| p.to_vec1::<f32>()))
        .transpose()?
        .unwrap_or_default()
        .into_iter()
        .map(|v| v.clamp(-1.0, 1.0))
        .collect();
    if state.len() != PROPRIO_DIM {
        return Err(ModelError::msg(format!("tiny ψ: future proprio has {} values", state.len())));
    }
    let _ = fp; // read through `read_future_proprio`
    let (wrist, primary) = (codec.frame(&buf, fw), codec.frame(&buf, fq));
    let cond = codec.condition_from_frames(&state, &wrist, &primary);
    let mut predicted = RtObservation::new(current.index + 1)
        .with(FIELD_LATENTS, conditioning_latents(codec, cond, &device)?)
        .with(FIELD_STATE, Tensor::from_vec(state, PROPRIO_DIM, &device)?)
        .with(FIELD_PRIMARY, image_255(codec, &primary, &device)?)
        .with(FIELD_WRIST, image_255(codec, &wrist, &device)?);
    if let Ok(ctx) = current.get(FIELD_CONTEXT) {
        predicted.insert(FIELD_CONTEXT, ctx.clone());
    }
    Ok(Some(predicted))
}
