//! `rr-fleet`: the fleet operator's command line. Talks to a running `rr-hub serve` over Zenoh
//! (the hub's operator queries, `hub::ops`): human tables by default, JSON with `--json`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use hub::ops::{
    DATASETS_KEY, JOB_LOGS_KEY, JobLogsReply, JobLogsRequest, MODELS_KEY, MODELS_PROMOTE_KEY,
    MODELS_ROLLBACK_KEY, MODELS_SHOW_KEY, ModelRow, ModelShow, MoveReply, PromoteRequest,
    ROLLOUT_KEY, RollbackRequest, RolloutRequest, STATUS_KEY, ShowRequest, StatusReply,
};

#[derive(Parser)]
#[command(
    name = "rr-fleet",
    version,
    about = "The RoadRunner Fleet operator CLI: fleet status, models, rollouts, datasets, jobs"
)]
struct Cli {
    /// The hub's Zenoh endpoint; repeat for several.
    #[arg(long, global = true, default_value = hub::config::DEFAULT_LISTEN)]
    connect: Vec<String>,
    /// A full Zenoh JSON5 configuration (TLS, credentials) replacing --connect.
    #[arg(long, global = true)]
    zenoh_config: Option<PathBuf>,
    /// JSON instead of tables.
    #[arg(long, global = true)]
    json: bool,
    /// How long to wait for the hub, s.
    #[arg(long, global = true, default_value_t = 30)]
    timeout_s: u64,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Vehicles online, their models, groups, spool backlog and last shadow report; the stages.
    Status,
    /// Model versions.
    Models {
        #[command(subcommand)]
        command: ModelsCommand,
    },
    /// Starts a rollout of a validated version at a stage (its candidate).
    Rollout {
        /// The version (v3).
        version: String,
        /// The stage it starts at.
        #[arg(long)]
        canary: String,
        /// Who (default $USER@$HOSTNAME).
        #[arg(long)]
        actor: Option<String>,
        /// Why.
        #[arg(long)]
        reason: String,
    },
    /// Dataset snapshots.
    Datasets {
        #[command(subcommand)]
        command: DatasetsCommand,
    },
    /// Training jobs.
    Jobs {
        #[command(subcommand)]
        command: JobsCommand,
    },
    /// Asks the hub to train now (as `rr-hub train`).
    Train {
        /// The snapshot (default: the newest).
        #[arg(long)]
        snapshot: Option<String>,
        /// Who (default $USER@$HOSTNAME).
        #[arg(long)]
        actor: Option<String>,
        /// Why.
        #[arg(long)]
        reason: String,
    },
}

#[derive(Subcommand)]
enum ModelsCommand {
    /// Every version with its status and aliases.
    List,
    /// One version: manifest, metrics, gate report, aliases, rollout evidence.
    Show {
        /// The version (v3).
        version: String,
    },
    /// Makes a version a group's production (approval, or an override with --force).
    Promote {
        /// The version.
        version: String,
        /// The stage group.
        #[arg(long)]
        group: String,
        /// Also a version that is not validated (recorded as forced).
        #[arg(long)]
        force: bool,
        /// Who (default $USER@$HOSTNAME).
        #[arg(long)]
        actor: Option<String>,
        /// Why.
        #[arg(long)]
        reason: String,
    },
    /// Moves a group's production back to where its last move took it from.
    Rollback {
        /// The stage group.
        #[arg(long)]
        group: String,
        /// Who (default $USER@$HOSTNAME).
        #[arg(long)]
        actor: Option<String>,
        /// Why.
        #[arg(long)]
        reason: String,
    },
}

#[derive(Subcommand)]
enum DatasetsCommand {
    /// The catalogue's snapshots.
    List,
}

