//! `sweep key` (the server's signing keys, on its database) and
//! `sweep policy verify` (a policy's signature against trusted keys).

use std::path::PathBuf;

use anyhow::{Context, Result};

use super::exit::{Exit, fail};
use crate::engine::signing::{self, SignedPolicy};
use crate::service::grpc::pb;
use crate::service::store::{KeyInfo, Store};

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread().enable_all().build()?)
}

fn print_key(k: &KeyInfo) {
    println!(
        "{}  {}  {}  {}",
        k.key_id,
        k.public_key,
        k.created_at,
        if k.current { "current" } else { "verifies older versions" }
    );
}

/// `sweep key rotate --db PATH`: a new key signs from now on (a running
/// server uses it from its next publication); old keys stay listed.
pub fn rotate(db: &str, json: bool) -> Result<()> {
    runtime()?.block_on(async {
        let store = Store::open(db).await?;
        let key = store.rotate_key("cli").await.context("rotating the signing key")?;
        let keys = store.keys().await?;
        if json {
            println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "current": key, "keys": keys }))?);
        } else {
            eprintln!("key {} is now current; {} older key(s) stay listed", key.key_id, keys.len().saturating_sub(1));
            for k in &keys {
                print_key(k);
            }
        }
        Ok(())
    })
}

/// `sweep key list --db PATH`.
pub fn list(db: &str, json: bool) -> Result<()> {
    runtime()?.block_on(async {
        let keys = Store::open(db).await?.keys().await?;
        if json {
            println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "keys": keys }))?);
        } else {
            keys.iter().for_each(print_key);
        }
        Ok(())
    })
}

/// `sweep policy verify`: the policy from a file (or stdin, or the server)
/// must carry a signature by one of the trusted keys over exactly its fields.
pub fn verify(
    file: Option<PathBuf>,
    channel: Option<String>,
    keys: &[String],
    target: &super::client::Target,
) -> Result<()> {
    if keys.is_empty() {
        return Err(fail(
            Exit::Usage,
            "--key: give the trusted public key (64 hex digits, as `sweep key list` or GET /v1/keys shows it)",
        ));
    }
    let trusted = keys
        .iter()
        .map(|k| signing::parse_public_key(k).map_err(|e| fail(Exit::Usage, format!("--key {k:?}: {e}"))))
        .collect::<Result<Vec<_>>>()?;
    let doc: serde_json::Value = match (file, channel) {
        (Some(path), None) => {
            let text = if path.as_os_str() == "-" {
                std::io::read_to_string(std::io::stdin())?
            } else {
                std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?
            };
            serde_json::from_str(&text).with_context(|| format!("{} is not a policy JSON document", path.display()))?
        }
        (None, Some(channel)) => runtime()?.block_on(async {
            let mut c = super::client::policies(target).await?;
            let target = Some(pb::get_policy_request::Target::Channel(channel));
            let p = c
                .get_policy(pb::GetPolicyRequest { target, version: 0 })
                .await
                .map_err(super::client::status_error)?
                .into_inner();
            Ok::<_, anyhow::Error>(serde_json::to_value(crate::service::resources::PolicyDocument::from(&p))?)
        })?,
        _ => {
            return Err(fail(
                Exit::Usage,
                "give either a policy file (from `sweep policy --out`, '-' for stdin) or --channel, not both",
            ));
        }
    };
    let policy =
        SignedPolicy::from_json(&doc).map_err(|e| fail(Exit::Invalid, format!("not a policy document: {e}")))?;
    let name = format!("{}@{}", policy.fields.channel, policy.fields.version);
    match policy.verify(&trusted) {
        Ok(()) => {
            println!("policy {name} verifies: signed by key {}", policy.key_id);
            Ok(())
        }
        Err(e) => Err(fail(Exit::Invalid, format!("policy {name} refused: {e}"))),
    }
}
