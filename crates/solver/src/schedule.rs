//! Noise schedules: Karras σ (Cosmos Policy), shifted and plain flow-matching linspace
//! (Fast-WAM, Motus), each computed with the arithmetic of the official code so the numbers
//! match bit for bit.

use std::ops::{Add, Div, Mul, Sub};

use half::bf16;

use crate::error::{Result, SolverError};

/// Which rounding the schedule's numbers get. Every variant keeps the values as `f64`
/// (holding the rounded numbers exactly).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SchedulePrecision {
    /// The official code run on CPU in float32 — what the goldens use. Cosmos: σ in float64,
    /// model time input `t = σ/(1+σ)` in float32 of float32 σ. Flow models: every σ, time input
    /// and Euler step size a float32 number computed with float32 operations.
    #[default]
    F32,
    /// Official bf16 inference of Cosmos Policy and Fast-WAM: the F32 schedule is computed, then
    /// the model time inputs (and the Euler step sizes Δ_k) are rounded to bf16 (Cosmos §3.6,
    /// Fast-WAM §5 table). σ keeps its F32 value.
    Bf16Inputs,
    /// Official bf16 deployment of Motus (§7.1): `linspace(1, 0, N+1)` itself computed in bf16
    /// arithmetic, `t·1000` and the differences `t_{k+1} − t_k` as bf16 operations on it. Only
    /// for unshifted flow schedules.
    Bf16Linspace,
}

/// The per-stage numbers of one trajectory. Stage k is the k-th model call; `sigma(k)` is the
/// noise level of the latent entering it, `time_input(k)` what the model is given as time.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    /// σ_0..σ_{n−1} of the n stages, then σ_n = 0, the level of the sample.
    sigmas: Vec<f64>,
    /// Model time input per stage, n entries.
    time_inputs: Vec<f64>,
}

impl Schedule {
    /// Number of stages (model calls) of a full trajectory.
    pub fn num_stages(&self) -> usize {
        self.time_inputs.len()
    }

    /// σ_0..σ_n: one entry per stage plus σ_n = 0 for the finished state.
    pub fn sigmas(&self) -> &[f64] {
        &self.sigmas
    }

    /// Model time input of every stage.
    pub fn time_inputs(&self) -> &[f64] {
        &self.time_inputs
    }

    /// σ of the latent entering `stage` (`stage == num_stages` gives the sample's level, 0).
    pub fn sigma(&self, stage: usize) -> Result<f64> {
        self.sigmas.get(stage).copied().ok_or(SolverError::StageOutOfRange { stage, limit: self.sigmas.len() })
    }

    /// Model time input of `stage`.
    pub fn time_input(&self, stage: usize) -> Result<f64> {
        self.time_inputs
            .get(stage)
            .copied()
            .ok_or(SolverError::StageOutOfRange { stage, limit: self.time_inputs.len() })
    }
}

/// Karras σ schedule with a final clean call (Cosmos Policy §5):
/// `σ_i = (σ_max^{1/ρ} + i/(n−1)·(σ_min^{1/ρ} − σ_max^{1/ρ}))^ρ`, i = 0..n−1, in float64.
/// Stage n−1 (at σ_min) is the clean call whose x0 is the sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KarrasConfig {
    pub sigma_max: f64,
    pub sigma_min: f64,
    pub rho: f64,
    /// Model calls per full trajectory, clean call included (n ≥ 2).
    pub num_stages: usize,
    /// [`SchedulePrecision::F32`] or [`SchedulePrecision::Bf16Inputs`].
    pub precision: SchedulePrecision,
}

impl KarrasConfig {
    /// Cosmos Policy on LIBERO: σ_max 80, σ_min 4, ρ 7, 5 calls (4 RES steps + the clean call).
    pub fn cosmos_libero() -> Self {
        Self { sigma_max: 80.0, sigma_min: 4.0, rho: 7.0, num_stages: 5, precision: SchedulePrecision::F32 }
    }

    pub fn with_precision(self, precision: SchedulePrecision) -> Self {
        Self { precision, ..self }
    }

