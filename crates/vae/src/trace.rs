//! [`Trace`]: the stage outputs of one encode or decode, by golden name.

use candle_core::{Result, Tensor};

/// Stage outputs recorded by [`WanVae::encode_traced`](crate::WanVae::encode_traced) and
/// [`WanVae::decode_traced`](crate::WanVae::decode_traced), in the official layout
/// `[B, C, T, H, W]` and named as in the goldens without the case prefix: `enc.patchify`
/// (Wan2.2), `enc.conv1`, `enc.downsamples.{i}`, `enc.middle.{0,1,2}`, `enc.head`,
/// `enc.moments`, `enc.mu`, `enc.logvar`, `z`; `dec.z_denorm`, `dec.conv2`, `dec.conv1`,
/// `dec.middle.{0,1,2}`, `dec.upsamples.{i}`, `dec.head`, `dec.out`, `dec.out_clamped`.
/// A [`Trace::off`] trace records nothing.
#[derive(Clone, Debug, Default)]
pub struct Trace {
    recording: bool,
    entries: Vec<(String, Tensor)>,
}

impl Trace {
    /// An empty trace that records.
    pub fn new() -> Self {
        Self { recording: true, entries: Vec::new() }
    }

    /// A trace that records nothing (the plain `encode` / `decode`).
    pub fn off() -> Self {
        Self::default()
    }

    /// Records `x`, already in the official layout.
    pub(crate) fn record(&mut self, name: &str, x: &Tensor) {
        if self.recording {
            self.entries.push((name.to_string(), x.clone()));
        }
    }

    /// Records a frame-major `[B, T, C, H, W]` tensor in the official layout (a view).
    pub(crate) fn record_frames(&mut self, name: &str, x: &Tensor) -> Result<()> {
        if self.recording {
            self.entries.push((name.to_string(), x.permute((0, 2, 1, 3, 4))?));
        }
        Ok(())
    }

    /// The tensor recorded under `name`.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.entries.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }

    /// Everything recorded, in order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.entries.iter().map(|(n, t)| (n.as_str(), t))
    }
}
