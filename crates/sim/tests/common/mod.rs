//! What several integration tests share.

use candle_core::{DType, Tensor, Var};

/// Checks backprop against central finite differences: for every variable of `vars`, the
/// coordinate i of its largest gradient g_i (which must not be 0) is moved by ±h,
/// `h = 1e-2·max(|w_i|, 0.3)`, and `fd = (loss(w + h) − loss(w − h)) / 2h` must satisfy
/// `|fd − g_i| ≤ 0.03·|g_i| + 2e-4` (f32 resolves an O(1) loss to ~1e-7, these differences to
/// ~1e-4). The variables are restored; returns how many were checked.
pub fn check_gradients(vars: &[(String, Var)], loss: impl Fn() -> Tensor) -> usize {
    let grads = loss().backward().unwrap();
    for (name, v) in vars {
        let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        let (i, &gi) = g.iter().enumerate().max_by(|a, b| a.1.abs().total_cmp(&b.1.abs())).unwrap();
        assert!(gi.abs() > 0.0, "{name}: all-zero gradient");
        let orig: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
        let h = 1e-2f32 * orig[i].abs().max(0.3);
        let at = |delta: f32| {
            let mut w = orig.clone();
            w[i] += delta;
            v.set(&Tensor::from_vec(w, v.dims(), v.device()).unwrap()).unwrap();
            loss().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
        };
        let fd = (at(h) - at(-h)) / (2.0 * h as f64);
        v.set(&Tensor::from_vec(orig, v.dims(), v.device()).unwrap()).unwrap();
        let err = (fd - gi as f64).abs();
        assert!(err <= 0.03 * (gi as f64).abs() + 2e-4, "{name}[{i}]: backprop {gi}, finite difference {fd}");
    }
    vars.len()
}
