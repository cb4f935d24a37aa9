//! The action expert, keys `action_expert.*` (spec §2.2): tokens [state, actions, registers]
//! with its own time conditioning, projecting into the video head space in every coupled group.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::wan::{Ffn, Head, TimeCond, TimeEmbedding};

use crate::config::Config;
use crate::nn::{HeadSpace, Mlp3};

/// `action_expert`.
#[derive(Clone, Debug)]
pub struct ActionExpert {
    input_encoder: InputEncoder,
    /// `registers` `[1, R, D_a]`.
    registers: Tensor,
    /// `time_embedding.{0,2}`, `time_projection.1`, in f32 (spec §7.1).
    time: TimeEmbedding,
    pub(crate) blocks: Vec<ActionBlock>,
    /// `decoder`: `(s, c) = modulation + e_a`, `y = action_head.0(LN(h)·(1 + c) + s)`.
    decoder: Head,
    num_actions: usize,
    action_dim: usize,
}

impl ActionExpert {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let a = &cfg.action;
        let blocks =
            (0..a.num_layers).map(|l| ActionBlock::new(cfg, vb.pp(format!("blocks.{l}")))).collect::<Result<_>>()?;
        Ok(Self {
            input_encoder: InputEncoder::new(cfg, vb.pp("input_encoder"))?,
            registers: vb.get((1, a.num_registers, a.dim), "registers")?,
            time: TimeEmbedding::new(a.freq_dim, a.dim, vb.to_dtype(DType::F32))?,
            blocks,
            decoder: Head::new(a.dim, a.action_dim, a.eps, "action_head.0", vb.pp("decoder"))?,
            num_actions: a.num_actions,
            action_dim: a.action_dim,
        })
    }

    /// The state token `S + pos[0]` `[B, 1, D_a]` of the robot state `[B, state_dim]`:
    /// constant over a replan (spec §4.4).
    pub(crate) fn state_token(&self, state: &Tensor) -> Result<Tensor> {
        let s = self.input_encoder.state_encoder.forward(&state.unsqueeze(1)?)?;
        s.broadcast_add(&self.input_encoder.pos_embedding.narrow(1, 0, 1)?)
    }

    /// `h_a^0 = concat(S, mlp3_action(x_a), registers) + pos[0 : 1+N+R]` (f32) with the cached
    /// `S + pos[0]`; `x_a` `[B, N, action_dim]` (spec §4.4).
    pub(crate) fn embed(&self, state_token: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (b, n, d) = actions.dims3()?;
        if (n, d) != (self.num_actions, self.action_dim) {
            candle_core::bail!(
                "action latent is [{b}, {n}, {d}], expected [B, {}, {}]",
                self.num_actions,
                self.action_dim
            );
        }
        let pos = &self.input_encoder.pos_embedding;
        let a = self.input_encoder.action_encoder.forward(actions)?.broadcast_add(&pos.narrow(1, 1, n)?)?;
        let r = self.registers.dim(1)?;
        let registers =
            self.registers.broadcast_add(&pos.narrow(1, 1 + n, r)?)?.broadcast_as((b, r, self.registers.dim(2)?))?;
        Tensor::cat(&[state_token, &a, &registers], 1)?.to_dtype(DType::F32)
    }

    /// Action time conditioning `e_a`, `E_a` (spec §4.3), one row per timestep of `ts`.
    pub(crate) fn time(&self, ts: &[f64]) -> Result<TimeCond> {
        self.time.forward(ts)
    }

    /// The same of the timesteps `t [B]` already on the device (f64; a training batch's draws).
    pub(crate) fn time_tensor(&self, t: &Tensor) -> Result<TimeCond> {
        self.time.forward_tensor(t)
    }

    /// Decoder output for every action-expert token `[B, 1+N+R, action_dim]` (spec §6).
    pub(crate) fn decode(&self, h: &Tensor, time: &TimeCond) -> Result<Tensor> {
        self.decoder.forward(h, time.embedding())
    }
}

/// `input_encoder`: state and action `mlp3x_silu` encoders and the fixed positional table.
#[derive(Clone, Debug)]
struct InputEncoder {
    state_encoder: Mlp3,
    action_encoder: Mlp3,
    /// `pos_embedding` `[1, P, D_a]`: the sin/cos buffer as stored (rounded to bf16 by the
    /// official constructor, spec §4.2), loaded rather than recomputed.
    pos_embedding: Tensor,
}

impl InputEncoder {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let a = &cfg.action;
        Ok(Self {
            state_encoder: Mlp3::new(a.state_dim, a.dim, vb.pp("state_encoder"))?,
            action_encoder: Mlp3::new(a.action_dim, a.dim, vb.pp("action_encoder"))?,
            pos_embedding: vb.get((1, a.pos_len(), a.dim), "pos_embedding")?,
        })
    }
}

/// `blocks.{l}`: the action block of coupled group l.
#[derive(Clone, Debug)]
pub(crate) struct ActionBlock {
    /// `modulation` as `[6, D_a]`, f32.
    pub(crate) modulation: Tensor,
    pub(crate) attn: HeadSpace,
    pub(crate) ffn: Ffn,
}

impl ActionBlock {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let a = &cfg.action;
        Ok(Self {
            modulation: vb.to_dtype(DType::F32).get((1, 6, a.dim), "modulation")?.reshape((6, a.dim))?,
            attn: HeadSpace::new("action", a.dim, cfg.num_heads(), cfg.head_dim(), a.eps, vb.clone())?,
            ffn: Ffn::new(a.dim, a.ffn_dim, vb.pp("ffn"))?,
        })
    }
}
