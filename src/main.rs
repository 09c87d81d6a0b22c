//! The `kubm` binary: parses the command line, runs the command, and prints
//! the error if there is one. Every command lives in `cli/`.

use std::process::ExitCode;

use clap::Parser;

mod cli;

#[derive(Parser)]
#[command(name = "kubm", version, about = "Koopman Unified Behavioral Models for dexterous manipulation", long_about = None)]
struct Cli {
    /// Print only errors.
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: cli::Command,
}

fn main() -> ExitCode {
    let args = Cli::parse();
    match cli::run(args.command, args.quiet) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
