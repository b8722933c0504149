//! Signed policies: every published version verifies with the server's key,
//! with sweep's code and with an independent implementation (Python's
//! `cryptography`, `scripts/verify-policy.py`); any changed field fails;
//! `sweep policy verify` refuses a tampered policy; rotation keeps old
//! signatures valid; versions stored unsigned are signed at start.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::path::Path;
use std::process::Command;

use common::{SMALL_SPEC, start, watch_to_end};
use serde_json::{Value, json};
use sweep::engine::signing::{SignedPolicy, VerifyError, VerifyingKey, parse_public_key};
use sweep::service::grpc::pb;

async fn get(url: &str) -> (u16, Value) {
    let r = reqwest::get(url).await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn publish(server: &common::TestServer, channel: &str) {
    publish_spec(server, channel, json!({})).await;
}

/// Publishes SMALL_SPEC with the fields of `extra` set.
async fn publish_spec(server: &common::TestServer, channel: &str, extra: Value) {
    let mut spec: Value = serde_json::from_str(SMALL_SPEC).unwrap();
    spec["policy_channel"] = json!(channel);
    for (k, v) in extra.as_object().unwrap() {
        spec[k] = v.clone();
    }
    let r = reqwest::Client::new()
        .post(format!("{}/v1/experiments", server.http))
        .header("content-type", "application/json")
        .body(spec.to_string())
        .send()
        .await
        .unwrap();
    let created: Value = r.json().await.unwrap();
    let id = created["id"].as_str().unwrap();
    assert_eq!(watch_to_end(server, id).await.state_name, "succeeded");
}

fn trusted(keys: &Value) -> Vec<VerifyingKey> {
    keys["keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| parse_public_key(k["public_key"].as_str().unwrap()).unwrap())
        .collect()
}

fn verify(doc: &Value, keys: &[VerifyingKey]) -> Result<(), VerifyError> {
    SignedPolicy::from_json(doc)?.verify(keys)
}

/// A change to one field of a policy document.
type Tamper = Box<dyn Fn(&mut Value)>;

fn sweep_cli(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sweep")).args(args).output().unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

fn python_verify(policy: &Path, key_hex: &str) -> Option<(bool, String)> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/verify-policy.py");
    let out = Command::new("python3").arg(script).arg(policy).arg(key_hex).output().ok()?;
    Some((
        out.status.success(),
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)),
    ))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn published_policies_verify_and_any_change_fails() {
    let server = start("signed", 2).await;
    publish(&server, "signed").await;
    let (_, keys) = get(&format!("{}/v1/keys", server.http)).await;
    let keys_list = keys["keys"].as_array().unwrap();
    assert_eq!(keys_list.len(), 1, "{keys}");
    assert_eq!((keys_list[0]["algorithm"].as_str(), keys_list[0]["current"].as_bool()), (Some("ed25519"), Some(true)));
    let key_hex = keys_list[0]["public_key"].as_str().unwrap().to_string();
    let trusted = trusted(&keys);
    let (status, doc) = get(&format!("{}/v1/policies/signed", server.http)).await;
    assert_eq!(status, 200);
    assert_eq!(doc["key_id"], keys_list[0]["key_id"]);
    assert_eq!(doc["signature"].as_str().unwrap().len(), 128);
    verify(&doc, &trusted).unwrap();

    // gRPC serves the same signature and keys; the JSON built from the
    // gRPC message (what `sweep policy --out` writes) verifies too.
    let mut grpc = server.policies().await;
    let target = Some(pb::get_policy_request::Target::Channel("signed".into()));
    let p = grpc.get_policy(pb::GetPolicyRequest { target, version: 0 }).await.unwrap().into_inner();
    assert_eq!(
        (p.signature.as_str(), p.key_id.as_str()),
        (doc["signature"].as_str().unwrap(), doc["key_id"].as_str().unwrap())
    );
    verify(&serde_json::to_value(sweep::service::resources::PolicyDocument::from(&p)).unwrap(), &trusted).unwrap();
    let listed = grpc.list_keys(pb::ListKeysRequest {}).await.unwrap().into_inner().keys;
    assert_eq!(listed[0].public_key, key_hex);

    // Every signed field matters.
    let tampers: Vec<(&str, Tamper)> = vec![
        ("weight", Box::new(|d| d["weights"][3] = json!(d["weights"][3].as_f64().unwrap() + 1e-12))),
        ("channel", Box::new(|d| d["channel"] = json!("other"))),
        ("version", Box::new(|d| d["version"] = json!(2))),
        ("experiment_id", Box::new(|d| d["experiment_id"] = json!("exp_0"))),
        ("run", Box::new(|d| d["run"] = json!(d["run"].as_u64().unwrap() + 1))),
        ("hidden", Box::new(|d| d["hidden"] = json!(d["hidden"].as_u64().unwrap() + 1))),
        ("inputs", Box::new(|d| d["inputs"] = json!(d["inputs"].as_u64().unwrap() + 1))),
        ("agents", Box::new(|d| d["agents"] = json!(2))),
        ("observe_others", Box::new(|d| d["observe_others"] = json!("density"))),
        ("sensor_layers", Box::new(|d| d["sensor_layers"][0] = json!(2))),
        ("sensor_window", Box::new(|d| d["sensor_window"] = json!(1))),
        ("observe_last_move", Box::new(|d| d["observe_last_move"] = json!(true))),
        ("observe_nearest_targets", Box::new(|d| d["observe_nearest_targets"] = json!(true))),
        ("actions", Box::new(|d| d["actions"] = json!(["left", "up", "down", "right"]))),
        ("spec_json", Box::new(|d| d["spec_json"] = json!(d["spec_json"].as_str().unwrap().replace("0.95", "0.9")))),
    ];
    for (what, tamper) in &tampers {
        let mut bad = doc.clone();
        tamper(&mut bad);
        assert_ne!(bad, doc, "{what}");
        assert_eq!(verify(&bad, &trusted), Err(VerifyError::BadSignature), "{what}");
    }
    let mut unsigned = doc.clone();
    unsigned["signature"] = json!("");
    assert_eq!(verify(&unsigned, &trusted), Err(VerifyError::Unsigned));
    let stranger = parse_public_key(&"11".repeat(32)).unwrap_or(trusted[0]);
    assert!(matches!(verify(&doc, &[stranger]), Err(VerifyError::UnknownKey(_)) | Err(VerifyError::Malformed { .. })));

    // `sweep policy verify`: the file verifies; a tampered copy, another
    // key and a malformed key are refused with a reason.
    let dir = server.db.parent().unwrap().to_path_buf();
    let good = dir.join("policy.json");
    std::fs::write(&good, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
    let mut tampered = doc.clone();
    tampered["weights"][0] = json!(tampered["weights"][0].as_f64().unwrap() * 1.5 + 0.01);
    let bad = dir.join("tampered.json");
    std::fs::write(&bad, tampered.to_string()).unwrap();
    let (ok, out) = sweep_cli(&["policy", "verify", good.to_str().unwrap(), "--key", &key_hex]);
    assert!(ok && out.contains("policy signed@1 verifies"), "{out}");
    let (ok, out) = sweep_cli(&["policy", "verify", bad.to_str().unwrap(), "--key", &key_hex]);
    assert!(!ok && out.contains("refused: the signature does not verify"), "{out}");
    let other_key = sweep::engine::signing::hex(&sweep::engine::signing::public_key(&[9; 32]));
    let (ok, out) = sweep_cli(&["policy", "verify", good.to_str().unwrap(), "--key", &other_key]);
    assert!(!ok && out.contains("not a trusted key"), "{out}");
    let (ok, out) = sweep_cli(&["policy", "verify", good.to_str().unwrap(), "--key", "abc"]);
    assert!(!ok && out.contains("64 hex digits"), "{out}");
    let (ok, out) =
        sweep_cli(&["policy", "verify", "--channel", "signed", "--key", &key_hex, "--server", &server.grpc]);
    assert!(ok && out.contains("verifies"), "{out}");

    // An implementation that shares no code with sweep's.
    match python_verify(&good, &key_hex) {
        None => println!("skipped the Python check: python3 is not installed"),
        Some((ok, out)) => {
            assert!(
                ok && out.contains("verifies"),
                "Python refused a good policy (is `cryptography` installed? scripts/test installs it): {out}"
            );
            let (ok, out) = python_verify(&bad, &key_hex).unwrap();
            assert!(!ok && out.contains("does not verify"), "{out}");
        }
    }

    // Policies observing the nearest targets (and their teammates' distances
    // to them) sign those flags too, and the independent implementation
    // agrees; with a flag flipped, both refuse.
    let cases = [
        ("nearest", json!({"observe_nearest_targets": true}), "observe_nearest_targets"),
        (
            "teammates",
            json!({"agents": 2, "observe_nearest_targets": true, "observe_teammate_distances": true}),
            "observe_teammate_distances",
        ),
        (
            "relative",
            json!({"observe_nearest_targets": true, "nearest_targets_proximity": "relative_to_nearest"}),
            "nearest_targets_proximity",
        ),
    ];
    for (channel, spec, flag) in cases {
        publish_spec(&server, channel, spec).await;
        let (_, near) = get(&format!("{}/v1/policies/{channel}", server.http)).await;
        let (on, off) = match flag {
            "nearest_targets_proximity" => (json!("relative_to_nearest"), json!("inverse_distance")),
            _ => (json!(true), json!(false)),
        };
        assert_eq!(near[flag], on, "{near}");
        verify(&near, &trusted).unwrap();
        let mut flipped = near.clone();
        flipped[flag] = off;
        assert_eq!(verify(&flipped, &trusted), Err(VerifyError::BadSignature), "{flag}");
        let near_file = dir.join(format!("{channel}.json"));
        std::fs::write(&near_file, near.to_string()).unwrap();
        let flipped_file = dir.join(format!("{channel}-flipped.json"));
        std::fs::write(&flipped_file, flipped.to_string()).unwrap();
        if let Some((ok, out)) = python_verify(&near_file, &key_hex) {
            assert!(ok && out.contains("verifies"), "{out}");
            let (ok, out) = python_verify(&flipped_file, &key_hex).unwrap();
            assert!(!ok && out.contains("does not verify"), "{out}");
        }
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rotation_keeps_old_signatures_and_unsigned_versions_are_signed_at_start() {
    let server = start("rotate", 2).await;
    publish(&server, "rot").await;
    let (_, before) = get(&format!("{}/v1/policies/rot", server.http)).await;
    let old_key = before["key_id"].as_str().unwrap().to_string();
    // The CLI rotates on the database file while the server runs; the next
    // publication is signed with the new key.
    let (ok, out) = sweep_cli(&["key", "rotate", "--db", server.db.to_str().unwrap(), "--json"]);
    assert!(ok, "{out}");
    let rotated: Value = serde_json::from_str(&out[..out.rfind('}').unwrap() + 1]).unwrap();
    let new_key = rotated["current"]["key_id"].as_str().unwrap().to_string();
    assert_ne!(new_key, old_key);
    publish(&server, "rot").await;
    let (_, keys) = get(&format!("{}/v1/keys", server.http)).await;
    assert_eq!(keys["keys"].as_array().unwrap().len(), 2);
    assert_eq!(
        (keys["keys"][0]["key_id"].as_str(), keys["keys"][0]["current"].as_bool()),
        (Some(new_key.as_str()), Some(true))
    );
    assert_eq!(keys["keys"][1]["current"], false);
    let (_, v1) = get(&format!("{}/v1/policies/rot@1", server.http)).await;
    let (_, v2) = get(&format!("{}/v1/policies/rot@2", server.http)).await;
    assert_eq!((v1["key_id"].as_str(), v2["key_id"].as_str()), (Some(old_key.as_str()), Some(new_key.as_str())));
    let all = trusted(&keys);
    verify(&v1, &all).unwrap();
    verify(&v2, &all).unwrap();
    // Trusting only the new key refuses the old signature, and vice versa.
    assert!(matches!(verify(&v1, &all[..1]), Err(VerifyError::UnknownKey(_))));
    assert!(matches!(verify(&v2, &all[1..]), Err(VerifyError::UnknownKey(_))));
    let db = server.db.clone();
    server.stop().await;

    // A version stored without a signature (as before signing existed) is
    // signed when the store next opens.
    let url = format!("sqlite://{}", db.display());
    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    sqlx::query("UPDATE policies SET signature = NULL, key_id = NULL WHERE version = 1").execute(&pool).await.unwrap();
    pool.close().await;
    let store = sweep::service::store::Store::open(db.to_str().unwrap()).await.unwrap();
    let row = store.policy(Some("rot"), None, 1).await.unwrap();
    assert_eq!(row.key_id.as_deref(), Some(new_key.as_str()));
    let fields = sweep::service::store::policy_fields(&row);
    sweep::engine::signing::verify(&fields, row.signature.as_deref().unwrap(), &new_key, &all).unwrap();
}

/// A database written before signing and channels existed: after migrating,
/// its versions are signed, each channel serves its newest version, and the
/// if_better rule can compare with the stored evaluation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_from_before_signing_migrates() {
    let db = common::temp_db("premigration");
    let old = db.parent().unwrap().join("old-migrations");
    std::fs::create_dir_all(&old).unwrap();
    for m in ["0001_init.sql", "0002_sweeps.sql", "0003_durability.sql"] {
        std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations").join("sqlite").join(m), old.join(m))
            .unwrap();
    }
    let options = sqlx::sqlite::SqliteConnectOptions::new().filename(&db).create_if_missing(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    sqlx::migrate::Migrator::new(old.as_path()).await.unwrap().run(&pool).await.unwrap();
    let exp = sweep::engine::spec::Experiment::from_json(r#"{"map": "thesis-3x3", "runs": 1}"#).unwrap();
    let spec_json = serde_json::to_string(&exp).unwrap();
    let theta: Vec<u8> = (0..exp.shape().params()).flat_map(|i| (i as f64 * 0.01).to_le_bytes()).collect();
    sqlx::query(
        "INSERT INTO experiments (id, seq, spec_json, policy_channel, state, runs_total, updates_max, created_at, updated_at) \
         VALUES ('exp_old', 1, ?, 'old', 'succeeded', 1, 10, '2026-01-01T00:00:00.000Z', '2026-01-01T00:00:00.000Z')",
    )
    .bind(&spec_json)
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query("INSERT INTO runs (experiment_id, run_index, priority, seq, state, outcome_json) VALUES ('exp_old', 0, 0, 1, 'succeeded', '{\"mean_steps\": 4.5}')")
        .execute(&pool)
        .await
        .unwrap();
    for version in [1, 2] {
        sqlx::query(
            "INSERT INTO policies (channel, version, experiment_id, run_index, theta, sha256, spec_json, created_at) \
             VALUES ('old', ?, 'exp_old', 0, ?, 'x', ?, '2026-01-01T00:00:00.000Z')",
        )
        .bind(version)
        .bind(&theta)
        .bind(&spec_json)
        .execute(&pool)
        .await
        .unwrap();
    }
    pool.close().await;

    let store = sweep::service::store::Store::open(db.to_str().unwrap()).await.unwrap();
    let keys: Vec<VerifyingKey> =
        store.keys().await.unwrap().iter().map(|k| parse_public_key(&k.public_key).unwrap()).collect();
    let served = store.policy(Some("old"), None, 0).await.unwrap();
    assert_eq!(served.version, 2, "the newest version is current after the migration");
    for version in [1, 2] {
        let row = store.policy(Some("old"), None, version).await.unwrap();
        let fields = sweep::service::store::policy_fields(&row);
        sweep::engine::signing::verify(
            &fields,
            row.signature.as_deref().unwrap(),
            row.key_id.as_deref().unwrap(),
            &keys,
        )
        .unwrap();
    }
    let versions = store.policy_versions("old", 10).await.unwrap();
    assert_eq!(versions[0].mean_steps, Some(4.5), "the evaluation is carried over for if_better");
    let channel = store.channel("old").await.unwrap();
    assert_eq!((channel.rule.as_str(), channel.current_version, channel.pinned_version), ("always", Some(2), None));
    assert_eq!(store.latest_policy().await.unwrap().channel, "old");
}
