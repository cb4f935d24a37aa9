//! The tiny model's closed-loop task: a procedurally generated planar **moving-target
//! reacher** with rendered RGB observations.
//!
//! A white agent disk and three coloured target disks (red, green, blue) live in the arena
//! [−1, 1]², seen by a third-person camera of the whole arena and an agent-centred ("wrist")
//! camera with a 2× zoom (both small RGB images). The instruction names one colour; the episode succeeds when the agent stays
//! within `success_radius` of that target for `hold_steps` consecutive control steps before
//! `max_steps`. The policy sees the two images, the agent's own state
//! (position, velocity — never the targets) and the instruction (a fixed one-hot "text
//! embedding", [`Goal::context`]); it acts in chunks of `chunk` velocity commands executed
//! open-loop, as Cosmos Policy does on LIBERO.
//!
//! Why the task needs closed-loop feedback: the targets keep moving along paths that turn at
//! random (hidden per-step draws), so no single frame predicts where the target will be, and a
//! hidden slowly turning drift ("wind") pushes the agent, so dead reckoning drifts off. Where
//! the targets are is only visible in the image. All dynamics are smooth (velocity lag,
//! constant-speed targets with small heading changes, anti-aliased rendering), so consecutive
//! observations are continuous, as in LIBERO. Everything is deterministic given the episode
//! seed ([`EpisodeSpec`]), and the hidden draws do not depend on the actions, so every policy
//! meets the same world on the same seed.
//!
//! - [`world`]: goals, seeds and splits, the world state, dynamics and observations;
//! - [`render`]: the anti-aliased renderer and [`Frame`];
//! - [`controller`]: the [`Expert`], the [`RandomController`] and [`OpenLoop`] baselines, a road
//!   policy as a controller, and the closed-loop rollout of a controller ([`rollout`],
//!   [`evaluate`]);
//! - [`env`]: the task as the road's `Environment` ([`SimEnv`]): raw frames and state in,
//!   action chunks out;
//! - [`demo`]: demonstrations in the Cosmos training layout (observation, action chunk,
//!   future observation, value);
//! - [`paired`]: two policies' successes on the same episodes compared (McNemar, success ratio);
//! - [`tiny`]: the tiny Cosmos-Policy-architecture model trained on the task (training, the
//!   model folder as a road policy, evaluation per mode);
//! - [`clips`]: demonstrations as clips of actions and video frames, the training data of the
//!   video-and-action models;
//! - [`clip_training`]: what the trainings of the video-and-action models on clips share (a
//!   step's draws, the two losses and their curve, the run report);
//! - [`folder`]: a trained model's folder (`config.json`, weights, training log);
//! - [`fastwam`]: a small Fast-WAM-IDM trained on the task (training, the model folder);
//! - [`motus`]: a small Motus trained on the task (training, the model folder);
//! - [`training`]: the optimisation pieces the trainers share;
//! - [`trainer`]: the driver of the video-and-action models' trainer binaries;
//! - [`trainer_args`]: the command line of the trainer binaries.

pub mod clip_training;
pub mod clips;
pub mod config;
pub mod controller;
pub mod demo;
pub mod env;
pub mod fastwam;
pub mod folder;
pub mod motus;
pub mod paired;
pub mod render;
pub mod tiny;
pub mod trainer;
pub mod trainer_args;
pub mod training;
pub mod world;

pub use config::{ConfigError, Range, TaskConfig};
pub use controller::{
    evaluate, rollout, Controller, ControllerError, EpisodeOutcome, Evaluation, Expert, OpenLoop, PolicyController,
    RandomController, SimError,
};
pub use demo::{demonstrate, demonstrations, DemoConfig, Sample};
pub use env::{raw_observation, SimEnv};
pub use folder::ModelFolder;
pub use render::{render, Disk, Frame, View};
pub use world::{
    Action, EpisodeSpec, Goal, Split, StepOutcome, TaskObservation, World, ACTION_DIM, CONTEXT_DIM, CONTEXT_TOKENS,
    NUM_GOALS, PROPRIO_DIM,
};
