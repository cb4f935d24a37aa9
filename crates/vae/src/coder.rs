//! `Encoder3d` and `Decoder3d` of both versions (spec §3.1, §3.2, §3.4), as lists of named
//! stages: the golden records the output of each, and `verify` can run each on its own.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::blocks::{AttentionBlock, ResidualBlock};
use crate::config::{Config, Version};
use crate::conv::CausalConv3d;
use crate::norm::RmsNorm;
use crate::rearrange::{AvgDown3d, DupUp3d};
use crate::resample::Resample;
use crate::resume::{FeatCache, Resumable};
use crate::trace::Trace;

/// `Down_ResidualBlock` (Wan2.2 encoder level): `[ResidualBlock × n, Resample?](x) + AvgDown3D(x)`.
#[derive(Clone, Debug)]
pub struct DownLevel {
    blocks: Vec<ResidualBlock>,
    resample: Option<Resample>,
    shortcut: AvgDown3d,
}

impl Module for DownLevel {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for block in &self.blocks {
            y = block.forward(&y)?;
        }
        if let Some(r) = &self.resample {
            y = r.forward(&y)?;
        }
        y + self.shortcut.forward(x)?
    }
}

impl Resumable for DownLevel {
    /// The AvgDown3D shortcut needs no state: the frames after a `1 + 4k`-frame prefix start
    /// at an odd index of every level's sequence and come in even counts, so its pairs
    /// `(x_{2j−1}, x_{2j})` (one zero frame in front) never straddle the boundary.
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        let mut y = x.clone();
        for block in &self.blocks {
            y = block.forward_cached(&y, cache)?;
        }
        if let Some(r) = &self.resample {
            y = r.forward_cached(&y, cache)?;
        }
        y + self.shortcut.forward(x)?
    }
}

/// `Up_ResidualBlock` (Wan2.2 decoder level): `[ResidualBlock × (n+1), Resample?](x) + DupUp3D(x)`;
/// the last level has neither resample nor shortcut.
#[derive(Clone, Debug)]
pub struct UpLevel {
    blocks: Vec<ResidualBlock>,
    resample: Option<Resample>,
    shortcut: Option<DupUp3d>,
}

impl Module for UpLevel {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for block in &self.blocks {
            y = block.forward(&y)?;
        }
        if let Some(r) = &self.resample {
            y = r.forward(&y)?;
        }
        match &self.shortcut {
            Some(s) => y + s.forward(x)?,
            None => Ok(y),
        }
    }
}

/// One entry of `downsamples` / `upsamples`: Wan2.1 lists residual blocks and resamples flat,
/// Wan2.2 lists levels.
#[derive(Clone, Debug)]
pub enum Layer {
    Residual(ResidualBlock),
    Resample(Resample),
    Down(DownLevel),
    Up(UpLevel),
}

impl Module for Layer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Residual(m) => m.forward(x),
            Self::Resample(m) => m.forward(x),
            Self::Down(m) => m.forward(x),
            Self::Up(m) => m.forward(x),
        }
    }
}

impl Resumable for Layer {
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        match self {
            Self::Residual(m) => m.forward_cached(x, cache),
            Self::Resample(m) => m.forward_cached(x, cache),
            Self::Down(m) => m.forward_cached(x, cache),
            Self::Up(_) => {
                candle_core::bail!("resumable forward: an up level belongs to the decoder, which does not resume")
            }
        }
    }
}

/// `head`: RMS_norm (`head.0`) → SiLU → CausalConv3d k3 (`head.2`).
#[derive(Clone, Debug)]
pub struct Head {
    norm: RmsNorm,
    conv: CausalConv3d,
}

impl Head {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { norm: RmsNorm::new(cin, false, vb.pp(0))?, conv: CausalConv3d::new(cin, cout, 3, 3, 1, vb.pp(2))? })
    }
}

impl Module for Head {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(&self.norm.forward_silu(x)?)
    }
}

impl Resumable for Head {
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        self.conv.forward_cached(&self.norm.forward_silu(x)?, cache)
    }
}

/// An encoder stage: the plain forward and the one that resumes.
type EncoderStage = dyn Resumable + Send + Sync;

