//! `scvd infer` (scaffold: replaced by the real implementation).

/// Arguments of `scvd infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {
    #[command(flatten)]
    pub rerun: crate::telemetry::RerunArgs,
}

/// Runs `scvd infer`.
pub fn run(_args: InferArgs) -> anyhow::Result<()> {
    anyhow::bail!("scvd infer is not built yet")
}
