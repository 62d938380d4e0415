//! `rr-registry`: the model registry's command line, for operators (before `rr-fleet`) and for
//! the crash test. Every mutating command returns only after the registry flushed its change.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use model_registry::signing::load_or_create_signing_key;
use model_registry::{Lineage, Registry, VersionId, VersionRecord};
use serde::Serialize;

/// The RoadRunner Fleet model registry.
#[derive(Debug, Parser)]
#[command(name = "rr-registry", version, about)]
struct Cli {
    /// The registry directory (created on first use).
    #[arg(long, value_name = "DIR")]
    dir: PathBuf,
    /// The hub's ed25519 signing key (32-byte seed file); default DIR/signing.key. Created on
    /// first use either way.
    #[arg(long, value_name = "FILE")]
    key: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// List every version.
    List {
        /// One JSON array instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Show one version: status, lineage, signed manifest, gate report.
    Show {
        /// The version (v7 or 7).
        version: VersionId,
        /// The full record as JSON (the signed documents included).
        #[arg(long)]
        json: bool,
    },
    /// Re-hash every blob and check every signature, alias and the audit log; exits non-zero
    /// when anything is wrong.
    Verify,
    /// Begin a version (status training); prints its id.
    Begin {
        /// The dataset snapshot it is trained on.
        #[arg(long)]
        snapshot: String,
        /// The code that trains it.
        #[arg(long)]
        code_version: String,
        /// The version it derives from.
        #[arg(long)]
        parent: Option<VersionId>,
        /// The training configuration (JSON).
        #[arg(long, value_name = "JSON")]
        config: Option<String>,
    },
    /// Register a trained artifact (`rr-train fit --out DIR`) as a training version.
    Register {
        /// The version.
        version: VersionId,
        /// The artifact directory (weights.safetensors and manifest.json).
        #[arg(long, value_name = "DIR")]
        artifact: PathBuf,
    },
    /// Mark a training version failed.
    Fail {
        /// The version.
        version: VersionId,
        /// Why.
        #[arg(long)]
        reason: String,
    },
    /// Attach the gate's report to a registered version: validated or rejected.
    Gate {
        /// The version.
        version: VersionId,
        /// The gate report (JSON file).
        #[arg(long, value_name = "FILE")]
        report: PathBuf,
        /// The version passed the gate.
        #[arg(
            long,
            conflicts_with = "rejected",
            required_unless_present = "rejected"
        )]
        validated: bool,
        /// The version failed the gate.
        #[arg(long)]
        rejected: bool,
        /// Why.
        #[arg(long)]
        reason: String,
    },
    /// Aliases (`production`, `candidate`, … per vehicle group).
    Alias {
        #[command(subcommand)]
        command: AliasCommand,
    },
    /// The audit log.
    Audit {
        /// First sequence number to show.
        #[arg(long, default_value_t = 1)]
        since: u64,
        /// One JSON array instead of lines.
        #[arg(long)]
        json: bool,
    },
    /// Write a version's weights.safetensors and manifest.json into a directory.
    Export {
        /// The version.
        version: VersionId,
        /// The directory (created; existing files are not overwritten).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum AliasCommand {
    /// Point GROUP/ALIAS at a version (validated, unless --force).
    Set {
        /// The vehicle group ([a-z0-9_-]{1,64}).
        group: String,
        /// The alias ([a-z0-9_-]{1,64}).
        alias: String,
        /// The version.
        version: VersionId,
        /// Who moves it.
        #[arg(long)]
        actor: String,
        /// Why.
        #[arg(long)]
        reason: String,
        /// Also accept a registered or rejected version (recorded in the audit log).
        #[arg(long)]
        force: bool,
    },
    /// Remove GROUP/ALIAS (recorded in the audit log with its old target).
    Remove {
        /// The vehicle group.
        group: String,
        /// The alias.
        alias: String,
        /// Who removes it.
        #[arg(long)]
        actor: String,
        /// Why.
        #[arg(long)]
        reason: String,
    },
    /// List the aliases.
    List {
        /// One JSON array instead of lines.
        #[arg(long)]
        json: bool,
    },
}

/// One row of `list --json`.
#[derive(Debug, Serialize)]
struct ListRow<'a> {
    version: String,
    id: u64,
    status: &'a model_registry::Status,
    weights_sha256: Option<String>,
    dataset_snapshot: &'a str,
    parent: Option<VersionId>,
    code_version: &'a str,
    created_unix_ms: u64,
    updated_unix_ms: u64,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rr-registry: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn open(cli: &Cli) -> Result<Registry> {
    let context = || format!("opening the model registry {}", cli.dir.display());
    match &cli.key {
        Some(path) => {
            let key = load_or_create_signing_key(path)?;
            Registry::open(&cli.dir, key).with_context(context)
        }
        None => Registry::open_with_key_file(&cli.dir).with_context(context),
    }
}

