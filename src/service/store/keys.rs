//! Signing keys: created on first start, rotated by `sweep key rotate`, the
//! newest signing every version published from then on. Public halves stay
//! listed, so signatures made with an older key still verify.

use serde::Serialize;
use sqlx::AnyConnection;
use sqlx::Row;

use super::{Db, PolicyRow, Store, internal, parse_experiment, theta_from};
use crate::engine::env::ACTIONS;
use crate::engine::signing::{self, PolicyFields};
use crate::service::clock::now_rfc3339;
use crate::service::error::Result;

/// A signing key's public half, as served by `GET /v1/keys` and `ListKeys`.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct KeyInfo {
    pub key_id: String,
    /// The 32-byte Ed25519 public key, 64 hex digits.
    pub public_key: String,
    pub algorithm: &'static str,
    pub created_at: String,
    /// Whether this key signs newly published versions.
    pub current: bool,
}

/// The signed fields of a stored policy: the one place that decides what a
/// served policy says about itself (gRPC and REST build on it too).
pub fn policy_fields(row: &PolicyRow) -> PolicyFields {
    let exp = &row.experiment;
    let shape = exp.shape();
    PolicyFields {
        channel: row.channel.clone(),
        version: row.version as u64,
        experiment_id: row.experiment_id.clone(),
        run: row.run_index as u32,
        inputs: shape.inputs as u32,
        hidden: shape.hidden as u32,
        agents: exp.agents as u32,
        observe_others: serde_json::to_value(exp.observe_others)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default(),
        sensor_layers: exp.sensor_layers.iter().map(|&l| l as u32).collect(),
        sensor_window: exp.sensor_window as u32,
        observe_last_move: exp.observe_last_move,
        actions: ACTIONS.iter().map(|a| a.to_string()).collect(),
        weights: row.theta.clone(),
        spec_json: row.spec_json.clone(),
        observe_nearest_targets: exp.observe_nearest_targets,
        observe_teammate_distances: exp.observe_teammate_distances,
        nearest_targets_relative: !exp.nearest_targets_proximity.is_inverse_distance(),
    }
}

/// A fresh 32-byte secret from the operating system.
fn new_secret() -> Result<[u8; 32]> {
    let mut secret = [0u8; 32];
    getrandom::fill(&mut secret).map_err(|e| internal(anyhow::anyhow!("no randomness for a signing key: {e}")))?;
    Ok(secret)
}

async fn insert_key(c: &mut AnyConnection, actor: &str, action: &str) -> Result<KeyInfo> {
    let secret = new_secret()?;
    let public = signing::public_key(&secret);
    let id = signing::key_id(&public);
    let now = now_rfc3339();
    sqlx::query(
        "INSERT INTO signing_keys (key_id, seq, public_key, secret_key, created_at) \
         VALUES ($1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM signing_keys), $2, $3, $4)",
    )
    .bind(&id)
    .bind(public.as_slice())
    .bind(secret.as_slice())
    .bind(&now)
    .execute(&mut *c)
    .await
    .db("INSERT INTO signing_keys")?;
    let details = serde_json::json!({ "key_id": id, "public_key": signing::hex(&public) });
    super::channels::audit(c, actor, action, None, &details).await?;
    Ok(KeyInfo { key_id: id, public_key: signing::hex(&public), algorithm: "ed25519", created_at: now, current: true })
}

/// The current (newest) key: (key id, secret), inside a transaction.
pub(super) async fn current_secret(c: &mut AnyConnection) -> Result<(String, [u8; 32])> {
    let row = sqlx::query("SELECT key_id, secret_key FROM signing_keys ORDER BY seq DESC LIMIT 1")
        .fetch_optional(&mut *c)
        .await
        .db("SELECT signing key")?
        .ok_or_else(|| internal(anyhow::anyhow!("no signing key (the store creates one when it opens)")))?;
    let secret: Vec<u8> = row.try_get(1).db("signing key row")?;
    let secret: [u8; 32] =
        secret.try_into().map_err(|_| internal(anyhow::anyhow!("stored signing key is not 32 bytes")))?;
    Ok((row.try_get(0).db("signing key row")?, secret))
}

/// Signs a policy row with the current key: (signature, key id).
pub(super) async fn sign_row(c: &mut AnyConnection, row: &PolicyRow) -> Result<(Vec<u8>, String)> {
    let (key_id, secret) = current_secret(c).await?;
    Ok((signing::sign(&secret, &policy_fields(row)).to_vec(), key_id))
}

