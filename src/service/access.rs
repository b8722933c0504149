//! Authentication and rate limits shared by both transports: a request's
//! credentials become an [`Identity`] (token lookups cached for a second,
//! so a revoked token stops working within about a second), CSRF tokens for
//! the dashboard's forms, and per-caller token buckets.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

use super::auth::Identity;
use super::conn::Peer;
use super::error::{Result, ServiceError};
use super::store::{Store, sha256_hex};

/// Requests per second allowed to one caller (a token, or an address when
/// the server is open), with bursts of two seconds' worth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RateLimits {
    pub submit_per_second: f64,
    pub act_per_second: f64,
    /// Unknown or revoked tokens one address may present per second before
    /// its further lookups are refused unread (bursts of twice that, at
    /// least 20): each costs a database query, and sending random ones
    /// takes no token.
    pub unknown_tokens_per_second: f64,
}

impl Default for RateLimits {
    fn default() -> Self {
        // Far above what this machine can serve (about 70 k Act/s): a
        // safety net against one runaway caller, not a quota.
        RateLimits { submit_per_second: 200.0, act_per_second: 100_000.0, unknown_tokens_per_second: 10.0 }
    }
}

/// What a rate limit counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Metered {
    /// Submissions and every other write (`--rate-submit`).
    Write,
    Act,
}

const CACHE_TTL: Duration = Duration::from_secs(1);
/// How long a token once found valid is exempt from the unknown-token limit.
const KNOWN_TTL: Duration = Duration::from_secs(600);
const MAX_CACHED: usize = 4096;
const MAX_BUCKETS: usize = 16_384;

pub struct Access {
    pub required: bool,
    pub rates: RateLimits,
    csrf_key: [u8; 32],
    /// sha256(secret) -> (when looked up, the identity or None if unknown).
    cache: Mutex<HashMap<String, (Instant, Option<Identity>)>>,
    buckets: Mutex<HashMap<(Caller, Metered), Bucket>>,
    /// token id -> (when checked, still live), for long-lived streams.
    live: Mutex<HashMap<String, (Instant, bool)>>,
    /// Per address: how many more unknown tokens it may present.
    unknown: Mutex<HashMap<IpAddr, Bucket>>,
}

struct Bucket {
    tokens: f64,
    at: Instant,
}

impl Access {
    /// `csrf_key` is shared by every node of a deployment (derived from
    /// the database's first signing key), so a form one API node served
    /// posts to any other.
    pub fn new(required: bool, rates: RateLimits, csrf_key: [u8; 32]) -> Access {
        Access {
            required,
            rates,
            csrf_key,
            cache: Mutex::new(HashMap::new()),
            buckets: Mutex::new(HashMap::new()),
            live: Mutex::new(HashMap::new()),
            unknown: Mutex::new(HashMap::new()),
        }
    }

    /// Whether `identity`'s token is still live (checked at most once a
    /// second per token): streams opened with a token end when it is revoked.
    pub async fn still_valid(&self, store: &Store, identity: &Identity) -> bool {
        if identity.id == "open" {
            return true;
        }
        if let Ok(live) = self.live.lock()
            && let Some((at, ok)) = live.get(&identity.id)
            && at.elapsed() < CACHE_TTL
        {
            return *ok;
        }
        // A read that fails (the database busy) keeps the stream: revocation
        // is checked again a second later.
        let ok = match store.token_by_id(&identity.id).await {
            Ok(token) => token.revoked_at.is_none(),
            Err(ServiceError::NotFound { .. }) => false,
            Err(_) => return true,
        };
        if let Ok(mut live) = self.live.lock() {
            if live.len() >= MAX_CACHED {
                live.clear();
            }
            live.insert(identity.id.clone(), (Instant::now(), ok));
        }
        ok
    }

    /// The caller of a request: a bearer token if one was sent (an unknown
    /// or revoked one is refused even on an open server), else a client
    /// certificate's robot, else the open identity where auth is off.
    pub async fn authenticate(&self, store: &Store, secret: Option<&str>, peer: Option<&Peer>) -> Result<Identity> {
        if let Some(secret) = secret {
            // Not the shape `sweep token create` makes: no database lookup.
            let well_formed = secret
                .strip_prefix("swp_")
                .is_some_and(|hex| hex.len() == 64 && hex.bytes().all(|b| b.is_ascii_hexdigit()));
            if !well_formed {
                return Err(ServiceError::Unauthenticated("the token is unknown or revoked".into()));
            }
            return match self.lookup(store, secret, peer.map(|p| p.addr.ip())).await? {
                Some(identity) => Ok(identity),
                None => Err(ServiceError::Unauthenticated("the token is unknown or revoked".into())),
            };
        }
        if let Some(name) = peer.and_then(|p| p.client_name.as_deref()) {
            return match self.robot_by_name(store, name).await? {
                Some(identity) => Ok(identity),
                None => Err(ServiceError::Unauthenticated(format!(
                    "the client certificate's common name {name:?} is no robot token's name (sweep token create --role robot --name ...)"
                ))),
            };
        }
        if self.required {
            return Err(ServiceError::Unauthenticated(
                "this server requires a token: send Authorization: Bearer TOKEN (gRPC: authorization metadata); an admin creates one with `sweep token create`".into(),
            ));
        }
        Ok(Identity::open())
    }