    /// σ per stage (float64, as `get_rev_ts` computes it) and the model time inputs
    /// `t = σ/(1+σ)` (float32 of float32 σ; bf16 of that for `Bf16Inputs`).
    pub fn schedule(&self) -> Result<Schedule> {
        self.validate()?;
        let n = self.num_stages;
        let max_inv = self.sigma_max.powf(1.0 / self.rho);
        let min_inv = self.sigma_min.powf(1.0 / self.rho);
        let mut sigmas: Vec<f64> =
            (0..n).map(|i| (max_inv + i as f64 / (n - 1) as f64 * (min_inv - max_inv)).powf(self.rho)).collect();
        let time_inputs = sigmas
            .iter()
            .map(|&s| {
                let s = s as f32;
                let t = s / (1.0 + s);
                match self.precision {
                    SchedulePrecision::Bf16Inputs => bf16::from_f32(t).to_f64(),
                    _ => f64::from(t),
                }
            })
            .collect();
        sigmas.push(0.0);
        Ok(Schedule { sigmas, time_inputs })
    }

    fn validate(&self) -> Result<()> {
        let finite_positive = |field, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(invalid(field, value, "a finite value > 0"))
            }
        };
        finite_positive("sigma_min", self.sigma_min)?;
        finite_positive("rho", self.rho)?;
        if !(self.sigma_max.is_finite() && self.sigma_max > self.sigma_min) {
            return Err(invalid("sigma_max", self.sigma_max, "a finite value > sigma_min"));
        }
        if self.num_stages < 2 {
            return Err(invalid("num_stages", self.num_stages, "at least 2"));
        }
        if self.precision == SchedulePrecision::Bf16Linspace {
            return Err(invalid(
                "precision",
                "Bf16Linspace",
                "F32 or Bf16Inputs (Bf16Linspace is Motus's flow schedule)",
            ));
        }
        Ok(())
    }
}

/// Flow-matching schedule `σ_k = s·u_k / (1 + (s−1)·u_k)`, `u = linspace(1, 0, N+1)`, with model
/// time input `t_k = 1000·σ_k` and Euler step `Δ_k = σ_{k+1} − σ_k` (Fast-WAM §5, Motus §7;
/// Motus is s = 1, where σ = u).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowConfig {
    /// Euler steps N = model calls per full trajectory.
    pub num_steps: usize,
    /// Shift s (1 = no shift).
    pub shift: f64,
    pub precision: SchedulePrecision,
}

impl FlowConfig {
    /// Fast-WAM-IDM on LIBERO (both branches): N = 10, s = 5.
    pub fn fastwam() -> Self {
        Self { num_steps: 10, shift: 5.0, precision: SchedulePrecision::F32 }
    }

    /// Motus on RoboTwin 2.0: N = 10, no shift.
    pub fn motus() -> Self {
        Self { num_steps: 10, shift: 1.0, precision: SchedulePrecision::F32 }
    }

    pub fn with_precision(self, precision: SchedulePrecision) -> Self {
        Self { precision, ..self }
    }

    /// σ per stage, time inputs `1000·σ_k`, rounded as [`SchedulePrecision`] says.
    pub fn schedule(&self) -> Result<Schedule> {
        self.build().map(|(schedule, _)| schedule)
    }

    /// The schedule and the Euler step sizes Δ_k, k = 0..N−1.
    pub(crate) fn build(&self) -> Result<(Schedule, Vec<f64>)> {
        self.validate()?;
        let steps = self.num_steps + 1;
        let (sigmas, time_inputs, deltas) = match self.precision {
            SchedulePrecision::Bf16Linspace => {
                // Motus bf16: t = linspace(1, 0, N+1) in bf16; bf16(t·1000); bf16(t_{k+1} − t_k).
                let t = torch_linspace(bf16::ONE, bf16::ZERO, steps, |i| bf16::from_f32(i as f32));
                let time_inputs = t[..self.num_steps].iter().map(|&t| t * bf16::from_f32(1000.0)).collect::<Vec<_>>();
                let deltas = t.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>();
                (to_f64(&t), to_f64(&time_inputs), to_f64(&deltas))
            }
            SchedulePrecision::F32 | SchedulePrecision::Bf16Inputs => {
                // torch float32: shift·u / (1 + (shift − 1)·u), 1000·σ, σ_{k+1} − σ_k.
                let (s, s_minus_1) = (self.shift as f32, (self.shift - 1.0) as f32);
                let sigmas = torch_linspace(1.0f32, 0.0, steps, |i| i as f32)
                    .into_iter()
                    .map(|u| s * u / (1.0 + s_minus_1 * u))
                    .collect::<Vec<f32>>();
                let mut time_inputs = sigmas[..self.num_steps].iter().map(|&s| 1000.0 * s).collect::<Vec<f32>>();
                let mut deltas = sigmas.windows(2).map(|w| w[1] - w[0]).collect::<Vec<f32>>();
                if self.precision == SchedulePrecision::Bf16Inputs {
                    // Fast-WAM eval casts the schedule to the model dtype.
                    for v in time_inputs.iter_mut().chain(deltas.iter_mut()) {
                        *v = bf16::from_f32(*v).to_f32();
                    }
                }
                (to_f64(&sigmas), to_f64(&time_inputs), to_f64(&deltas))
            }
        };
        Ok((Schedule { sigmas, time_inputs }, deltas))
    }

