//! The hub's settings: where its data lives, how it joins the fleet's Zenoh network, and each
//! service's section. `rr-hub serve --config hub.toml` reads them (see `deploy/hub.toml`, which
//! lists every field with its default); the command's flags override the file.

use std::path::{Path, PathBuf};

use edge::config::{ZenohMode, ZenohSection};
use serde::Deserialize;

use crate::flywheel::TrainingConfig;
use crate::gate::GateConfig;
use crate::ingest::{IngestConfig, IngestError};
use crate::labels::LabelConfig;
use crate::rollout::RolloutConfig;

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
    /// Labels and snapshot cutting.
    #[serde(default)]
    pub labels: LabelConfig,
    /// The training jobs.
    #[serde(default)]
    pub training: TrainingConfig,
    /// Where the training jobs run.
    #[serde(default)]
    pub executor: ExecutorSection,
    /// The validation gate.
    #[serde(default)]
    pub gate: GateConfig,
    /// The model registry.
    #[serde(default)]
    pub registry: RegistrySection,
    /// The rollout of validated versions to the vehicle groups.
    #[serde(default)]
    pub rollout: RolloutConfig,
    /// Whether the flywheel (labels, training, gate) runs beside the ingest.
    #[serde(default = "default_true")]
    pub flywheel: bool,
}

fn default_true() -> bool {
    true
}

/// `[executor]`: where training jobs run.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum ExecutorSection {
    /// `rr-train` as a child process of the hub (the default).
    Local {
        /// The `rr-train` binary (default: beside `rr-hub`).
        #[serde(default)]
        rr_train: Option<PathBuf>,
    },
    /// A Kubernetes Job per attempt, through the API server (`deploy/kubernetes/`).
    Kubernetes {
        /// The API server (default: in-cluster, from the service account).
        #[serde(default)]
        api_server: Option<String>,
        /// Namespace (default: the service account's).
        #[serde(default)]
        namespace: Option<String>,
        /// Bearer token file (default: the service account's).
        #[serde(default)]
        token_file: Option<PathBuf>,
        /// CA of the API server (default: the service account's `ca.crt`).
        #[serde(default)]
        ca_file: Option<PathBuf>,
        /// The `rr-train` image.
        image: String,
        /// The Job template.
        #[serde(default = "default_template")]
        template: PathBuf,
        /// The PersistentVolumeClaim holding the data directory.
        data_claim: String,
        /// Where the training pod mounts it (default: the hub's own data path).
        #[serde(default)]
        pod_data_dir: Option<PathBuf>,
    },
}

fn default_template() -> PathBuf {
    PathBuf::from("/etc/roadrunner/train-job.yaml")
}

impl Default for ExecutorSection {
    fn default() -> Self {
        Self::Local { rr_train: None }
    }
}

/// `[registry]`: the model registry.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrySection {
    /// The hub's ed25519 signing key (default: `<data>/registry/signing.key`, created on first
    /// use; keep a copy: edges trust only its public key).
    #[serde(default)]
    pub key_file: Option<PathBuf>,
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
            labels: LabelConfig::default(),
            training: TrainingConfig::default(),
            executor: ExecutorSection::default(),
            gate: GateConfig::default(),
            registry: RegistrySection::default(),
            rollout: RolloutConfig::default(),
            flywheel: true,
        }
    }

    /// Reads `hub.toml` at `path`; a relative `data_dir` is taken relative to the file.
    pub fn load(path: &Path) -> Result<Self, IngestError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| IngestError::Config(format!("cannot read {}: {e}", path.display())))?;
        let mut c: Self = toml::from_str(&text).map_err(|e| {
            IngestError::Config(format!(
                "{}: {e}(every field is listed in deploy/hub.toml)",
                path.display()
            ))
        })?;
        if c.data_dir.is_relative()
            && let Some(dir) = path.parent()
        {
            c.data_dir = dir.join(&c.data_dir);
        }
        Ok(c)
    }

    /// The dataset store inside the data directory.
    pub fn datasets_dir(&self) -> PathBuf {
        self.data_dir.join("datasets")
    }

    /// The model registry inside the data directory.
    pub fn registry_dir(&self) -> PathBuf {
        self.data_dir.join("registry")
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
        self.ingest.validate()?;
        self.labels
            .build_config()
            .map_err(|e| IngestError::Config(e.to_string()))?;
        self.gate
            .validate()
            .map_err(|e| IngestError::Config(format!("gate: {e}")))?;
        let t = &self.training;
        if t.steps == 0 || t.batch_size == 0 || t.max_attempts == 0 || t.max_concurrent == 0 {
            return Err(IngestError::Config(format!(
                "training: steps ({}), batch_size ({}), max_attempts ({}) and max_concurrent ({}) must be at least 1",
                t.steps, t.batch_size, t.max_attempts, t.max_concurrent
            )));
        }
        if !(t.retry_backoff_s.is_finite() && t.retry_backoff_s >= 0.0) {
            return Err(IngestError::Config(format!(
                "training.retry_backoff_s = {} must be a non-negative number of seconds",
                t.retry_backoff_s
            )));
        }
        if !model_registry::registry::is_valid_name(&t.group) {
            return Err(IngestError::Config(format!(
                "training.group `{}` must be 1-64 characters of [a-z0-9_-]",
                t.group
            )));
        }
        self.rollout.validate().map_err(IngestError::Config)?;
        if t.group != self.rollout.last_stage() {
            return Err(IngestError::Config(format!(
                "training.group `{}` must be the last rollout stage (the fleet-wide group whose \
                 production the gate compares against): set training.group = \"{}\" or make \
                 `{}` the last of rollout.stages ({:?})",
                t.group,
                self.rollout.last_stage(),
                t.group,
                self.rollout.stages
            )));
        }
        Ok(())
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

    #[test]
    fn deploy_hub_toml_parses_to_the_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/hub.toml");
        let c = HubConfig::load(&path).unwrap();
        c.validate().unwrap();
        let defaults = HubConfig::new("/var/lib/rr-hub");
        assert_eq!(c, defaults, "deploy/hub.toml must list the defaults");
    }

    #[test]
    fn bad_fields_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("hub.toml");
        std::fs::write(&p, "data_dir = \"d\"\n[labels]\nsnapshot_every_mi = 3\n").unwrap();
        let e = HubConfig::load(&p).unwrap_err().to_string();
        assert!(e.contains("snapshot_every_mi"), "{e}");
        std::fs::write(&p, "data_dir = \"d\"\n[training]\nsteps = 0\n").unwrap();
        let c = HubConfig::load(&p).unwrap();
        assert_eq!(c.data_dir, dir.path().join("d"));
        assert!(c.validate().unwrap_err().to_string().contains("steps"));
        std::fs::write(
            &p,
            "data_dir = \"d\"\n[rollout]\nstages = [\"canary\", \"fleet\"]\n",
        )
        .unwrap();
        let e = HubConfig::load(&p)
            .unwrap()
            .validate()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("training.group `default`") && e.contains("training.group = \"fleet\""),
            "{e}"
        );
        std::fs::write(&p, "data_dir = \"d\"\n[rollout]\nmin_distance_m = -1.0\n").unwrap();
        let e = HubConfig::load(&p)
            .unwrap()
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("rollout.min_distance_m"), "{e}");
        std::fs::write(&p, "data_dir = \"d\"\n[rollout]\nstages = []\n").unwrap();
        let e = HubConfig::load(&p)
            .unwrap()
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("rollout.stages is empty"), "{e}");
    }
}
