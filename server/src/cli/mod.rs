//! Subcommands of the `colabsfm` binary. (in progress)

use std::process::ExitCode;

#[derive(Debug, clap::Parser)]
#[command(name = "colabsfm", version, about = "Register SfM maps from geometry alone")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Run the map-merging server (gRPC + HTTP).
    Serve(colabsfm_server::serve::ServeArgs),
}

pub fn main(cli: Cli) -> ExitCode {
    match cli.command {
        Command::Serve(args) => {
            let rt = match tokio::runtime::Runtime::new() {
                Ok(rt) => rt,
                Err(e) => {
                    eprintln!("error: cannot start the async runtime: {e}");
                    return ExitCode::from(1);
                }
            };
            match rt.block_on(colabsfm_server::serve::run(args)) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e:#}");
                    ExitCode::from(1)
                }
            }
        }
    }
}
