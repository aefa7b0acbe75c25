//! Zenoh plumbing shared by the AVERY processes: loading the `router-config/` files and the
//! configurations for one machine (loopback, no scouting).

use std::path::{Path, PathBuf};

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Zenoh refused the configuration.
    #[error("zenoh configuration {path}: {message}")]
    Config {
        /// The file (or `<built-in>`).
        path: PathBuf,
        /// Zenoh's message.
        message: String,
    },
}

/// The `router-config/` folder of this repository.
pub fn router_config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("router-config")
}

/// Loads a zenoh JSON5 configuration file.
pub fn load_config(path: &Path) -> Result<zenoh::Config, Error> {
    zenoh::Config::from_file(path).map_err(|e| Error::Config { path: path.to_path_buf(), message: e.to_string() })
}
