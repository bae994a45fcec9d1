//! Rerun logging (scaffold: replaced by the real implementation).

/// Where the daemon streams to Rerun.
#[derive(Debug, clap::Args)]
pub struct RerunArgs {
    /// off | spawn | connect URL | serve PORT | save FILE
    #[arg(long, default_value = "off")]
    pub rerun: String,
    /// Log the network internals every N frames.
    #[arg(long, default_value_t = 10)]
    pub rerun_internals_every: u32,
}
