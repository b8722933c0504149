//! Policy signatures: the canonical byte string a published policy is signed
//! over, key ids, and verification. No async runtime, database or transport,
//! so a robot can verify on board (README, "Verifying a policy", gives the
//! same byte string for other languages).
//!
//! Byte string, version 1 (`str` = u32 little-endian byte length, then the
//! UTF-8 bytes; every integer little-endian; counts are u32):
//!
//! ```text
//! "sweep.policy.v1" 0x00          domain separation, 16 bytes
//! str channel
//! u64 version
//! str experiment_id
//! u32 run
//! u32 inputs
//! u32 hidden
//! u32 agents
//! str observe_others              "none" | "relative" | "density"
//! u32 count, u32 x count          sensor_layers
//! u32 sensor_window
//! u8  observe_last_move           0 or 1
//! u32 count, str x count          actions, in output order
//! u32 count, f64 x count          weights, IEEE 754 binary64
//! str spec_json                   the resolved spec exactly as served
//! u8  flags                       only if not 0: 1 observe_nearest_targets,
//!                                 | 2 observe_teammate_distances
//!                                 | 4 nearest_targets_proximity is
//!                                     "relative_to_nearest"
//! ```
//!
//! The last byte is present only for policies that observe the nearest
//! targets, so every other policy keeps the byte string it was signed over
//! (and one observing the nearest targets alone keeps its byte 1).
//!
//! The signature is pure Ed25519 (RFC 8032, no pre-hash) over those bytes.
//! A key's id is the first 16 hex digits of sha256 of its 32-byte public key.

pub use ed25519_dalek::VerifyingKey;
use ed25519_dalek::{Signature, Signer, SigningKey, Verifier};
use sha2::{Digest, Sha256};

/// The served names of the nearest-target scalings (as in the spec).
pub const PROXIMITY_INVERSE: &str = "inverse_distance";
pub const PROXIMITY_RELATIVE: &str = "relative_to_nearest";

/// The served name of a policy's nearest-target scaling.
pub fn proximity_name(relative: bool) -> &'static str {
    if relative { PROXIMITY_RELATIVE } else { PROXIMITY_INVERSE }
}

/// Domain separation: a signature over this byte string means nothing else.
pub const DOMAIN: &[u8; 16] = b"sweep.policy.v1\0";

/// Everything that decides what a published policy does, as served.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct PolicyFields {
    pub channel: String,
    pub version: u64,
    pub experiment_id: String,
    pub run: u32,
    pub inputs: u32,
    pub hidden: u32,
    pub agents: u32,
    pub observe_others: String,
    pub sensor_layers: Vec<u32>,
    pub sensor_window: u32,
    pub observe_last_move: bool,
    pub actions: Vec<String>,
    pub weights: Vec<f64>,
    pub spec_json: String,
    pub observe_nearest_targets: bool,
    pub observe_teammate_distances: bool,
    /// `nearest_targets_proximity` is `relative_to_nearest` (d_min/d, not 1/d).
    pub nearest_targets_relative: bool,
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    put_u32(out, s.len());
    out.extend_from_slice(s.as_bytes());
}

fn put_u32(out: &mut Vec<u8>, n: usize) {
    // Lengths beyond u32 cannot occur in a valid policy (1 MiB messages);
    // saturating keeps the function total rather than panicking.
    out.extend_from_slice(&u32::try_from(n).unwrap_or(u32::MAX).to_le_bytes());
}

