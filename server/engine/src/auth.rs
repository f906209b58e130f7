//! API keys and the per-key rate limit.
//!
//! Keys come from a file (`--api-keys-file`, one per line) or an environment
//! variable (`ADAWAM_API_KEYS`, comma-separated). Each entry is `NAME:KEY`
//! or a bare `KEY`; the name is what logs, metrics and the session store
//! record, so a key itself is never written anywhere. A bare key is named
//! `key-` and the first 8 hex digits of its SHA-256, which is the same on
//! every replica that loads the same keys.
//!
//! Requests present a key as `Authorization: Bearer <key>` or
//! `Authorization: Api-Key <key>` (what openpi-client sends). Keys are
//! compared by SHA-256 digest, so the lookup's timing depends on the digest
//! and not on how many leading characters of a guess are right.
//!
//! Without keys configured, every request is the [`Tenant::anonymous`]
//! tenant and nothing is refused for lack of a key.

use std::collections::HashMap;
use std::fmt;
use std::num::NonZeroU32;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};
use sha2::{Digest, Sha256};

use crate::error::EngineError;

/// Who a request acts for: the name of its API key. Sessions belong to the
/// tenant that created them.
#[derive(Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Tenant(Arc<str>);

/// Names no key may take: the tenants of keyless requests and of the
/// server's warm-up, so a key cannot inherit their sessions.
const RESERVED_NAMES: [&str; 2] = ["anonymous", "warm-up"];

impl Tenant {
    /// The tenant of every request when no keys are configured.
    pub fn anonymous() -> Tenant {
        Tenant(Arc::from(RESERVED_NAMES[0]))
    }

    /// The tenant of the start-up warm-up's sessions.
    pub fn warm_up() -> Tenant {
        Tenant(Arc::from(RESERVED_NAMES[1]))
    }

    /// A tenant by name (as the session store records it).
    pub fn named(name: &str) -> Tenant {
        Tenant(Arc::from(name))
    }

    /// The key's name.
    pub fn name(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Tenant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl fmt::Debug for Tenant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Tenant({})", self.0)
    }
}

/// Why the key set cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum KeysError {
    /// The file cannot be read.
    #[error("cannot read the API key file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// An entry is malformed (the message names where, never the key).
    #[error("{0}")]
    Invalid(String),
}

fn digest(key: &str) -> [u8; 32] {
    Sha256::digest(key.as_bytes()).into()
}

/// The configured API keys.
#[derive(Clone, Default)]
pub struct ApiKeys {
    by_digest: HashMap<[u8; 32], Tenant>,
}

impl fmt::Debug for ApiKeys {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut names: Vec<&str> = self.by_digest.values().map(Tenant::name).collect();
        names.sort_unstable();
        f.debug_struct("ApiKeys").field("names", &names).finish()
    }
}

impl ApiKeys {
    /// No keys: authentication is off.
    pub fn none() -> ApiKeys {
        ApiKeys::default()
    }

    /// Whether keys are configured (and so required).
    pub fn enabled(&self) -> bool {
        !self.by_digest.is_empty()
    }

    /// Whether a key of this name is configured.
    pub fn has_name(&self, name: &str) -> bool {
        self.by_digest.values().any(|t| t.name() == name)
    }

    /// How many keys are configured.
    pub fn len(&self) -> usize {
        self.by_digest.len()
    }

    /// True when no key is configured.
    pub fn is_empty(&self) -> bool {
        self.by_digest.is_empty()
    }

