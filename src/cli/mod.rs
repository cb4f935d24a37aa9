//! The `wamachine` command line.

mod verify;

use clap::{Parser, Subcommand, ValueEnum};
use std::process::ExitCode;

/// wamachine — stateful inference runtime for World Action Models.
#[derive(Debug, Parser)]
#[command(name = "wamachine", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Check a model against golden vectors of the official code (one row per golden tensor).
    Verify(verify::VerifyArgs),
}

/// The models wamachine knows (ids used everywhere: CLI, `models/<id>.toml`, JSON).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModelId {
    Cosmos,
    Fastwam,
    Motus,
}

impl ModelId {
    pub fn as_str(&self) -> &'static str {
        match self {
            ModelId::Cosmos => "cosmos",
            ModelId::Fastwam => "fastwam",
            ModelId::Motus => "motus",
        }
    }
}

/// Runs a parsed command; `Ok(code)` is the process exit status.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Verify(args) => verify::run(args),
    }
}