fn run(cli: Cli) -> Result<()> {
    let registry = open(&cli)?;
    match cli.command {
        Command::List { json } => list(&registry, json),
        Command::Show { version, json } => show(&registry, version, json),
        Command::Verify => verify(&registry),
        Command::Begin {
            snapshot,
            code_version,
            parent,
            config,
        } => {
            let training_config = match config {
                Some(text) => serde_json::from_str(&text).context("--config is not JSON")?,
                None => serde_json::Value::Null,
            };
            let id = registry.begin(Lineage {
                dataset_snapshot: snapshot,
                parent,
                training_config,
                code_version,
            })?;
            println!("{id}");
            Ok(())
        }
        Command::Register { version, artifact } => {
            let manifest = registry
                .register(version, &artifact)
                .with_context(|| format!("registering {} as {version}", artifact.display()))?;
            let bytes = manifest
                .file(model_registry::WEIGHTS_FILE)
                .map_or(0, |f| f.bytes);
            println!(
                "registered {version}: weights {} ({bytes} bytes)",
                manifest.weights_sha256
            );
            Ok(())
        }
        Command::Fail { version, reason } => {
            registry.fail(version, &reason)?;
            println!("{version} failed: {reason}");
            Ok(())
        }
        Command::Gate {
            version,
            report,
            validated,
            rejected: _,
            reason,
        } => {
            let text = std::fs::read_to_string(&report)
                .with_context(|| format!("reading the gate report {}", report.display()))?;
            let value: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("gate report {} is not JSON", report.display()))?;
            registry.attach_gate_report(version, value, validated, &reason)?;
            if validated {
                println!("{version} validated: {reason}");
            } else {
                println!("{version} rejected: {reason}");
            }
            Ok(())
        }
        Command::Alias { command } => match command {
            AliasCommand::Set {
                group,
                alias,
                version,
                actor,
                reason,
                force,
            } => {
                let previous =
                    registry.set_alias(&group, &alias, version, &actor, &reason, force)?;
                let from = previous.map_or_else(|| "(unset)".to_string(), |p| p.to_string());
                println!("{group}/{alias}: {from} -> {version}");
                Ok(())
            }
            AliasCommand::Remove {
                group,
                alias,
                actor,
                reason,
            } => {
                match registry.remove_alias(&group, &alias, &actor, &reason)? {
                    Some(previous) => println!("{group}/{alias}: {previous} -> (removed)"),
                    None => println!("{group}/{alias}: not set; nothing removed"),
                }
                Ok(())
            }
            AliasCommand::List { json } => {
                let aliases = registry.aliases()?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&aliases)?);
                } else {
                    for a in aliases {
                        println!(
                            "{}/{} -> {} (moved by {} at {}, audit #{})",
                            a.group,
                            a.alias,
                            a.version,
                            a.actor,
                            format_utc(a.moved_unix_ms),
                            a.audit_seq
                        );
                    }
                }
                Ok(())
            }
        },
        Command::Audit { since, json } => {
            let entries = registry.audit(since)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&entries)?);
            } else {
                for e in entries {
                    let opt =
                        |v: Option<VersionId>| v.map_or_else(|| "-".into(), |v| v.to_string());
                    let target = match (&e.group, &e.alias) {
                        (Some(g), Some(a)) => format!(
                            " {g}/{a} {} -> {}{}",
                            opt(e.from),
                            opt(e.to),
                            if e.forced { " (forced)" } else { "" }
                        ),
                        _ => String::new(),
                    };
                    println!(
                        "#{} {} {} {:?} {}{target}: {}",
                        e.seq,
                        format_utc(e.unix_ms),
                        e.actor,
                        e.action,
                        opt(e.version),
                        e.reason
                    );
                }
            }
            Ok(())
        }
        Command::Export { version, out } => {
            registry
                .export(version, &out)
                .with_context(|| format!("exporting {version} to {}", out.display()))?;
            println!("exported {version} to {}", out.display());
            Ok(())
        }
    }
}

fn weights_of(record: &VersionRecord) -> Result<Option<String>> {
    Ok(record.manifest_contents()?.map(|m| m.weights_sha256))
}

