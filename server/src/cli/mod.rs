//! Subcommands of the `colabsfm` binary.
//!
//! Exit codes: 0 success, 1 no transform found (or another runtime failure), 2 bad input
//! (unreadable or invalid map, bad arguments).

mod bench;
mod client;
mod codec;
mod dataset;
mod diagnose;
mod fleet;
mod graph;
mod register;
mod retrieval;
mod speed;

use std::path::Path;
use std::process::ExitCode;

use colabsfm_server::network;
use model::registration::method::Method;
use model::registration::pipeline::{RegisterError, Registrar};
use model::PointCloud;

#[derive(Debug, clap::Parser)]
#[command(
    name = "colabsfm",
    version,
    about = "Register SfM maps from geometry alone"
)]
pub struct Cli {
    /// Log filter (tracing EnvFilter syntax), e.g. "info" or "model=debug" [default: "info" for
    /// serve, "warn" otherwise].
    #[arg(long, global = true, env = "COLABSFM_LOG")]
    pub log: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Register SOURCE onto TARGET and print target_from_source.
    Register(register::RegisterArgs),
    /// Make registration pairs from reconstructions, or generate synthetic scenes.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Run a registration method over a pair folder and print IR / FMR / RR, or merge a fleet
    /// (`bench fleet`).
    Bench(Box<bench::BenchCli>),
    /// Time registration of two generated maps, stage by stage, against the FPFH baseline.
    Speed(speed::SpeedArgs),
    /// Run the map-merging server (gRPC + HTTP).
    Serve(colabsfm_server::serve::ServeArgs),
    /// Manage tenants and API keys of the server's store.
    Admin(colabsfm_server::admin::AdminArgs),
    /// Call a running server's REST API: upload, register, graph, export.
    Client(client::ClientArgs),
}

/// A failed command: message plus exit code.
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub message: String,
}

impl Failure {
    /// Bad input (exit 2).
    pub fn input(message: impl Into<String>) -> Self {
        Self {
            code: 2,
            message: message.into(),
        }
    }

    /// Runtime failure (exit 1).
    pub fn runtime(message: impl Into<String>) -> Self {
        Self {
            code: 1,
            message: message.into(),
        }
    }

    /// Preparation errors are the input's fault; "no transform" is exit 1.
    pub fn from_register(e: RegisterError) -> Self {
        match e {
            RegisterError::NoTransform(_) | RegisterError::Matcher(..) => {
                Self::runtime(e.to_string())
            }
            other => Self::input(other.to_string()),
        }
    }
}

/// Which learned model the CLI loads (`register`, `bench`).
#[derive(Debug, Clone, clap::Args)]
pub struct NetworkArgs {
    /// Network model: "bundled" (compiled in), "none", or a manifest `<name>.json` path.
    #[arg(long, default_value = "bundled")]
    pub model: String,
    /// ONNX Runtime threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

impl NetworkArgs {
    /// A registrar with this model (classical, with a warning, when it cannot be loaded).
    pub fn registrar(&self) -> Registrar {
        self.registrar_with_cache(model::registration::network::DEFAULT_ENCODER_CACHE)
    }

    /// The network matcher alone (an error when the model is "none" or cannot be loaded).
    pub fn matcher(&self) -> Result<model::registration::network::NetworkMatcher, String> {
        match network::load_matcher(&self.settings(0)) {
            Ok(Some(m)) => Ok(m),
            Ok(None) => Err("no network model is configured (--model none)".into()),
            Err(e) => Err(e.to_string()),
        }
    }

    /// [`NetworkArgs::registrar`] with `encoder_cache` cached encodings (0: none).
    pub fn registrar_with_cache(&self, encoder_cache: usize) -> Registrar {
        network::registrar(&self.settings(encoder_cache))
    }

    /// A registrar for runs of `method` only: ONNX Runtime is loaded only when that method
    /// (with `auto` resolved by the model's manifest) uses the network.
    pub fn registrar_for(&self, method: Method) -> Registrar {
        network::registrar_for(
            &self.settings(model::registration::network::DEFAULT_ENCODER_CACHE),
            method,
        )
    }