/// The canonical byte string of version 1 (see the module docs).
pub fn canonical_bytes(p: &PolicyFields) -> Vec<u8> {
    let mut out = Vec::with_capacity(128 + 8 * p.weights.len() + p.spec_json.len());
    out.extend_from_slice(DOMAIN);
    put_str(&mut out, &p.channel);
    out.extend_from_slice(&p.version.to_le_bytes());
    put_str(&mut out, &p.experiment_id);
    for n in [p.run, p.inputs, p.hidden, p.agents] {
        out.extend_from_slice(&n.to_le_bytes());
    }
    put_str(&mut out, &p.observe_others);
    put_u32(&mut out, p.sensor_layers.len());
    for l in &p.sensor_layers {
        out.extend_from_slice(&l.to_le_bytes());
    }
    out.extend_from_slice(&p.sensor_window.to_le_bytes());
    out.push(u8::from(p.observe_last_move));
    put_u32(&mut out, p.actions.len());
    for a in &p.actions {
        put_str(&mut out, a);
    }
    put_u32(&mut out, p.weights.len());
    for w in &p.weights {
        out.extend_from_slice(&w.to_le_bytes());
    }
    put_str(&mut out, &p.spec_json);
    // Last, after a length-prefixed field, so its presence is unambiguous.
    let flags = u8::from(p.observe_nearest_targets)
        | u8::from(p.observe_teammate_distances) << 1
        | u8::from(p.nearest_targets_relative) << 2;
    if flags != 0 {
        out.push(flags);
    }
    out
}

/// Why a policy was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum VerifyError {
    #[error("the policy carries no signature")]
    Unsigned,
    #[error("signed by key {0}, which is not a trusted key")]
    UnknownKey(String),
    #[error("{what}: {why}")]
    Malformed { what: &'static str, why: String },
    #[error("the signature does not verify: the policy was changed after signing, or signed by another key")]
    BadSignature,
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Lowercase or uppercase hex to bytes; None unless every pair is hex.
pub fn from_hex(text: &str) -> Option<Vec<u8>> {
    let text = text.trim();
    if !text.len().is_multiple_of(2) || !text.is_ascii() {
        return None;
    }
    (0..text.len()).step_by(2).map(|i| u8::from_str_radix(&text[i..i + 2], 16).ok()).collect()
}

/// The id of a public key: the first 16 hex digits of its sha256.
pub fn key_id(public_key: &[u8; 32]) -> String {
    hex(&Sha256::digest(public_key)[..8])
}

/// A public key given as 64 hex digits.
pub fn parse_public_key(text: &str) -> Result<VerifyingKey, VerifyError> {
    let bytes: [u8; 32] = from_hex(text).and_then(|b| b.try_into().ok()).ok_or_else(|| VerifyError::Malformed {
        what: "public key",
        why: format!("must be 64 hex digits (got {} characters)", text.trim().len()),
    })?;
    VerifyingKey::from_bytes(&bytes)
        .map_err(|_| VerifyError::Malformed { what: "public key", why: "not a valid Ed25519 point".into() })
}

/// Signs the policy with a 32-byte Ed25519 secret key (seed): the signature
/// as 64 bytes.
pub fn sign(secret: &[u8; 32], fields: &PolicyFields) -> [u8; 64] {
    SigningKey::from_bytes(secret).sign(&canonical_bytes(fields)).to_bytes()
}

/// The public key of a secret key (seed).
pub fn public_key(secret: &[u8; 32]) -> [u8; 32] {
    SigningKey::from_bytes(secret).verifying_key().to_bytes()
}

/// Checks a policy's signature (hex) and key id against the trusted keys.
pub fn verify(
    fields: &PolicyFields,
    signature_hex: &str,
    key_id_given: &str,
    trusted: &[VerifyingKey],
) -> Result<(), VerifyError> {
    if signature_hex.is_empty() {
        return Err(VerifyError::Unsigned);
    }
    let key = trusted
        .iter()
        .find(|k| key_id(k.as_bytes()) == key_id_given)
        .ok_or_else(|| VerifyError::UnknownKey(key_id_given.to_string()))?;
    let bytes: [u8; 64] = from_hex(signature_hex)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| VerifyError::Malformed { what: "signature", why: "must be 128 hex digits (64 bytes)".into() })?;
    key.verify(&canonical_bytes(fields), &Signature::from_bytes(&bytes)).map_err(|_| VerifyError::BadSignature)
}

