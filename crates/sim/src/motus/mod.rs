//! A small Motus trained on the reacher task: the real architecture (`wamachine-motus`: the
//! Wan2.2-style video expert, the action expert and the understanding expert in coupled layer
//! groups with one joint self-attention, 10-step plain flow Euler with the frame-0 reset) at the
//! real depth (30 groups) and small widths, trained by our own candle code with Motus's joint
//! flow matching, run on the road like every model: its image code is the block-DCT pixel code
//! of the two cameras side by side (`[primary | wrist]`, as Motus composites its cameras into one
//! image), its text the goal's one-hot context ([`crate::tiny::GoalText`], standing in for umT5),
//! and its VLM features a frozen, untrained projection of that text and of the observation's
//! image code ([`wamachine_policy::LatentVlm`], standing in for Qwen3-VL).
//!
//! **Layout** (as the reacher Fast-WAM's, [`crate::fastwam`]): the model predicts **16
//! actions** per replan (Motus's chunk), the task executes the first **8** (`TaskConfig::chunk`;
//! the TR action shift is 8, where RoboTwin executes all 16), and the video has a latent frame at
//! control steps **0, 4, 8, 12, 16** after the observation (frame 0 = the clean observation
//! latent c0, reset after every step). The next observation comes after 8 actions: ψ is latent
//! frame 2 (step 8), exactly. Demonstrations and clips are [`crate::clips`]'.
//!
//! - [`MotusSpec`]: the size and layout → the `wamachine_motus::Config`, and the VLM stand-in;
//! - [`train`]: Motus's joint flow matching of video and actions;
//! - [`model`]: the model folder as a [`wamachine_policy::WamPolicy`];
//! - [`profile`]: its WAMachine profile `motus.toml` (Motus's, the split scaled to L);
//! - its [`TrainerSpec`]: the model as the binary `train-motus` trains it ([`crate::trainer`]).

pub mod model;
pub mod profile;
pub mod spec;
pub mod train;

pub use model::{MotusFile, MotusModel};
pub use profile::profile_toml;
pub use spec::MotusSpec;
pub use train::{train, TrainConfig, TrainReport};

use candle_core::Device;
use candle_nn::VarMap;
use wamachine_policy::dct::LatentStats;

use crate::clip_training::{LossPoint, RunReport};
use crate::config::TaskConfig;
use crate::tiny::train::TrainError;
use crate::trainer::TrainerSpec;

impl TrainerSpec for MotusSpec {
    const ID: &'static str = "motus";
    const NAME: &'static str = "MotusSpec";
    type Recipe = TrainConfig;
    type Report = TrainReport;
    type File = MotusFile;

    fn shipped_recipe() -> TrainConfig {
        TrainConfig::shipped()
    }

    fn size_label(&self) -> String {
        format!("V{}-A{}-U{}-L{}", self.video_dim, self.action_width, self.und_width, self.num_layers)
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

    fn file(self, task: TaskConfig, stats: LatentStats) -> MotusFile {
        MotusFile { task, motus: self, stats }
    }

    fn of_file(file: MotusFile) -> Self {
        file.motus
    }
}
