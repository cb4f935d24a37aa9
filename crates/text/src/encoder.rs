//! [`TextEncoder`]: what the embedding cache needs from an encoder, and the zero padding the
//! three models apply after the prompt.

use candle_core::{Result, Tensor};

use crate::tokenizer::Tokens;

/// A text encoder as the models consume it: tokens in, `[1, text_len, dim]` out, the rows of the
/// real tokens followed by zero rows.
pub trait TextEncoder {
    /// Names the weights and output layout (part of every [`InstructionCache`] key), e.g.
    /// `umt5:<checkpoint path>:BF16`.
    ///
    /// [`InstructionCache`]: crate::InstructionCache
    fn id(&self) -> &str;

    /// `[1, tokens.text_len(), dim]`: the encoder output of the real tokens, then zero rows.
    fn encode(&self, tokens: &Tokens) -> Result<Tensor>;
}

/// `[1, n, d]` → `[1, rows, d]` with zero rows after the `n` given ones (Cosmos, Fast-WAM and
/// Motus zero every row past the prompt); an error if `n > rows`.
pub fn zero_pad_rows(x: &Tensor, rows: usize) -> Result<Tensor> {
    let (_, n, _) = x.dims3()?;
    if n > rows {
        candle_core::bail!("{n} encoded tokens do not fit {rows} rows");
    }
    x.pad_with_zeros(1, 0, rows - n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn pads_with_zero_rows_after() {
        let x = Tensor::new(&[[[1f32, 2.], [3., 4.]]], &Device::Cpu).unwrap();
        let y = zero_pad_rows(&x, 3).unwrap();
        assert_eq!(y.to_vec3::<f32>().unwrap(), vec![vec![vec![1., 2.], vec![3., 4.], vec![0., 0.]]]);
        assert_eq!(zero_pad_rows(&x, 2).unwrap().to_vec3::<f32>().unwrap(), x.to_vec3::<f32>().unwrap());
        assert!(zero_pad_rows(&x, 1).is_err());
    }
}
