//! `scvd demo` (scaffold: replaced by the real implementation).

/// Arguments of `scvd demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    #[command(flatten)]
    pub rerun: crate::telemetry::RerunArgs,
}

/// Runs `scvd demo`.
pub fn run(_args: DemoArgs) -> anyhow::Result<()> {
    anyhow::bail!("scvd demo is not built yet")
}
