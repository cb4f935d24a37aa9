//! Memory order of strided views.

use candle_core::Tensor;

/// The dimension order that makes `t` contiguous (`t.permute(order)`), when `t` is a permuted
/// view of a dense buffer (a transpose, a split-head view); `None` for gaps or broadcasts.
pub fn dense_order(t: &Tensor) -> Option<Vec<usize>> {
    let (dims, stride) = (t.dims(), t.layout().stride());
    let mut order: Vec<usize> = (0..t.rank()).collect();
    // outermost first; a size-1 dimension's stride is arbitrary and does not matter
    order.sort_by_key(|&i| std::cmp::Reverse((stride[i], dims[i])));
    t.permute(order.clone()).ok().filter(Tensor::is_contiguous).map(|_| order)
}

/// Zeros of `t`'s shape and dtype in `t`'s memory order: the same strides when `t` is a
/// permuted view of a dense buffer (a split-head K/V view), contiguous otherwise. A copy of `t`
/// into it is one dense pass.
pub fn zeros_in_order(t: &Tensor) -> candle_core::Result<Tensor> {
    match dense_order(t) {
        Some(order) if !t.is_contiguous() => {
            let base = Tensor::zeros(t.permute(order.clone())?.shape(), t.dtype(), t.device())?;
            let mut inverse = vec![0; order.len()];
            for (i, &o) in order.iter().enumerate() {
                inverse[o] = i;
            }
            base.permute(inverse)
        }
        _ => t.zeros_like(),
    }
}

/// The element distance between consecutive token rows of a `[B, N, C]` tensor whose channels
/// are contiguous and whose rows are evenly spaced: C for a contiguous tensor, the buffer's
/// width for a column block of a wider one (q of a fused q/k/v output); `None` otherwise.
pub fn row_stride(t: &Tensor) -> Option<usize> {
    let (b, n, c) = t.dims3().ok()?;
    let s = t.layout().stride();
    if c > 1 && s[2] != 1 {
        return None;
    }
    let ld = match (b, n) {
        (1, 1) => c,
        (1, _) => s[1],
        (_, 1) => s[0],
        _ if s[0] == n * s[1] => s[1],
        _ => return None,
    };
    (ld >= c).then_some(ld)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn zeros_in_order_keep_the_strides_of_permuted_views() {
        let x = Tensor::zeros((1, 5, 3, 4), DType::F32, &Device::Cpu).unwrap();
        let heads = x.transpose(1, 2).unwrap();
        let z = zeros_in_order(&heads).unwrap();
        assert_eq!((z.dims(), z.stride()), (heads.dims(), heads.stride()));
        // a view with gaps gets a contiguous buffer
        let gapped = x.narrow(3, 0, 2).unwrap();
        assert!(zeros_in_order(&gapped).unwrap().is_contiguous());
    }

    #[test]
    fn row_stride_of_contiguous_tensors_and_column_blocks() {
        let fused = Tensor::zeros((2, 5, 12), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(row_stride(&fused), Some(12));
        // q/k/v column blocks of a fused projection: rows 12 apart
        for i in 0..3 {
            assert_eq!(row_stride(&fused.narrow(2, 4 * i, 4).unwrap()), Some(12));
        }
        assert_eq!(row_stride(&fused.narrow(0, 1, 1).unwrap().narrow(2, 8, 4).unwrap()), Some(12));
        // a single row per batch: rows are the batch stride apart
        assert_eq!(row_stride(&fused.narrow(1, 2, 1).unwrap().narrow(2, 0, 4).unwrap()), Some(60));
        // every other token is still evenly strided, the first half of each batch's tokens is not
        let tokens = Tensor::zeros((2, 10, 12), DType::F32, &Device::Cpu).unwrap();
        let every_other = tokens.reshape((2, 5, 2, 12)).unwrap().narrow(2, 0, 1).unwrap().squeeze(2).unwrap();
        assert_eq!(row_stride(&every_other), Some(24));
        assert_eq!(row_stride(&tokens.narrow(1, 0, 5).unwrap()), None);
        // channels not contiguous (a transposed view), or not a [B, N, C] tensor
        assert_eq!(row_stride(&fused.transpose(1, 2).unwrap()), None);
        assert_eq!(row_stride(&fused.reshape((10, 12)).unwrap()), None);
    }

    #[test]
    fn dense_order_undoes_transposes_and_rejects_gaps() {
        let x = Tensor::zeros((1, 5, 3, 4), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(dense_order(&x), Some(vec![0, 1, 2, 3]));
        // a split-head view [B, H, N, d] of [B, N, H, d]
        let heads = x.transpose(1, 2).unwrap();
        let order = dense_order(&heads).unwrap();
        assert_eq!(order, vec![0, 2, 1, 3]);
        assert!(heads.permute(order).unwrap().is_contiguous());
        // a narrow along an inner dim leaves gaps; a broadcast repeats memory
        assert_eq!(dense_order(&x.narrow(3, 0, 2).unwrap()), None);
        let row = Tensor::zeros((1, 4), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(dense_order(&row.broadcast_as((3, 4)).unwrap()), None);
    }
}
