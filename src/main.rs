use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = match wamachine::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(err) if !err.use_stderr() => {
            // --help, --version
            let _ = err.print();
            return std::process::ExitCode::SUCCESS;
        }
        Err(err) if err.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = err.print();
            return std::process::ExitCode::from(2);
        }
        Err(err) => {
            eprintln!("{}", wamachine::cli::one_line_usage_error(&err));
            return std::process::ExitCode::from(2);
        }
    };
    match wamachine::cli::run(cli) {
        Ok(code) => code,
        Err(err) => {
            // One readable line: what failed, with its context chain.
            eprintln!("error: {}", format!("{err:#}").replace('\n', " "));
            std::process::ExitCode::FAILURE
        }
    }
}