    /// Parses entries (`NAME:KEY` or `KEY`); `origin` and the entry's
    /// number name a bad entry in errors.
    fn parse<'a>(
        entries: impl Iterator<Item = (usize, &'a str)>,
        origin: &str,
    ) -> Result<ApiKeys, KeysError> {
        let mut keys = ApiKeys::default();
        let mut names = std::collections::HashSet::new();
        for (n, raw) in entries {
            let entry = raw.trim();
            if entry.is_empty() || entry.starts_with('#') {
                continue;
            }
            let (name, key) = match entry.split_once(':') {
                Some((name, key)) => (name.trim().to_string(), key.trim()),
                None => {
                    let d = digest(entry);
                    let hex: String = d[..4].iter().map(|b| format!("{b:02x}")).collect();
                    (format!("key-{hex}"), entry)
                }
            };
            let at = format!("{origin}, entry {n}");
            if name.is_empty()
                || !name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            {
                return Err(KeysError::Invalid(format!(
                    "{at}: the key name must be letters, digits, `-`, `_` or `.`"
                )));
            }
            if key.len() < 16 {
                return Err(KeysError::Invalid(format!(
                    "{at} (`{name}`): the key is shorter than 16 characters"
                )));
            }
            if key.chars().any(|c| c.is_whitespace() || c.is_control()) {
                return Err(KeysError::Invalid(format!(
                    "{at} (`{name}`): the key holds whitespace or control characters"
                )));
            }
            if RESERVED_NAMES.contains(&name.as_str()) {
                return Err(KeysError::Invalid(format!(
                    "{at}: `{name}` is reserved for the server's own sessions; name the key otherwise"
                )));
            }
            if !names.insert(name.clone()) {
                return Err(KeysError::Invalid(format!(
                    "{at}: the name `{name}` is used twice"
                )));
            }
            if keys
                .by_digest
                .insert(digest(key), Tenant(Arc::from(name.as_str())))
                .is_some()
            {
                return Err(KeysError::Invalid(format!(
                    "{at} (`{name}`): the same key is listed twice"
                )));
            }
        }
        Ok(keys)
    }

    /// Keys from the environment variable's value (comma-separated).
    pub fn from_env_value(value: &str) -> Result<ApiKeys, KeysError> {
        Self::parse(
            value.split(',').enumerate().map(|(i, e)| (i + 1, e)),
            "ADAWAM_API_KEYS",
        )
    }

    /// Keys from a file, one per line; `#` starts a comment line.
    pub fn from_file(path: &Path) -> Result<ApiKeys, KeysError> {
        let text = std::fs::read_to_string(path).map_err(|source| KeysError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let origin = path.display().to_string();
        Self::parse(text.lines().enumerate().map(|(i, e)| (i + 1, e)), &origin)
    }

    /// Both sources together (a name or key in both is an error).
    pub fn merge(mut self, other: ApiKeys) -> Result<ApiKeys, KeysError> {
        for (d, t) in other.by_digest {
            if self.by_digest.values().any(|have| *have == t) {
                return Err(KeysError::Invalid(format!(
                    "the key name `{t}` is in both the key file and ADAWAM_API_KEYS"
                )));
            }
            if self.by_digest.insert(d, t.clone()).is_some() {
                return Err(KeysError::Invalid(format!(
                    "the key `{t}` is in both the key file and ADAWAM_API_KEYS"
                )));
            }
        }
        Ok(self)
    }

    /// The tenant of an `Authorization` header value (`None`: no header).
    pub fn authenticate(&self, authorization: Option<&str>) -> Result<Tenant, EngineError> {
        if !self.enabled() {
            return Ok(Tenant::anonymous());
        }
        let value = authorization.ok_or_else(|| {
            EngineError::Unauthenticated(
                "missing API key: send `Authorization: Bearer <key>` or `Authorization: Api-Key <key>`"
                    .into(),
            )
        })?;
        let (scheme, key) = value.trim().split_once(' ').ok_or_else(|| {
            EngineError::Unauthenticated(
                "authorization: expected `Bearer <key>` or `Api-Key <key>`".into(),
            )
        })?;
        if !scheme.eq_ignore_ascii_case("bearer") && !scheme.eq_ignore_ascii_case("api-key") {
            return Err(EngineError::Unauthenticated(
                "authorization: the scheme must be `Bearer` or `Api-Key`".into(),
            ));
        }
        self.by_digest
            .get(&digest(key.trim()))
            .cloned()
            .ok_or_else(|| EngineError::Unauthenticated("authorization: unknown API key".into()))
    }
}

/// A per-tenant request rate limit (a token bucket per key, from `governor`).
pub struct RateLimit {
    limiter: DefaultKeyedRateLimiter<Tenant>,
    clock: DefaultClock,
}

impl fmt::Debug for RateLimit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RateLimit").finish_non_exhaustive()
    }
}

impl RateLimit {
    /// `per_second` requests a second on average, bursts of up to `burst`.
    /// `None` if `per_second` is not positive (no limit).
    pub fn new(per_second: f64, burst: u32) -> Option<RateLimit> {
        if per_second.is_nan() || per_second <= 0.0 {
            return None;
        }
        let period = Duration::from_secs_f64((1.0 / per_second).max(1e-9));
        let burst = NonZeroU32::new(burst.max(1)).unwrap_or(NonZeroU32::MIN);
        let quota = Quota::with_period(period)?.allow_burst(burst);
        Some(RateLimit {
            limiter: RateLimiter::keyed(quota),
            clock: DefaultClock::default(),
        })
    }