/// A decoder stage.
type DecoderStage = dyn Module + Send + Sync;

/// `middle`: ResidualBlock, AttentionBlock, ResidualBlock at width `c`.
fn middle(c: usize, vb: VarBuilder) -> Result<[Box<EncoderStage>; 3]> {
    Ok([
        Box::new(ResidualBlock::new(c, c, vb.pp(0))?),
        Box::new(AttentionBlock::new(c, vb.pp(1))?),
        Box::new(ResidualBlock::new(c, c, vb.pp(2))?),
    ])
}

/// A stage list run in order, each output recorded as `{prefix}.{name}`.
struct Stages<S: ?Sized> {
    prefix: &'static str,
    stages: Vec<(String, Box<S>)>,
}

impl<S: Module + ?Sized> Stages<S> {
    fn forward(&self, x: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        let mut x = x.clone();
        for (name, stage) in &self.stages {
            x = stage.forward(&x)?;
            trace.record_frames(&format!("{}.{name}", self.prefix), &x)?;
        }
        Ok(x)
    }
}

/// `Encoder3d`: conv1 → downsamples → middle → head; `[B, T, Cin, H, W]` (Cin = 3, or 12 after
/// patchify) → `2·z_dim` moments at `[B, 1 + (T−1)/s_t, 2z, H/s, W/s]` (frame-major layout).
pub struct Encoder {
    stages: Stages<EncoderStage>,
}

impl Encoder {
    /// Keys `conv1.*`, `downsamples.*`, `middle.{0,1,2}.*`, `head.{0,2}.*` under `vb`.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let dims = cfg.encoder_dims();
        let cin = 3 * cfg.patch_size() * cfg.patch_size();
        let mut stages: Vec<(String, Box<EncoderStage>)> = Vec::new();
        stages.push(("conv1".into(), Box::new(CausalConv3d::new(cin, dims[0], 3, 3, 1, vb.pp("conv1"))?)));
        let down = vb.pp("downsamples");
        let levels = cfg.dim_mult.len();
        let mut layers = Vec::new();
        for i in 0..levels {
            let (mut c, cout) = (dims[i], dims[i + 1]);
            let spatial = i + 1 < levels;
            let temporal = cfg.down_factor_t(i) == 2;
            match cfg.version {
                // spec §3.1: flat list of residual blocks and resamples
                Version::Wan21 => {
                    for _ in 0..cfg.num_res_blocks {
                        layers.push(Layer::Residual(ResidualBlock::new(c, cout, down.pp(layers.len()))?));
                        c = cout;
                    }
                    if spatial {
                        layers.push(Layer::Resample(Resample::down(cout, temporal, down.pp(layers.len()))?));
                    }
                }
                // spec §3.2: one Down_ResidualBlock per level
                Version::Wan22 => {
                    let vb = down.pp(i).pp("downsamples");
                    let mut blocks = Vec::new();
                    for j in 0..cfg.num_res_blocks {
                        blocks.push(ResidualBlock::new(c, cout, vb.pp(j))?);
                        c = cout;
                    }
                    let resample =
                        if spatial { Some(Resample::down(cout, temporal, vb.pp(cfg.num_res_blocks))?) } else { None };
                    let shortcut = AvgDown3d::new(cout, cfg.down_factor_t(i), cfg.down_factor_s(i));
                    layers.push(Layer::Down(DownLevel { blocks, resample, shortcut }));
                }
            }
        }
        for (k, layer) in layers.into_iter().enumerate() {
            stages.push((format!("downsamples.{k}"), Box::new(layer)));
        }
        let c = dims[levels];
        for (k, m) in middle(c, vb.pp("middle"))?.into_iter().enumerate() {
            stages.push((format!("middle.{k}"), m));
        }
        stages.push(("head".into(), Box::new(Head::new(c, 2 * cfg.z_dim, vb.pp("head"))?)));
        Ok(Self { stages: Stages { prefix: "enc", stages } })
    }

    /// Runs all stages, recording each as `enc.{stage}`.
    pub fn forward(&self, x: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        self.stages.forward(x, trace)
    }

    /// Runs all stages on frames that follow those `cache` carries the tails of (spec §8).
    pub(crate) fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        let mut x = x.clone();
        for (_, stage) in &self.stages.stages {
            x = stage.forward_cached(&x, cache)?;
        }
        Ok(x)
    }

    /// The stages in order with their golden names (`conv1`, `downsamples.3`, `middle.1`, `head`).
    pub fn stages(&self) -> impl Iterator<Item = (&str, &dyn Module)> {
        self.stages.stages.iter().map(|(n, s)| (n.as_str(), s.as_ref() as &dyn Module))
    }
}