/// A policy in its JSON form (REST `GET /v1/policies/{channel}`, `sweep
/// policy --out`): the signed fields, the signature and the key id.
#[derive(Clone, Debug)]
pub struct SignedPolicy {
    pub fields: PolicyFields,
    /// Hex; empty when unsigned.
    pub signature: String,
    pub key_id: String,
}

impl SignedPolicy {
    /// Reads a policy document; names the first field that is missing or of
    /// the wrong type.
    pub fn from_json(doc: &serde_json::Value) -> Result<SignedPolicy, VerifyError> {
        fn bad(what: &'static str) -> VerifyError {
            VerifyError::Malformed { what, why: "missing or of the wrong type".into() }
        }
        let s = |k: &'static str| doc.get(k).and_then(|v| v.as_str()).map(String::from).ok_or_else(|| bad(k));
        let u64_of = |k: &'static str| doc.get(k).and_then(|v| v.as_u64()).ok_or_else(|| bad(k));
        let u32_of = |k: &'static str| u64_of(k).and_then(|n| u32::try_from(n).map_err(|_| bad(k)));
        // Flags absent from documents of policies that do not set them.
        let optional_flag = |k: &'static str| doc.get(k).map_or(Ok(false), |v| v.as_bool().ok_or_else(|| bad(k)));
        let list = |k: &'static str| doc.get(k).and_then(|v| v.as_array()).ok_or_else(|| bad(k));
        let fields = PolicyFields {
            channel: s("channel")?,
            version: u64_of("version")?,
            experiment_id: s("experiment_id")?,
            run: u32_of("run")?,
            inputs: u32_of("inputs")?,
            hidden: u32_of("hidden")?,
            agents: u32_of("agents")?,
            observe_others: s("observe_others")?,
            sensor_layers: list("sensor_layers")?
                .iter()
                .map(|v| v.as_u64().and_then(|n| u32::try_from(n).ok()).ok_or_else(|| bad("sensor_layers")))
                .collect::<Result<_, _>>()?,
            sensor_window: u32_of("sensor_window")?,
            observe_last_move: doc
                .get("observe_last_move")
                .and_then(|v| v.as_bool())
                .ok_or_else(|| bad("observe_last_move"))?,
            actions: list("actions")?
                .iter()
                .map(|v| v.as_str().map(String::from).ok_or_else(|| bad("actions")))
                .collect::<Result<_, _>>()?,
            weights: list("weights")?
                .iter()
                .map(|v| v.as_f64().ok_or_else(|| bad("weights")))
                .collect::<Result<_, _>>()?,
            spec_json: s("spec_json")?,
            observe_nearest_targets: optional_flag("observe_nearest_targets")?,
            observe_teammate_distances: optional_flag("observe_teammate_distances")?,
            nearest_targets_relative: match doc.get("nearest_targets_proximity").map(|v| v.as_str()) {
                None | Some(Some(PROXIMITY_INVERSE)) => false,
                Some(Some(PROXIMITY_RELATIVE)) => true,
                Some(_) => return Err(bad("nearest_targets_proximity")),
            },
        };
        let opt = |k: &str| doc.get(k).and_then(|v| v.as_str()).unwrap_or_default().to_string();
        Ok(SignedPolicy { fields, signature: opt("signature"), key_id: opt("key_id") })
    }