impl Store {
    /// Creates the first signing key if there is none.
    pub(super) async fn ensure_signing_key(&self) -> Result<()> {
        // A read first: a server must still start (and report not ready) on a
        // database that refuses writes, as long as it has its key.
        let n: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM signing_keys").fetch_one(&self.writer).await.db("count keys")?;
        if n > 0 {
            return Ok(());
        }
        self.write("create signing key", async |c| {
            let n: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM signing_keys").fetch_one(&mut *c).await.db("count keys")?;
            if n == 0 {
                let key = insert_key(c, "server", "key_create").await?;
                tracing::info!(key_id = %key.key_id, public_key = %key.public_key, "created the policy signing key");
            }
            Ok(())
        })
        .await
    }

    /// Makes a new key current; older keys stay listed.
    /// A key for `purpose`, derived from the first signing key (rotation
    /// keeps it): every node of a deployment derives the same one.
    pub(super) async fn derived_key(&self, purpose: &[u8]) -> Result<[u8; 32]> {
        let secret: Vec<u8> = sqlx::query_scalar("SELECT secret_key FROM signing_keys ORDER BY seq LIMIT 1")
            .fetch_one(&self.reader)
            .await
            .db("SELECT first signing key")?;
        let mut h = <sha2::Sha256 as sha2::Digest>::new();
        sha2::Digest::update(&mut h, purpose);
        sha2::Digest::update(&mut h, [0u8]);
        sha2::Digest::update(&mut h, &secret);
        Ok(sha2::Digest::finalize(h).into())
    }

    /// The dashboard's CSRF key (see [`Store::derived_key`]).
    pub fn csrf_key(&self) -> [u8; 32] {
        self.csrf_key
    }

    pub async fn rotate_key(&self, actor: &str) -> Result<KeyInfo> {
        self.write("rotate signing key", async |c| insert_key(c, actor, "key_rotate").await).await
    }

    /// Every key's public half, newest first.
    pub async fn keys(&self) -> Result<Vec<KeyInfo>> {
        let rows = sqlx::query("SELECT key_id, public_key, created_at FROM signing_keys ORDER BY seq DESC")
            .fetch_all(&self.reader)
            .await
            .db("SELECT signing keys")?;
        rows.iter()
            .enumerate()
            .map(|(i, r)| {
                Ok(KeyInfo {
                    key_id: r.try_get(0).db("key row")?,
                    public_key: signing::hex(&r.try_get::<Vec<u8>, _>(1).db("key row")?),
                    algorithm: "ed25519",
                    created_at: r.try_get(2).db("key row")?,
                    current: i == 0,
                })
            })
            .collect()
    }

    /// Signs versions stored without a signature (published before signing
    /// existed) with the current key; a version whose stored spec no longer
    /// parses stays unsigned, and robots refuse it. Returns how many were signed.
    pub(super) async fn sign_unsigned(&self) -> Result<usize> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM policies WHERE signature IS NULL")
            .fetch_one(&self.writer)
            .await
            .db("count unsigned policies")?;
        if n == 0 {
            return Ok(0);
        }
        self.write("sign unsigned policies", async |c| {
            let rows = sqlx::query(
                "SELECT channel, version, experiment_id, run_index, theta, sha256, spec_json, created_at \
                 FROM policies WHERE signature IS NULL",
            )
            .fetch_all(&mut *c)
            .await
            .db("SELECT unsigned policies")?;
            let mut signed = 0;
            for r in rows {
                let spec_json: String = r.try_get(6).db("policy row")?;
                let experiment = match parse_experiment(&spec_json) {
                    Ok(e) => e,
                    Err(e) => {
                        tracing::warn!(error = %e, "a stored policy's spec does not parse; left unsigned");
                        continue;
                    }
                };
                let row = PolicyRow {
                    channel: r.try_get(0).db("policy row")?,
                    version: r.try_get(1).db("policy row")?,
                    experiment_id: r.try_get(2).db("policy row")?,
                    run_index: r.try_get(3).db("policy row")?,
                    theta: theta_from(&r.try_get::<Vec<u8>, _>(4).db("policy row")?),
                    sha256: r.try_get(5).db("policy row")?,
                    experiment,
                    spec_json,
                    created_at: r.try_get(7).db("policy row")?,
                    signature: None,
                    key_id: None,
                };
                let (signature, key_id) = sign_row(c, &row).await?;
                sqlx::query("UPDATE policies SET signature = $1, key_id = $2 WHERE channel = $3 AND version = $4")
                    .bind(signature)
                    .bind(key_id)
                    .bind(&row.channel)
                    .bind(row.version)
                    .execute(&mut *c)
                    .await
                    .db("UPDATE policies (signature)")?;
                signed += 1;
            }
            Ok(signed)
        })
        .await
    }
}
