//! The native sampler (spec §5): the crate-`solver` RES 2ab multistep on the Karras schedule,
//! driven by the [`Denoiser`], plus the official initial noise.
//!
//! A native replan is `x_0 = σ_max·ε`, then one denoiser call per stage at the float32 view of
//! the float64 state and σ_k as float32; the x0 of the last (clean) call is the sample.

use candle_core::{DType, Device, Shape, Tensor};
use wamachine_core::SplitDit;
use wamachine_solver::{ResMultistep, Result, Solver, SolverState};

use crate::config::SamplerConfig;
use crate::denoiser::{Denoiser, DenoiserCondition, NoisyLatent};

/// The solver of a sampler config.
pub fn solver(cfg: &SamplerConfig) -> Result<ResMultistep> {
    ResMultistep::new(cfg.karras())
}

/// The denoiser input at a state's stage: the solver's float32 view of the latent and σ_stage.
pub fn noisy_at(solver: &impl Solver, state: &SolverState) -> Result<NoisyLatent> {
    let sigma = solver.schedule().sigma(state.stage())?;
    Ok(NoisyLatent::new(solver.model_input(state)?, sigma)?)
}

/// One denoiser call of a trajectory, as seen by [`run`]'s observer.
#[derive(Clone, Debug)]
pub struct Call {
    pub stage: usize,
    pub input: NoisyLatent,
    pub x0: Tensor,
}

/// Steps `state` to the end of the schedule, one monolithic denoiser call per stage;
/// `observe` sees every call before its update.
pub fn run(
    denoiser: &Denoiser,
    cond: &DenoiserCondition,
    solver: &impl Solver,
    mut state: SolverState,
    mut observe: impl FnMut(&Call),
) -> Result<SolverState> {
    while !solver.is_done(&state) {
        let input = noisy_at(solver, &state)?;
        let x0 = denoiser.forward(&input, cond)?;
        let call = Call { stage: state.stage(), input, x0 };
        observe(&call);
        state = solver.step(&state, &call.x0)?;
    }
    Ok(state)
}

/// A native replan from the initial noise `ε` (`x_0 = σ_0·ε`, σ_0 = σ_max): the f32 sample
/// `[B, C, T, H, W]`.
pub fn sample(denoiser: &Denoiser, cond: &DenoiserCondition, solver: &impl Solver, eps: &Tensor) -> Result<Tensor> {
    let start = solver.start(&eps.affine(solver.schedule().sigma(0)?, 0.0)?, 0)?;
    let done = run(denoiser, cond, solver, start, |_| ())?;
    Ok(solver.sample(&done)?.to_dtype(DType::F32)?)
}

/// The official architecture-invariant noise: numpy `RandomState(seed).standard_normal(shape)`
/// cast to float32 (MT19937 with `init_genrand` seeding, 53-bit doubles, the legacy polar
/// Gaussian that returns `f·x2` and keeps `f·x1` for the next draw), filled in row-major order.
pub fn official_noise(seed: u32, shape: impl Into<Shape>, device: &Device) -> candle_core::Result<Tensor> {
    let shape = shape.into();
    let mut gauss = LegacyGauss { rng: Mt19937::new(seed), cached: None };
    let values: Vec<f32> = (0..shape.elem_count()).map(|_| gauss.next() as f32).collect();
    Tensor::from_vec(values, shape, device)
}

/// The 32-bit Mersenne Twister (Matsumoto & Nishimura), numpy's `RandomState` bit generator.
struct Mt19937 {
    state: [u32; 624],
    index: usize,
}

impl Mt19937 {
    fn new(seed: u32) -> Self {
        let mut state = [0u32; 624];
        state[0] = seed;
        for i in 1..624 {
            state[i] = 1_812_433_253u32.wrapping_mul(state[i - 1] ^ (state[i - 1] >> 30)).wrapping_add(i as u32);
        }
        Self { state, index: 624 }
    }

    fn next_u32(&mut self) -> u32 {
        if self.index >= 624 {
            for i in 0..624 {
                let y = (self.state[i] & 0x8000_0000) | (self.state[(i + 1) % 624] & 0x7fff_ffff);
                let mut v = self.state[(i + 397) % 624] ^ (y >> 1);
                if y & 1 != 0 {
                    v ^= 0x9908_b0df;
                }
                self.state[i] = v;
            }
            self.index = 0;
        }
        let mut y = self.state[self.index];
        self.index += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// Uniform in [0, 1) with 53 random bits: `(a·2²⁶ + b)/2⁵³`, a = 27 bits, b = 26 bits.
    fn next_f64(&mut self) -> f64 {
        let a = f64::from(self.next_u32() >> 5);
        let b = f64::from(self.next_u32() >> 6);
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }
}

/// numpy's `legacy_gauss` (Marsaglia polar method with one cached value).
struct LegacyGauss {
    rng: Mt19937,
    cached: Option<f64>,
}

impl LegacyGauss {
    fn next(&mut self) -> f64 {
        if let Some(g) = self.cached.take() {
            return g;
        }
        loop {
            let x1 = 2.0 * self.rng.next_f64() - 1.0;
            let x2 = 2.0 * self.rng.next_f64() - 1.0;
            let r2 = x1 * x1 + x2 * x2;
            if r2 < 1.0 && r2 != 0.0 {
                let f = (-2.0 * r2.ln() / r2).sqrt();
                self.cached = Some(f * x1);
                return f * x2;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mersenne_twister_reference_outputs() {
        // the reference implementation's first outputs for init_genrand(5489)
        let mut mt = Mt19937::new(5489);
        let first: Vec<u32> = (0..3).map(|_| mt.next_u32()).collect();
        assert_eq!(first, vec![3_499_211_612, 581_869_302, 3_890_346_734]);
        // the 10000th output of the default-seeded generator (C++ std::mt19937 requirement)
        let mut mt = Mt19937::new(5489);
        let v = (0..10_000).map(|_| mt.next_u32()).last().unwrap();
        assert_eq!(v, 4_123_659_995);
    }
}
