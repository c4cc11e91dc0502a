//! `colabsfm`: command-line entry point (register, dataset, bench, serve, admin).

mod cli;

use clap::Parser;

fn main() -> std::process::ExitCode {
    cli::main(cli::Cli::parse())
}
