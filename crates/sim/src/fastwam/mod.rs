//! A small Fast-WAM-IDM trained on the reacher task: the real architecture
//! (`wamachine-fastwam`: video DiT + action DiT coupled through the t = 0 prefill K/V, 10 + 1 + 10
//! IDM inference, shifted flow Euler) at the real depth (30 + 30 blocks) and small widths, trained
//! by our own candle code, run on the road like every model: its image code is the block-DCT
//! pixel code of the two cameras side by side (`[primary | wrist]`, as Fast-WAM concatenates
//! its cameras before the VAE), its text the goal's one-hot context ([`crate::tiny::GoalText`]).
//!
//! **Layout** (the reacher analogue of Fast-WAM's 32-action chunk, 10 executed, a video frame
//! every 4 control steps): the model predicts **16 actions** per replan, the task executes the
//! first **8** (`TaskConfig::chunk`, as for the tiny model; the TR action shift is 8), and the
//! video has a latent frame at control steps **0, 4, 8, 12, 16** after the observation (frame 0
//! = the clean observation latent, reset after every step as `idm::FirstFrameReset` does). The
//! next observation comes after 8 actions: ψ is latent frame 2 (step 8), exactly.
//! Demonstrations are the expert acting closed loop (8-step chunks); a clip is what it did over
//! the next 16 steps ([`crate::clips`]).
//!
//! - [`FastWamSpec`]: the size and layout → the `wamachine_fastwam::Config`;
//! - [`train`]: flow matching of the video and of the actions given the clean video's prefill;
//! - [`model`]: the model folder as a [`wamachine_policy::WamPolicy`];
//! - [`profile`]: its WAMachine profile `fastwam.toml` (Fast-WAM's, the split scaled to L);
//! - its [`TrainerSpec`]: the model as the binary `train-fastwam` trains it ([`crate::trainer`]).

pub mod model;
pub mod profile;
pub mod spec;
pub mod train;

pub use model::{FastWamFile, FastWamModel};
pub use profile::profile_toml;
pub use spec::FastWamSpec;
pub use train::{train, TrainConfig, TrainReport};

use candle_core::Device;
use candle_nn::VarMap;
use wamachine_policy::dct::LatentStats;

use crate::clip_training::{LossPoint, RunReport};
use crate::config::TaskConfig;
use crate::tiny::train::TrainError;
use crate::trainer::TrainerSpec;

impl TrainerSpec for FastWamSpec {
    const ID: &'static str = "fastwam";
    const NAME: &'static str = "FastWamSpec";
    type Recipe = TrainConfig;
    type Report = TrainReport;
    type File = FastWamFile;

    fn shipped_recipe() -> TrainConfig {
        TrainConfig::shipped()
    }

    fn size_label(&self) -> String {
        format!("V{}-A{}-L{}", self.video_dim, self.action_width, self.num_layers)
    }

    fn profile_toml(&self, task: &TaskConfig) -> Result<String, String> {
        profile_toml(self, task)
    }

    fn train(
        &self,
        task: &TaskConfig,
        recipe: &TrainConfig,
        device: &Device,
        progress: impl FnMut(&LossPoint),
    ) -> Result<(VarMap, TrainReport), TrainError> {
        train(task, self, recipe, device, progress).map(|(model, report)| (model.varmap, report))
    }

    fn run(report: &TrainReport) -> &RunReport {
        &report.run
    }

    fn file(self, task: TaskConfig, stats: LatentStats) -> FastWamFile {
        FastWamFile { task, fastwam: self, stats }
    }

    fn of_file(file: FastWamFile) -> Self {
        file.fastwam
    }
}
