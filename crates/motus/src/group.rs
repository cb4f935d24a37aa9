//! Coupled layer group l = video block l + action block l + und block l (spec §5): one joint
//! self-attention over [video; action; und], video-only cross-attention, per-expert FFNs.
//!
//! Stream dtypes: video and action residual streams are f32 (in the official bf16 run they become
//! f32 at the first gated add); the und stream keeps the model dtype. Sub-layer inputs are cast
//! to the weight dtype by the linear layers.

use candle_core::{Module, Result, Tensor};
use wamachine_core::nn::wan::{Block, Modulation};
use wamachine_core::nn::{attention, joint_attention, layer_norm, merge_heads, residual_add, KvCache};

use crate::action_expert::ActionBlock;
use crate::condition::Condition;
use crate::model::StepContext;
use crate::und_expert::UndBlock;

/// A point inside a coupled group whose tensor a [`Tap`] may observe.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Probe {
    /// Joint q / k / v `[B, heads, L_v+L_a+L_u, d]` (video RoPE applied), step 3.
    JointQ,
    JointK,
    JointV,
    /// Joint attention output before the per-stream output projections, step 3.
    JointOut,
    /// Streams after the joint-attention residual, step 4.
    VideoPostAttn,
    ActionPostAttn,
    UndPostAttn,
    /// Cross-attention q `[B, heads, L_v, d]` and output before `cross_attn.o`, step 5.
    CrossQ,
    CrossOut,
    /// Video stream after the cross-attention residual, step 5.
    VideoPostCross,
}

/// Observer of intermediate tensors (golden checks, debugging); `()` observes nothing.
pub trait Tap {
    fn record(&mut self, group: usize, probe: Probe, tensor: &Tensor) -> Result<()>;

    /// Whether `record` keeps anything (the unit tap keeps nothing: what only a probe would
    /// read, such as the concatenated joint q/k/v, is then never built).
    fn active(&self) -> bool {
        true
    }
}

impl Tap for () {
    fn record(&mut self, _: usize, _: Probe, _: &Tensor) -> Result<()> {
        Ok(())
    }

    fn active(&self) -> bool {
        false
    }
}

/// The three stream states `(h_v, h_a, h_u)` between groups.
pub(crate) struct Streams {
    pub(crate) video: Tensor,
    pub(crate) action: Tensor,
    pub(crate) und: Tensor,
}

/// One coupled layer group: views of the three experts' blocks of one index.
pub(crate) struct CoupledGroup<'a> {
    pub(crate) index: usize,
    pub(crate) video: &'a Block,
    pub(crate) action: &'a ActionBlock,
    pub(crate) und: &'a UndBlock,
    /// LayerNorm eps of the video, action and und experts.
    pub(crate) eps: [f64; 3],
}

impl CoupledGroup<'_> {
    /// `h^l → h^{l+1}` (spec §5 steps 1–6).
    pub(crate) fn forward(
        &self,
        h: Streams,
        ctx: &StepContext,
        cond: &Condition,
        tap: &mut dyn Tap,
    ) -> Result<Streams> {
        let l = self.index;
        let [eps_v, eps_a, eps_u] = self.eps;
        let (video_attn, cross_attn) = (self.video.self_attn(), self.video.cross_attn());
        let mv = self.video.modulation(ctx.video().projection())?;
        let ma = Modulation::new(&self.action.modulation, ctx.action().projection())?;
        // spec §5 step 1 (pre-norms)
        // sub-layer inputs straight in the GEMM dtype (the linears would cast them)
        let wdt = video_attn.dtype();
        let xv = mv.attn_input(&h.video, eps_v, wdt)?;
        let xa = ma.attn_input(&h.action, eps_a, wdt)?;
        let xu = layer_norm(&h.und, eps_u)?;
        // spec §5 step 2 (per-stream q/k/v in the shared head space)
        let (qv, KvCache { k: kv, v: vv }) = video_attn.qkv(&xv, cond.rope())?;
        let (qa, ka, va) = self.action.attn.qkv(&xa)?;
        let (qu, ku, vu) = self.und.attn.qkv(&xu)?;
        let dtype = qv.dtype();
        let (qa, ka, va) = (qa.to_dtype(dtype)?, ka.to_dtype(dtype)?, va.to_dtype(dtype)?);
        let (qu, ku, vu) = (qu.to_dtype(dtype)?, ku.to_dtype(dtype)?, vu.to_dtype(dtype)?);
        let (q, k, v) = ([&qv, &qa, &qu], [&kv, &ka, &ku], [&vv, &va, &vu]);
        if tap.active() {
            tap.record(l, Probe::JointQ, &Tensor::cat(&q, 2)?)?;
            tap.record(l, Probe::JointK, &Tensor::cat(&k, 2)?)?;
            tap.record(l, Probe::JointV, &Tensor::cat(&v, 2)?)?;
        }
        // spec §5 step 3 (joint attention over [video ; action ; und], no mask)
        let o = joint_attention(&q, &k, &v, None, video_attn.scale())?;
        tap.record(l, Probe::JointOut, &o)?;
        let (lv, la, lu) = (qv.dim(2)?, qa.dim(2)?, qu.dim(2)?);
        let oa = merge_heads(&o.narrow(2, lv, la)?)?;
        let ou = merge_heads(&o.narrow(2, lv + la, lu)?)?;
        // spec §5 step 4 (attention residuals; und has no gate)
        // (the gated residual casts the sub-layer output to the stream dtype)
        let video = mv.attn_residual(&h.video, &video_attn.output(&o.narrow(2, 0, lv)?)?)?;
        let action = ma.attn_residual(&h.action, &self.action.attn.o.forward(&oa)?)?;
        let und = (&h.und + self.und.attn.o.forward(&ou)?.to_dtype(h.und.dtype())?)?;
        tap.record(l, Probe::VideoPostAttn, &video)?;
        tap.record(l, Probe::ActionPostAttn, &action)?;
        tap.record(l, Probe::UndPostAttn, &und)?;
        // spec §5 step 5 (video cross-attention to the cached text K/V; no mask, no RoPE)
        let text = cond.text().cross_kv(l)?;
        let q = cross_attn.query(&self.video.cross_input(&video)?)?;
        tap.record(l, Probe::CrossQ, &q)?;
        let out = attention(&q, &text.k, &text.v, None, cross_attn.scale())?;
        tap.record(l, Probe::CrossOut, &out)?;
        let video = residual_add(&video, &cross_attn.output(&out)?)?;
        tap.record(l, Probe::VideoPostCross, &video)?;
        // spec §5 step 6 (FFNs)
        let video = mv.ffn_residual(&video, self.video.ffn(), eps_v)?;
        let action = ma.ffn_residual(&action, &self.action.ffn, eps_a)?;
        let fu = self.und.ffn.forward(&layer_norm(&und, eps_u)?)?;
        let und = (&und + fu.to_dtype(und.dtype())?)?;
        Ok(Streams { video, action, und })
    }
}
