//! The deployment's Zenoh security (deploy/README.md): the router, edge and operator configs of
//! `deploy/` parse as Zenoh configurations; a router opened from `deploy/zenoh-router.json5` on
//! localhost (certificates from `scripts/dev-certs`) refuses sessions without a certificate,
//! without a password or with a wrong one, and its access control keeps a vehicle off the
//! hub's assignment and model keys and off another vehicle's keys, while the hub's assignment
//! reaches the vehicles; and even on an open transport a forged or edited assignment fails
//! `verify_assignment`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use model_registry::manifest::{ASSIGNMENT_FORMAT, ModelAssignment, VersionId};
use model_registry::signing::{
    SignedDocument, SigningError, load_or_create_signing_key, public_key_hex, sign_document,
    verify_assignment,
};
use zenoh::Wait;
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::sample::Locality;

/// How long a message that access control should drop is waited for.
const DENIED_WAIT: Duration = Duration::from_millis(1500);
/// The most a message that should pass may take (sessions still exchanging declarations).
const ALLOWED_WAIT: Duration = Duration::from_secs(10);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn deploy_text(name: &str) -> String {
    let path = repo().join("deploy").join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The `@NAME@` placeholders of a config's text (comments included: they document them).
fn placeholders(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(start) = rest.find('@') {
        let after = &rest[start + 1..];
        let len = after
            .find(|c: char| !(c.is_ascii_uppercase() || c == '_'))
            .unwrap_or(after.len());
        if len > 0 && after[len..].starts_with('@') {
            out.insert(after[..len].to_string());
            rest = &after[len + 1..];
        } else {
            rest = after;
        }
    }
    out
}

/// `text` with each `(from, to)` replaced; every `from` must occur (a renamed placeholder or
/// path fails here, not as a puzzling connection failure), and no placeholder may remain.
fn substitute(name: &str, text: &str, pairs: &[(&str, String)]) -> String {
    let mut out = text.to_string();
    for (from, to) in pairs {
        assert!(out.contains(from), "{name} has no `{from}` to replace");
        out = out.replace(from, to);
    }
    let left = placeholders(&out);
    assert!(left.is_empty(), "{name}: placeholders left: {left:?}");
    out
}

fn parse(name: &str, text: &str) -> zenoh::Config {
    zenoh::Config::from_json5(text).unwrap_or_else(|e| panic!("{name} does not parse: {e}"))
}

fn json(config: &zenoh::Config, key: &str) -> serde_json::Value {
    let text = config
        .get_json(key)
        .unwrap_or_else(|e| panic!("config key {key}: {e}"));
    serde_json::from_str(&text).unwrap()
}

/// A lab deployment in a temporary directory: certificates made by `scripts/dev-certs`, a user
/// dictionary, and the deploy configs rendered for it.
struct Lab {
    dir: tempfile::TempDir,
    port: u16,
}

const CLIENTS: [&str; 4] = ["rr-hub", "rr-operator", "veh-1", "veh-2"];

fn password(user: &str) -> String {
    format!("pw-{user}-7f3a9c")
}

impl Lab {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let tls = dir.path().join("tls");
        let out = Command::new(repo().join("scripts/dev-certs"))
            .arg(&tls)
            .args(["--hub-host", "127.0.0.1"])
            .args(CLIENTS)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "scripts/dev-certs: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let users: String = CLIENTS
            .iter()
            .map(|u| format!("{u}:{}\n", password(u)))
            .collect();
        std::fs::write(dir.path().join("zenoh-users.txt"), users).unwrap();
        Self {
            dir,
            port: rr_tests::free_port(),
        }
    }

    fn etc(&self) -> String {
        format!("{}/", self.dir.path().display())
    }

    /// The router of `deploy/zenoh-router.json5`; `declarations_visible` adds a rule telling
    /// every session of every subscriber and queryable, so that forgers send their messages
    /// (Zenoh sends a put only toward a declared subscriber) and the ingress rules are what
    /// stops them, as for a modified client that sends regardless.
    fn router_config(&self, declarations_visible: bool) -> zenoh::Config {
        let mut text = substitute(
            "zenoh-router.json5",
            &deploy_text("zenoh-router.json5"),
            &[
                ("tls/[::]:7447", format!("tls/127.0.0.1:{}", self.port)),
                ("/etc/roadrunner/", self.etc()),
            ],
        );
        if declarations_visible {
            // The first `rules: [` is the rule list (the policies' come after it).
            for (from, to) in [
                (
                    "rules: [",
                    r#"rules: [{ id: "test-visible", messages: ["declare_subscriber",
                       "declare_queryable"], flows: ["egress"], permission: "allow",
                       key_exprs: ["**"] },"#,
                ),
                ("subjects: [", r#"subjects: [{ id: "test-anyone" },"#),
                (
                    "policies: [",
                    r#"policies: [{ rules: ["test-visible"], subjects: ["test-anyone"] },"#,
                ),
            ] {
                assert!(text.contains(from), "zenoh-router.json5 has no `{from}`");
                text = text.replacen(from, to, 1);
            }
        }
        parse("zenoh-router.json5", &text)
    }

    /// `deploy/zenoh-edge.json5` for `user` with `password` and the client certificate `cert`.
    fn edge_config(&self, user: &str, password: &str, cert: &str) -> zenoh::Config {
        let text = substitute(
            "zenoh-edge.json5",
            &deploy_text("zenoh-edge.json5"),
            &[
                (
                    "tls/@HUB_HOST@:7447",
                    format!("tls/127.0.0.1:{}", self.port),
                ),
                ("@HUB_HOST@", "127.0.0.1".into()),
                ("@VEHICLE_ID@", user.to_string()),
                ("@VEHICLE_PASSWORD@", password.to_string()),
                (
                    "/etc/roadrunner/tls/vehicle.",
                    format!("{}tls/{cert}.", self.etc()),
                ),
                ("/etc/roadrunner/", self.etc()),
            ],
        );
        parse("zenoh-edge.json5", &text)
    }

    /// `deploy/zenoh-operator.json5` as `user` (rr-operator, or rr-hub for a hub-side tool).
    fn operator_config(&self, user: &str) -> zenoh::Config {
        let text = substitute(
            "zenoh-operator.json5",
            &deploy_text("zenoh-operator.json5"),
            &[
                (
                    "tls/@HUB_HOST@:7447",
                    format!("tls/127.0.0.1:{}", self.port),
                ),
                ("@HUB_HOST@", "127.0.0.1".into()),
                ("@OPERATOR_PASSWORD@", password(user)),
                ("rr-operator", user.to_string()),
                ("/etc/roadrunner/", self.etc()),
            ],
        );
        parse("zenoh-operator.json5", &text)
    }
}