    async fn lookup(&self, store: &Store, secret: &str, peer: Option<IpAddr>) -> Result<Option<Identity>> {
        let key = sha256_hex(secret.as_bytes());
        // A token seen valid lately is looked up again (it may have been
        // revoked) whatever its address's count of unknown ones.
        let mut known = false;
        if let Ok(cache) = self.cache.lock()
            && let Some((at, identity)) = cache.get(&key)
        {
            if at.elapsed() < CACHE_TTL {
                return Ok(identity.clone());
            }
            known = identity.is_some() && at.elapsed() < KNOWN_TTL;
        }
        // Taken before the lookup, so that lookups in flight count too;
        // given back when the token turns out to be valid.
        let counted = match (known, peer) {
            (false, Some(ip)) => Some(self.take_unknown_token(ip)?),
            _ => None,
        };
        let identity = store.token_by_secret(secret).await?.map(|t| Identity::from_token(&t));
        if let (Some(_), Some(ip)) = (&identity, counted) {
            self.give_back_unknown_token(ip);
        }
        self.remember(key, &identity);
        Ok(identity)
    }

    /// The robot a verified client certificate's common name stands for,
    /// cached like a bearer token (a second, so a revocation still takes
    /// effect within about one): a robot under mutual TLS must not cost a
    /// query per request.
    async fn robot_by_name(&self, store: &Store, name: &str) -> Result<Option<Identity>> {
        // Token hashes are hex: a key with ':' cannot collide with them.
        let key = format!("cn:{name}");
        if let Ok(cache) = self.cache.lock()
            && let Some((at, identity)) = cache.get(&key)
            && at.elapsed() < CACHE_TTL
        {
            return Ok(identity.clone());
        }
        let identity = store.robot_token_by_name(name).await?.map(|t| Identity::from_token(&t));
        self.remember(key, &identity);
        Ok(identity)
    }

    /// Caches a lookup's answer; unknown ones are evicted first, so they
    /// cannot crowd out known ones.
    fn remember(&self, key: String, identity: &Option<Identity>) {
        if let Ok(mut cache) = self.cache.lock() {
            if cache.len() >= MAX_CACHED {
                cache.retain(|_, (at, identity)| identity.is_some() && at.elapsed() < KNOWN_TTL);
                if cache.len() >= MAX_CACHED {
                    cache.clear();
                }
            }
            cache.insert(key, (Instant::now(), identity.clone()));
        }
    }

    /// Counts one possibly unknown token against `ip`, or refuses the lookup
    /// when the address has used up its allowance.
    fn take_unknown_token(&self, ip: IpAddr) -> Result<IpAddr> {
        let (rate, burst) = unknown_token_rate(&self.rates);
        let Ok(mut unknown) = self.unknown.lock() else { return Ok(ip) };
        if unknown.len() >= MAX_BUCKETS && !unknown.contains_key(&ip) {
            // Full buckets are the same as absent ones.
            unknown.retain(|_, b| {
                refill(b, rate, burst);
                b.tokens < burst
            });
            if unknown.len() >= MAX_BUCKETS {
                unknown.clear();
            }
        }
        let bucket = unknown.entry(ip).or_insert(Bucket { tokens: burst, at: Instant::now() });
        refill(bucket, rate, burst);
        if bucket.tokens >= 1.0 {
            bucket.tokens -= 1.0;
            return Ok(ip);
        }
        let wait = ((1.0 - bucket.tokens) / rate).ceil().max(1.0) as u64;
        Err(ServiceError::ResourceExhausted {
            message: format!(
                "more than {rate} unknown or revoked tokens per second from this address (--rate-unknown-tokens); retry in {wait} s"
            ),
            retry_after_seconds: wait,
        })
    }

    /// The token `ip` was counted for was valid.
    fn give_back_unknown_token(&self, ip: IpAddr) {
        let (rate, burst) = unknown_token_rate(&self.rates);
        if let Ok(mut unknown) = self.unknown.lock()
            && let Some(bucket) = unknown.get_mut(&ip)
        {
            refill(bucket, rate, burst);
            bucket.tokens = (bucket.tokens + 1.0).min(burst);
        }
    }

