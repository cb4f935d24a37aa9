//! Linear layers `y = x·Wᵀ (+ b)` with candle-nn's semantics, the fused bias (+ activation)
//! epilogue on CUDA, and [`Linear`], the layer every model builds from its checkpoint.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::Activation;
use crate::op_times::{self, Op};

/// Tensors combined into one for a fused op (stacked projection weights, a batched GEMM's
/// operand).
#[derive(Clone, Debug)]
pub enum Combined {
    /// Loaded weights, combined once.
    Once(Tensor),
    /// Trainable parts (candle `Var`s, which an optimizer updates in place), combined at every
    /// use: the fused op sees their current values and the gradients reach each part.
    PerUse(Vec<Tensor>, fn(&[Tensor]) -> Result<Tensor>),
}

impl Combined {
    /// `combine(parts)`, computed here if no part is a `Var`, else at every [`Combined::get`].
    pub fn new(parts: Vec<Tensor>, combine: fn(&[Tensor]) -> Result<Tensor>) -> Result<Self> {
        if parts.iter().any(Tensor::is_variable) {
            return Ok(Self::PerUse(parts, combine));
        }
        Ok(Self::Once(combine(&parts)?))
    }

    /// The combined tensor.
    pub fn get(&self) -> Result<Tensor> {
        match self {
            Self::Once(t) => Ok(t.clone()),
            Self::PerUse(parts, combine) => combine(parts),
        }
    }

    /// A tensor the combination is made of (its dtype and device are the combination's).
    fn part(&self) -> &Tensor {
        match self {
            Self::Once(t) => t,
            // `new` only defers a non-empty list (it holds a `Var`)
            Self::PerUse(parts, _) => &parts[0],
        }
    }
}

/// `[T_1; T_2; …]` along dim 0.
fn cat_rows(parts: &[Tensor]) -> Result<Tensor> {
    Tensor::cat(parts, 0)
}

/// `y = x·Wᵀ + b` (bias optional) over the last dim of an input of any rank, `W` stored
/// `[out, in]`; the input is cast to the weight dtype first (with bf16 weights every GEMM takes
/// and returns bf16, as CUDA autocast does). The weights are read from a `VarBuilder` under
/// `weight` and `bias`.
///
/// [`Linear::stacked`] holds several linears of the same input as one `[W_1; W_2; …]`
/// `[Σ out, in]` (one GEMM for q/k/v): loaded weights are stacked once; trainable parts
/// (`Var`s) are stacked at every forward ([`Combined::PerUse`]), so training sees the
/// optimizer's updates and backprop reaches each part.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Combined,
    bias: Option<Combined>,
}

impl Linear {
    /// `weight [out, in]` and `bias [out]` under `vb`.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::stacked(in_dim, out_dim, true, &[vb])
    }

    /// `weight [out, in]` under `vb`, no bias.
    pub fn no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::stacked(in_dim, out_dim, false, &[vb])
    }

    /// A linear of the given tensors (`weight [out, in]`, `bias [out]`).
    pub fn from_weights(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight: Combined::Once(weight), bias: bias.map(Combined::Once) }
    }

    /// The linears under `vbs` (each `weight [out, in]`, with `bias [out]` if `bias`) stacked
    /// into one `[Σ out, in]`: one GEMM for projections of the same input (q/k/v).
    pub fn stacked(in_dim: usize, out_dim: usize, bias: bool, vbs: &[VarBuilder]) -> Result<Self> {
        let get = |name: &str, shape: &[usize]| -> Result<Combined> {
            let parts = vbs.iter().map(|vb| vb.get(shape, name)).collect::<Result<Vec<_>>>()?;
            match <[Tensor; 1]>::try_from(parts) {
                // one part is used as it is (a `Var` too: the GEMM reads it)
                Ok([t]) => Ok(Combined::Once(t)),
                Err(parts) => Combined::new(parts, cat_rows),
            }
        };
        Ok(Self {
            weight: get("weight", &[out_dim, in_dim])?,
            bias: if bias { Some(get("bias", &[out_dim])?) } else { None },
        })
    }

    /// Output rows `start..start + len` as a linear of their own (views of the weight and bias,
    /// no copy): one projection of a [`Linear::stacked`]. Of trainable parts, the rows of their
    /// current values (differentiable): use it for one forward, before the next optimizer update.
    pub fn rows(&self, start: usize, len: usize) -> Result<Self> {
        let rows = |c: &Combined| Ok::<_, candle_core::Error>(Combined::Once(c.get()?.narrow(0, start, len)?));
        Ok(Self { weight: rows(&self.weight)?, bias: self.bias.as_ref().map(rows).transpose()? })
    }

    /// Whether the weights are trainable parts (`Var`s), read at every forward.
    pub fn is_trainable(&self) -> bool {
        match &self.weight {
            Combined::Once(t) => t.is_variable(),
            Combined::PerUse(..) => true,
        }
    }

    /// The compute dtype (of the weight).
    pub fn dtype(&self) -> DType {
        self.weight.part().dtype()
    }

    pub fn device(&self) -> &Device {
        self.weight.part().device()
    }

    /// `act(x·Wᵀ + b)`: bias and activation fused on CUDA ([`linear_act`]).
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        self.apply(x, Some(act))
    }

    fn apply(&self, x: &Tensor, act: Option<Activation>) -> Result<Tensor> {
        let weight = self.weight.get()?;
        let bias = self.bias.as_ref().map(Combined::get).transpose()?;
        linear_act(&x.to_dtype(weight.dtype())?, &weight, bias.as_ref(), act)
    }
}