    /// Takes one request's token for `tenant`, or says how long to wait.
    pub fn check(&self, tenant: &Tenant) -> Result<(), EngineError> {
        self.limiter.check_key(tenant).map_err(|not_until| {
            let wait = not_until.wait_time_from(self.clock.now());
            EngineError::RateLimited {
                tenant: tenant.to_string(),
                retry_after: wait,
            }
        })
    }

    /// Forgets idle tenants' buckets (called by the reaper).
    pub fn shrink(&self) {
        self.limiter.retain_recent();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_parse_and_authenticate_both_schemes() {
        let keys = ApiKeys::from_env_value("lab-a:aaaaaaaaaaaaaaaaaaaa, bbbbbbbbbbbbbbbbbbbbbbbb")
            .unwrap();
        assert_eq!(keys.len(), 2);
        let a = keys
            .authenticate(Some("Bearer aaaaaaaaaaaaaaaaaaaa"))
            .unwrap();
        assert_eq!(a.name(), "lab-a");
        assert_eq!(
            keys.authenticate(Some("api-key aaaaaaaaaaaaaaaaaaaa"))
                .unwrap(),
            a
        );
        let b = keys
            .authenticate(Some("Api-Key bbbbbbbbbbbbbbbbbbbbbbbb"))
            .unwrap();
        assert!(b.name().starts_with("key-") && b.name().len() == 12, "{b}");
        for bad in [
            None,
            Some("aaaaaaaaaaaaaaaaaaaa"),
            Some("Basic aaaaaaaaaaaaaaaaaaaa"),
            Some("Bearer aaaaaaaaaaaaaaaaaaab"),
            Some("Bearer "),
        ] {
            let e = keys.authenticate(bad).unwrap_err();
            assert!(matches!(e, EngineError::Unauthenticated(_)), "{bad:?}: {e}");
            assert!(!e.to_string().contains("aaaaaaaaaaaa"), "{e}");
        }
        assert_eq!(
            ApiKeys::none().authenticate(None).unwrap(),
            Tenant::anonymous()
        );
    }

    #[test]
    fn bad_entries_are_named_without_the_key() {
        for (value, want) in [
            ("a:short", "shorter than 16"),
            ("a b:cccccccccccccccccccc", "key name"),
            (
                "a:cccccccccccccccccccc,a:dddddddddddddddddddd",
                "used twice",
            ),
            (
                "a:cccccccccccccccccccc,b:cccccccccccccccccccc",
                "listed twice",
            ),
        ] {
            let e = ApiKeys::from_env_value(value).unwrap_err().to_string();
            assert!(e.contains(want), "{value}: {e}");
            assert!(!e.contains("cccccccc") && !e.contains("dddddddd"), "{e}");
        }
        let dir = std::env::temp_dir().join(format!("adawam-keys-{}", std::process::id()));
        std::fs::write(&dir, "# comment\n\nlab-b:eeeeeeeeeeeeeeeeeeee\n").unwrap();
        let file = ApiKeys::from_file(&dir).unwrap();
        let _ = std::fs::remove_file(&dir);
        let both = file
            .merge(ApiKeys::from_env_value("lab-c:ffffffffffffffffffff").unwrap())
            .unwrap();
        assert_eq!(both.len(), 2);
        let e = both
            .clone()
            .merge(ApiKeys::from_env_value("lab-b:gggggggggggggggggggg").unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("both"), "{e}");
        assert!(!format!("{both:?}").contains("eeeeeeee"));
    }

    #[test]
    fn rate_limit_is_per_tenant_and_says_when_to_retry() {
        assert!(RateLimit::new(0.0, 5).is_none());
        let rl = RateLimit::new(1.0, 2).unwrap();
        let (a, b) = (Tenant::named("a"), Tenant::named("b"));
        rl.check(&a).unwrap();
        rl.check(&a).unwrap();
        match rl.check(&a).unwrap_err() {
            EngineError::RateLimited {
                tenant,
                retry_after,
            } => {
                assert_eq!(tenant, "a");
                assert!(retry_after > Duration::ZERO && retry_after <= Duration::from_secs(1));
            }
            e => panic!("{e}"),
        }
        rl.check(&b).unwrap();
    }
}