    fn settings(&self, encoder_cache: usize) -> network::NetworkSettings {
        let threads = self.threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
        network::NetworkSettings {
            source: network::ModelSource::parse(&self.model),
            threads: threads.max(1),
            encoder_cache,
            memory_arena: true,
        }
    }
}

/// Loads a map (COLMAP folder or .ply) as a descriptor-free cloud, as bad input on failure.
pub fn load_map(path: &Path) -> Result<PointCloud, Failure> {
    model::sfm::formats::load_cloud(path)
        .map_err(|e| Failure::input(format!("{}: {e}", path.display())))
}

fn init_tracing(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: log files and collectors get plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

pub fn main(cli: Cli) -> ExitCode {
    let default_log = if matches!(cli.command, Command::Serve(_)) {
        "info"
    } else {
        "warn"
    };
    init_tracing(cli.log.as_deref().unwrap_or(default_log));
    if !matches!(cli.command, Command::Serve(_)) {
        restore_sigpipe();
    }
    let result = match cli.command {
        Command::Register(args) => register::run(args),
        Command::Dataset(cmd) => dataset::run(cmd),
        Command::Bench(args) => bench::run(*args),
        Command::Speed(args) => speed::run(args),
        Command::Serve(args) => serve(args),
        Command::Admin(args) => admin(args),
        Command::Client(args) => client::run(args),
    };
    match result {
        Ok(code) => code,
        Err(f) => {
            eprintln!("error: {}", f.message);
            ExitCode::from(f.code)
        }
    }
}

/// One-shot commands end quietly when their output pipe closes (`colabsfm register … | head`)
/// instead of panicking in `println!`: the default SIGPIPE action, which the Rust runtime
/// replaces with "ignore". The server keeps ignoring it (socket errors are handled per
/// connection).
fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called once at start-up, before any thread is spawned; `signal` with SIG_DFL
    // only resets the disposition of SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn serve(args: colabsfm_server::serve::ServeArgs) -> Result<ExitCode, Failure> {
    let rt = tokio::runtime::Runtime::new()
        .map_err(|e| Failure::runtime(format!("cannot start the async runtime: {e}")))?;
    rt.block_on(colabsfm_server::serve::run(args))
        .map_err(|e| Failure::runtime(format!("{e:#}")))?;
    Ok(ExitCode::SUCCESS)
}

fn admin(args: colabsfm_server::admin::AdminArgs) -> Result<ExitCode, Failure> {
    let rt = tokio::runtime::Runtime::new()
        .map_err(|e| Failure::runtime(format!("cannot start the async runtime: {e}")))?;
    rt.block_on(colabsfm_server::admin::run(args))
        .map_err(|e| Failure::runtime(format!("{e:#}")))?;
    Ok(ExitCode::SUCCESS)
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{msg:>10} [{elapsed_precise}] {wide_bar} {pos}/{len} (eta {eta})",
    ) {
        bar.set_style(style);
    }
    bar.set_message(what.to_string());
    bar
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    use super::*;

    /// clap checks the declared arguments (ids named in `conflicts_with`, `requires`, …) only
    /// when the command is built; this builds every subcommand.
    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    #[test]
    fn later_upload_orders_cannot_write_order_zero_files() {
        let parse = |args: &[&str]| {
            Cli::try_parse_from(
                ["colabsfm", "bench", "fleet", "--fleet", "f"]
                    .iter()
                    .chain(args),
            )
        };
        assert!(parse(&["--first-seed", "1", "--seeds", "2"]).is_ok());
        assert!(parse(&["--edges-out", "e.jsonl"]).is_ok());
        let refused = parse(&["--first-seed", "1", "--edges-out", "e.jsonl"]).unwrap_err();
        assert_eq!(refused.kind(), clap::error::ErrorKind::ArgumentConflict);
    }
}
