use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = wamachine::cli::Cli::parse();
    match wamachine::cli::run(cli) {
        Ok(code) => code,
        Err(err) => {
            // One readable line: what failed, with its context chain.
            eprintln!("error: {}", format!("{err:#}").replace('\n', " "));
            std::process::ExitCode::FAILURE
        }
    }
}
