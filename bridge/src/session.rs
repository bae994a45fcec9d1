//! The Zenoh session of the bridge. Without a configuration file it is configured as
//! rmw_zenoh_cpp configures a ROS 2 process: a peer that connects to the Zenoh router at
//! `tcp/localhost:7447`, multicast scouting off, gossip scouting on; the router may be absent
//! at start and may go away: Zenoh retries the connection in the background for ever.

use std::path::PathBuf;

use thiserror::Error;
use zenoh::Wait;

/// How to open the session.
#[derive(Debug, Clone, Default)]
pub struct SessionOptions {
    /// A Zenoh configuration file (JSON5); else `$ZENOH_SESSION_CONFIG_URI`; else
    /// rmw_zenoh_cpp's defaults.
    pub config_file: Option<PathBuf>,
    /// `peer`, `client` or `router`; None: the file's, else `peer`.
    pub mode: Option<String>,
    /// Endpoints to connect to (replacing the file's); empty: keep them.
    pub connect: Vec<String>,
    /// Endpoints to listen on (replacing the file's); empty: keep them.
    pub listen: Vec<String>,
}

/// A session that could not be opened.
#[derive(Debug, Error)]
pub enum SessionError {
    /// The configuration file could not be read.
    #[error("the Zenoh configuration {path} could not be read: {details}")]
    Config {
        /// The file.
        path: String,
        /// Zenoh's error.
        details: String,
    },
    /// An option was refused.
    #[error("the Zenoh option {key} = {value} was refused: {details}")]
    Option {
        /// The configuration key.
        key: String,
        /// Its value.
        value: String,
        /// Zenoh's error.
        details: String,
    },
    /// Zenoh could not open the session.
    #[error("the Zenoh session could not be opened: {0}")]
    Open(String),
}

fn set(config: &mut zenoh::Config, key: &str, value: String) -> Result<(), SessionError> {
    config
        .insert_json5(key, &value)
        .map_err(|e| SessionError::Option {
            key: key.into(),
            value,
            details: e.to_string(),
        })
}

fn endpoints(list: &[String]) -> String {
    let quoted: Vec<String> = list.iter().map(|e| format!("{e:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// The configuration `options` describe.
pub fn config(options: &SessionOptions) -> Result<zenoh::Config, SessionError> {
    let file = options.config_file.clone().or_else(|| {
        std::env::var_os("ZENOH_SESSION_CONFIG_URI")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    });
    let mut config = match &file {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| SessionError::Config {
            path: path.display().to_string(),
            details: e.to_string(),
        })?,
        None => {
            let mut c = zenoh::Config::default();
            set(&mut c, "mode", "\"peer\"".into())?;
            set(
                &mut c,
                "connect/endpoints",
                endpoints(&["tcp/localhost:7447".into()]),
            )?;
            set(
                &mut c,
                "listen/endpoints",
                endpoints(&["tcp/localhost:0".into()]),
            )?;
            set(&mut c, "scouting/multicast/enabled", "false".into())?;
            set(&mut c, "scouting/gossip/enabled", "true".into())?;
            c
        }
    };
    if let Some(mode) = &options.mode {
        set(&mut config, "mode", format!("{mode:?}"))?;
    }
    if !options.connect.is_empty() {
        set(
            &mut config,
            "connect/endpoints",
            endpoints(&options.connect),
        )?;
    }
    if !options.listen.is_empty() {
        set(&mut config, "listen/endpoints", endpoints(&options.listen))?;
    }
    // Start without the peers and routers named, and keep trying to reach them (the defaults
    // of a peer; a client gives up at once otherwise).
    set(&mut config, "connect/timeout_ms", "0".into())?;
    set(&mut config, "connect/exit_on_failure", "false".into())?;
    set(
        &mut config,
        "connect/retry",
        "{period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2}".into(),
    )?;
    Ok(config)
}

/// Opens the session.
pub fn open(options: &SessionOptions) -> Result<zenoh::Session, SessionError> {
    zenoh::open(config(options)?)
        .wait()
        .map_err(|e| SessionError::Open(e.to_string()))
}
