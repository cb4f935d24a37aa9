//! Trains the reacher Motus model (crates/sim/src/motus): `OUT/weights.safetensors` (official
//! Motus denoiser key names, no VLM part), `OUT/config.json`, `OUT/train.json` and the profile
//! `OUT/motus.toml`.
//!
//! `train-motus --out DIR [--init PREV] [--train JSON] [--spec JSON] [--device cpu|cuda]`, the
//! driver of [`wamachine_sim::trainer`] over `MotusSpec` (`TrainConfig::shipped()` and
//! `MotusSpec::shipped()` under the JSON overrides).

fn main() -> anyhow::Result<()> {
    wamachine_sim::trainer::main::<wamachine_sim::motus::MotusSpec>()
}