    fn validate(&self) -> Result<()> {
        if self.num_steps == 0 {
            return Err(invalid("num_steps", self.num_steps, "at least 1"));
        }
        if !(self.shift.is_finite() && self.shift > 0.0) {
            return Err(invalid("shift", self.shift, "a finite value > 0"));
        }
        if self.precision == SchedulePrecision::Bf16Linspace && self.shift != 1.0 {
            return Err(invalid("shift", self.shift, "1 with Bf16Linspace (Motus's unshifted bf16 schedule)"));
        }
        Ok(())
    }
}

/// `torch.linspace(start, end, steps)` as PyTorch's CPU kernel evaluates it in the element type
/// T (steps ≥ 2): `step = (end − start)/(steps − 1)`; the first `steps/2` points are
/// `start + step·i`, the others `end − step·(steps − 1 − i)`. `from_index` converts an index
/// to T (c10 converts the integer operand to T before multiplying).
pub fn torch_linspace<T>(start: T, end: T, steps: usize, from_index: impl Fn(usize) -> T) -> Vec<T>
where
    T: Copy + Add<Output = T> + Sub<Output = T> + Mul<Output = T> + Div<Output = T>,
{
    let step = (end - start) / from_index(steps - 1);
    let halfway = steps / 2;
    (0..steps)
        .map(|i| if i < halfway { start + step * from_index(i) } else { end - step * from_index(steps - 1 - i) })
        .collect()
}

fn to_f64<T: Copy + Into<f64>>(values: &[T]) -> Vec<f64> {
    values.iter().map(|&v| v.into()).collect()
}

