//! The agent's Zenoh session: map and status publishers that never delay the vehicle, and the
//! liveliness token that tells the hub the vehicle is online.

use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};

use crate::config::{EdgeConfig, ZenohMode, ZenohSection};
use crate::keys::VehicleKeys;

/// Errors of the transport.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The configuration cannot be turned into a Zenoh configuration.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// Zenoh refused an operation.
    #[error("zenoh: cannot {action}: {message}")]
    Zenoh {
        /// What was being done.
        action: String,
        /// Zenoh's message.
        message: String,
    },
}

fn zerr(action: impl Into<String>) -> impl FnOnce(zenoh::Error) -> TransportError {
    let action = action.into();
    move |e| TransportError::Zenoh {
        action,
        message: e.to_string(),
    }
}

/// The Zenoh configuration of `[zenoh]`: the given file, or mode, endpoints and scouting.
pub fn zenoh_config(section: &ZenohSection) -> Result<zenoh::Config, TransportError> {
    if let Some(path) = &section.config_file {
        return zenoh::Config::from_file(path)
            .map_err(|e| TransportError::Config(format!("cannot load `{}`: {e}", path.display())));
    }
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| TransportError::Config(format!("{key} = {value}: {e}")))
    };
    let mode = match section.mode {
        ZenohMode::Peer => "peer",
        ZenohMode::Client => "client",
    };
    set(&mut c, "mode", format!("\"{mode}\""))?;
    let list =
        |v: &[String]| serde_json::to_string(v).map_err(|e| TransportError::Config(e.to_string()));
    set(&mut c, "connect/endpoints", list(&section.connect)?)?;
    set(&mut c, "listen/endpoints", list(&section.listen)?)?;
    set(
        &mut c,
        "scouting/multicast/enabled",
        section.multicast_scouting.to_string(),
    )?;
    Ok(c)
}

/// Opens a session with `[zenoh]`'s settings.
pub async fn open_session(section: &ZenohSection) -> Result<Session, TransportError> {
    let config = zenoh_config(section)?;
    zenoh::open(config).await.map_err(zerr("open a session"))
}

/// The encoding of a protobuf payload of type `full_name`: receivers read the type from it.
pub fn protobuf_encoding(full_name: &str) -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema(full_name.to_string())
}

/// The protobuf type named by an encoding string such as `application/protobuf;foxglove.Grid`.
pub fn protobuf_schema(encoding: &str) -> Option<String> {
    let schema = encoding.strip_prefix("application/protobuf;")?;
    (!schema.is_empty()).then(|| schema.to_string())
}

/// A map's two publishers: compact `MapSet` and `foxglove.Grid`.
#[derive(Debug)]
pub struct MapPublishers {
    /// `.../map`, when compact maps are on.
    pub compact: Option<Publisher<'static>>,
    /// `.../grid`, when Foxglove grids are on.
    pub grid: Option<Publisher<'static>>,
}

/// Everything the agent publishes.
#[derive(Debug)]
pub struct Transport {
    /// The session.
    pub session: Session,
    /// The vehicle's keys.
    pub keys: VehicleKeys,
    /// RoadRunner's production map.
    pub roadrunner: MapPublishers,
    /// X-Racer's map.
    pub xracer: MapPublishers,
    /// Vehicle status.
    pub status: Publisher<'static>,
    _alive: LivelinessToken,
}

/// Declares a publisher for live data: dropped rather than queued when the network is congested
/// and sent without batching, so a slow subscriber never delays the vehicle.
async fn live_publisher(
    session: &Session,
    key: String,
    schema: &str,
    priority: Priority,
) -> Result<Publisher<'static>, TransportError> {
    session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .priority(priority)
        .encoding(protobuf_encoding(schema))
        .await
        .map_err(zerr(format!("declare a publisher on `{key}`")))
}

