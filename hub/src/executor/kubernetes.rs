//! The Kubernetes executor: each attempt is a `batch/v1` Job running the `rr-train` image with
//! the same command line as the local executor, submitted through the Kubernetes API.
//!
//! - **Template.** `deploy/kubernetes/train-job.yaml` is YAML written in its JSON subset (plus
//!   whole-line `#` comments), so the hub reads it with `serde_json` and needs no YAML parser,
//!   and `kubectl` still reads it as YAML. Placeholders are `${NAME}` inside JSON strings; they
//!   are substituted after parsing, in the parsed strings, so no value can change the
//!   manifest's structure. The string `"${ARGS}"` as an element of an array is replaced by the
//!   `rr-train` arguments. Known names: see [`KubernetesExecutor::variables`]; any other is an
//!   error naming it.
//! - **Paths.** The dataset store, the feature cache and the jobs directory must lie on one
//!   volume that the hub sees at [`KubernetesConfig::hub_data_dir`] and the pod mounts (the
//!   PersistentVolumeClaim [`KubernetesConfig::data_claim`]) at
//!   [`KubernetesConfig::pod_data_dir`]; every path is rewritten from one to the other. The pod
//!   writes the artifact there, and the hub checks it there as it does for a local run.
//! - **Names.** Attempt `n` of job `job-000042` is the Job `rr-train-job-000042-a<n>`, so a
//!   retry never collides with the failed attempt's Job (kept for its `ttlSecondsAfterFinished`).
//!   A `409 Conflict` on create means a hub that died between submitting and recording the
//!   attempt already created it: that Job is adopted.
//! - **Requests.** `POST /apis/batch/v1/namespaces/{ns}/jobs` (JSON), `GET .../jobs/{name}`
//!   for its status (`succeeded`/`failed` counts and the `Complete`/`Failed` conditions), `GET
//!   /api/v1/namespaces/{ns}/pods?labelSelector=job-name={name}` and `.../pods/{pod}/log` for
//!   the log (the part not yet copied is appended to the job's `log.txt`), and `DELETE
//!   .../jobs/{name}?propagationPolicy=Background` on cancel. The bearer token is read from its
//!   file on every request, since a projected service-account token is rotated in place.
//! - **Restart.** A Job outlives the hub, so [`Executor::reattach`] is true while the API still
//!   has it.
//!
//! No real cluster was available where this was written: it is tested against a fake API server
//! on 127.0.0.1 (`hub/tests/scheduler.rs`), speaking plain HTTP.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;

use super::{AttemptRun, Executor, ExecutorError, ExecutorRef, Outcome, rr_train_args};

/// The name recorded with attempts this executor starts.
pub const KUBERNETES: &str = "kubernetes";

/// Where the service-account token, CA and namespace are mounted in every pod.
pub const SERVICE_ACCOUNT_DIR: &str = "/var/run/secrets/kubernetes.io/serviceaccount";

/// Container waiting reasons after which the pod will never run: the Job is deleted and the
/// attempt ends (otherwise it would wait for ever).
const FATAL_WAITING: &[&str] = &[
    "ErrImagePull",
    "ImagePullBackOff",
    "InvalidImageName",
    "CreateContainerConfigError",
    "CreateContainerError",
];

/// Settings of the Kubernetes executor.
#[derive(Debug, Clone, PartialEq)]
pub struct KubernetesConfig {
    /// The API server's base URL (in a pod: `https://kubernetes.default.svc`).
    pub api_server: String,
    /// The namespace the Jobs are created in.
    pub namespace: String,
    /// The bearer token's file (in a pod: the service account's `token`).
    pub token_file: PathBuf,
    /// The PEM file of the CA that signed the API server's certificate (in a pod: `ca.crt`);
    /// required for an `https` server, and then the only root trusted.
    pub ca_file: Option<PathBuf>,
    /// The `rr-train` container image.
    pub image: String,
    /// The Job template (`deploy/kubernetes/train-job.yaml`).
    pub template: PathBuf,
    /// The PersistentVolumeClaim holding the datasets, the feature cache and the jobs directory.
    pub data_claim: String,
    /// Where the hub sees that volume.
    pub hub_data_dir: PathBuf,
    /// Where the training pod mounts it.
    pub pod_data_dir: PathBuf,
    /// The container's CPU request (a Kubernetes quantity, e.g. `"2"`).
    pub cpu: String,
    /// The container's memory request and limit (e.g. `"8Gi"`).
    pub memory: String,
    /// Timeout of one API request.
    pub request_timeout: Duration,
}

