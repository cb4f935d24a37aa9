//! The model contract of the stateful runtime: [`WamModel`], what a model declares about itself
//! ([`ModelSpec`]), and the values that cross the boundary ([`Observation`], [`StepInput`],
//! [`BranchSample`], [`ScoreInput`]).
//!
//! A model is a sequence of **branches** run one after the other within a replan (Cosmos: one
//! joint branch; Fast-WAM: the video branch, then the action branch whose condition needs the
//! video's final latent; Motus: one joint branch). A branch is one DiT (a [`wamachine_core::SplitDit`]
//! in the model crate) whose hidden state has one or more streams, and it denoises one or more
//! **tracks** in lockstep: a track is one latent with its own solver (Cosmos: the joint latent;
//! Motus: the video latent and the action latent, both advanced by every joint call). Every step
//! of a branch is one DiT call that consumes the model inputs of all its tracks and returns one
//! solver model output per track.
//!
//! The engine never looks inside a model: everything model-specific (conditioning, the
//! denoiser preconditioning, the frame-0 reset, the action readout, the predicted observation ψ,
//! the score components) sits behind this trait, and the mechanisms only see tensors, the
//! [`wamachine_core::Hidden`] streams and the layer split.

use std::ops::Range;

use candle_core::{Device, Tensor};
use wamachine_core::{Hidden, Stream};
use wamachine_solver::Solver;

use crate::error::{ModelError, ModelResult};

/// One latent a branch denoises.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackSpec {
    /// Name used by the profile (`[[profile.branch.track]] name = …`).
    pub name: String,
    /// Shape of the latent (and of its noise ε), e.g. `[1, 16, 9, 28, 28]`.
    pub shape: Vec<usize>,
    /// The dimension of `shape` that is the track's time axis: the slots that Trajectory
    /// Remapping shifts and masks (latent frames, or action positions).
    pub time_axis: usize,
}

impl TrackSpec {
    pub fn new(name: impl Into<String>, shape: impl Into<Vec<usize>>, time_axis: usize) -> Self {
        Self { name: name.into(), shape: shape.into(), time_axis }
    }

    /// Number of slots along the time axis.
    pub fn slots(&self) -> usize {
        self.shape.get(self.time_axis).copied().unwrap_or(0)
    }
}

/// One DiT branch of a model.
#[derive(Clone, Debug, PartialEq)]
pub struct BranchSpec {
    /// Name used by the profile (`[[profile.branch]] name = …`).
    pub name: String,
    /// The streams of its hidden state, in order (Residual Rescaling gates each one).
    pub streams: Vec<Stream>,
    /// Layers L of the DiT (Motus: coupled layer groups).
    pub num_layers: usize,
    /// Native solver stages (model calls of a full trajectory); every track has this many.
    pub num_stages: usize,
    /// The latents this branch denoises in lockstep.
    pub tracks: Vec<TrackSpec>,
    /// DiT layer evaluations done by [`WamModel::prepare_branch`] for this branch (Fast-WAM's
    /// action branch: the 30-layer video prefill; 0 for most branches). Counted in the layer
    /// evaluations of a replan.
    pub prepare_layers: usize,
}

/// One named field of an [`Observation`] that a model consumes (so a synthetic environment can
/// produce observations for any model).
#[derive(Clone, Debug, PartialEq)]
pub struct FieldSpec {
    pub name: String,
    pub shape: Vec<usize>,
}

impl FieldSpec {
    pub fn new(name: impl Into<String>, shape: impl Into<Vec<usize>>) -> Self {
        Self { name: name.into(), shape: shape.into() }
    }
}

/// What a model declares about itself.
#[derive(Clone, Debug)]
pub struct ModelSpec {
    /// Model id (`cosmos`, `fastwam`, `motus`, or a test model's name).
    pub id: String,
    /// Branches in execution order.
    pub branches: Vec<BranchSpec>,
    /// The observation fields the model reads.
    pub observation: Vec<FieldSpec>,
    /// Where the latents live (noise is drawn on the host and moved here).
    pub device: Device,
}

/// A real or predicted observation: named tensors (images, robot state, or for small test
/// configurations already-encoded latents) plus the control step it belongs to.
#[derive(Clone, Debug)]
pub struct Observation {
    /// Index of the replan (control cycle) this observation starts.
    pub index: u64,
    fields: Vec<(String, Tensor)>,
}

impl Observation {
    pub fn new(index: u64) -> Self {
        Self { index, fields: Vec::new() }
    }

    /// Adds (or replaces) a field.
    pub fn with(mut self, name: impl Into<String>, value: Tensor) -> Self {
        self.insert(name, value);
        self
    }

    /// Adds (or replaces) a field.
    pub fn insert(&mut self, name: impl Into<String>, value: Tensor) {
        let name = name.into();
        match self.fields.iter_mut().find(|(n, _)| *n == name) {
            Some(slot) => slot.1 = value,
            None => self.fields.push((name, value)),
        }
    }

