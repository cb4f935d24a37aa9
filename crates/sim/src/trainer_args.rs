//! The command line every trainer binary reads: `--flag VALUE` pairs out of the binary's own
//! flag list (a repeated flag keeps its last value), `--help` / `-h` anywhere a flag may stand,
//! the folder of `--out` and the training device of `--device cpu|cuda`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::Device;

/// What the command line asks for.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    Help,
    Train(TrainerArgs),
}

/// The flags given and their values.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrainerArgs {
    values: BTreeMap<String, String>,
}

/// Reads `args` (without the program name); `flags` are the flags the binary takes, each with
/// a value. The error names the unknown flag or the flag without a value.
pub fn parse(args: impl IntoIterator<Item = String>, flags: &[&str]) -> Result<Command, String> {
    let mut values = BTreeMap::new();
    let mut it = args.into_iter();
    while let Some(flag) = it.next() {
        if flag == "--help" || flag == "-h" {
            return Ok(Command::Help);
        }
        if !flags.contains(&flag.as_str()) {
            return Err(format!("unknown argument {flag} (see --help)"));
        }
        let value = it.next().ok_or_else(|| format!("{flag} needs a value"))?;
        values.insert(flag, value);
    }
    Ok(Command::Train(TrainerArgs { values }))
}

/// This process's command line ([`parse`]); `None` once `--help` has printed `usage`.
pub fn from_env(flags: &[&str], usage: &str) -> Result<Option<TrainerArgs>, String> {
    match parse(std::env::args().skip(1), flags)? {
        Command::Help => {
            println!("{usage}");
            Ok(None)
        }
        Command::Train(args) => Ok(Some(args)),
    }
}

impl TrainerArgs {
    /// The value of `flag`, if given.
    pub fn get(&self, flag: &str) -> Option<&str> {
        self.values.get(flag).map(String::as_str)
    }

    /// The value of `flag` as a path, if given.
    pub fn path(&self, flag: &str) -> Option<PathBuf> {
        self.get(flag).map(PathBuf::from)
    }

    /// `--out`, the folder to write (required).
    pub fn out(&self) -> Result<PathBuf, String> {
        self.path("--out").ok_or_else(|| "--out DIR is required".to_string())
    }

    /// `--device`: `cpu` (the default) or `cuda` (ordinal 0; needs the `cuda` feature).
    pub fn device(&self) -> Result<Device, String> {
        match self.get("--device").unwrap_or("cpu") {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Device::new_cuda(0).map_err(|e| format!("--device cuda: {e}")),
            other => Err(format!("unknown device {other}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(line: &str) -> Result<Command, String> {
        parse(line.split_whitespace().map(String::from), &["--out", "--train", "--device"])
    }

    #[test]
    fn flags_values_and_help() {
        let Command::Train(args) = run("--out a --train {} --out b").unwrap() else { panic!("not a run") };
        assert_eq!((args.get("--out"), args.get("--train"), args.get("--init")), (Some("b"), Some("{}"), None));
        assert_eq!((args.path("--out"), args.out()), (Some(PathBuf::from("b")), Ok(PathBuf::from("b"))));
        assert!(matches!(args.device(), Ok(Device::Cpu)));
        assert_eq!(run("--out a -h").unwrap(), Command::Help);
        assert_eq!(run("--help").unwrap(), Command::Help);
    }

    #[test]
    fn errors_name_the_flag() {
        assert_eq!(run("--spec {}").unwrap_err(), "unknown argument --spec (see --help)");
        assert_eq!(run("--out").unwrap_err(), "--out needs a value");
        let Command::Train(args) = run("--train {}").unwrap() else { panic!("not a run") };
        assert_eq!(args.out().unwrap_err(), "--out DIR is required");
        let Command::Train(args) = run("--device tpu").unwrap() else { panic!("not a run") };
        assert_eq!(args.device().unwrap_err(), "unknown device tpu");
    }
}
