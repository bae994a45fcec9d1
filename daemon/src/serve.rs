//! `scvd serve` (scaffold: replaced by the real implementation).

/// Arguments of `scvd serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub rerun: crate::telemetry::RerunArgs,
}

/// Runs `scvd serve`.
pub fn run(_args: ServeArgs) -> anyhow::Result<()> {
    anyhow::bail!("scvd serve is not built yet")
}
