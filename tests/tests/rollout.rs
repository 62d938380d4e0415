//! The whole loop as separate processes on localhost, with one promotion and one rollback:
//!
//! 1. two `rr-edge` agents drive and upload; `rr-hub serve` ingests, labels, cuts a snapshot,
//!    trains v1 with `rr-train`, gates and registers it, and starts its rollout at the canary
//!    group (the gate here does not ask a 4-step model to beat X-Racer; everything else is the
//!    production path);
//! 2. the agents drive again, now trusting the hub's key: the canary vehicle installs v1 from
//!    the hub's signed assignment, runs it in shadow mode and reports; the hub promotes v1 in
//!    the canary group on that evidence, then makes it the default group's candidate, where the
//!    second vehicle shadows it until it is promoted there too; both vehicles end up publishing
//!    v1's maps;
//! 3. the hub is stopped; a broken v2 (its traversability head saturated at 1) is registered
//!    with `rr-registry`; the hub restarts, an operator forces v2 into production for the canary
//!    group with `rr-fleet`, the canary vehicle switches to it, its production reports regress
//!    against v1's measured agreement with X-Racer, and the hub rolls the group back to v1 —
//!    every alias move in the audit log with its actor and reason.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod rig;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use rig::{
    Rig, fleet, production_of, registry_args, run_json, run_ok, set_traversability_constant,
    start_follower, wait_alias, wait_exit, wait_for_verdict,
};
use rr_tests::record_drive;
use serde_json::Value;

/// A vehicle of phases 2 and 3: follows the assignments of `group`, no linger.
fn start_vehicle(
    rig: &Rig,
    vehicle_group: (&str, &str),
    drive: &std::path::Path,
    trusted: &str,
    run: &str,
) -> std::process::Child {
    start_follower(
        (rig.dir.path(), &rig.endpoint),
        vehicle_group,
        drive,
        trusted,
        (run, 0),
    )
}