fn open(config: zenoh::Config, who: &str) -> zenoh::Session {
    zenoh::open(config)
        .wait()
        .unwrap_or_else(|e| panic!("{who}: cannot open a session: {e}"))
}

fn connected(session: &zenoh::Session) -> bool {
    session.info().routers_zid().wait().next().is_some()
}

/// Waits until a peer session has its link to the router.
fn wait_connected(session: &zenoh::Session, who: &str) {
    let deadline = Instant::now() + ALLOWED_WAIT;
    while !connected(session) {
        assert!(
            Instant::now() < deadline,
            "{who} did not connect to the router"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// (key, payload) of every sample a subscriber on `key` receives.
type Received = Arc<Mutex<Vec<(String, String)>>>;

fn collect(session: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Received) {
    let got: Received = Arc::default();
    let sink = got.clone();
    let sub = session
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            let payload = s.payload().try_to_string().unwrap_or_default().to_string();
            sink.lock()
                .unwrap()
                .push((s.key_expr().to_string(), payload));
        })
        .wait()
        .unwrap();
    (sub, got)
}

fn received(got: &Received) -> Vec<(String, String)> {
    got.lock().unwrap().clone()
}

/// Replies (payloads) to a get on `key` from every queryable.
fn get_all(session: &zenoh::Session, key: &str) -> Vec<String> {
    let replies = session
        .get(key)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(DENIED_WAIT)
        .wait()
        .unwrap();
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            out.push(sample.payload().try_to_string().unwrap().to_string());
        }
    }
    out.sort();
    out
}