impl KubernetesConfig {
    /// The configuration of a hub running in a pod: the API server from the
    /// `KUBERNETES_SERVICE_HOST`/`_PORT` variables the kubelet sets (else
    /// `https://kubernetes.default.svc`), token, CA and namespace from [`SERVICE_ACCOUNT_DIR`].
    pub fn in_cluster(
        image: &str,
        template: PathBuf,
        data_claim: &str,
        hub_data_dir: PathBuf,
    ) -> Result<Self, ExecutorError> {
        let sa = Path::new(SERVICE_ACCOUNT_DIR);
        let ns_file = sa.join("namespace");
        let namespace = std::fs::read_to_string(&ns_file)
            .map_err(|e| {
                ExecutorError::Config(format!(
                    "cannot read {} ({e}): the hub is not running in a pod with a service account; give the API server, namespace and token explicitly",
                    ns_file.display()
                ))
            })?
            .trim()
            .to_string();
        let api_server = match (
            std::env::var("KUBERNETES_SERVICE_HOST"),
            std::env::var("KUBERNETES_SERVICE_PORT"),
        ) {
            (Ok(h), Ok(p)) if h.contains(':') => format!("https://[{h}]:{p}"),
            (Ok(h), Ok(p)) => format!("https://{h}:{p}"),
            _ => "https://kubernetes.default.svc".into(),
        };
        Ok(KubernetesConfig {
            api_server,
            namespace,
            token_file: sa.join("token"),
            ca_file: Some(sa.join("ca.crt")),
            image: image.into(),
            template,
            data_claim: data_claim.into(),
            pod_data_dir: hub_data_dir.clone(),
            hub_data_dir,
            cpu: "2".into(),
            memory: "8Gi".into(),
            request_timeout: Duration::from_secs(30),
        })
    }
}

/// Submits attempts as Kubernetes Jobs (see the module documentation).
pub struct KubernetesExecutor {
    config: KubernetesConfig,
    template: Value,
    agent: ureq::Agent,
    base: String,
}