#[derive(Subcommand)]
enum JobsCommand {
    /// Every training job.
    List,
    /// The end of one job's log.
    Logs {
        /// The job (job-000001).
        job: String,
        /// Bytes from the end.
        #[arg(long)]
        tail_bytes: Option<u64>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,zenoh=error")),
        )
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rr-fleet: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// `$USER@$HOSTNAME`, the default actor.
fn default_actor() -> String {
    let user = std::env::var("USER")
        .or_else(|_| std::env::var("LOGNAME"))
        .unwrap_or_else(|_| "operator".into());
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_default();
    if host.is_empty() {
        user
    } else {
        format!("{user}@{host}")
    }
}

struct Hub {
    config: zenoh::Config,
    timeout: Duration,
}

impl Hub {
    fn ask<T: serde::de::DeserializeOwned>(
        &self,
        key: &str,
        body: Option<serde_json::Value>,
    ) -> Result<T> {
        let payload = body.map(|b| b.to_string().into_bytes());
        let bytes = hub::ops::ask_blocking(self.config.clone(), key, payload, self.timeout)?;
        serde_json::from_slice(&bytes).with_context(|| format!("the hub's reply to {key}"))
    }
}

fn print_json<T: serde::Serialize>(v: &T) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

fn opt<T: std::fmt::Display>(v: &Option<T>) -> String {
    v.as_ref().map_or_else(|| "-".into(), |v| v.to_string())
}

fn run(cli: Cli) -> Result<()> {
    let config = hub::ops::client_config(&cli.connect, cli.zenoh_config.as_deref())
        .context("--connect / --zenoh-config")?;
    let hub = Hub {
        config,
        timeout: Duration::from_secs(cli.timeout_s.max(1)),
    };
    let json = cli.json;
    let actor = |a: Option<String>| a.unwrap_or_else(default_actor);
    match cli.command {
        Command::Status => {
            let s: StatusReply = hub.ask(STATUS_KEY, None)?;
            if json {
                return print_json(&s);
            }
            println!(
                "| vehicle | online | group | production | candidate | spool segments | spool MB | last shadow report | warnings |"
            );
            println!("|---|---|---|---|---|---:|---:|---|---|");
            for v in &s.vehicles {
                let report = v.last_shadow_report.as_ref().map_or_else(
                    || "-".to_string(),
                    |r| {
                        let side = |s: &Option<(String, f64)>| {
                            s.as_ref()
                                .map_or_else(|| "-".into(), |(v, m)| format!("{v} MSE {m:.4}"))
                        };
                        format!(
                            "{:.0} m, candidate {}, production {}, {} skipped",
                            r.distance_m,
                            side(&r.candidate),
                            side(&r.production),
                            r.frames_skipped
                        )
                    },
                );
                let warnings = if v.warnings.is_empty() {
                    "-".to_string()
                } else {
                    v.warnings.join("; ")
                };
                println!(
                    "| {} | {} | {} | {} | {} | {} | {} | {report} | {warnings} |",
                    v.vehicle,
                    if v.online { "yes" } else { "no" },
                    opt(&v.group),
                    opt(&v.production_model),
                    opt(&v.candidate_model),
                    opt(&v.spool_segments_pending),
                    opt(&v
                        .spool_bytes_pending
                        .map(|b| format!("{:.1}", b as f64 / 1e6))),
                )
            }
            println!();
            print_stages(&s.stages);
            println!(
                "{} vehicles ({} online); hub key {}",
                s.vehicles.len(),
                s.vehicles.iter().filter(|v| v.online).count(),
                s.key_id
            );
            Ok(())
        }
        Command::Models { command } => match command {
            ModelsCommand::List => {
                let rows: Vec<ModelRow> = hub.ask(MODELS_KEY, None)?;
                if json {
                    return print_json(&rows);
                }
                println!("| version | status | snapshot | parent | weights | aliases |");
                println!("|---|---|---|---|---|---|");
                for r in &rows {
                    println!(
                        "| {} | {}{} | {} | {} | {} | {} |",
                        r.version,
                        r.status,
                        r.reason
                            .as_ref()
                            .map(|x| format!(" ({x})"))
                            .unwrap_or_default(),
                        &r.dataset_snapshot[..12.min(r.dataset_snapshot.len())],
                        opt(&r.parent),
                        r.weights_sha256
                            .as_deref()
                            .map_or("-", |w| &w[..12.min(w.len())]),
                        if r.aliases.is_empty() {
                            "-".into()
                        } else {
                            r.aliases.join(", ")
                        }
                    );
                }
                println!("{} versions", rows.len());
                Ok(())
            }
            ModelsCommand::Show { version } => {
                let m: ModelShow = hub.ask(
                    MODELS_SHOW_KEY,
                    Some(serde_json::to_value(ShowRequest { version })?),
                )?;
                if json {
                    return print_json(&m);
                }
                let r = &m.record;
                println!("version        {}", r.id);
                println!("status         {}", r.status.name());
                println!("snapshot       {}", r.lineage.dataset_snapshot);
                println!("parent         {}", opt(&r.lineage.parent));
                println!("code version   {}", r.lineage.code_version);
                if let Some(man) = &m.manifest {
                    println!("weights        {}", man.weights_sha256);
                    for f in &man.files {
                        println!("file           {} {} ({} bytes)", f.name, f.sha256, f.bytes);
                    }
                    println!("metrics        {}", man.metrics);
                    println!("signed by      {}", man.key_id);
                }
                if let Some(g) = &m.gate_report {
                    println!(
                        "gate           {} ({})",
                        if g["validated"].as_bool() == Some(true) {
                            "validated"
                        } else {
                            "rejected"
                        },
                        g["reason"].as_str().unwrap_or("")
                    );
                }
                for a in &m.aliases {
                    println!(
                        "alias          {}/{} (by {}, audit #{})",
                        a.group, a.alias, a.actor, a.audit_seq
                    );
                }
                for e in &m.evidence {
                    println!(
                        "evidence       {} {:?} since #{}: {} reports, {:.0} m, candidate MSE {}, production MSE {}",
                        e.group,
                        e.phase,
                        e.since_seq,
                        e.reports,
                        e.distance_m,
                        opt(&e.candidate.mse().map(|x| format!("{x:.5}"))),
                        opt(&e.production.mse().map(|x| format!("{x:.5}")))
                    );
                }
                Ok(())
            }
            ModelsCommand::Promote {
                version,
                group,
                force,
                actor: a,
                reason,
            } => {
                let req = PromoteRequest {
                    version,
                    group,
                    force,
                    actor: actor(a),
                    reason,
                };
                let r: MoveReply = hub.ask(MODELS_PROMOTE_KEY, Some(serde_json::to_value(req)?))?;
                print_moves(&r, json)
            }
            ModelsCommand::Rollback {
                group,
                actor: a,
                reason,
            } => {
                let req = RollbackRequest {
                    group,
                    actor: actor(a),
                    reason,
                };
                let r: MoveReply =
                    hub.ask(MODELS_ROLLBACK_KEY, Some(serde_json::to_value(req)?))?;
                print_moves(&r, json)
            }
        },
        Command::Rollout {
            version,
            canary,
            actor: a,
            reason,
        } => {
            let req = RolloutRequest {
                version,
                group: canary,
                actor: actor(a),
                reason,
            };
            let r: MoveReply = hub.ask(ROLLOUT_KEY, Some(serde_json::to_value(req)?))?;
            print_moves(&r, json)
        }
        Command::Datasets {
            command: DatasetsCommand::List,
        } => {
            let snaps: Vec<hub::catalogue::SnapshotRecord> = hub.ask(DATASETS_KEY, None)?;
            if json {
                return print_json(&snaps);
            }
            print!("{}", hub::catalogue::snapshot_table(&snaps));
            println!("{} snapshots", snaps.len());
            Ok(())
        }
        Command::Jobs { command } => match command {
            JobsCommand::List => {
                let jobs: Vec<hub::scheduler::JobRecord> =
                    hub.ask(hub::flywheel::JOBS_KEY, None)?;
                if json {
                    return print_json(&jobs);
                }
                println!("| job | status | snapshot | version | attempts |");
                println!("|---|---|---|---|---:|");
                for j in &jobs {
                    println!(
                        "| {} | {} | {} | {} | {} |",
                        j.id,
                        j.status.name(),
                        &j.spec.snapshot[..12.min(j.spec.snapshot.len())],
                        j.spec.version.as_deref().unwrap_or("-"),
                        j.attempts.len()
                    );
                }
                println!("{} jobs", jobs.len());
                Ok(())
            }
            JobsCommand::Logs { job, tail_bytes } => {
                let r: JobLogsReply = hub.ask(
                    JOB_LOGS_KEY,
                    Some(serde_json::to_value(JobLogsRequest { job, tail_bytes })?),
                )?;
                if json {
                    return print_json(&r);
                }
                print!("{}", r.text);
                eprintln!(
                    "({} of {} bytes of {})",
                    r.text.len(),
                    r.bytes,
                    r.path.display()
                );
                Ok(())
            }
        },
        Command::Train {
            snapshot,
            actor: a,
            reason,
        } => {
            let req = hub::flywheel::TrainRequest {
                snapshot,
                actor: actor(a),
                reason,
            };
            let r: hub::flywheel::TrainReply =
                hub.ask(hub::flywheel::TRAIN_KEY, Some(serde_json::to_value(req)?))?;
            if json {
                return print_json(&r);
            }
            println!(
                "queued {} for {} on snapshot {}",
                r.job, r.version, r.snapshot
            );
            Ok(())
        }
    }
}

fn print_stages(stages: &[hub::rollout::StageState]) {
    println!("| stage | production | candidate | phase | evidence |");
    println!("|---|---|---|---|---|");
    for s in stages {
        let evidence = match (&s.shadow, &s.watch) {
            (Some(e), _) => format!(
                "shadow {:.0}/{:.0} m, candidate MSE {}, production MSE {}{}",
                e.distance_m,
                e.required_distance_m,
                opt(&e.candidate_mse.map(|x| format!("{x:.5}"))),
                opt(&e.production_mse.map(|x| format!("{x:.5}"))),
                e.verdict
                    .as_ref()
                    .map(|v| format!(": {}", v.reason))
                    .unwrap_or_default()
            ),
            (None, Some(w)) => format!(
                "watch {:.0}/{:.0} m, MSE {} (baseline {})",
                w.distance_m,
                w.required_distance_m,
                opt(&w.production_mse.map(|x| format!("{x:.5}"))),
                w.baseline
                    .as_ref()
                    .map_or_else(|| "-".into(), |b| format!("{:.5}", b.mse))
            ),
            (None, None) => "-".into(),
        };
        println!(
            "| {} | {} | {} | {} | {evidence} |",
            s.group,
            opt(&s.production),
            opt(&s.candidate),
            s.phase
        );
    }
}

fn print_moves(r: &MoveReply, json: bool) -> Result<()> {
    if json {
        return print_json(r);
    }
    for m in &r.moves {
        println!("{m}");
    }
    println!();
    print_stages(&r.stages);
    Ok(())
}