    /// Verifies the signature against the trusted keys.
    pub fn verify(&self, trusted: &[VerifyingKey]) -> Result<(), VerifyError> {
        verify(&self.fields, &self.signature, &self.key_id, trusted)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn sample(actions: &[String], weights: &[f64]) -> PolicyFields {
        PolicyFields {
            channel: "a".into(),
            version: 2,
            experiment_id: "e".into(),
            run: 1,
            inputs: 3,
            hidden: 4,
            agents: 1,
            observe_others: "none".into(),
            sensor_layers: vec![1, 2],
            sensor_window: 0,
            observe_last_move: true,
            actions: actions.to_vec(),
            weights: weights.to_vec(),
            spec_json: "{}".into(),
            observe_nearest_targets: false,
            observe_teammate_distances: false,
            nearest_targets_relative: false,
        }
    }

    #[test]
    fn the_byte_string_is_laid_out_as_documented() {
        let actions = vec!["up".to_string()];
        let b = canonical_bytes(&sample(&actions, &[1.5]));
        let mut want = b"sweep.policy.v1\0".to_vec();
        want.extend([1, 0, 0, 0, b'a']);
        want.extend(2u64.to_le_bytes());
        want.extend([1, 0, 0, 0, b'e']);
        for n in [1u32, 3, 4, 1] {
            want.extend(n.to_le_bytes());
        }
        want.extend([4, 0, 0, 0]);
        want.extend(b"none");
        want.extend([2, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
        want.extend([0, 0, 0, 0, 1]);
        want.extend([1, 0, 0, 0, 2, 0, 0, 0, b'u', b'p']);
        want.extend([1, 0, 0, 0]);
        want.extend(1.5f64.to_le_bytes());
        want.extend([2, 0, 0, 0, b'{', b'}']);
        assert_eq!(b, want);
        let nearest = PolicyFields { observe_nearest_targets: true, ..sample(&actions, &[1.5]) };
        want.push(1);
        assert_eq!(canonical_bytes(&nearest), want);
        let teammates = PolicyFields { observe_teammate_distances: true, ..nearest.clone() };
        *want.last_mut().unwrap() = 3;
        assert_eq!(canonical_bytes(&teammates), want);
        let relative = PolicyFields { nearest_targets_relative: true, ..nearest };
        *want.last_mut().unwrap() = 5;
        assert_eq!(canonical_bytes(&relative), want);
    }

    #[test]
    fn any_change_breaks_the_signature() {
        let secret = [7u8; 32];
        let key = VerifyingKey::from_bytes(&public_key(&secret)).unwrap();
        let id = key_id(key.as_bytes());
        let actions = vec!["up".to_string(), "left".to_string()];
        let weights = [0.25, -1.0];
        let fields = sample(&actions, &weights);
        let sig = hex(&sign(&secret, &fields));
        assert_eq!(verify(&fields, &sig, &id, &[key]), Ok(()));
        let w2 = [0.25, -1.0000000000000002];
        assert_eq!(verify(&sample(&actions, &w2), &sig, &id, &[key]), Err(VerifyError::BadSignature));
        let swapped = vec!["left".to_string(), "up".to_string()];
        assert_eq!(verify(&sample(&swapped, &weights), &sig, &id, &[key]), Err(VerifyError::BadSignature));
        let other = PolicyFields { sensor_window: 1, ..fields.clone() };
        assert_eq!(verify(&other, &sig, &id, &[key]), Err(VerifyError::BadSignature));
        let other = PolicyFields { observe_nearest_targets: true, ..fields.clone() };
        assert_eq!(verify(&other, &sig, &id, &[key]), Err(VerifyError::BadSignature));
        let other = PolicyFields { observe_teammate_distances: true, ..fields.clone() };
        assert_eq!(verify(&other, &sig, &id, &[key]), Err(VerifyError::BadSignature));
        let other = PolicyFields { nearest_targets_relative: true, ..fields.clone() };
        assert_eq!(verify(&other, &sig, &id, &[key]), Err(VerifyError::BadSignature));
        assert_eq!(verify(&fields, &sig, "0000", &[key]), Err(VerifyError::UnknownKey("0000".into())));
        assert_eq!(verify(&fields, "", &id, &[key]), Err(VerifyError::Unsigned));
        assert!(parse_public_key("zz").is_err());
        assert_eq!(parse_public_key(&hex(key.as_bytes())).unwrap(), key);
    }
}
