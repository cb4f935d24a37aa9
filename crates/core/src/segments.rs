//! [`SegmentGraphs`]: a branch's block segments replayed as CUDA graphs where that is on (a
//! CUDA device in a build with the `cuda` feature: [`crate::graphs::BlockGraphs`]), run eagerly
//! otherwise — one code path for a model adapter in every build.

use std::ops::Range;

use candle_core::{Device, Result};

use crate::hidden::Hidden;

/// What a segment reads besides the hidden state (a step context, a condition): in `cuda`
/// builds a [`crate::graphs::GraphInput`], otherwise anything.
#[cfg(feature = "cuda")]
pub trait SegmentInput: crate::graphs::GraphInput {}
#[cfg(feature = "cuda")]
impl<T: crate::graphs::GraphInput> SegmentInput for T {}

/// What a segment reads besides the hidden state (in `cuda` builds a `GraphInput`).
#[cfg(not(feature = "cuda"))]
pub trait SegmentInput {}
#[cfg(not(feature = "cuda"))]
impl<T> SegmentInput for T {}

/// The block segments of one branch, graphed or eager (module docs). A clone starts with no
/// graphs of its own (it captures its own at its first calls).
pub struct SegmentGraphs<S, C> {
    #[cfg(feature = "cuda")]
    graphs: Option<crate::graphs::BlockGraphs<S, C>>,
    #[cfg(not(feature = "cuda"))]
    eager: std::marker::PhantomData<fn(&S, &C)>,
}

impl<S: SegmentInput, C: SegmentInput> SegmentGraphs<S, C> {
    /// Graphs on `device` if `on` and it is a CUDA device (in a `cuda` build); eager otherwise.
    pub fn new(on: bool, device: &Device) -> Self {
        #[cfg(feature = "cuda")]
        return Self { graphs: (on && device.is_cuda()).then(|| crate::graphs::BlockGraphs::new(device)) };
        #[cfg(not(feature = "cuda"))]
        {
            let _ = (on, device);
            Self { eager: std::marker::PhantomData }
        }
    }

    /// Whether the segments replay as CUDA graphs.
    pub fn is_on(&self) -> bool {
        #[cfg(feature = "cuda")]
        return self.graphs.is_some();
        #[cfg(not(feature = "cuda"))]
        false
    }

    /// `blocks(h, layers, step, cond)`, from the graph of `layers` when graphs are on and `h`
    /// tracks no gradients (a replay records no autograd graph: RTC's guided steps run eagerly).
    pub fn run(
        &self,
        h: Hidden,
        layers: Range<usize>,
        step: &S,
        cond: &C,
        blocks: impl Fn(Hidden, Range<usize>, &S, &C) -> Result<Hidden>,
    ) -> Result<Hidden> {
        #[cfg(feature = "cuda")]
        if let Some(g) = self.graphs.as_ref().filter(|_| !h.iter().any(|(_, t)| t.track_op())) {
            return g.run(&h, layers, step, cond, blocks);
        }
        blocks(h, layers, step, cond)
    }

    /// The CUDA graphs, when on (for passes other than layer segments).
    #[cfg(feature = "cuda")]
    pub fn graphs(&self) -> Option<&crate::graphs::BlockGraphs<S, C>> {
        self.graphs.as_ref()
    }
}

impl<S: SegmentInput, C: SegmentInput> Clone for SegmentGraphs<S, C> {
    fn clone(&self) -> Self {
        #[cfg(feature = "cuda")]
        return Self { graphs: self.graphs.as_ref().map(|g| crate::graphs::BlockGraphs::new(g.device())) };
        #[cfg(not(feature = "cuda"))]
        Self { eager: std::marker::PhantomData }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hidden::Stream;
    use candle_core::Tensor;

    #[test]
    fn eager_segments_run_the_blocks_as_given() {
        let g: SegmentGraphs<Tensor, Tensor> = SegmentGraphs::new(true, &Device::Cpu);
        assert!(!g.is_on(), "no graphs off a CUDA device");
        let h = Hidden::single(Stream::Joint, Tensor::ones(3, candle_core::DType::F32, &Device::Cpu).unwrap());
        let scale = Tensor::new(2f32, &Device::Cpu).unwrap();
        let out = g
            .clone()
            .run(h, 1..3, &scale, &scale, |h, layers, s, _| {
                h.map(|_, t| t.broadcast_mul(s)?.affine(layers.len() as f64, 0.0))
            })
            .unwrap();
        assert_eq!(out.get(Stream::Joint).unwrap().to_vec1::<f32>().unwrap(), vec![4.0; 3]);
    }
}
