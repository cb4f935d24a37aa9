//! The Motus denoising network and its layer-split forward (spec §4–§6).

use std::ops::Range;
use std::sync::Arc;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::dit::check_layer_range;
#[cfg(feature = "cuda")]
use wamachine_core::graphs::GraphInput;
use wamachine_core::nn::wan::TimeCond;
use wamachine_core::nn::{Memo, RopeAxis, RopeFreqs, RopePairing, RopeTable};
use wamachine_core::{Hidden, SplitDit, Stream};

use crate::action_expert::ActionExpert;
use crate::condition::{Condition, TextContext};
use crate::config::Config;
use crate::group::{CoupledGroup, Streams, Tap};
use crate::und_expert::UndExpert;
use crate::vlm::VlmFeatures;
use crate::wan_model::WanModel;

/// What one network call consumes that changes every step.
#[derive(Clone, Debug)]
pub struct MotusInput {
    /// Video latent `[B, C, F, H, W]` (frame 0 = the observation latent).
    pub video: Tensor,
    /// Noisy action chunk `[B, N, action_dim]`.
    pub action: Tensor,
    /// Time inputs on the 0..1000 scale (`1000·t`); the RoboTwin inference passes one value.
    pub t_video: f64,
    pub t_action: f64,
}

/// Velocities of one network call.
#[derive(Clone, Debug)]
pub struct MotusOutput {
    /// Video velocity `[B, C, F, H, W]` (f32; frame 0 is discarded by the frame-0 reset).
    pub video: Tensor,
    /// Action velocity `[B, N, action_dim]` = rows 1..=N of [`Self::action_tokens`].
    pub action: Tensor,
    /// Action decoder output for every action-expert token `[B, 1+N+R, action_dim]`.
    pub action_tokens: Tensor,
}

/// Per-call context built by `embed`: one row of time embedding and projection per expert.
#[derive(Clone, Debug)]
pub struct StepContext {
    video: TimeCond,
    action: TimeCond,
}

impl StepContext {
    pub fn video(&self) -> &TimeCond {
        &self.video
    }