    /// One field, or an error naming it.
    pub fn get(&self, name: &str) -> ModelResult<&Tensor> {
        self.fields
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
            .ok_or_else(|| ModelError::msg(format!("observation {} has no field `{name}`", self.index)))
    }

    /// `(name, tensor)` pairs in insertion order.
    pub fn fields(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.fields.iter().map(|(n, t)| (n.as_str(), t))
    }
}

/// The model input of one track at one step.
#[derive(Clone, Debug)]
pub struct TrackInput {
    /// `Solver::model_input` of the track's state (float32 view for RES).
    pub latent: Tensor,
    /// σ of the stage.
    pub sigma: f64,
    /// Model time input of the stage (`Schedule::time_input`).
    pub time: f64,
}

/// The input of one DiT call of a branch: the stage and every track's model input.
#[derive(Clone, Debug)]
pub struct StepInput {
    pub stage: usize,
    pub tracks: Vec<TrackInput>,
}

/// The final samples of one branch, one per track (`Solver::sample`, state dtype).
#[derive(Clone, Debug)]
pub struct BranchSample {
    pub tracks: Vec<Tensor>,
}

/// One consistency component of Observation Rebinding (profile §5): the predicted value û and
/// the real value u in the space the profile's scale refers to (e.g. Cosmos images in 0..255,
/// states mapped to [−1, 1]), plus an optional per-element divisor (Motus: the action range per
/// state dimension). The effective δ is `max(scale · delta, floor)` with the profile's `scale`
/// and `floor` of the component.
#[derive(Clone, Debug)]
pub struct ScoreInput {
    pub name: String,
    pub predicted: Tensor,
    pub real: Tensor,
    pub delta: Option<Tensor>,
}

/// The observation tokens of one field (a camera image `[C, H, W]` or `[H, W]`): the image cut
/// into a `grid` of equal patches (row-major), `rows[i]` the row of patch i on the stream's
/// token axis (a stream of one sample flattened to `[N, D]`, every dim but the channels being
/// tokens).
#[derive(Clone, Debug, PartialEq)]
pub struct FieldTokens {
    pub field: String,
    pub grid: (usize, usize),
    pub rows: Vec<usize>,
}

/// Which tokens of a branch carry the observation (VLA-Cache's reuse candidates) and which
/// produce the actions (whose attention scores task relevance).
#[derive(Clone, Debug, PartialEq)]
pub struct TokenMap {
    pub stream: Stream,
    pub fields: Vec<FieldTokens>,
    /// The action tokens, rows of the same stream.
    pub queries: Vec<usize>,
}

