//! The hidden state between DiT layers: one tensor per named stream.
//!
//! Cosmos Policy has one stream (the joint video/action latent), a Fast-WAM branch has one
//! (video or action), Motus carries three (video, action, und) through every coupled layer group.
//! Residual Rescaling needs a little arithmetic on it — differences, `a + α·b` with one α per
//! stream, and per-stream inner products — which lives here so the runtime stays model-agnostic.

use candle_core::{DType, Result, Tensor};
use std::fmt;

/// Name of one token stream of a hidden state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stream {
    /// Cosmos Policy's joint video/action latent tokens.
    Joint,
    Video,
    Action,
    /// Motus's understanding (VLM) stream.
    Und,
}

impl fmt::Display for Stream {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Stream::Joint => "joint",
            Stream::Video => "video",
            Stream::Action => "action",
            Stream::Und => "und",
        })
    }
}

/// Named per-stream tensors `h_ℓ`, in a fixed order.
#[derive(Clone, Debug)]
pub struct Hidden {
    streams: Vec<(Stream, Tensor)>,
}

impl Hidden {
    /// A hidden state of a single stream.
    pub fn single(stream: Stream, tensor: Tensor) -> Self {
        Self { streams: vec![(stream, tensor)] }
    }

    /// A hidden state of several streams; names must be distinct.
    pub fn new(streams: Vec<(Stream, Tensor)>) -> Result<Self> {
        for (i, (name, _)) in streams.iter().enumerate() {
            if streams[..i].iter().any(|(other, _)| other == name) {
                candle_core::bail!("hidden state has stream {name} twice");
            }
        }
        if streams.is_empty() {
            candle_core::bail!("hidden state needs at least one stream");
        }
        Ok(Self { streams })
    }