    pub fn action(&self) -> &TimeCond {
        &self.action
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for StepContext {
    fn tensors(&self) -> Vec<&Tensor> {
        let mut t = self.video.tensors();
        t.extend(self.action.tensors());
        t
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(Self { video: self.video.deep_copy()?, action: self.action.deep_copy()? })
    }
}

/// RoPE axes of the video head dim d (spec §4.5): `C = d/2` pairs split
/// `[C − 2⌊C/3⌋, ⌊C/3⌋, ⌊C/3⌋]` over (f, h, w), θ = 10000; pairs of axis a get
/// `ω_j = θ^(−2j/(2·pairs_a))` — i.e. `d − 4⌊d/6⌋` temporal and `2⌊d/6⌋` spatial denominators.
pub fn video_rope_axes(head_dim: usize) -> [RopeAxis; 3] {
    let c = head_dim / 2;
    let s = c / 3;
    let axis = |pairs| RopeAxis { pairs, theta: 10000.0 };
    [axis(c - 2 * s), axis(s), axis(s)]
}

/// The Motus denoiser: video, action and und experts in coupled layer groups.
///
/// Built from a `VarBuilder` at the root of the canonical key tree (`video_model.wan_model.*`,
/// `action_expert.*`, `und_expert.*`); its dtype is the GEMM weight dtype: f32 for the reference
/// path, bf16 for the speed path (spec §7.1: time embeddings, modulation tables, `norm3`, the
/// video head, LayerNorm/RMSNorm statistics and the RoPE tables stay f32; the video and action
/// residual streams are f32; the und stream and every GEMM output are bf16).
#[derive(Clone, Debug)]
pub struct Motus {
    cfg: Config,
    dtype: DType,
    device: Device,
    video: WanModel,
    action: ActionExpert,
    und: UndExpert,
    /// The video RoPE tables of the patch grids seen so far.
    ropes: Memo<(usize, usize, usize), RopeTable>,
}

impl Motus {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok(Self {
            cfg: cfg.clone(),
            dtype: vb.dtype(),
            device: vb.device().clone(),
            video: WanModel::new(cfg, vb.pp("video_model.wan_model"))?,
            action: ActionExpert::new(cfg, vb.pp("action_expert"))?,
            und: UndExpert::new(cfg, vb.pp("und_expert"))?,
            ropes: Memo::new(16),
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Weight dtype of the GEMMs.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `h_u^0 = adapter(VLM last hidden)` (spec §4.4); computed once per replan.
    pub fn und_input(&self, vlm: &VlmFeatures) -> Result<Tensor> {
        self.und.adapt(vlm)
    }

    /// The text side of the condition from the umT5 output `[B, L_txt, text_dim]` (real tokens
    /// only): `C` and every group's cross-attention K/V, once per instruction.
    pub fn text_context(&self, t5: &Tensor) -> Result<TextContext> {
        let context = self.video.context(t5)?;
        let cross_kv = self.video.blocks.iter().map(|b| b.cross_attn().context_kv(&context)).collect::<Result<_>>()?;
        Ok(TextContext { context, cross_kv })
    }

    /// The replan condition: `h_u^0` from the VLM features, the state token from the robot state
    /// `[B, state_dim]`, the observation latent `c0` `[B, C, F0, H, W]` and the RoPE table of a
    /// video latent with `latent_frames` frames (frame 0.. F0 = the observation).
    pub fn condition(
        &self,
        vlm: &VlmFeatures,
        text: Arc<TextContext>,
        state: &Tensor,
        cond_latent: &Tensor,
        latent_frames: usize,
    ) -> Result<Condition> {
        let (b, c, f0, h, w) = cond_latent.dims5()?;
        let v = &self.cfg.video;
        if c != v.in_dim || f0 == 0 || f0 > latent_frames {
            candle_core::bail!(
                "observation latent is {:?}; expected [B, {}, F0, H, W] with 1 ≤ F0 ≤ {latent_frames}",
                cond_latent.dims(),
                v.in_dim
            );
        }
        let (bs, sd) = state.dims2()?;
        if (bs, sd) != (b, self.cfg.action.state_dim) {
            candle_core::bail!("robot state is [{bs}, {sd}], expected [{b}, {}]", self.cfg.action.state_dim);
        }
        let und = self.und_input(vlm)?;
        for (what, t) in [("VLM features", &und), ("text context", &text.context)] {
            if t.dim(0)? != b {
                candle_core::bail!("{what} have batch {}, the observation latent {b}", t.dim(0)?);
            }
        }
        let grid = self.video.patch().grid(latent_frames, h, w)?;
        let rope = self.ropes.get_or_build(grid, || {
            let axes = video_rope_axes(self.cfg.head_dim());
            RopeTable::grid_3d(axes, grid, RopeFreqs::F64, RopePairing::Interleaved, cond_latent.device())
        })?;
        Ok(Condition {
            text,
            und,
            state_token: self.action.state_token(state)?,
            cond_latent: cond_latent.clone(),
            rope,
            latent: [c, latent_frames, h, w],
            grid,
        })
    }

    /// Training: the step context of a batch whose samples each have their own timesteps
    /// `t_video[b]`, `t_action[b]` (`[B]` f64 on the device, 0..1000 scale): one time row per
    /// sample and expert, read as that sample's modulation group (`e [B, 1, D]`,
    /// `m [B, 1, 6, D]`). With it, `blocks` and `output` give every sample what a forward at
    /// its own timesteps gives.
    pub fn step_per_sample(&self, t_video: &Tensor, t_action: &Tensor) -> Result<StepContext> {
        if t_video.dims().len() != 1 || t_video.dims() != t_action.dims() {
            candle_core::bail!(
                "video timesteps {:?} for action timesteps {:?}: want [B] each",
                t_video.dims(),
                t_action.dims()
            );
        }
        Ok(StepContext {
            video: self.video.time_tensor(t_video)?.per_sample()?,
            action: self.action.time_tensor(t_action)?.per_sample()?,
        })
    }

    /// [`SplitDit::blocks`] with a [`Tap`] observing the tensors inside every group.
    pub fn blocks_tapped(
        &self,
        h: Hidden,
        layers: Range<usize>,
        ctx: &StepContext,
        cond: &Condition,
        tap: &mut dyn Tap,
    ) -> Result<Hidden> {
        check_layer_range(&layers, self.num_layers())?;
        let mut s = Streams {
            video: h.get(Stream::Video)?.clone(),
            action: h.get(Stream::Action)?.clone(),
            und: h.get(Stream::Und)?.clone(),
        };
        let eps = [self.cfg.video.eps, self.cfg.action.eps, self.cfg.und.eps];
        for l in layers {
            let group = CoupledGroup {
                index: l,
                video: &self.video.blocks[l],
                action: &self.action.blocks[l],
                und: &self.und.blocks[l],
                eps,
            };
            s = group.forward(s, ctx, cond, tap)?;
        }
        Hidden::new(vec![(Stream::Video, s.video), (Stream::Action, s.action), (Stream::Und, s.und)])
    }
}

impl SplitDit for Motus {
    type Input = MotusInput;
    type Condition = Condition;
    type Context = StepContext;
    type Output = MotusOutput;

    /// Coupled layer groups.
    fn num_layers(&self) -> usize {
        self.cfg.num_layers()
    }

    /// `h^0 = (patch_embedding(x_v), [S; mlp3(x_a); registers] + pos, h_u^0)` and the time
    /// conditioning of both experts (spec §4.3, §4.4).
    fn embed(&self, input: &MotusInput, cond: &Condition) -> Result<(Hidden, StepContext)> {
        let want = cond.video_latent_dims()?;
        if input.video.dims() != want {
            candle_core::bail!("video latent is {:?}, the condition was built for {want:?}", input.video.dims());
        }
        let video = self.video.embed(&input.video)?;
        let action = self.action.embed(cond.state_token(), &input.action)?;
        let ctx =
            StepContext { video: self.video.time(&[input.t_video])?, action: self.action.time(&[input.t_action])? };
        let h = Hidden::new(vec![(Stream::Video, video), (Stream::Action, action), (Stream::Und, cond.und().clone())])?;
        Ok((h, ctx))
    }

    fn blocks(&self, h: Hidden, layers: Range<usize>, ctx: &StepContext, cond: &Condition) -> Result<Hidden> {
        self.blocks_tapped(h, layers, ctx, cond, &mut ())
    }

    /// Video head + unpatchify and the action decoder (spec §6); h_u^L is discarded.
    fn output(&self, h: Hidden, ctx: &StepContext, cond: &Condition) -> Result<MotusOutput> {
        let video = self.video.head(h.get(Stream::Video)?, ctx.video().embedding(), cond.grid())?;
        let action_tokens = self.action.decode(h.get(Stream::Action)?, ctx.action())?;
        let action = action_tokens.narrow(1, 1, self.cfg.action.num_actions)?;
        Ok(MotusOutput { video, action, action_tokens })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rope_split_rule() {
        // d = 128: 64 pairs → [22, 21, 21], temporal 10000^(−2j/44), spatial 10000^(−2j/42)
        let axes = video_rope_axes(128);
        assert_eq!(axes.map(|a| a.pairs), [22, 21, 21]);
        // golden d = 16: 8 pairs → [4, 2, 2], denominators 16 − 4·2 = 8 and 2·2 = 4
        let axes = video_rope_axes(16);
        assert_eq!(axes.map(|a| a.pairs), [4, 2, 2]);
        let t =
            RopeTable::grid_3d(axes, (2, 2, 2), RopeFreqs::F64, RopePairing::Interleaved, &candle_core::Device::Cpu)
                .unwrap();
        let a = t.angles().to_vec2::<f32>().unwrap();
        // token (f=1, h=1, w=1) = index 7
        let want: Vec<f32> = [0.0, 2.0, 4.0, 6.0]
            .iter()
            .map(|e: &f64| 10000f64.powf(-e / 8.0) as f32)
            .chain([0.0, 2.0].iter().map(|e: &f64| 10000f64.powf(-e / 4.0) as f32))
            .chain([0.0, 2.0].iter().map(|e: &f64| 10000f64.powf(-e / 4.0) as f32))
            .collect();
        assert_eq!(a[7], want);
        // token (f=1, h=0, w=0) = index 4: only the temporal pairs turn
        assert_eq!(&a[4][4..], &[0.0; 4]);
    }
}