fn list(registry: &Registry, json: bool) -> Result<()> {
    let records = registry.list()?;
    if json {
        let mut rows = Vec::with_capacity(records.len());
        for r in &records {
            rows.push(ListRow {
                version: r.id.to_string(),
                id: r.id.0,
                status: &r.status,
                weights_sha256: weights_of(r)?,
                dataset_snapshot: &r.lineage.dataset_snapshot,
                parent: r.lineage.parent,
                code_version: &r.lineage.code_version,
                created_unix_ms: r.created_unix_ms,
                updated_unix_ms: r.updated_unix_ms,
            });
        }
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "{:<6} {:<10} {:<12} {:<16} {:<6} created",
        "id", "status", "weights", "snapshot", "parent"
    );
    for r in &records {
        let weights =
            weights_of(r)?.map_or_else(|| "-".into(), |w| w.get(..12).unwrap_or(&w).to_string());
        println!(
            "{:<6} {:<10} {:<12} {:<16} {:<6} {}",
            r.id.to_string(),
            r.status.name(),
            weights,
            r.lineage.dataset_snapshot,
            r.lineage
                .parent
                .map_or_else(|| "-".into(), |p| p.to_string()),
            format_utc(r.created_unix_ms)
        );
    }
    Ok(())
}

fn show(registry: &Registry, version: VersionId, json: bool) -> Result<()> {
    let record = registry.get(version)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&record)?);
        return Ok(());
    }
    println!("version        {}", record.id);
    println!("status         {}", record.status.name());
    match &record.status {
        model_registry::Status::Failed { reason } | model_registry::Status::Rejected { reason } => {
            println!("reason         {reason}");
        }
        _ => {}
    }
    println!("snapshot       {}", record.lineage.dataset_snapshot);
    println!(
        "parent         {}",
        record
            .lineage
            .parent
            .map_or_else(|| "-".into(), |p| p.to_string())
    );
    println!("code version   {}", record.lineage.code_version);
    println!("config         {}", record.lineage.training_config);
    println!("created        {}", format_utc(record.created_unix_ms));
    println!("updated        {}", format_utc(record.updated_unix_ms));
    if let Some(manifest) = record.manifest_contents()? {
        println!("weights        {}", manifest.weights_sha256);
        for f in &manifest.files {
            println!("file           {} {} ({} bytes)", f.name, f.sha256, f.bytes);
        }
        println!("metrics        {}", manifest.metrics);
        println!("signed by      {}", manifest.key_id);
        match registry.verified_manifest(version) {
            Ok(_) => println!("signature      ok"),
            Err(e) => println!("signature      BAD: {e}"),
        }
        println!(
            "weights blob   {}",
            registry.artifact_path(version)?.display()
        );
    }
    if let Some(gate) = &record.gate_report {
        let value: serde_json::Value =
            serde_json::from_str(&gate.manifest_json).context("gate report is not JSON")?;
        println!("gate report    {}", value["report"]);
    }
    Ok(())
}

fn verify(registry: &Registry) -> Result<()> {
    let report = registry.verify()?;
    for f in &report.info {
        println!("info {f}");
    }
    for f in &report.problems {
        println!("BAD {f}");
    }
    println!(
        "{} versions ({} with artifacts), {} blobs re-hashed, {} aliases, {} audit entries: {}",
        report.versions,
        report.versions_with_artifact,
        report.blobs_checked,
        report.aliases,
        report.audit_entries,
        if report.is_ok() {
            "ok".to_string()
        } else {
            format!("{} problem(s)", report.problems.len())
        }
    );
    if !report.is_ok() {
        bail!(
            "registry {} has {} problem(s), listed above as BAD",
            registry.dir().display(),
            report.problems.len()
        );
    }
    Ok(())
}

/// `YYYY-MM-DDTHH:MM:SSZ` for milliseconds since the Unix epoch (UTC).
fn format_utc(unix_ms: u64) -> String {
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_millis(unix_ms);
    humantime::format_rfc3339_seconds(t).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_are_right() {
        assert_eq!(format_utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(format_utc(951_782_400_000), "2000-02-29T00:00:00Z");
        assert_eq!(format_utc(1_700_000_000_123), "2023-11-14T22:13:20Z");
        assert_eq!(format_utc(4_102_444_799_000), "2099-12-31T23:59:59Z");
    }

    #[test]
    fn the_command_line_parses() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
        let cli = Cli::try_parse_from([
            "rr-registry",
            "--dir",
            "/r",
            "gate",
            "v3",
            "--report",
            "r.json",
            "--rejected",
            "--reason",
            "slow",
        ])
        .unwrap();
        assert!(matches!(
            cli.command,
            Command::Gate {
                version: VersionId(3),
                validated: false,
                rejected: true,
                ..
            }
        ));
        // A verdict is required, and only one.
        for verdicts in [&[][..], &["--validated", "--rejected"][..]] {
            let mut args = vec!["rr-registry", "--dir", "/r", "gate", "3", "--report", "r"];
            args.extend_from_slice(verdicts);
            args.extend_from_slice(&["--reason", "x"]);
            assert!(Cli::try_parse_from(args).is_err());
        }
        assert!(Cli::try_parse_from(["rr-registry", "--dir", "/r", "show", "v0"]).is_err());
    }
}