/// A signed assignment of `group` by the key in `key_file` (made there on first use), and that
/// key's public half.
fn signed_assignment(key_file: &Path, group: &str, seq: u64) -> (SignedDocument, String) {
    let key = load_or_create_signing_key(key_file).unwrap();
    let a = ModelAssignment {
        format: ASSIGNMENT_FORMAT.to_string(),
        group: group.to_string(),
        production: Some(VersionId(3)),
        candidate: Some(VersionId(4)),
        audit_seq: seq,
        issued_unix_ms: 1_760_000_000_000,
        key_id: public_key_hex(&key),
    };
    (sign_document(&key, &a).unwrap(), public_key_hex(&key))
}

/// Every string in a JSON value (a mode-dependent list is a list or an object of lists).
fn strings(value: &serde_json::Value) -> Vec<String> {
    match value {
        serde_json::Value::String(s) => vec![s.clone()],
        serde_json::Value::Array(a) => a.iter().flat_map(strings).collect(),
        serde_json::Value::Object(o) => o.values().flat_map(strings).collect(),
        _ => Vec::new(),
    }
}

#[test]
fn the_deploy_configs_parse_and_say_what_the_deployment_needs() {
    // The router's file has no placeholder: rr-hub loads it as it is.
    let router_text = deploy_text("zenoh-router.json5");
    assert_eq!(placeholders(&router_text), BTreeSet::new());
    let router = zenoh::Config::from_file(repo().join("deploy/zenoh-router.json5"))
        .unwrap_or_else(|e| panic!("deploy/zenoh-router.json5: {e}"));
    assert_eq!(json(&router, "mode"), "router");
    let listen = strings(&json(&router, "listen/endpoints"));
    assert!(
        !listen.is_empty() && listen.iter().all(|e| e.starts_with("tls/")),
        "{listen:?}"
    );
    assert_eq!(json(&router, "transport/link/tls/enable_mtls"), true);
    assert_eq!(
        json(&router, "transport/auth/usrpwd/dictionary_file"),
        "/etc/roadrunner/zenoh-users.txt"
    );
    assert_eq!(json(&router, "access_control/enabled"), true);
    assert_eq!(json(&router, "access_control/default_permission"), "deny");
    // Every subject binds a user name to the same certificate common name.
    let subjects = json(&router, "access_control/subjects");
    let mut ids = Vec::new();
    for s in subjects.as_array().unwrap() {
        let id = s["id"].as_str().unwrap();
        assert_eq!(s["usernames"], serde_json::json!([id]), "subject {id}");
        assert_eq!(
            s["cert_common_names"],
            serde_json::json!([id]),
            "subject {id}"
        );
        ids.push(id.to_string());
    }
    assert_eq!(ids, ["rr-hub", "rr-operator", "veh-1", "veh-2"]);

    let edge_text = deploy_text("zenoh-edge.json5");
    assert_eq!(
        placeholders(&edge_text),
        ["HUB_HOST", "VEHICLE_ID", "VEHICLE_PASSWORD"]
            .map(String::from)
            .into()
    );
    let edge = parse(
        "zenoh-edge.json5",
        &substitute(
            "zenoh-edge.json5",
            &edge_text,
            &[
                ("@HUB_HOST@", "hub.fleet.example".into()),
                ("@VEHICLE_ID@", "veh-7".into()),
                ("@VEHICLE_PASSWORD@", "s3cret".into()),
            ],
        ),
    );
    assert_eq!(json(&edge, "mode"), "peer");
    assert_eq!(
        strings(&json(&edge, "connect/endpoints")),
        ["tls/hub.fleet.example:7447"]
    );
    assert!(strings(&json(&edge, "listen/endpoints")).is_empty());
    assert_eq!(json(&edge, "transport/auth/usrpwd/user"), "veh-7");
    assert_eq!(
        json(&edge, "transport/link/tls/verify_name_on_connect"),
        true
    );
    assert_eq!(
        json(&edge, "transport/link/tls/connect_certificate"),
        "/etc/roadrunner/tls/vehicle.crt"
    );

    let operator_text = deploy_text("zenoh-operator.json5");
    assert_eq!(
        placeholders(&operator_text),
        ["HUB_HOST", "OPERATOR_PASSWORD"].map(String::from).into()
    );
    let operator = parse(
        "zenoh-operator.json5",
        &substitute(
            "zenoh-operator.json5",
            &operator_text,
            &[
                ("@HUB_HOST@", "hub.fleet.example".into()),
                ("@OPERATOR_PASSWORD@", "s3cret".into()),
            ],
        ),
    );
    assert_eq!(json(&operator, "mode"), "client");
    assert_eq!(json(&operator, "transport/auth/usrpwd/user"), "rr-operator");
    assert_eq!(
        strings(&json(&operator, "connect/endpoints")),
        ["tls/hub.fleet.example:7447"]
    );
}

