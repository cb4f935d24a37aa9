//! Layer segments of a fixed-shape DiT branch replayed as CUDA graphs (feature `cuda`).
//!
//! Eager candle launches every op from the host (~5-10 µs each); a branch with small token
//! counts (Fast-WAM's 32-token action expert) is then bound by the host, not the GPU. A
//! [`BlockGraphs`] captures `blocks(h, a..b, step, cond)` once per layer range and replays it.
//!
//! A graph always reads the same buffers, so the branch's inputs live in buffers owned here:
//! every call copies the hidden state in (device to device), and the per-forward context and
//! the replan condition only when their tensors are not the ones copied last (a new step, a
//! new replan; compared by [`TensorId`], which candle never reuses: the head, probe, middle and
//! tail of one step share their context). The copies cost a few µs: the context is a few
//! modulation rows, `h` one activation, the condition is copied once per replan. A buffer keeps
//! the memory order of the tensor it mirrors (split-head K/V are transposed views), so every
//! copy is one dense pass, never a gather into a new buffer and a second copy.
//! A change of any shape or dtype drops every graph and captures again.
//!
//! Besides layer segments, a branch may replay a named pass over the same inputs whose results
//! are not a hidden state ([`BlockGraphs::run_pass`]: Fast-WAM's prefill, which returns every
//! layer's K/V).

use std::collections::HashMap;
use std::ops::Range;
use std::sync::Mutex;

use candle_core::{Device, Result, Tensor, TensorId};

use crate::cuda::{copy_into, GraphStep};
use crate::hidden::Hidden;
use crate::layout::zeros_in_order;
use crate::nn::KvCache;

/// A value made of tensors that a graph reads: its tensors in a fixed order, and a copy of it
/// in fresh buffers of the same shapes.
pub trait GraphInput: Sized {
    fn tensors(&self) -> Vec<&Tensor>;
    fn deep_copy(&self) -> Result<Self>;
}

/// `t` in a fresh buffer of the same memory order (same strides when `t` is a permuted view
/// of a dense buffer, contiguous otherwise).
pub fn fresh(t: &Tensor) -> Result<Tensor> {
    let d = zeros_in_order(t)?;
    copy_into(&d, t)?;
    Ok(d)
}

impl GraphInput for Tensor {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![self]
    }
    fn deep_copy(&self) -> Result<Self> {
        fresh(self)
    }
}

impl<T: GraphInput> GraphInput for Option<T> {
    fn tensors(&self) -> Vec<&Tensor> {
        self.as_ref().map_or_else(Vec::new, T::tensors)
    }
    fn deep_copy(&self) -> Result<Self> {
        self.as_ref().map(T::deep_copy).transpose()
    }
}

impl<T: GraphInput> GraphInput for Vec<T> {
    fn tensors(&self) -> Vec<&Tensor> {
        self.iter().flat_map(T::tensors).collect()
    }
    fn deep_copy(&self) -> Result<Self> {
        self.iter().map(T::deep_copy).collect()
    }
}

impl GraphInput for KvCache {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.k, &self.v]
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(KvCache { k: fresh(&self.k)?, v: fresh(&self.v)? })
    }
}

impl GraphInput for Hidden {
    fn tensors(&self) -> Vec<&Tensor> {
        self.iter().map(|(_, t)| t).collect()
    }
    fn deep_copy(&self) -> Result<Self> {
        self.map(|_, t| fresh(t))
    }
}

/// Shapes and dtypes of a value's tensors: two values with the same layout fit one graph.
fn layout<T: GraphInput>(value: &T) -> Vec<(Vec<usize>, candle_core::DType)> {
    value.tensors().into_iter().map(|t| (t.dims().to_vec(), t.dtype())).collect()
}

fn ids<T: GraphInput>(value: &T) -> Vec<TensorId> {
    value.tensors().into_iter().map(Tensor::id).collect()
}

/// Copies every tensor of `src` into the matching buffer of `dst` (same layout).
fn copy_all<T: GraphInput>(dst: &T, src: &T) -> Result<()> {
    for (d, s) in dst.tensors().into_iter().zip(src.tensors()) {
        copy_into(d, s)?;
    }
    Ok(())
}

/// A captured graph. CUDA graph handles belong to the context, not to a thread; the
/// [`BlockGraphs`] mutex serializes every use.
struct Graph(GraphStep);

// SAFETY: `CudaGraph` holds raw driver handles (not auto-Send); the driver allows launching
// and destroying a graph exec from any thread of its context, and each `Graph` is only
// reached through the mutex of its `BlockGraphs`.
unsafe impl Send for Graph {}