/// A World Action Model as the stateful engine drives it.
///
/// Implementations are the per-model adapters (`wamachine-policy`: `CosmosAdapter`,
/// `FastWamAdapter`, `MotusAdapter`, and the test models of this crate), which delegate the
/// layer-split calls to the model crates' [`wamachine_core::SplitDit`] branches; `branch` is
/// the index into [`ModelSpec::branches`]. Rules the engine relies on:
///
/// - `embed`, `blocks` and `output` are the `SplitDit` pieces: running `blocks` over
///   `0..q, q..s, s..e, e..L` back to back must equal one `blocks(0..L)` bit for bit.
/// - `solver` may be called before `prepare_branch` of the same branch; the schedule must not
///   depend on the condition (only the post-step hook does: the frame-0 reset binds the
///   condition's observation latent). Build solvers with the solver's own finite check off
///   (`with_finite_check(false)`): the engine checks every model output itself, counts that read
///   and names the source; with the check on the solver adds an uncounted host read per step.
/// - Nothing here may keep state between calls: all replan state is owned by the engine.
pub trait WamModel: Send + 'static {
    /// Everything fixed for one replan under one observation (real or predicted): context K/V,
    /// conditioning latents, prefill K/V, …
    type Condition: Send + 'static;
    /// The per-forward context produced by `embed` (time embeddings, RoPE tables, …).
    type StepCtx;

    /// The static description.
    fn spec(&self) -> &ModelSpec;

    /// Encodes an observation into a condition (VAE/T5/VLM work; outside the DiT time).
    fn condition(&self, observation: &Observation) -> ModelResult<Self::Condition>;

    /// The solver of `track` of `branch`, with the post-step hook bound to `cond`.
    fn solver(&self, branch: usize, track: usize, cond: &Self::Condition) -> ModelResult<Box<dyn Solver>>;

    /// The fresh latent at noise level σ from standard-normal noise ε (the model's native
    /// initialization; default `σ·ε` as `eps.affine(σ, 0)`, CONVENTIONS "fresh noise").
    fn fresh_latent(&self, branch: usize, track: usize, eps: &Tensor, sigma: f64) -> ModelResult<Tensor> {
        let _ = (branch, track);
        Ok(eps.affine(sigma, 0.0)?)
    }

    /// Work before the first step of `branch` that needs the final samples of the branches
    /// before it (Fast-WAM: the video prefill at t = 0 whose K/V the action branch reads). Runs
    /// inside the DiT timer; its layer count is [`BranchSpec::prepare_layers`].
    fn prepare_branch(&self, branch: usize, cond: &mut Self::Condition, earlier: &[BranchSample]) -> ModelResult<()> {
        let _ = (branch, cond, earlier);
        Ok(())
    }

    /// `h_0` and the per-forward context of one step.
    fn embed(&self, branch: usize, input: &StepInput, cond: &Self::Condition) -> ModelResult<(Hidden, Self::StepCtx)>;

    /// Runs layers `layers` on `h`.
    fn blocks(
        &self,
        branch: usize,
        h: Hidden,
        layers: Range<usize>,
        ctx: &Self::StepCtx,
        cond: &Self::Condition,
    ) -> ModelResult<Hidden>;

    /// The output head on `h_L`, converted to the solver model output of every track (Cosmos:
    /// the denoiser's x0 with the conditioning frames replaced; flow models: the velocity).
    fn output(
        &self,
        branch: usize,
        h: Hidden,
        ctx: &Self::StepCtx,
        input: &StepInput,
        cond: &Self::Condition,
    ) -> ModelResult<Vec<Tensor>>;

    /// The action chunk `[horizon, action_dim]` (float32, de-normalized) from the final samples.
    fn readout(&self, samples: &[BranchSample], cond: &Self::Condition) -> ModelResult<Tensor>;

    /// ψ: the predicted next observation from the final samples (the decoded future frame and
    /// the predicted robot state), or `None` when the model cannot predict one (then an episode
    /// needs a forecast from its observation source to run anticipatory prefixes).
    fn forecast(
        &self,
        samples: &[BranchSample],
        cond: &Self::Condition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        let _ = (samples, cond, current);
        Ok(None)
    }

    /// The OR consistency components of a predicted and a real observation. Default: every
    /// field of the real observation, compared as is ([`score_every_field`]).
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        score_every_field(predicted, real)
    }

    // ------------------------------------------------------------- baseline accelerators

    /// `(branch, track)` of the latent holding the action chunk (RTI-DP's warm start, RTC's
    /// guidance); `None` when the model does not say.
    fn action_track(&self) -> Option<(usize, usize)> {
        None
    }

    /// The action chunk `[H, D]` in model units held by a clean latent of the action track;
    /// differentiable (RTC reads it through autograd). Default: the latent is the chunk
    /// (`[…, H, D]`).
    fn action_rows(&self, x0: &Tensor) -> ModelResult<Tensor> {
        let dims = x0.dims();
        let (h, d) = match dims {
            [.., h, d] => (*h, *d),
            _ => return Err(ModelError::msg(format!("an action latent of shape {dims:?} has no [H, D] chunk"))),
        };
        Ok(x0.reshape((h, d))?)
    }

    /// `latent` of the action track with its action chunk replaced by `rows` `[H, D]` (the
    /// inverse of [`WamModel::action_rows`]); shape and dtype kept. Default: the rows are the
    /// latent.
    fn with_action_rows(&self, latent: &Tensor, rows: &Tensor) -> ModelResult<Tensor> {
        Ok(rows.reshape(latent.shape())?.to_dtype(latent.dtype())?)
    }

    /// The observation and action tokens of `branch` (VLA-Cache); `None` when the model does
    /// not say (then VLA-Cache reuses nothing on it).
    fn token_map(&self, branch: usize) -> Option<TokenMap> {
        let _ = branch;
        None
    }

    /// Layer `layer` with only the rows `active` (u32, on the flattened token axis) of
    /// `stream` computed: the other rows of that stream keep their input values (the caller
    /// replaces them with cached ones) and still serve as keys and values. Must equal
    /// [`WamModel::blocks`] on the active rows. Default: the whole layer (no saving).
    #[allow(clippy::too_many_arguments)]
    fn block_rows(
        &self,
        branch: usize,
        h: Hidden,
        layer: usize,
        stream: Stream,
        active: &Tensor,
        ctx: &Self::StepCtx,
        cond: &Self::Condition,
    ) -> ModelResult<Hidden> {
        let _ = (stream, active);
        self.blocks(branch, h, layer..layer + 1, ctx, cond)
    }

    /// The self-attention `queries` pay to every row of `stream` at the input of layer
    /// `layer` — softmax over the keys, mean over heads and queries — or `None` when the model
    /// does not expose it (VLA-Cache's task relevance).
    #[allow(clippy::too_many_arguments)]
    fn attention_scores(
        &self,
        branch: usize,
        h: &Hidden,
        layer: usize,
        stream: Stream,
        queries: &[usize],
        ctx: &Self::StepCtx,
        cond: &Self::Condition,
    ) -> ModelResult<Option<Vec<f32>>> {
        let _ = (branch, h, layer, stream, queries, ctx, cond);
        Ok(None)
    }
}

/// Every field of `real` against the same field of `predicted`, as they are, with no
/// per-element divisor.
pub fn score_every_field(predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
    real.fields()
        .map(|(name, u)| {
            Ok(ScoreInput {
                name: name.to_string(),
                predicted: predicted.get(name)?.clone(),
                real: u.clone(),
                delta: None,
            })
        })
        .collect()
}