fn invalid(field: &'static str, value: impl ToString, expected: &'static str) -> SolverError {
    SolverError::InvalidConfig { field, value: value.to_string(), expected }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_rel(got: f64, want: f64, tol: f64) {
        let rel = ((got - want) / want).abs();
        assert!(rel <= tol, "got {got:?}, want {want:?} (rel {rel:e})");
    }

    #[test]
    fn cosmos_karras_sigmas() {
        let s = KarrasConfig::cosmos_libero().schedule().unwrap();
        let want = [80.0, 42.29112070739096, 20.97244866800536, 9.618250562522087, 3.9999999999999987];
        assert_eq!(s.num_stages(), 5);
        for (got, want) in s.sigmas().iter().zip(want) {
            assert_rel(*got, want, 1e-12);
        }
        assert_eq!(s.sigma(5).unwrap(), 0.0);
        // spec §5 table: t = σ/(1+σ) as the net sees it
        assert_rel(s.time_input(2).unwrap(), 0.95448846, 1e-7);
        assert_rel(s.time_input(4).unwrap(), 0.8, 1e-7);
    }

    #[test]
    fn cosmos_bf16_time_inputs() {
        let s = KarrasConfig::cosmos_libero().with_precision(SchedulePrecision::Bf16Inputs).schedule().unwrap();
        assert_eq!(s.time_inputs(), &[0.98828125, 0.9765625, 0.953125, 0.90625, 0.80078125]);
        // σ itself stays float64
        assert_eq!(s.sigma(3).unwrap(), 9.618250562522087);
    }

    #[test]
    fn fastwam_shifted_sigmas() {
        let s = FlowConfig::fastwam().schedule().unwrap();
        assert_eq!(s.num_stages(), 10);
        assert_eq!(format!("{:.6}", s.sigma(4).unwrap()), "0.882353");
        assert_eq!(format!("{:.6}", s.sigma(5).unwrap()), "0.833333");
        // the formula computed the official way: float32 u = 1 + (−0.1)·k, then 5u/(1 + 4u)
        let official = |k: f32| {
            let u = 1.0f32 + (-1.0f32 / 10.0) * k;
            5.0f32 * u / (1.0 + 4.0f32 * u)
        };
        assert_rel(s.sigma(4).unwrap(), f64::from(official(4.0)), 1e-12);
        // k = 5 is past the linspace halfway point: u = 0 − (−0.1)·5
        let u5 = 0.0f32 - (-1.0f32 / 10.0) * 5.0;
        assert_rel(s.sigma(5).unwrap(), f64::from(5.0f32 * u5 / (1.0 + 4.0 * u5)), 1e-12);
        assert_eq!(s.sigma(10).unwrap(), 0.0);
        assert_eq!(format!("{:.4}", s.time_input(4).unwrap()), "882.3529");
    }

    #[test]
    fn fastwam_bf16_table() {
        let cfg = FlowConfig::fastwam().with_precision(SchedulePrecision::Bf16Inputs);
        let (s, deltas) = cfg.build().unwrap();
        let t = [1000.0, 980.0, 952.0, 920.0, 884.0, 832.0, 768.0, 680.0, 556.0, 358.0];
        assert_eq!(s.time_inputs(), &t);
        let d = [
            -0.021729, -0.025879, -0.031250, -0.038818, -0.049072, -0.063965, -0.087402, -0.125977, -0.198242,
            -0.357422,
        ];
        for (got, want) in deltas.iter().zip(d) {
            assert_eq!(format!("{got:.6}"), format!("{want:.6}"));
        }
        // σ keeps its float32 value
        assert_eq!(format!("{:.6}", s.sigma(4).unwrap()), "0.882353");
    }

    #[test]
    fn motus_linspace() {
        let s = FlowConfig::motus().schedule().unwrap();
        assert_eq!(s.sigma(3).unwrap(), f64::from(0.7f32));
        assert_eq!(s.time_input(3).unwrap(), 700.0);
        let bf = FlowConfig::motus().with_precision(SchedulePrecision::Bf16Linspace).build().unwrap();
        let t = [
            1.0,
            0.8984375,
            0.80078125,
            0.69921875,
            0.6015625,
            0.5,
            0.400390625,
            0.30078125,
            0.2001953125,
            0.10009765625,
            0.0,
        ];
        assert_eq!(bf.0.sigmas(), &t);
        let t_scaled: Vec<f64> = (0..10).map(|k| 1000.0 - 100.0 * k as f64).collect();
        assert_eq!(bf.0.time_inputs(), t_scaled.as_slice());
        let dt = [
            -0.1015625,
            -0.09765625,
            -0.1015625,
            -0.09765625,
            -0.1015625,
            -0.099609375,
            -0.099609375,
            -0.1005859375,
            -0.10009765625,
            -0.10009765625,
        ];
        assert_eq!(bf.1, dt);
    }

    #[test]
    fn linspace_halves_like_torch() {
        // the second half counts back from the end: 0 − (−0.1)·4, not 1 + (−0.1)·6
        let u = torch_linspace(1.0f32, 0.0, 11, |i| i as f32);
        let step = -1.0f32 / 10.0;
        assert_eq!(u[6], 0.0 - step * 4.0);
        assert_ne!(u[6], 1.0 + step * 6.0);
        assert_eq!(u[3], 1.0 + step * 3.0);
        assert_eq!(u[3], 0.7);
        assert_eq!((u[0], u[10]), (1.0, 0.0));
    }

    #[test]
    fn invalid_configs_name_the_field() {
        let field = |r: Result<Schedule>| match r {
            Err(SolverError::InvalidConfig { field, .. }) => field,
            other => panic!("expected InvalidConfig, got {other:?}"),
        };
        let k = KarrasConfig::cosmos_libero();
        assert_eq!(field(KarrasConfig { num_stages: 1, ..k }.schedule()), "num_stages");
        assert_eq!(field(KarrasConfig { sigma_max: 3.0, ..k }.schedule()), "sigma_max");
        assert_eq!(field(KarrasConfig { sigma_min: 0.0, ..k }.schedule()), "sigma_min");
        assert_eq!(field(KarrasConfig { rho: f64::NAN, ..k }.schedule()), "rho");
        let bf = k.with_precision(SchedulePrecision::Bf16Linspace);
        assert_eq!(field(bf.schedule()), "precision");
        let f = FlowConfig::fastwam();
        assert_eq!(field(FlowConfig { num_steps: 0, ..f }.schedule()), "num_steps");
        assert_eq!(field(FlowConfig { shift: -1.0, ..f }.schedule()), "shift");
        let bf = f.with_precision(SchedulePrecision::Bf16Linspace);
        assert_eq!(field(bf.schedule()), "shift");
    }

    #[test]
    fn stage_lookup_out_of_range() {
        let s = FlowConfig::motus().schedule().unwrap();
        assert!(matches!(s.time_input(10), Err(SolverError::StageOutOfRange { stage: 10, limit: 10 })));
        assert!(matches!(s.sigma(11), Err(SolverError::StageOutOfRange { .. })));
    }
}