impl Module for Linear {
    /// `x·Wᵀ + b` ([`linear`]: candle-nn's linear on the CPU, a fused bias add on CUDA).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, None)
    }
}

/// `x·Wᵀ + b` over the last dim, `W` `[out, in]`: exactly [`candle_nn::Linear::forward`] on the
/// CPU (an input of rank other than 2 to 4 on its `[rows, in]` view); on CUDA a bias-free GEMM
/// followed by one fused bias-add kernel (candle's broadcast add runs at a tenth of the memory
/// bandwidth).
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_act(x, weight, bias, None)
}

/// `act(x·Wᵀ + b)`: [`linear`] then `act` on the CPU. On CUDA in bf16 with no activation or
/// GELU-tanh, one cuBLASLt matmul with bias and activation in its epilogue
/// ([`super::fused::Kernel::LtGemm`]); otherwise a GEMM and one fused bias + activation pass.
pub fn linear_act(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, act: Option<Activation>) -> Result<Tensor> {
    if !(2..=4).contains(&x.rank()) {
        // candle-nn's linear takes ranks 2 to 4: any other runs on its [rows, in] view
        let mut dims = x.dims().to_vec();
        let in_dim = dims.pop().unwrap_or(1);
        let y = linear_act(&x.reshape((dims.iter().product::<usize>(), in_dim))?, weight, bias, act)?;
        dims.push(y.dim(1)?);
        return y.reshape(dims);
    }
    let _p = op_times::scope(Op::Linear, x);
    #[cfg(feature = "cuda")]
    if let Some(b) = bias {
        use super::fused::{self, Kernel};
        let dt = x.dtype();
        // both fused paths take a weight and bias in x's dtype, the bias one per output
        let fits = weight.dtype() == dt && b.dtype() == dt && weight.dims().first().is_some_and(|&n| b.dims() == [n]);
        let epilogue = match act {
            None => Some(super::lt_gemm::Epilogue::Bias),
            Some(Activation::GeluTanh) => Some(super::lt_gemm::Epilogue::GeluBias),
            Some(_) => None,
        };
        if let Some(epilogue) = epilogue {
            if fits && dt == candle_core::DType::BF16 && weight.rank() == 2 && fused::applies(Kernel::LtGemm, x) {
                let (x, w, b) = (x.contiguous()?, weight.contiguous()?, b.contiguous()?);
                if let Some(y) = super::lt_gemm::linear(&x, &w, &b, epilogue)? {
                    return Ok(y);
                }
            }
        }
        if fits && fused::kernel_dtype(dt) && fused::applies(Kernel::BiasAct, x) {
            let y = candle_nn::Linear::new(weight.clone(), None).forward(x)?;
            let code = act.map_or(0, Activation::code);
            return super::cuda_kernels::bias_act(&y.contiguous()?, &b.contiguous()?, code);
        }
    }
    let y = candle_nn::Linear::new(weight.clone(), bias.cloned()).forward(x)?;
    match act {
        Some(a) => a.forward(&y),
        None => Ok(y),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};
    use std::collections::HashMap;

    fn randn(dims: &[usize], seed: u64) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn stacked_linears_are_the_separate_projections_and_rows_recover_each() {
        let x = randn(&[2, 5, 8], 1);
        let mut tensors = HashMap::new();
        for (i, p) in ["q", "k", "v"].into_iter().enumerate() {
            tensors.insert(format!("{p}.weight"), randn(&[6, 8], 10 + i as u64));
            tensors.insert(format!("{p}.bias"), randn(&[6], 20 + i as u64));
        }
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let vbs = [vb.pp("q"), vb.pp("k"), vb.pp("v")];
        let fused = Linear::stacked(8, 6, true, &vbs).unwrap();
        let y = fused.forward(&x).unwrap();
        assert_eq!(y.dims(), [2, 5, 18]);
        for (i, vb) in vbs.iter().enumerate() {
            let want = Linear::new(8, 6, vb.clone()).unwrap().forward(&x).unwrap();
            let d = max_abs_diff(&y.i((.., .., 6 * i..6 * (i + 1))).unwrap(), &want);
            assert!(d < 1e-5, "projection {i}: max |diff| {d}");
            let r = fused.rows(6 * i, 6).unwrap();
            assert_eq!(max_abs_diff(&r.forward(&x).unwrap(), &want), 0.0, "rows of projection {i}");
        }
        // without biases: the stacked weights alone
        let bare = Linear::stacked(8, 6, false, &vbs).unwrap().forward(&x).unwrap();
        let w = Tensor::cat(&vbs.iter().map(|vb| vb.get((6, 8), "weight").unwrap()).collect::<Vec<_>>(), 0).unwrap();
        assert_eq!(max_abs_diff(&bare, &linear(&x, &w, None).unwrap()), 0.0);
    }

    #[test]
    fn any_input_rank() {
        let d = &Device::Cpu;
        let w = Tensor::new(&[[1f32, 0.], [1., 1.], [0., 2.]], d).unwrap();
        let lin = Linear::from_weights(w, None);
        let x = Tensor::new(&[1f32, 2., 3., 4.], d).unwrap().reshape((2, 1, 1, 1, 2)).unwrap();
        let y = lin.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 1, 1, 1, 3]);
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1., 3., 4., 3., 7., 8.]);
        let y = lin.forward(&Tensor::new(&[1f32, 2.], d).unwrap()).unwrap();
        assert_eq!(y.to_vec1::<f32>().unwrap(), vec![1., 3., 4.]);
    }

    /// A stack of trainable weights sees their updates (an optimizer sets `Var`s in place) and
    /// passes the gradient to each part.
    #[test]
    fn stacked_vars_are_read_at_every_forward() {
        let d = &Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, d);
        let lin = Linear::stacked(2, 1, false, &[vb.pp("a"), vb.pp("b")]).unwrap();
        for (name, w) in [("a.weight", [[1f32, 0.]]), ("b.weight", [[0f32, 3.]])] {
            varmap.data().lock().unwrap()[name].set(&Tensor::new(&w, d).unwrap()).unwrap();
        }
        let y = lin.forward(&Tensor::new(&[[2f32, 1.]], d).unwrap()).unwrap();
        assert_eq!(y.to_vec2::<f32>().unwrap(), vec![vec![2., 3.]]);
        let grads = y.sum_all().unwrap().backward().unwrap();
        let data = varmap.data().lock().unwrap();
        for name in ["a.weight", "b.weight"] {
            let g = grads.get(data[name].as_tensor()).expect("a gradient for each part");
            assert_eq!(g.to_vec2::<f32>().unwrap(), vec![vec![2., 1.]], "{name}");
        }
        drop(data);
        // rows of the parts' current values, with the gradient reaching the part they come from
        let second = lin.rows(1, 1).unwrap().forward(&Tensor::new(&[[2f32, 1.]], d).unwrap()).unwrap();
        assert_eq!(second.to_vec2::<f32>().unwrap(), vec![vec![3.]]);
        let grads = second.sum_all().unwrap().backward().unwrap();
        let data = varmap.data().lock().unwrap();
        assert_eq!(grads.get(data["b.weight"].as_tensor()).unwrap().to_vec2::<f32>().unwrap(), vec![vec![2., 1.]]);
        assert_eq!(grads.get(data["a.weight"].as_tensor()).unwrap().to_vec2::<f32>().unwrap(), vec![vec![0., 0.]]);
    }
}
