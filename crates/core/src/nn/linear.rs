//! Linear layers `y = x·Wᵀ (+ b)` with candle-nn's semantics, and the fused bias (+ activation)
//! epilogue on CUDA.

use candle_core::{Module, Result, Tensor};

use super::Activation;
use crate::profile::{self, Op};

/// Linears of the same input stacked into one, `[W_1; W_2; …]` `[Σ out, in]` (biases likewise,
/// all or none): one GEMM for projections such as q/k/v. The result is a copy, for loaded
/// weights: parts updated in place later (trainable `Var`s) are not seen through it.
pub fn stacked(parts: &[candle_nn::Linear]) -> Result<candle_nn::Linear> {
    let weights: Vec<&Tensor> = parts.iter().map(candle_nn::Linear::weight).collect();
    let biases: Vec<&Tensor> = parts.iter().filter_map(candle_nn::Linear::bias).collect();
    let bias = match biases.len() {
        0 => None,
        n if n == parts.len() => Some(Tensor::cat(&biases, 0)?),
        n => candle_core::bail!("stacked linears: {n} of {} have a bias", parts.len()),
    };
    Ok(candle_nn::Linear::new(Tensor::cat(&weights, 0)?, bias))
}

/// Output rows `start..start + len` of `l` as a linear of their own (views of its weight and
/// bias, no copy): one projection of a [`stacked`] linear.
pub fn rows(l: &candle_nn::Linear, start: usize, len: usize) -> Result<candle_nn::Linear> {
    Ok(candle_nn::Linear::new(
        l.weight().narrow(0, start, len)?,
        l.bias().map(|b| b.narrow(0, start, len)).transpose()?,
    ))
}

/// `x·Wᵀ + b` over the last dim, `W` `[out, in]`: exactly [`candle_nn::Linear::forward`] on the
/// CPU; on CUDA a bias-free GEMM followed by one fused bias-add kernel (candle's broadcast add
/// runs at a tenth of the memory bandwidth).
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_act(x, weight, bias, None)
}

/// `act(x·Wᵀ + b)`: [`linear`] then `act` on the CPU. On CUDA in bf16 with no activation or
/// GELU-tanh, one cuBLASLt matmul with bias and activation in its epilogue
/// ([`super::fused::Kernel::LtGemm`]); otherwise a GEMM and one fused bias + activation pass.
pub fn linear_act(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, act: Option<Activation>) -> Result<Tensor> {
    let _p = profile::scope(Op::Linear, x);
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

    fn randn(dims: &[usize], seed: u64) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    #[test]
    fn stacked_linears_are_the_separate_projections_and_rows_recover_each() {
        let x = randn(&[2, 5, 8], 1);
        let parts: Vec<candle_nn::Linear> =
            (0..3).map(|i| candle_nn::Linear::new(randn(&[6, 8], 10 + i), Some(randn(&[6], 20 + i)))).collect();
        let fused = stacked(&parts).unwrap();
        assert_eq!(fused.weight().dims(), [18, 8]);
        let y = linear(&x, fused.weight(), fused.bias()).unwrap();
        let max_abs_diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        for (i, p) in parts.iter().enumerate() {
            let want = linear(&x, p.weight(), p.bias()).unwrap();
            let d = max_abs_diff(&y.i((.., .., 6 * i..6 * (i + 1))).unwrap(), &want);
            assert!(d < 1e-5, "projection {i}: max |diff| {d}");
            let r = rows(&fused, 6 * i, 6).unwrap();
            assert_eq!(max_abs_diff(&linear(&x, r.weight(), r.bias()).unwrap(), &want), 0.0, "rows of projection {i}");
        }
        // no biases stack to none; a mix is an error naming the count
        let bare: Vec<candle_nn::Linear> =
            parts.iter().map(|p| candle_nn::Linear::new(p.weight().clone(), None)).collect();
        assert!(stacked(&bare).unwrap().bias().is_none());
        let mixed = [parts[0].clone(), bare[1].clone()];
        let e = stacked(&mixed).unwrap_err().to_string();
        assert!(e.contains("1 of 2 have a bias"), "{e}");
    }
}