    /// The CSRF token the dashboard's forms carry for `identity`: a keyed
    /// hash a page from another origin cannot read or compute.
    pub fn csrf_token(&self, identity: &Identity) -> String {
        let mut h = Sha256::new();
        h.update(self.csrf_key);
        h.update(identity.id.as_bytes());
        h.update(self.csrf_key);
        h.finalize().iter().take(16).map(|b| format!("{b:02x}")).collect()
    }

    /// Takes `cost` from the caller's bucket, or says how long to wait.
    pub fn meter(&self, identity: &Identity, peer: Option<IpAddr>, what: Metered, cost: f64) -> Result<()> {
        let rate = rate_of(&self.rates, what);
        let who = caller(Some(identity), peer);
        let burst = burst_of(&self.rates, what);
        let Ok(mut buckets) = self.buckets.lock() else { return Ok(()) };
        if buckets.len() >= MAX_BUCKETS {
            // Full buckets are the same as absent ones.
            buckets.retain(|(_, w), b| {
                b.tokens + b.at.elapsed().as_secs_f64() * rate_of(&self.rates, *w) < burst_of(&self.rates, *w)
            });
            if buckets.len() >= MAX_BUCKETS {
                buckets.clear();
            }
        }
        let bucket = buckets.entry((who, what)).or_insert(Bucket { tokens: burst, at: Instant::now() });
        refill(bucket, rate, burst);
        if bucket.tokens >= cost {
            bucket.tokens -= cost;
            return Ok(());
        }
        let wait = ((cost - bucket.tokens) / rate).ceil().max(1.0) as u64;
        Err(ServiceError::ResourceExhausted {
            message: format!(
                "rate limit: at most {rate} {} per second for this caller (--rate-{}); retry in {wait} s",
                match what {
                    Metered::Write => "submissions and other writes",
                    Metered::Act => "Act requests",
                },
                match what {
                    Metered::Write => "submit",
                    Metered::Act => "act",
                }
            ),
            retry_after_seconds: wait,
        })
    }
}

/// Who a per-caller limit (rates, streams, the body budget) counts.
pub type Caller = u64;

/// The caller of a request: its token, or its address where there is none
/// (an open server, where everyone is `open`; the sign-in form). Hashed, so
/// that no string is built per request.
pub fn caller(identity: Option<&Identity>, peer: Option<IpAddr>) -> Caller {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    match (identity.map(|i| i.id.as_str()), peer) {
        (None | Some("open"), Some(ip)) => ("ip", ip).hash(&mut h),
        (Some(id), _) => ("token", id).hash(&mut h),
        (None, None) => "open".hash(&mut h),
    }
    h.finish()
}

/// The unknown-token allowance per address: (per second, burst).
fn unknown_token_rate(rates: &RateLimits) -> (f64, f64) {
    let rate = rates.unknown_tokens_per_second;
    (rate, (rate * 2.0).max(20.0))
}

/// Adds what `bucket` earned since it was last touched, up to `burst`.
fn refill(bucket: &mut Bucket, rate: f64, burst: f64) {
    let now = Instant::now();
    bucket.tokens = (bucket.tokens + now.duration_since(bucket.at).as_secs_f64() * rate).min(burst);
    bucket.at = now;
}

fn rate_of(rates: &RateLimits, what: Metered) -> f64 {
    match what {
        Metered::Write => rates.submit_per_second,
        Metered::Act => rates.act_per_second,
    }
}

fn burst_of(rates: &RateLimits, what: Metered) -> f64 {
    (rate_of(rates, what) * 2.0).max(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_refill_at_their_rate() {
        let access = Access::new(
            false,
            RateLimits { submit_per_second: 2.0, act_per_second: 1000.0, ..Default::default() },
            [7; 32],
        );
        let me = Identity::open();
        let ip = Some(IpAddr::from([10, 0, 0, 1]));
        for _ in 0..4 {
            access.meter(&me, ip, Metered::Write, 1.0).expect("within the burst");
        }
        let e = access.meter(&me, ip, Metered::Write, 1.0).expect_err("over");
        assert!(matches!(e, ServiceError::ResourceExhausted { retry_after_seconds: 1, .. }), "{e:?}");
        // Another address has its own bucket; Act is counted apart.
        access.meter(&me, Some(IpAddr::from([10, 0, 0, 2])), Metered::Write, 1.0).expect("other caller");
        access.meter(&me, ip, Metered::Act, 1.0).expect("other class");
        std::thread::sleep(Duration::from_millis(600));
        access.meter(&me, ip, Metered::Write, 1.0).expect("refilled");
    }
}
