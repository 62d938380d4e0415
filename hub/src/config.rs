//! The hub's settings: where its data lives, how it joins the fleet's Zenoh network, and each
//! service's section. The `rr-hub serve` flags fill it today; a `hub.toml` will deserialize
//! into the same struct.

use std::path::PathBuf;

use edge::config::{ZenohMode, ZenohSection};
use serde::Deserialize;

use crate::ingest::{IngestConfig, IngestError};

/// The default listening endpoint: localhost only, so a hub started without flags exposes
/// nothing; a deployment names its interfaces.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// Settings of a hub.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HubConfig {
    /// The data directory (the store; see [`crate::store`]).
    pub data_dir: PathBuf,
    /// The hub's Zenoh session (the same `[zenoh]` section as the edge agent's).
    #[serde(default = "default_zenoh")]
    pub zenoh: ZenohSection,
    /// The segment ingest.
    #[serde(default)]
    pub ingest: IngestConfig,
}

fn default_zenoh() -> ZenohSection {
    ZenohSection {
        mode: ZenohMode::Peer,
        connect: Vec::new(),
        listen: vec![DEFAULT_LISTEN.to_string()],
        multicast_scouting: false,
        config_file: None,
    }
}

impl HubConfig {
    /// A hub on `data_dir` with the defaults: peer mode listening on [`DEFAULT_LISTEN`],
    /// multicast scouting off, the default [`IngestConfig`].
    pub fn new(data_dir: impl Into<PathBuf>) -> Self {
        Self {
            data_dir: data_dir.into(),
            zenoh: default_zenoh(),
            ingest: IngestConfig::default(),
        }
    }

    /// Checks the settings; the error names the field.
    pub fn validate(&self) -> Result<(), IngestError> {
        if self.zenoh.config_file.is_none()
            && self.zenoh.mode == ZenohMode::Peer
            && self.zenoh.listen.is_empty()
            && self.zenoh.connect.is_empty()
        {
            return Err(IngestError::Config(
                "zenoh: a peer hub needs at least one listen or connect endpoint (edges connect \
                 to it)"
                    .into(),
            ));
        }
        self.ingest.validate()
    }

    /// The Zenoh configuration of [`Self::zenoh`].
    pub fn zenoh_config(&self) -> Result<zenoh::Config, IngestError> {
        edge::transport::zenoh_config(&self.zenoh).map_err(|e| IngestError::Config(e.to_string()))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn defaults_listen_on_localhost_in_peer_mode_without_multicast() {
        let c = HubConfig::new("/tmp/hub");
        c.validate().unwrap();
        assert_eq!(c.zenoh.listen, vec!["tcp/127.0.0.1:7447".to_string()]);
        let json = format!("{}", c.zenoh_config().unwrap());
        assert!(
            json.contains("\"peer\"") && json.contains("tcp/127.0.0.1:7447"),
            "{json}"
        );
        let none = HubConfig {
            zenoh: ZenohSection {
                listen: vec![],
                ..c.zenoh.clone()
            },
            ..c
        };
        assert!(none.validate().unwrap_err().to_string().contains("listen"));
    }
}
