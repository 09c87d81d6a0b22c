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
    // SAFETY: the first statement of main; no other thread exists yet.
    unsafe { cli::threads::pin() };
    let args = Cli::parse();
    match cli::run(args.command, args.quiet) {
        Ok(()) => ExitCode::SUCCESS,
        // Whoever read the output has stopped reading: nothing more to say.
        Err(e) if is_closed_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn is_closed_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
