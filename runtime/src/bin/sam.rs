//! The `sam` command line. Errors print one line and exit non-zero.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sam_spec::Spec;

#[derive(Parser)]
#[command(name = "sam", version, about = "SAM: structured attention-based image matcher")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Model specs.
    Spec {
        #[command(subcommand)]
        command: SpecCommand,
    },
}

#[derive(Subcommand)]
enum SpecCommand {
    /// Validate a spec and print its stages, token sizes and parameter count.
    Check {
        /// A spec file, or the name of a shipped spec (`sam`, `sam-tiny`).
        spec: String,
    },
}

fn load_spec(arg: &str) -> Result<Spec, String> {
    let path = PathBuf::from(arg);
    if path.exists() || arg.ends_with(".toml") {
        Spec::load(&path).map_err(|e| format!("{}: {e}", path.display()))
    } else {
        Spec::shipped(arg).map_err(|e| e.to_string())
    }
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Spec { command: SpecCommand::Check { spec } } => {
            let spec = load_spec(&spec)?;
            print!("{}", spec.summary());
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", e.replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}