impl Transport {
    /// Opens the session, declares the publishers and the liveliness token.
    pub async fn open(config: &EdgeConfig) -> Result<Self, TransportError> {
        let session = open_session(&config.zenoh).await?;
        let keys = VehicleKeys::new(&config.vehicle.id);
        let p = &config.publish;
        let map_set = "roadrunner.v1.MapSet";
        let grid = "foxglove.Grid";
        let mut pubs = Vec::new();
        for (on, key, schema) in [
            (p.compact, keys.roadrunner_map(), map_set),
            (p.foxglove, keys.roadrunner_grid(), grid),
            (p.compact, keys.xracer_map(), map_set),
            (p.foxglove, keys.xracer_grid(), grid),
        ] {
            pubs.push(if on {
                Some(live_publisher(&session, key, schema, Priority::DataHigh).await?)
            } else {
                None
            });
        }
        let status = live_publisher(
            &session,
            keys.status(),
            "roadrunner.v1.VehicleStatus",
            Priority::Data,
        )
        .await?;
        let alive = session
            .liveliness()
            .declare_token(keys.alive())
            .await
            .map_err(zerr("declare the liveliness token"))?;
        let mut it = pubs.into_iter();
        let mut next = || it.next().flatten();
        let roadrunner = MapPublishers {
            compact: next(),
            grid: next(),
        };
        let xracer = MapPublishers {
            compact: next(),
            grid: next(),
        };
        Ok(Self {
            session,
            keys,
            roadrunner,
            xracer,
            status,
            _alive: alive,
        })
    }

    /// Closes the session (the liveliness token disappears at once instead of at lease expiry).
    pub async fn close(self) -> Result<(), TransportError> {
        self.session
            .close()
            .await
            .map_err(zerr("close the session"))
    }
}

/// Puts an encoded message on a live publisher; an error is returned, never waited on.
pub async fn put(publisher: &Publisher<'static>, bytes: Vec<u8>) -> Result<(), TransportError> {
    let key = publisher.key_expr().to_string();
    publisher
        .put(bytes)
        .await
        .map_err(zerr(format!("publish on `{key}`")))
}

/// Logs to stderr through `tracing` (`RUST_LOG`, default `info,zenoh=warn`: Zenoh's own chatter
/// only when it matters), as the fleet's long-running processes (`rr-edge`, `rr-hub`) do.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// SIGINT and SIGTERM, caught from the moment [`TerminationSignal::install`] returns: how the
/// agent and the hub learn that systemd, Kubernetes or an operator wants them to stop cleanly.
/// Installed before the process starts its work, so a signal that comes early (a test that
/// stops a hub as soon as it logs) stops it cleanly instead of killing it with the default
/// disposition.
pub struct TerminationSignal {
    #[cfg(unix)]
    interrupt: tokio::signal::unix::Signal,
    #[cfg(unix)]
    terminate: tokio::signal::unix::Signal,
}

impl TerminationSignal {
    /// Installs the handlers; must run inside a Tokio runtime (`Runtime::enter` or async code).
    pub fn install() -> std::io::Result<Self> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(TerminationSignal {
                interrupt: signal(SignalKind::interrupt())?,
                terminate: signal(SignalKind::terminate())?,
            })
        }
        #[cfg(not(unix))]
        {
            Ok(TerminationSignal {})
        }
    }

    /// Resolves on the first SIGINT or SIGTERM since [`Self::install`] (Ctrl-C where there are
    /// no Unix signals).
    pub async fn recv(mut self) {
        #[cfg(unix)]
        {
            tokio::select! {
                _ = self.interrupt.recv() => {}
                _ = self.terminate.recv() => {}
            }
        }
        #[cfg(not(unix))]
        {
            let _ = &mut self;
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn a_signal_sent_right_after_install_is_caught_not_fatal() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let signals = {
            let _in = rt.enter();
            TerminationSignal::install().unwrap()
        };
        // Sent before anything awaits the handler: without the handlers installed at once this
        // SIGTERM would end the test process.
        let sent = std::process::Command::new("kill")
            .args(["-TERM", &std::process::id().to_string()])
            .status()
            .unwrap();
        assert!(sent.success());
        let caught = rt.block_on(async {
            tokio::time::timeout(std::time::Duration::from_secs(10), signals.recv()).await
        });
        assert!(caught.is_ok(), "no SIGTERM within 10 s");
    }

    #[test]
    fn the_zenoh_configuration_carries_the_sections_settings() {
        let section = ZenohSection {
            mode: ZenohMode::Client,
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec![],
            multicast_scouting: false,
            config_file: None,
        };
        let c = zenoh_config(&section).unwrap();
        let json = format!("{c}");
        assert!(json.contains("\"client\""), "{json}");
        assert!(json.contains("tcp/127.0.0.1:7447"), "{json}");
        let missing = ZenohSection {
            config_file: Some("/nonexistent/zenoh.json5".into()),
            ..section
        };
        let e = zenoh_config(&missing).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/zenoh.json5"), "{e}");
        let enc = protobuf_encoding("foxglove.Grid").to_string();
        assert_eq!(
            protobuf_schema(&enc).as_deref(),
            Some("foxglove.Grid"),
            "{enc}"
        );
        assert_eq!(protobuf_schema("application/json"), None);
    }
}