#[test]
fn the_fleet_trains_shadows_promotes_and_rolls_back_a_regression() {
    let rig = Rig::new(16.0, 4);
    let key_file = rig.path("hub-signing.key");
    let key = model_registry::signing::load_or_create_signing_key(&key_file).unwrap();
    let trusted = model_registry::signing::public_key_hex(&key);
    // The rig's hub, plus: the gate lets a 4-step model be up to 21x X-Racer's error (it still
    // scores it and checks coverage), a two-stage rollout judged over tens of metres, and a
    // regression watch that a saturated head cannot pass: a 4-step v1 scores about 0.39 MSE
    // against X-Racer's reliable cells, v2 (risk 1 everywhere) about 0.5, 28 % worse.
    let toml = std::fs::read_to_string(&rig.hub_toml).unwrap();
    let toml = toml.replace("[gate]\n", "[gate]\nxracer_margin = 20.0\n");
    let toml = format!(
        "{toml}[registry]\nkey_file = \"{}\"\n\
         [rollout]\nstages = [\"canary\", \"default\"]\nmin_distance_m = 30.0\n\
         max_mse_vs_xracer = 1.0\nmse_tolerance = 1.0\nf1_tolerance = 1.0\n\
         watch_distance_m = 40.0\nregression_tolerance = 0.15\nassignment_period_s = 1.0\n",
        key_file.display()
    );
    std::fs::write(&rig.hub_toml, toml).unwrap();
    let drives: Vec<PathBuf> = [(41u64, "canary"), (42, "default"), (43, "canary-again")]
        .iter()
        .map(|(seed, name)| {
            let p = rig.path(&format!("drive-{name}.mcap"));
            record_drive(&p, *seed, 30.0, &[]).unwrap();
            p
        })
        .collect();

    // 1. Drive, upload, label, snapshot, train, gate, register: v1 validated, rollout begins.
    let mut hub = rig.start_hub();
    let mut edges = rig.start_edges(120);
    let verdict = wait_for_verdict(&mut hub, &mut edges, Duration::from_secs(600));
    assert!(verdict.contains("VALIDATED"), "{verdict}\n{}", hub.text());
    let ep = rig.endpoint.clone();
    wait_alias(
        &mut hub,
        &ep,
        ("canary", "candidate", 1),
        Duration::from_secs(30),
    );

    // 2. Shadow, promote in canary, widen to default, promote there.
    let mut vehicles = vec![
        start_vehicle(&rig, ("car-a", "canary"), &drives[0], &trusted, "p2"),
        start_vehicle(&rig, ("car-b", "default"), &drives[1], &trusted, "p2"),
    ];
    wait_alias(
        &mut hub,
        &ep,
        ("canary", "production", 1),
        Duration::from_secs(150),
    );
    wait_alias(
        &mut hub,
        &ep,
        ("default", "production", 1),
        Duration::from_secs(150),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while production_of(&ep, "car-b").as_deref() != Some("v1") && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
    }
    assert_eq!(production_of(&ep, "car-a").as_deref(), Some("v1"));
    assert_eq!(production_of(&ep, "car-b").as_deref(), Some("v1"));
    wait_exit(&mut vehicles, Duration::from_secs(120));
    hub.stop();

    // The shadow evidence that promoted v1, in the audit log with the numbers.
    let reg = rig.data.join("registry");
    let reg = reg.to_str().unwrap();
    let key_arg = key_file.to_str().unwrap();
    let audit = run_json(
        "rr-registry",
        &registry_args(reg, key_arg, &["audit", "--json"]),
    );
    let moves: Vec<&Value> = audit
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["action"] == "alias_moved")
        .collect();
    let promoted: Vec<&&Value> = moves
        .iter()
        .filter(|e| e["alias"] == "production" && e["to"] == 1)
        .collect();
    assert_eq!(promoted.len(), 2, "{audit}");
    assert!(promoted.iter().all(|e| e["actor"] == "rollout"), "{audit}");
    assert_eq!(promoted[0]["group"], "canary");
    assert_eq!(promoted[1]["group"], "default");

    // 3. A broken v2, forced into canary production by an operator; the regression watch rolls
    // the group back to v1.
    let bad = rig.path("v2-artifact");
    run_ok(
        "rr-registry",
        &registry_args(
            reg,
            key_arg,
            &["export", "v1", "--out", bad.to_str().unwrap()],
        ),
    );
    // The traversability head made constant at +20: every cell sigmoid(20) ≈ 1, the worst wheel
    // risk, so its maps disagree with X-Racer almost everywhere (a bias alone leaves the
    // trained head's input-dependent logits in play).
    set_traversability_constant(&bad, 20.0);
    // v2 claims v1's snapshot, as the artifact's manifest does.
    let artifact_manifest: Value =
        serde_json::from_slice(&std::fs::read(bad.join("manifest.json")).unwrap()).unwrap();
    let snapshot = artifact_manifest["training"]["dataset_snapshot"]
        .as_str()
        .unwrap_or_else(|| panic!("no training.dataset_snapshot in {artifact_manifest}"))
        .to_string();
    let begun = String::from_utf8(run_ok(
        "rr-registry",
        &registry_args(
            reg,
            key_arg,
            &[
                "begin",
                "--snapshot",
                &snapshot,
                "--code-version",
                "e2e-broken",
                "--parent",
                "v1",
            ],
        ),
    ))
    .unwrap();
    assert_eq!(begun.trim(), "v2");
    run_ok(
        "rr-registry",
        &registry_args(
            reg,
            key_arg,
            &["register", "v2", "--artifact", bad.to_str().unwrap()],
        ),
    );

    let mut hub = rig.start_hub();
    let mut vehicle = vec![start_vehicle(
        &rig,
        ("car-a", "canary"),
        &drives[2],
        &trusted,
        "p3",
    )];
    std::thread::sleep(Duration::from_secs(3));
    let moved = fleet(
        &ep,
        &[
            "models",
            "promote",
            "v2",
            "--group",
            "canary",
            "--force",
            "--actor",
            "tester",
            "--reason",
            "e2e: force a broken model",
        ],
    );
    let canary = moved["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["group"] == "canary")
        .unwrap();
    assert_eq!(canary["production"], 2, "{moved}");
    let deadline = Instant::now() + Duration::from_secs(60);
    while production_of(&ep, "car-a").as_deref() != Some("v2") && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
    }
    assert_eq!(production_of(&ep, "car-a").as_deref(), Some("v2"));
    wait_alias(
        &mut hub,
        &ep,
        ("canary", "production", 1),
        Duration::from_secs(120),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while production_of(&ep, "car-a").as_deref() != Some("v1") && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
    }
    assert_eq!(production_of(&ep, "car-a").as_deref(), Some("v1"));
    wait_exit(&mut vehicle, Duration::from_secs(120));
    hub.stop();

    let audit = run_json(
        "rr-registry",
        &registry_args(reg, key_arg, &["audit", "--json"]),
    );
    let canary_moves: Vec<&Value> = audit
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| {
            e["action"] == "alias_moved" && e["group"] == "canary" && e["alias"] == "production"
        })
        .collect();
    let forced = canary_moves.iter().find(|e| e["to"] == 2).unwrap();
    assert_eq!(forced["actor"], "tester");
    assert_eq!(forced["forced"], true);
    assert_eq!(forced["from"], 1);
    let rollback = canary_moves.last().unwrap();
    assert_eq!(rollback["from"], 2, "{audit}");
    assert_eq!(rollback["to"], 1, "{audit}");
    assert_eq!(rollback["actor"], "rollout", "{audit}");
    // The reason carries the evidence: v2's measured MSE against v1's, over the watch distance.
    let reason = rollback["reason"].as_str().unwrap();
    assert!(
        reason.starts_with("rollback: v2's traversability MSE") && reason.contains("exceeds"),
        "{rollback}"
    );
    let number_after = |text: &str, marker: &str| -> f64 {
        let rest = &text[text.find(marker).unwrap() + marker.len()..];
        rest.split_whitespace().next().unwrap().parse().unwrap()
    };
    let v2_mse = number_after(reason, "vs X-Racer ");
    let baseline = &reason[reason.find("exceeds").unwrap()..];
    let v1_mse = number_after(baseline, "'s ");
    assert!(v2_mse > v1_mse * 1.15, "{reason}");
    // The default group never ran v2 in production (it was widened to it as a candidate, which
    // the rollback removed).
    assert!(
        audit
            .as_array()
            .unwrap()
            .iter()
            .all(|e| !(e["group"] == "default" && e["alias"] == "production" && e["to"] == 2)),
        "{audit}"
    );
    run_ok("rr-registry", &registry_args(reg, key_arg, &["verify"]));
}