/// Puts `payload` on `key` from `session` every 100 ms until `done` or `ALLOWED_WAIT`.
fn put_until(session: &zenoh::Session, key: &str, payload: &str, done: impl Fn() -> bool) {
    let deadline = Instant::now() + ALLOWED_WAIT;
    while !done() {
        assert!(Instant::now() < deadline, "nothing put on {key} arrived");
        session.put(key, payload).wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn rogue_sessions_cannot_inject_assignments_models_or_another_vehicles_data() {
    rogue_sessions_are_refused_or_filtered(false);
}

#[test]
fn forgers_that_know_every_subscriber_are_still_filtered() {
    rogue_sessions_are_refused_or_filtered(true);
}

fn rogue_sessions_are_refused_or_filtered(declarations_visible: bool) {
    zenoh::try_init_log_from_env();
    let lab = Lab::new();
    let router = open(lab.router_config(declarations_visible), "the router");
    // The hub's model queryable, on its own session (the router).
    let _models = router
        .declare_queryable("hub/models/*/manifest")
        .callback(|q| {
            let _ = q.reply(q.key_expr().clone(), "hub manifest").wait();
        })
        .wait()
        .unwrap();
    let hub = open(lab.operator_config("rr-hub"), "rr-hub");
    let operator = open(lab.operator_config("rr-operator"), "rr-operator");
    let veh1 = open(
        lab.edge_config("veh-1", &password("veh-1"), "veh-1"),
        "veh-1",
    );
    let veh2 = open(
        lab.edge_config("veh-2", &password("veh-2"), "veh-2"),
        "veh-2",
    );
    wait_connected(&veh1, "veh-1");
    wait_connected(&veh2, "veh-2");
    // The same vehicles as clients: Zenoh's router forwards between a peer and a client but
    // not between two peers, so these are the receivers on which the router's filtering (and
    // not the topology) is what a forgery meets.
    let as_client = |user: &str| {
        let mut c = lab.edge_config(user, &password(user), user);
        c.insert_json5("mode", "\"client\"").unwrap();
        open(c, &format!("{user} as a client"))
    };
    let veh1c = as_client("veh-1");
    let veh2c = as_client("veh-2");
    let _alive = veh1
        .liveliness()
        .declare_token("fleet/veh-1/alive")
        .wait()
        .unwrap();

    // Sessions the router must refuse, and one it accepts but whose certificate names another
    // vehicle than its user (access control then matches no subject: default deny).
    let mut no_password = lab.edge_config("veh-1", "unused", "veh-1");
    no_password
        .insert_json5("transport/auth/usrpwd/user", "null")
        .unwrap();
    no_password
        .insert_json5("transport/auth/usrpwd/password", "null")
        .unwrap();
    let mut no_certificate = lab.edge_config("veh-1", &password("veh-1"), "veh-1");
    // Presents no certificate (the router's mTLS must refuse it, not the client's loader).
    no_certificate
        .insert_json5("transport/link/tls/enable_mtls", "false")
        .unwrap();
    no_certificate
        .insert_json5("transport/link/tls/connect_certificate", "null")
        .unwrap();
    no_certificate
        .insert_json5("transport/link/tls/connect_private_key", "null")
        .unwrap();
    let refused = [
        ("no password", open(no_password, "no password")),
        (
            "a wrong password",
            open(
                lab.edge_config("veh-1", "not-the-password", "veh-1"),
                "wrong password",
            ),
        ),
        ("no certificate", open(no_certificate, "no certificate")),
        (
            "an unknown user",
            open(
                lab.edge_config("veh-9", &password("veh-1"), "veh-1"),
                "unknown user",
            ),
        ),
    ];
    let other_certificate = open(
        lab.edge_config("veh-1", &password("veh-1"), "veh-2"),
        "veh-1 with veh-2's certificate",
    );
    wait_connected(&other_certificate, "veh-1 with veh-2's certificate");

    let (_s1, veh2_assignments) = collect(&veh2, "hub/assignments/canary");
    let (_s2, hub_status) = collect(&hub, "fleet/*/status");
    let (_s3, operator_status) = collect(&operator, "fleet/*/status");
    let (_s4, veh1_sees_veh2) = collect(&veh1c, "fleet/veh-2/**");
    let (_s5, veh2c_assignments) = collect(&veh2c, "hub/assignments/canary");
    // What reaches the hub itself: its own session is the router.
    let (_s6, router_hub_keys) = collect(&router, "hub/**");
    let (_s7, router_status) = collect(&router, "fleet/*/status");

    // The hub's user publishes an assignment the vehicle receives and can verify.
    let (genuine, hub_key) = signed_assignment(&lab.dir.path().join("hub.key"), "canary", 5);
    let genuine = serde_json::to_string(&genuine).unwrap();
    put_until(&hub, "hub/assignments/canary", &genuine, || {
        !received(&veh2_assignments).is_empty()
    });
    let (key, payload) = received(&veh2_assignments)[0].clone();
    assert_eq!(key, "hub/assignments/canary");
    let doc: SignedDocument = serde_json::from_str(&payload).unwrap();
    assert_eq!(verify_assignment(&doc, &hub_key).unwrap().audit_seq, 5);

    // Each vehicle's own status reaches the hub and the operator.
    let both = |got: &Received| {
        let keys: BTreeSet<String> = received(got).into_iter().map(|(k, _)| k).collect();
        keys.contains("fleet/veh-1/status") && keys.contains("fleet/veh-2/status")
    };
    let deadline = Instant::now() + ALLOWED_WAIT;
    while !(both(&hub_status) && both(&operator_status)) {
        assert!(
            Instant::now() < deadline,
            "vehicle status did not reach the hub and the operator"
        );
        veh1.put("fleet/veh-1/status", "veh-1 status")
            .wait()
            .unwrap();
        veh2.put("fleet/veh-2/status", "veh-2 status")
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }

    // The window: every forbidden message is tried every 100 ms for DENIED_WAIT, beside the
    // vehicles' own status, which must keep arriving (so the wait was long enough).
    let _forged_models = veh1
        .declare_queryable("hub/models/v1/manifest")
        .callback(|q| {
            let _ = q.reply(q.key_expr().clone(), "forged by veh-1").wait();
        })
        .wait()
        .unwrap();
    let before = received(&hub_status).len();
    let mut forgers: Vec<(&str, &zenoh::Session)> =
        refused.iter().map(|(who, s)| (*who, s)).collect();
    forgers.push(("veh-1", &veh1));
    forgers.push(("veh-1 as a client", &veh1c));
    forgers.push(("rr-operator", &operator));
    forgers.push(("veh-1 with veh-2's certificate", &other_certificate));
    let end = Instant::now() + DENIED_WAIT;
    while Instant::now() < end {
        for (who, s) in &forgers {
            let forged = format!("forged by {who}");
            let mut keys = vec!["hub/assignments/canary", "fleet/veh-2/status"];
            if !who.starts_with("veh-1") {
                keys.push("fleet/veh-1/status");
            }
            // Remote only: the forger's own subscribers would see it locally.
            for key in keys {
                s.put(key, forged.as_str())
                    .allowed_destination(Locality::Remote)
                    .wait()
                    .unwrap();
            }
        }
        veh1.put("fleet/veh-1/status", "veh-1 status")
            .wait()
            .unwrap();
        veh2.put("fleet/veh-2/status", "veh-2 status")
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    // A vehicle fetching a model gets the hub's manifest only.
    assert_eq!(get_all(&veh2, "hub/models/v1/manifest"), ["hub manifest"]);
    // The operator sees veh-1 online.
    let alive: Vec<String> = {
        let replies = operator
            .liveliness()
            .get("fleet/*/alive")
            .timeout(DENIED_WAIT)
            .wait()
            .unwrap();
        let mut keys = Vec::new();
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                keys.push(s.key_expr().to_string());
            }
        }
        keys
    };
    assert_eq!(alive, ["fleet/veh-1/alive"]);

    for (who, s) in &refused {
        assert!(!connected(s), "a session with {who} was accepted");
    }
    assert!(connected(&other_certificate));
    for (name, got) in [
        ("veh-2", &veh2_assignments),
        ("veh-2 as a client", &veh2c_assignments),
        ("the hub's router", &router_hub_keys),
    ] {
        let got = received(got);
        assert!(
            got.iter().any(|(_, p)| p == &genuine),
            "{name} did not receive the hub's assignment"
        );
        let forged: Vec<_> = got.iter().filter(|(_, p)| p != &genuine).collect();
        assert!(forged.is_empty(), "{name} received {forged:?}");
    }
    for (name, got) in [
        ("the hub's user", &hub_status),
        ("the operator", &operator_status),
        ("the hub's router", &router_status),
    ] {
        let got = received(got);
        let forged: Vec<_> = got
            .iter()
            .filter(|(_, p)| p.starts_with("forged"))
            .collect();
        assert!(forged.is_empty(), "{name} received {forged:?}");
        for (key, payload) in &got {
            let vehicle = key.split('/').nth(1).unwrap();
            assert_eq!(payload, &format!("{vehicle} status"), "{name}: {key}");
        }
    }
    let window = &received(&hub_status)[before..];
    for v in ["veh-1", "veh-2"] {
        let n = window
            .iter()
            .filter(|(k, _)| k == &format!("fleet/{v}/status"))
            .count();
        assert!(
            n >= 3,
            "only {n} of {v}'s own status messages arrived in the window"
        );
    }
    assert!(
        received(&veh1_sees_veh2).is_empty(),
        "veh-1 received veh-2's data: {:?}",
        received(&veh1_sees_veh2)
    );
}

/// A session connecting to `endpoint` with no security at all.
fn plain_session(endpoint: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    open(c, "a plain session")
}

#[test]
fn a_forged_or_edited_assignment_is_refused_even_on_an_open_transport() {
    let dir = tempfile::tempdir().unwrap();
    let (_router, endpoint) = rr_tests::listening_session();
    let edge = plain_session(&endpoint);
    let rogue = plain_session(&endpoint);
    let (_sub, got) = collect(&edge, "hub/assignments/canary");

    let (genuine, hub_key) = signed_assignment(&dir.path().join("hub.key"), "canary", 5);
    let (foreign, _) = signed_assignment(&dir.path().join("rogue.key"), "canary", 99);
    let mut edited = genuine.clone();
    edited.manifest_json = edited
        .manifest_json
        .replace("\"audit_seq\":5", "\"audit_seq\":99");
    assert_ne!(edited.manifest_json, genuine.manifest_json);
    // Signed by the rogue's key but claiming the hub's.
    let mut relabelled = foreign.clone();
    relabelled.public_key_hex = hub_key.clone();
    let sent: Vec<String> = [&foreign, &edited, &relabelled]
        .iter()
        .map(|d| serde_json::to_string(d).unwrap())
        .collect();
    put_until(&rogue, "hub/assignments/canary", &sent[0], || {
        !received(&got).is_empty()
    });
    for s in &sent[1..] {
        rogue
            .put("hub/assignments/canary", s.as_str())
            .wait()
            .unwrap();
    }
    let arrived = || -> BTreeSet<String> { received(&got).into_iter().map(|(_, p)| p).collect() };
    let deadline = Instant::now() + ALLOWED_WAIT;
    while arrived().len() < sent.len() {
        assert!(
            Instant::now() < deadline,
            "the open transport did not deliver all three"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(arrived(), sent.iter().cloned().collect::<BTreeSet<_>>());
    // Every one arrived, and the signature check refuses each for its own reason.
    let verdict = |payload: &str| {
        let doc: SignedDocument = serde_json::from_str(payload).unwrap();
        verify_assignment(&doc, &hub_key)
    };
    assert!(
        matches!(verdict(&sent[0]), Err(SigningError::ForeignKey { signer, .. }) if signer == foreign.public_key_hex)
    );
    assert!(matches!(verdict(&sent[1]), Err(SigningError::Tampered)));
    assert!(matches!(verdict(&sent[2]), Err(SigningError::Tampered)));
    assert_eq!(
        verdict(&serde_json::to_string(&genuine).unwrap())
            .unwrap()
            .audit_seq,
        5
    );
}
