//! `colabsfm serve` (in progress).

/// Command-line arguments of `colabsfm serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {}

/// Runs the server until shutdown.
pub async fn run(_args: ServeArgs) -> anyhow::Result<()> {
    anyhow::bail!("the server is not built yet")
}