/// `Decoder3d`: conv1 → middle → upsamples → head; `[B, T', z, h, w]` → `[B, 1 + s_t(T'−1), Cout,
/// h·s', w·s']` (Cout = 3, or 12 before unpatchify).
pub struct Decoder {
    stages: Stages<DecoderStage>,
}

impl Decoder {
    /// Keys `conv1.*`, `middle.*`, `upsamples.*`, `head.{0,2}.*` under `vb`.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let dims = cfg.decoder_dims();
        let cout_px = 3 * cfg.patch_size() * cfg.patch_size();
        let mut stages: Vec<(String, Box<DecoderStage>)> = Vec::new();
        stages.push(("conv1".into(), Box::new(CausalConv3d::new(cfg.z_dim, dims[0], 3, 3, 1, vb.pp("conv1"))?)));
        for (k, m) in middle(dims[0], vb.pp("middle"))?.into_iter().enumerate() {
            stages.push((format!("middle.{k}"), m as Box<DecoderStage>));
        }
        let up = vb.pp("upsamples");
        let levels = cfg.dim_mult.len();
        let mut layers = Vec::new();
        for i in 0..levels {
            let (cin, cout) = (dims[i], dims[i + 1]);
            let spatial = i + 1 < levels;
            let temporal = cfg.up_factor_t(i) == 2;
            match cfg.version {
                // spec §3.4: levels after the first take the halved width of the upsample
                // before them (`in_dim // 2`), and the upsample conv halves the width
                Version::Wan21 => {
                    let mut c = if i == 0 { cin } else { cin / 2 };
                    for _ in 0..=cfg.num_res_blocks {
                        layers.push(Layer::Residual(ResidualBlock::new(c, cout, up.pp(layers.len()))?));
                        c = cout;
                    }
                    if spatial {
                        layers.push(Layer::Resample(Resample::up(cout, cout / 2, temporal, up.pp(layers.len()))?));
                    }
                }
                Version::Wan22 => {
                    let vb = up.pp(i).pp("upsamples");
                    let mut blocks = Vec::new();
                    let mut c = cin;
                    for j in 0..=cfg.num_res_blocks {
                        blocks.push(ResidualBlock::new(c, cout, vb.pp(j))?);
                        c = cout;
                    }
                    let (resample, shortcut) = if spatial {
                        let ft = cfg.up_factor_t(i);
                        (
                            Some(Resample::up(cout, cout, temporal, vb.pp(cfg.num_res_blocks + 1))?),
                            Some(DupUp3d::new(cout, ft, 2)),
                        )
                    } else {
                        (None, None)
                    };
                    layers.push(Layer::Up(UpLevel { blocks, resample, shortcut }));
                }
            }
        }
        for (k, layer) in layers.into_iter().enumerate() {
            stages.push((format!("upsamples.{k}"), Box::new(layer)));
        }
        stages.push(("head".into(), Box::new(Head::new(dims[levels], cout_px, vb.pp("head"))?)));
        Ok(Self { stages: Stages { prefix: "dec", stages } })
    }

    /// Runs all stages, recording each as `dec.{stage}`.
    pub fn forward(&self, x: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        self.stages.forward(x, trace)
    }

    /// The stages in order with their golden names (`conv1`, `middle.0`, `upsamples.3`, `head`).
    pub fn stages(&self) -> impl Iterator<Item = (&str, &dyn Module)> {
        self.stages.stages.iter().map(|(n, s)| (n.as_str(), s.as_ref() as &dyn Module))
    }
}