/// What a graph of a [`BlockGraphs`] replays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Pass {
    /// `blocks(h, start..end, step, cond)`.
    Layers(usize, usize),
    /// A named pass of [`BlockGraphs::run_pass`].
    Named(&'static str),
}

/// The buffers the graphs read and the graphs per pass.
struct Bound<S, C> {
    h: Hidden,
    step: S,
    step_ids: Vec<TensorId>,
    cond: C,
    cond_ids: Vec<TensorId>,
    graphs: HashMap<Pass, Graph>,
}

/// CUDA graphs of one branch's layer segments (see the module docs).
pub struct BlockGraphs<S, C> {
    device: Device,
    bound: Mutex<Option<Bound<S, C>>>,
}

impl<S: GraphInput, C: GraphInput> BlockGraphs<S, C> {
    pub fn new(device: &Device) -> Self {
        Self { device: device.clone(), bound: Mutex::new(None) }
    }

    /// The device the graphs run on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `blocks(h, layers, step, cond)` from the graph of `layers` (captured at its first call;
    /// `blocks` must make no host reads and no synchronization). The result is in fresh
    /// buffers (the graph rewrites its own at the next replay).
    pub fn run(
        &self,
        h: &Hidden,
        layers: Range<usize>,
        step: &S,
        cond: &C,
        blocks: impl Fn(Hidden, Range<usize>, &S, &C) -> Result<Hidden>,
    ) -> Result<Hidden> {
        let pass = Pass::Layers(layers.start, layers.end);
        let outputs = self.replay(h, pass, step, cond, |h, s, c| {
            Ok(blocks(h, layers.clone(), s, c)?.tensors().into_iter().cloned().collect())
        })?;
        if outputs.len() != h.len() {
            candle_core::bail!("BlockGraphs: blocks returned {} streams for {} in", outputs.len(), h.len());
        }
        Hidden::new(h.names().zip(outputs).map(|(s, t)| Ok((s, t.copy()?))).collect::<Result<_>>()?)
    }

    /// `pass(h, step, cond)`'s tensors from the graph named `name` (captured at its first call,
    /// same rules as [`Self::run`]), each in a fresh buffer: a pass over the branch's inputs whose
    /// results are not a hidden state.
    pub fn run_pass(
        &self,
        name: &'static str,
        h: &Hidden,
        step: &S,
        cond: &C,
        pass: impl Fn(Hidden, &S, &C) -> Result<Vec<Tensor>>,
    ) -> Result<Vec<Tensor>> {
        let outputs = self.replay(h, Pass::Named(name), step, cond, pass)?;
        outputs.iter().map(Tensor::copy).collect()
    }

    /// Binds `h`, `step` and `cond` to the graphs' buffers, replays the graph of `pass`
    /// (capturing `body` on the bound buffers first, if new) and returns its outputs (views of
    /// buffers the next replay rewrites).
    fn replay(
        &self,
        h: &Hidden,
        pass: Pass,
        step: &S,
        cond: &C,
        body: impl Fn(Hidden, &S, &C) -> Result<Vec<Tensor>>,
    ) -> Result<Vec<Tensor>> {
        let mut guard = self.bound.lock().map_err(|_| candle_core::Error::Msg("BlockGraphs: poisoned".into()))?;
        let (step_ids, cond_ids) = (ids(step), ids(cond));
        // the values copied last have the bound layout by construction
        let fits = guard.as_ref().is_some_and(|b| {
            layout(&b.h) == layout(h)
                && (b.step_ids == step_ids || layout(&b.step) == layout(step))
                && (b.cond_ids == cond_ids || layout(&b.cond) == layout(cond))
        });
        if fits {
            let b = guard.as_mut().expect("checked above");
            copy_all(&b.h, h)?;
            if step_ids != b.step_ids {
                copy_all(&b.step, step)?;
                b.step_ids = step_ids;
            }
            if cond_ids != b.cond_ids {
                copy_all(&b.cond, cond)?;
                b.cond_ids = cond_ids;
            }
        } else {
            *guard = Some(Bound {
                h: h.deep_copy()?,
                step: step.deep_copy()?,
                step_ids,
                cond: cond.deep_copy()?,
                cond_ids,
                graphs: HashMap::new(),
            });
        }
        let b = guard.as_mut().expect("bound above");
        if !b.graphs.contains_key(&pass) {
            let (hs, ss, cs) = (&b.h, &b.step, &b.cond);
            let graph = GraphStep::capture(&self.device, 1, || body(hs.clone(), ss, cs))?;
            b.graphs.insert(pass, Graph(graph));
        }
        let graph = &b.graphs[&pass].0;
        graph.replay()?;
        Ok(graph.outputs().to_vec())
    }
}