    /// Stream names in order.
    pub fn names(&self) -> impl Iterator<Item = Stream> + '_ {
        self.streams.iter().map(|(s, _)| *s)
    }

    /// `(name, tensor)` pairs in order.
    pub fn iter(&self) -> impl Iterator<Item = (Stream, &Tensor)> {
        self.streams.iter().map(|(s, t)| (*s, t))
    }

    pub fn len(&self) -> usize {
        self.streams.len()
    }

    pub fn is_empty(&self) -> bool {
        self.streams.is_empty()
    }

    /// The tensor of one stream, or an error naming the missing stream.
    pub fn get(&self, stream: Stream) -> Result<&Tensor> {
        self.streams
            .iter()
            .find(|(s, _)| *s == stream)
            .map(|(_, t)| t)
            .ok_or_else(|| candle_core::Error::Msg(format!("hidden state has no {stream} stream")))
    }

    /// Consumes the state, returning the tensor of one stream.
    pub fn into_stream(self, stream: Stream) -> Result<Tensor> {
        self.streams
            .into_iter()
            .find(|(s, _)| *s == stream)
            .map(|(_, t)| t)
            .ok_or_else(|| candle_core::Error::Msg(format!("hidden state has no {stream} stream")))
    }

    /// Applies `f` to every stream.
    pub fn map(&self, mut f: impl FnMut(Stream, &Tensor) -> Result<Tensor>) -> Result<Self> {
        let streams = self.streams.iter().map(|(s, t)| Ok((*s, f(*s, t)?))).collect::<Result<_>>()?;
        Ok(Self { streams })
    }

    /// Applies `f` to the matching streams of `self` and `other` (same names, same order).
    pub fn zip_map(
        &self,
        other: &Hidden,
        mut f: impl FnMut(Stream, &Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Self> {
        self.check_same_streams(other)?;
        let streams = self
            .streams
            .iter()
            .zip(&other.streams)
            .map(|((s, a), (_, b))| Ok((*s, f(*s, a, b)?)))
            .collect::<Result<_>>()?;
        Ok(Self { streams })
    }

    /// Per-stream difference `self − other` (a residual `h_b − h_a`).
    pub fn sub(&self, other: &Hidden) -> Result<Self> {
        self.zip_map(other, |_, a, b| a - b)
    }

    /// Per-stream `self + α_k · other` with one α per stream (in stream order).
    pub fn add_scaled(&self, other: &Hidden, alphas: &[f64]) -> Result<Self> {
        if alphas.len() != self.len() {
            candle_core::bail!("add_scaled: {} alphas for {} streams", alphas.len(), self.len());
        }
        let mut k = 0;
        self.zip_map(other, |_, a, b| {
            let out = (a + (b * alphas[k])?)?;
            k += 1;
            Ok(out)
        })
    }

    /// Per-stream sufficient statistics of two residuals, as one f32 tensor `[streams, 3]` with
    /// rows `[Σ a⊙b, Σ a⊙a, Σ b⊙b]` — everything the RR gate needs (α, cosine, fit error) in a
    /// single device→host read.
    pub fn gram(&self, other: &Hidden) -> Result<Tensor> {
        self.check_same_streams(other)?;
        let rows = self
            .streams
            .iter()
            .zip(&other.streams)
            .map(|((_, a), (_, b))| {
                let a = a.to_dtype(DType::F32)?.flatten_all()?;
                let b = b.to_dtype(DType::F32)?.flatten_all()?;
                let ab = (&a * &b)?.sum_all()?;
                let aa = a.sqr()?.sum_all()?;
                let bb = b.sqr()?.sum_all()?;
                Tensor::stack(&[ab, aa, bb], 0)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::stack(&rows, 0)
    }

    /// Number of elements per stream, in stream order.
    pub fn elem_counts(&self) -> Vec<usize> {
        self.streams.iter().map(|(_, t)| t.elem_count()).collect()
    }

    /// Casts every stream.
    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        self.map(|_, t| t.to_dtype(dtype))
    }

    fn check_same_streams(&self, other: &Hidden) -> Result<()> {
        if self.names().eq(other.names()) {
            Ok(())
        } else {
            let a: Vec<_> = self.names().collect();
            let b: Vec<_> = other.names().collect();
            candle_core::bail!("hidden states have different streams: {a:?} vs {b:?}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn arithmetic_per_stream() {
        let a = Hidden::new(vec![(Stream::Video, t(&[1., 2.])), (Stream::Action, t(&[3.]))]).unwrap();
        let b = Hidden::new(vec![(Stream::Video, t(&[0.5, 1.])), (Stream::Action, t(&[-1.]))]).unwrap();
        let d = a.sub(&b).unwrap();
        assert_eq!(d.get(Stream::Video).unwrap().to_vec1::<f32>().unwrap(), vec![0.5, 1.0]);
        let s = a.add_scaled(&b, &[2.0, 0.5]).unwrap();
        assert_eq!(s.get(Stream::Video).unwrap().to_vec1::<f32>().unwrap(), vec![2.0, 4.0]);
        assert_eq!(s.get(Stream::Action).unwrap().to_vec1::<f32>().unwrap(), vec![2.5]);
        // [Σab, Σaa, Σbb] per stream: video 0.5+2=2.5, 1+4=5, 0.25+1=1.25; action -3, 9, 1.
        let g = a.gram(&b).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(g, vec![vec![2.5, 5.0, 1.25], vec![-3.0, 9.0, 1.0]]);
        assert_eq!(a.elem_counts(), vec![2, 1]);
    }

    #[test]
    fn rejects_mismatched_streams() {
        let a = Hidden::single(Stream::Video, t(&[1.]));
        let b = Hidden::single(Stream::Action, t(&[1.]));
        assert!(a.sub(&b).unwrap_err().to_string().contains("different streams"));
        assert!(a.add_scaled(&a, &[1.0, 2.0]).is_err());
        assert!(Hidden::new(vec![(Stream::Und, t(&[1.])), (Stream::Und, t(&[2.]))]).is_err());
        assert!(a.get(Stream::Und).unwrap_err().to_string().contains("no und stream"));
    }
}