impl std::fmt::Debug for KubernetesExecutor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KubernetesExecutor")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl KubernetesExecutor {
    /// An executor with `config`: reads and checks the template and the CA now, so a bad
    /// deployment fails at start-up rather than at the first job.
    pub fn new(config: KubernetesConfig) -> Result<Self, ExecutorError> {
        let template = load_template(&config.template)?;
        let base = config.api_server.trim_end_matches('/').to_string();
        if !(base.starts_with("https://") || base.starts_with("http://")) {
            return Err(ExecutorError::Config(format!(
                "API server `{base}` must be an http:// or https:// URL"
            )));
        }
        if !valid_dns_label(&config.namespace) {
            return Err(ExecutorError::Config(format!(
                "namespace `{}` is not a valid Kubernetes namespace name",
                config.namespace
            )));
        }
        let mut agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(config.request_timeout))
            .max_redirects(0);
        if base.starts_with("https://") {
            let Some(ca) = &config.ca_file else {
                return Err(ExecutorError::Config(format!(
                    "API server {base} is https but no CA file is given; pass the cluster's ca.crt"
                )));
            };
            let pem = std::fs::read(ca).map_err(ExecutorError::io("read the cluster CA", ca))?;
            let certs: Vec<_> = ureq::tls::parse_pem(&pem)
                .filter_map(|item| match item {
                    Ok(ureq::tls::PemItem::Certificate(c)) => Some(c),
                    _ => None,
                })
                .collect();
            if certs.is_empty() {
                return Err(ExecutorError::Config(format!(
                    "{} holds no PEM certificate; give the cluster's CA (ca.crt)",
                    ca.display()
                )));
            }
            // ring, as zenoh's TLS uses, rather than aws-lc-rs (a C build); rustls deprecates
            // it only for lacking post-quantum key exchange.
            #[allow(deprecated)]
            let ring = rustls::crypto::ring::default_provider();
            let tls = ureq::tls::TlsConfig::builder()
                .provider(ureq::tls::TlsProvider::Rustls)
                .root_certs(ureq::tls::RootCerts::new_with_certs(&certs))
                .unversioned_rustls_crypto_provider(Arc::new(ring))
                .build();
            agent = agent.tls_config(tls);
        }
        Ok(KubernetesExecutor {
            template,
            agent: agent.build().into(),
            base,
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &KubernetesConfig {
        &self.config
    }

    /// The Job name of attempt `attempt` of `job`.
    pub fn job_name(job: &str, attempt: u32) -> String {
        format!("rr-train-{job}-a{attempt}")
    }

    /// The template's placeholders and their values for one attempt (`ARGS` aside).
    pub fn variables(&self, run: &AttemptRun<'_>) -> BTreeMap<&'static str, String> {
        let c = &self.config;
        BTreeMap::from([
            ("JOB_NAME", Self::job_name(run.job.as_str(), run.attempt)),
            ("JOB_ID", run.job.as_str().to_string()),
            ("ATTEMPT", run.attempt.to_string()),
            ("NAMESPACE", c.namespace.clone()),
            ("IMAGE", c.image.clone()),
            ("CPU", c.cpu.clone()),
            ("MEMORY", c.memory.clone()),
            ("DATA_CLAIM", c.data_claim.clone()),
            ("DATA_MOUNT", c.pod_data_dir.display().to_string()),
        ])
    }

    /// The Job manifest of one attempt, as it is POSTed.
    pub fn manifest(&self, run: &AttemptRun<'_>) -> Result<Value, ExecutorError> {
        let args = rr_train_args(run.spec, run.artifact_dir, &|p| self.pod_path(p))?;
        let vars = self.variables(run);
        let m =
            render(&self.template, &vars, &args).map_err(|problem| self.template_error(problem))?;
        let name = &vars["JOB_NAME"];
        let check = |ptr: &str, want: &str| -> Result<(), ExecutorError> {
            match m.pointer(ptr).and_then(Value::as_str) {
                Some(v) if v == want => Ok(()),
                got => Err(self.template_error(format!(
                    "{ptr} renders to {got:?}, not `{want}`; keep the template's apiVersion, kind, ${{JOB_NAME}} and ${{NAMESPACE}}"
                ))),
            }
        };
        check("/apiVersion", "batch/v1")?;
        check("/kind", "Job")?;
        check("/metadata/name", name)?;
        check("/metadata/namespace", &self.config.namespace)?;
        Ok(m)
    }

    fn template_error(&self, problem: String) -> ExecutorError {
        ExecutorError::Template {
            path: self.config.template.clone(),
            problem,
        }
    }

    /// `path` (a hub path on the data volume) as the pod sees it.
    fn pod_path(&self, path: &Path) -> Result<String, ExecutorError> {
        let c = &self.config;
        let rel = path.strip_prefix(&c.hub_data_dir).map_err(|_| ExecutorError::Path {
            path: path.to_path_buf(),
            problem: format!(
                "is not on the data volume the training pod mounts (the hub's {}); keep the datasets, the feature cache and the jobs directory under it",
                c.hub_data_dir.display()
            ),
        })?;
        super::utf8(&c.pod_data_dir.join(rel))
    }

    fn jobs_url(&self) -> String {
        format!(
            "{}/apis/batch/v1/namespaces/{}/jobs",
            self.base, self.config.namespace
        )
    }

    fn token(&self) -> Result<String, ExecutorError> {
        let t = std::fs::read_to_string(&self.config.token_file).map_err(ExecutorError::io(
            "read the Kubernetes token",
            &self.config.token_file,
        ))?;
        Ok(t.trim().to_string())
    }

    /// One request; returns the status and body (any status: the caller decides).
    fn request(
        &self,
        method: &'static str,
        url: &str,
        body: Option<&[u8]>,
    ) -> Result<(u16, Vec<u8>), ExecutorError> {
        let auth = format!("Bearer {}", self.token()?);
        let transport = |e: ureq::Error| ExecutorError::Transport {
            method,
            url: url.to_string(),
            problem: e.to_string(),
        };
        let response = match (method, body) {
            ("POST", Some(b)) => self
                .agent
                .post(url)
                .header("Authorization", &auth)
                .header("Accept", "application/json")
                .header("Content-Type", "application/json")
                .send(b),
            ("DELETE", _) => self
                .agent
                .delete(url)
                .header("Authorization", &auth)
                .header("Accept", "application/json")
                .call(),
            _ => self
                .agent
                .get(url)
                .header("Authorization", &auth)
                .header("Accept", "application/json")
                .call(),
        }
        .map_err(transport)?;
        let status = response.status().as_u16();
        let bytes = response
            .into_body()
            .with_config()
            .limit(256 << 20)
            .read_to_vec()
            .map_err(transport)?;
        Ok((status, bytes))
    }

    /// A request whose answer must be 2xx JSON.
    fn json(
        &self,
        method: &'static str,
        url: &str,
        body: Option<&[u8]>,
    ) -> Result<Value, ExecutorError> {
        let (status, bytes) = self.request(method, url, body)?;
        if !(200..300).contains(&status) {
            return Err(api_error(method, url, status, &bytes));
        }
        serde_json::from_slice(&bytes).map_err(|e| ExecutorError::Transport {
            method,
            url: url.to_string(),
            problem: format!("the answer is not JSON ({e})"),
        })
    }

    /// Copies the part of the newest pod's log that `log.txt` does not have yet; returns the
    /// pod (or `None` when no pod exists yet).
    fn sync_log(&self, attempt: &ExecutorRef) -> Result<Option<Value>, ExecutorError> {
        let ns = &self.config.namespace;
        let url = format!(
            "{}/api/v1/namespaces/{ns}/pods?labelSelector=job-name%3D{}",
            self.base, attempt.handle
        );
        let pods = self.json("GET", &url, None)?;
        let Some(pod) = pods
            .get("items")
            .and_then(Value::as_array)
            .and_then(|items| {
                items.iter().max_by_key(|p| {
                    p.pointer("/metadata/creationTimestamp")
                        .and_then(Value::as_str)
                        .unwrap_or("")
                        .to_string()
                })
            })
            .cloned()
        else {
            return Ok(None);
        };
        let phase = pod.pointer("/status/phase").and_then(Value::as_str);
        let Some(name) = pod.pointer("/metadata/name").and_then(Value::as_str) else {
            return Ok(Some(pod));
        };
        if matches!(phase, Some("Pending") | None) {
            return Ok(Some(pod));
        }
        let url = format!("{}/api/v1/namespaces/{ns}/pods/{name}/log", self.base);
        let (status, bytes) = self.request("GET", &url, None)?;
        if !(200..300).contains(&status) {
            return Err(api_error("GET", &url, status, &bytes));
        }
        append_new_output(&attempt.log, attempt.log_start, &bytes)?;
        Ok(Some(pod))
    }
}

impl Executor for KubernetesExecutor {
    fn name(&self) -> &str {
        KUBERNETES
    }

    fn start(&self, run: &AttemptRun<'_>) -> Result<ExecutorRef, ExecutorError> {
        let manifest = self.manifest(run)?;
        let name = Self::job_name(run.job.as_str(), run.attempt);
        let body = serde_json::to_vec(&manifest)
            .map_err(|e| self.template_error(format!("does not serialise ({e})")))?;
        let url = self.jobs_url();
        let (status, bytes) = self.request("POST", &url, Some(&body))?;
        if status == 409 {
            tracing::warn!(job = %run.job, name, "the Kubernetes Job exists already (a hub stopped after submitting it); following it");
        } else if !(200..300).contains(&status) {
            return Err(api_error("POST", &url, status, &bytes));
        }
        let header = format!(
            "== rr-hub {} attempt {} (kubernetes Job {}/{name}) at unix ms {}\n",
            run.job,
            run.attempt,
            self.config.namespace,
            crate::fsutil::now_unix_ms()
        );
        let (_, log_start) = super::open_log_with_header(run.log, &header)?;
        tracing::info!(job = %run.job, attempt = run.attempt, name, "submitted the Kubernetes Job");
        Ok(ExecutorRef {
            executor: KUBERNETES.into(),
            handle: name,
            log: run.log.to_path_buf(),
            log_start,
        })
    }

    fn poll(&self, attempt: &ExecutorRef) -> Result<Option<Outcome>, ExecutorError> {
        let url = format!("{}/{}", self.jobs_url(), attempt.handle);
        let (status, bytes) = self.request("GET", &url, None)?;
        if status == 404 {
            return Ok(Some(Outcome::Lost {
                reason: format!(
                    "the Kubernetes Job {} no longer exists (deleted by someone, or by its ttlSecondsAfterFinished before the hub saw it end)",
                    attempt.handle
                ),
            }));
        }
        if !(200..300).contains(&status) {
            return Err(api_error("GET", &url, status, &bytes));
        }
        let job: Value = serde_json::from_slice(&bytes).map_err(|e| ExecutorError::Transport {
            method: "GET",
            url: url.clone(),
            problem: format!("the answer is not JSON ({e})"),
        })?;
        // The log first, so an ended attempt's last lines are in log.txt when it is judged.
        let pod = match self.sync_log(attempt) {
            Ok(pod) => pod,
            Err(e) => {
                tracing::warn!(job = attempt.handle, error = %e, "cannot copy the pod's log");
                let ended = job_outcome(&job, None).is_some();
                if ended {
                    let _ = crate::fsutil::append_line(
                        &attempt.log,
                        &format!("== rr-hub: the pod's log could not be copied: {e}"),
                    );
                }
                None
            }
        };
        if let Some(outcome) = job_outcome(&job, pod.as_ref()) {
            return Ok(Some(outcome));
        }
        if let Some(reason) = pod.as_ref().and_then(fatal_waiting) {
            self.kill(attempt)?;
            return Ok(Some(Outcome::Lost { reason }));
        }
        Ok(None)
    }

    fn kill(&self, attempt: &ExecutorRef) -> Result<(), ExecutorError> {
        let url = format!(
            "{}/{}?propagationPolicy=Background",
            self.jobs_url(),
            attempt.handle
        );
        let (status, bytes) = self.request("DELETE", &url, None)?;
        if (200..300).contains(&status) || status == 404 {
            Ok(())
        } else {
            Err(api_error("DELETE", &url, status, &bytes))
        }
    }

    fn outlives_hub(&self) -> bool {
        true
    }

    fn reattach(&self, attempt: &ExecutorRef) -> bool {
        if attempt.executor != KUBERNETES {
            return false;
        }
        let url = format!("{}/{}", self.jobs_url(), attempt.handle);
        matches!(self.request("GET", &url, None), Ok((200..=299, _)))
    }
}

/// How a Job ended, from its status (and its pod's container status, for the exit code); `None`
/// while it runs.
pub fn job_outcome(job: &Value, pod: Option<&Value>) -> Option<Outcome> {
    let count = |k: &str| {
        job.pointer(&format!("/status/{k}"))
            .and_then(Value::as_u64)
            .unwrap_or(0)
    };
    let condition = |kind: &str| {
        job.pointer("/status/conditions")
            .and_then(Value::as_array)
            .and_then(|cs| {
                cs.iter().find(|c| {
                    c.get("type").and_then(Value::as_str) == Some(kind)
                        && c.get("status").and_then(Value::as_str) == Some("True")
                })
            })
    };
    if count("succeeded") > 0 || condition("Complete").is_some() {
        return Some(Outcome::Exited { code: 0 });
    }
    let failed = condition("Failed");
    if count("failed") == 0 && failed.is_none() {
        return None;
    }
    let terminated = pod.and_then(|p| {
        p.pointer("/status/containerStatuses")
            .and_then(Value::as_array)
            .and_then(|cs| cs.first())
            .and_then(|c| c.pointer("/state/terminated"))
    });
    if let Some(t) = terminated {
        let reason = t.get("reason").and_then(Value::as_str).unwrap_or("");
        let code = t.get("exitCode").and_then(Value::as_i64);
        if reason == "OOMKilled" {
            return Some(Outcome::Lost {
                reason: format!(
                    "the pod was killed for exceeding its memory limit (OOMKilled, exit code {}); raise the executor's memory",
                    code.unwrap_or(137)
                ),
            });
        }
        if let Some(signal) = t.get("signal").and_then(Value::as_i64).filter(|s| *s > 0) {
            return Some(Outcome::Signalled {
                signal: signal as i32,
            });
        }
        if let Some(code) = code {
            return Some(Outcome::Exited { code: code as i32 });
        }
    }
    let why = failed
        .map(|c| {
            format!(
                "{}: {}",
                c.get("reason").and_then(Value::as_str).unwrap_or("Failed"),
                c.get("message").and_then(Value::as_str).unwrap_or("")
            )
        })
        .unwrap_or_else(|| "a pod failed".into());
    Some(Outcome::Lost {
        reason: format!("the Kubernetes Job failed without an exit status ({why})"),
    })
}

/// A pod that will never start (a bad image, a missing secret): why.
fn fatal_waiting(pod: &Value) -> Option<String> {
    let waiting = pod
        .pointer("/status/containerStatuses")
        .and_then(Value::as_array)?
        .first()?
        .pointer("/state/waiting")?;
    let reason = waiting.get("reason").and_then(Value::as_str)?;
    FATAL_WAITING.contains(&reason).then(|| {
        format!(
            "the training pod cannot start: {reason}: {}; check the executor's image and the pod's configuration",
            waiting.get("message").and_then(Value::as_str).unwrap_or("")
        )
    })
}

/// An error status as an error: the API's `Status.message` and what to do.
fn api_error(method: &'static str, url: &str, status: u16, body: &[u8]) -> ExecutorError {
    let message = serde_json::from_slice::<Value>(body)
        .ok()
        .and_then(|v| v.get("message").and_then(Value::as_str).map(str::to_string))
        .unwrap_or_else(|| {
            let text = String::from_utf8_lossy(body);
            text.chars()
                .take(300)
                .collect::<String>()
                .trim()
                .to_string()
        });
    let hint = match status {
        401 => "; the token is not accepted: check the service account token file",
        403 => {
            "; the hub's service account lacks a permission: apply deploy/kubernetes/rbac.yaml (create/get/delete jobs, list pods, get pods/log)"
        }
        404 => "; check the namespace and the API server URL",
        422 => "; the API refused the rendered Job: check deploy/kubernetes/train-job.yaml",
        500..=599 => "; the API server failed: the attempt is retried",
        _ => "",
    };
    ExecutorError::Api {
        method,
        url: url.to_string(),
        status,
        message,
        hint,
    }
}

/// Appends the part of `output` (the attempt's whole output so far) that the log, from
/// `start`, does not hold yet.
fn append_new_output(log: &Path, start: u64, output: &[u8]) -> Result<(), ExecutorError> {
    let len = std::fs::metadata(log)
        .map_err(ExecutorError::io("read the size of the job log", log))?
        .len();
    let have = usize::try_from(len.saturating_sub(start)).unwrap_or(usize::MAX);
    if output.len() <= have {
        return Ok(());
    }
    let mut f = OpenOptions::new()
        .append(true)
        .open(log)
        .map_err(ExecutorError::io("open the job log", log))?;
    f.write_all(&output[have..])
        .and_then(|()| f.flush())
        .map_err(ExecutorError::io("write the job log", log))
}

/// Reads the template: JSON, with whole-line `#` comments (YAML comments) left out.
pub fn load_template(path: &Path) -> Result<Value, ExecutorError> {
    let text =
        std::fs::read_to_string(path).map_err(ExecutorError::io("read the Job template", path))?;
    // Comment lines become empty lines, so serde_json's line numbers match the file's.
    let json: String = text
        .lines()
        .map(|l| {
            if l.trim_start().starts_with('#') {
                ""
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    serde_json::from_str(&json).map_err(|e| ExecutorError::Template {
        path: path.to_path_buf(),
        problem: format!(
            "is not JSON-style YAML ({e}); write it in YAML's JSON subset, comments on their own lines"
        ),
    })
}

/// Substitutes `${NAME}` in every string of `template` and splices `args` for an array
/// element `"${ARGS}"`.
pub fn render(
    template: &Value,
    vars: &BTreeMap<&str, String>,
    args: &[String],
) -> Result<Value, String> {
    Ok(match template {
        Value::String(s) if s == "${ARGS}" => {
            return Err("${ARGS} must be an element of an array (the container's args)".into());
        }
        Value::String(s) => Value::String(substitute(s, vars)?),
        Value::Array(items) => {
            let mut out = Vec::with_capacity(items.len());
            for item in items {
                if item.as_str() == Some("${ARGS}") {
                    out.extend(args.iter().cloned().map(Value::String));
                } else {
                    out.push(render(item, vars, args)?);
                }
            }
            Value::Array(out)
        }
        Value::Object(map) => {
            let mut out = serde_json::Map::new();
            for (k, v) in map {
                out.insert(k.clone(), render(v, vars, args)?);
            }
            Value::Object(out)
        }
        other => other.clone(),
    })
}

fn substitute(s: &str, vars: &BTreeMap<&str, String>) -> Result<String, String> {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(at) = rest.find("${") {
        out.push_str(&rest[..at]);
        let after = &rest[at + 2..];
        let Some(end) = after.find('}') else {
            return Err(format!("unclosed placeholder in \"{s}\""));
        };
        let name = &after[..end];
        match vars.get(name) {
            Some(v) => out.push_str(v),
            None => {
                return Err(format!(
                    "unknown placeholder ${{{name}}} in \"{s}\"; known: {}, and ARGS",
                    vars.keys().copied().collect::<Vec<_>>().join(", ")
                ));
            }
        }
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

fn valid_dns_label(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 63
        && s.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
        && !s.starts_with('-')
        && !s.ends_with('-')
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use serde_json::json;

    fn vars() -> BTreeMap<&'static str, String> {
        BTreeMap::from([
            ("JOB_NAME", "rr-train-job-000001-a1".to_string()),
            ("IMAGE", "img:1".into()),
        ])
    }

    #[test]
    fn placeholders_are_filled_in_strings_and_args_spliced() {
        let t = json!({"name": "${JOB_NAME}", "c": [{"image": "reg/${IMAGE}", "args": ["${ARGS}", "tail"]}], "n": 0});
        let args = vec![
            "fit".to_string(),
            "--out".into(),
            "/d/\"quoted\" ${IMAGE}".into(),
        ];
        let r = render(&t, &vars(), &args).unwrap();
        assert_eq!(r["name"], "rr-train-job-000001-a1");
        assert_eq!(r["c"][0]["image"], "reg/img:1");
        // Values are data: a quote or a placeholder in an argument is passed on as it is.
        assert_eq!(
            r["c"][0]["args"],
            json!(["fit", "--out", "/d/\"quoted\" ${IMAGE}", "tail"])
        );
        assert_eq!(r["n"], 0);
    }

    #[test]
    fn an_unknown_or_misplaced_placeholder_is_named() {
        let e = render(&json!({"x": "${NOPE}"}), &vars(), &[]).unwrap_err();
        assert!(e.contains("${NOPE}") && e.contains("JOB_NAME"), "{e}");
        let e = render(&json!({"x": "${ARGS}"}), &vars(), &[]).unwrap_err();
        assert!(e.contains("array"), "{e}");
        let e = render(&json!({"x": "${JOB_NAME"}), &vars(), &[]).unwrap_err();
        assert!(e.contains("unclosed"), "{e}");
    }

    #[test]
    fn the_shipped_template_renders_to_a_batch_v1_job() {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/kubernetes/train-job.yaml");
        let t = load_template(&path).unwrap();
        let mut v = vars();
        for (k, val) in [
            ("JOB_ID", "job-000001"),
            ("ATTEMPT", "1"),
            ("NAMESPACE", "fleet"),
            ("CPU", "2"),
            ("MEMORY", "8Gi"),
            ("DATA_CLAIM", "rr-data"),
            ("DATA_MOUNT", "/data"),
        ] {
            v.insert(k, val.into());
        }
        let r = render(&t, &v, &["fit".into()]).unwrap();
        assert_eq!(r["apiVersion"], "batch/v1");
        assert_eq!(r["kind"], "Job");
        assert_eq!(r["spec"]["backoffLimit"], 0);
        assert!(r["spec"]["ttlSecondsAfterFinished"].as_u64().unwrap() > 0);
        assert_eq!(
            r["metadata"]["labels"]["app.kubernetes.io/name"],
            "rr-train"
        );
        assert_eq!(
            r["metadata"]["labels"]["roadrunner.fleet/job-id"],
            "job-000001"
        );
        let pod = &r["spec"]["template"]["spec"];
        assert_eq!(pod["restartPolicy"], "Never");
        assert_eq!(pod["containers"][0]["args"], json!(["fit"]));
        assert_eq!(
            pod["volumes"][0]["persistentVolumeClaim"]["claimName"],
            "rr-data"
        );
        assert_eq!(
            pod["containers"][0]["volumeMounts"][0]["mountPath"],
            "/data"
        );
    }

    #[test]
    fn job_status_maps_to_outcomes() {
        assert_eq!(job_outcome(&json!({"status": {"active": 1}}), None), None);
        assert_eq!(job_outcome(&json!({}), None), None);
        assert_eq!(
            job_outcome(&json!({"status": {"succeeded": 1}}), None),
            Some(Outcome::Exited { code: 0 })
        );
        let failed = json!({"status": {"failed": 1, "conditions": [
            {"type": "Failed", "status": "True", "reason": "BackoffLimitExceeded", "message": "Job has reached the specified backoff limit"}]}});
        let pod =
            |t: Value| json!({"status": {"containerStatuses": [{"state": {"terminated": t}}]}});
        assert_eq!(
            job_outcome(
                &failed,
                Some(&pod(json!({"exitCode": 1, "reason": "Error"})))
            ),
            Some(Outcome::Exited { code: 1 })
        );
        assert_eq!(
            job_outcome(&failed, Some(&pod(json!({"exitCode": 137, "signal": 9})))),
            Some(Outcome::Signalled { signal: 9 })
        );
        let Some(Outcome::Lost { reason }) = job_outcome(
            &failed,
            Some(&pod(json!({"exitCode": 137, "reason": "OOMKilled"}))),
        ) else {
            panic!("OOMKilled must be lost with its reason");
        };
        assert!(
            reason.contains("OOMKilled") && reason.contains("memory"),
            "{reason}"
        );
        let Some(Outcome::Lost { reason }) = job_outcome(&failed, None) else {
            panic!("a failed Job without a pod is lost");
        };
        assert!(reason.contains("BackoffLimitExceeded"), "{reason}");
        // A Complete condition without counts (a Job whose pods were already removed).
        let done = json!({"status": {"conditions": [{"type": "Complete", "status": "True"}]}});
        assert_eq!(job_outcome(&done, None), Some(Outcome::Exited { code: 0 }));
    }

    #[test]
    fn a_pod_that_cannot_pull_its_image_is_fatal() {
        let pod = json!({"status": {"containerStatuses": [{"state": {"waiting": {"reason": "ImagePullBackOff", "message": "back-off pulling image"}}}]}});
        let why = fatal_waiting(&pod).unwrap();
        assert!(
            why.contains("ImagePullBackOff") && why.contains("image"),
            "{why}"
        );
        let starting = json!({"status": {"containerStatuses": [{"state": {"waiting": {"reason": "ContainerCreating"}}}]}});
        assert_eq!(fatal_waiting(&starting), None);
    }

    #[test]
    fn only_new_output_is_appended_to_the_log() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("log.txt");
        std::fs::write(&log, "earlier attempt\n== header\n").unwrap();
        let start = std::fs::metadata(&log).unwrap().len();
        append_new_output(&log, start, b"line 1\n").unwrap();
        append_new_output(&log, start, b"line 1\n").unwrap();
        append_new_output(&log, start, b"line 1\nline 2\n").unwrap();
        assert_eq!(
            std::fs::read_to_string(&log).unwrap(),
            "earlier attempt\n== header\nline 1\nline 2\n"
        );
    }

    #[test]
    fn api_errors_say_what_to_do() {
        let e = api_error(
            "POST",
            "http://k/apis/batch/v1/namespaces/fleet/jobs",
            403,
            br#"{"kind":"Status","message":"jobs.batch is forbidden: User \"system:serviceaccount:fleet:rr-hub\" cannot create resource \"jobs\""}"#,
        )
        .to_string();
        assert!(
            e.contains("HTTP 403") && e.contains("cannot create resource"),
            "{e}"
        );
        assert!(e.contains("rbac.yaml"), "{e}");
        let e = api_error("GET", "http://k/x", 500, b"internal error").to_string();
        assert!(e.contains("HTTP 500: internal error"), "{e}");
    }

    fn config(dir: &Path) -> KubernetesConfig {
        KubernetesConfig {
            api_server: "https://10.0.0.1:6443".into(),
            namespace: "fleet".into(),
            token_file: dir.join("token"),
            ca_file: None,
            image: "rr-train:1".into(),
            template: Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../deploy/kubernetes/train-job.yaml"),
            data_claim: "rr-data".into(),
            hub_data_dir: "/srv/hub".into(),
            pod_data_dir: "/data".into(),
            cpu: "2".into(),
            memory: "8Gi".into(),
            request_timeout: Duration::from_secs(1),
        }
    }

    #[test]
    fn a_bad_deployment_is_refused_when_the_executor_is_made() {
        let dir = tempfile::tempdir().unwrap();
        let e = KubernetesExecutor::new(config(dir.path()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no CA file"), "{e}");
        let pem = dir.path().join("ca.crt");
        std::fs::write(&pem, "not a certificate").unwrap();
        let mut c = config(dir.path());
        c.ca_file = Some(pem);
        let e = KubernetesExecutor::new(c).unwrap_err().to_string();
        assert!(e.contains("holds no PEM certificate"), "{e}");
        let mut c = config(dir.path());
        c.namespace = "Fleet_1".into();
        let e = KubernetesExecutor::new(c).unwrap_err().to_string();
        assert!(e.contains("namespace `Fleet_1`"), "{e}");
        let bad = dir.path().join("t.yaml");
        std::fs::write(&bad, "# a comment\n{\n  \"kind\": Job\n}\n").unwrap();
        let mut c = config(dir.path());
        c.api_server = "http://127.0.0.1:1".into();
        c.template = bad;
        let e = KubernetesExecutor::new(c).unwrap_err().to_string();
        // The line number counts the comment line.
        assert!(e.contains("line 3") && e.contains("JSON subset"), "{e}");
    }

    #[test]
    fn paths_outside_the_shared_volume_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(dir.path());
        c.api_server = "http://127.0.0.1:1".into();
        let k = KubernetesExecutor::new(c).unwrap();
        assert_eq!(
            k.pod_path(Path::new("/srv/hub/jobs/job-000001/artifact"))
                .unwrap(),
            "/data/jobs/job-000001/artifact"
        );
        let e = k
            .pod_path(Path::new("/home/me/datasets"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/home/me/datasets") && e.contains("/srv/hub"),
            "{e}"
        );
    }

    #[test]
    fn names_are_valid_kubernetes_names() {
        let n = KubernetesExecutor::job_name("job-000042", 3);
        assert_eq!(n, "rr-train-job-000042-a3");
        assert!(valid_dns_label(&n));
        assert!(!valid_dns_label("Fleet"));
        assert!(!valid_dns_label("-x"));
        assert!(!valid_dns_label(""));
    }
}
