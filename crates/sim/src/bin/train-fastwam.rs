//! Trains the reacher Fast-WAM model (crates/sim/src/fastwam): `OUT/weights.safetensors` (official
//! Fast-WAM key names), `OUT/config.json`, `OUT/train.json` and the profile `OUT/fastwam.toml`.
//!
//! `train-fastwam --out DIR [--init PREV] [--train JSON] [--spec JSON] [--device cpu|cuda]`, the
//! driver of [`wamachine_sim::trainer`] over `FastWamSpec` (`TrainConfig::shipped()` and
//! `FastWamSpec::shipped()` under the JSON overrides).

fn main() -> anyhow::Result<()> {
    wamachine_sim::trainer::main::<wamachine_sim::fastwam::FastWamSpec>()
}
