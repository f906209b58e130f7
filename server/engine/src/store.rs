//! The shared session store: versioned session snapshots in Redis, so that
//! a session outlives the replica that holds it.
//!
//! With `--redis-url` set, every session is written to Redis when it is
//! created and after every step and reset, as one hash per session
//! (`{prefix}session:{id}`):
//!
//! | field | value |
//! |---|---|
//! | `version` | 1 at creation, +1 on every write |
//! | `options` | JSON: `{"mode": "...", "return_dreams": bool, "owner": "<API key name>"}` |
//! | `episode` | the episode snapshot ([`adawam_models::Episode::to_snapshot`]): task, subtask, step, seed, RNG position, token ids, text embeddings, latent history |
//! | `last_reply` | msgpack of the last step's reply ([`ChunkView::to_bytes`]), empty after creation and reset: a retry of that step on any replica gets it again |
//!
//! Writes are compare-and-set in one Lua script: a write names the version
//! it was computed from and is refused when Redis holds another, so two
//! replicas that step the same session at once never fork it silently; the
//! loser answers ABORTED / 409 and drops its copy. The key expires after the
//! session TTL, counted from its last write.
//!
//! Without a Redis URL none of this runs and sessions live only in memory.

use std::time::{Duration, Instant};

use redis::aio::ConnectionManager;
use redis::Script;
use serde::{Deserialize, Serialize};

use crate::auth::Tenant;
use crate::error::EngineError;
use crate::metrics as m;
use crate::response::ChunkView;
use crate::session::SessionOptions;

/// One session as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSnapshot {
    /// Write counter: 1 at creation, +1 on every write.
    pub version: u64,
    /// Mode and options.
    pub options: SessionOptions,
    /// The episode snapshot bytes.
    pub episode: Vec<u8>,
    /// The last step's reply (`None` after creation and reset).
    pub last_reply: Option<std::sync::Arc<ChunkView>>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredOptions {
    mode: String,
    return_dreams: bool,
    /// The API key name that owns the session (never the key).
    #[serde(default = "anonymous")]
    owner: String,
}

fn anonymous() -> String {
    Tenant::anonymous().to_string()
}

/// `version`, `options`, `episode` and `last_reply` as HMGET answers them.
type StoredFields = (
    Option<u64>,
    Option<String>,
    Option<Vec<u8>>,
    Option<Vec<u8>>,
);

/// Compare-and-set of a whole session. ARGV: expected version ("" = the key
/// must not exist), new version, options, episode, TTL in ms, last reply
/// ("" = none). Returns
/// `{1, new}` on success, `{0, stored}` ("" when absent) on a conflict.
const PUT_SCRIPT: &str = r"
local cur = redis.call('HGET', KEYS[1], 'version')
if ARGV[1] == '' then
  if cur then return {0, cur} end
elseif cur ~= ARGV[1] then
  return {0, cur or ''}
end
redis.call('HSET', KEYS[1], 'version', ARGV[2], 'options', ARGV[3], 'episode', ARGV[4], 'last_reply', ARGV[6])
redis.call('PEXPIRE', KEYS[1], ARGV[5])
return {1, ARGV[2]}
";

/// Connection settings of the store.
#[derive(Debug, Clone)]
pub struct StoreConfig {
    /// `redis://[:PASSWORD@]host:port/db` (TLS to Redis is not built in).
    pub url: String,
    /// Prefix of every key.
    pub prefix: String,
    /// Expiry of a session's key after its last write.
    pub ttl: Duration,
    /// Limit on each Redis call (connect and response).
    pub timeout: Duration,
}

/// Why the store could not be set up at start-up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct StoreConnectError(pub String);

/// The Redis session store.
#[derive(Clone)]
pub struct RedisStore {
    con: ConnectionManager,
    cfg: StoreConfig,
    put: Script,
}

impl std::fmt::Debug for RedisStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RedisStore")
            .field("prefix", &self.cfg.prefix)
            .field("ttl", &self.cfg.ttl)
            .finish_non_exhaustive()
    }
}

fn unavailable(op: &str, e: impl std::fmt::Display) -> EngineError {
    EngineError::StoreUnavailable(format!("{op}: {e}"))
}

fn record(op: &'static str, outcome: &'static str, started: Instant) {
    metrics::counter!(m::STORE_OPS, "op" => op, "outcome" => outcome).increment(1);
    metrics::histogram!(m::STORE_SECONDS, "op" => op).record(started.elapsed().as_secs_f64());
}

impl RedisStore {
    /// Connects (and checks the connection with a PING). The error names
    /// the address, never the URL's password.
    pub async fn connect(cfg: StoreConfig) -> Result<Self, StoreConnectError> {
        let client = redis::Client::open(cfg.url.as_str())
            .map_err(|e| StoreConnectError(format!("--redis-url is not a Redis URL: {e}")))?;
        let addr = client.get_connection_info().addr().to_string();
        let mcfg = redis::aio::ConnectionManagerConfig::new()
            .set_connection_timeout(Some(cfg.timeout))
            .set_response_timeout(Some(cfg.timeout))
            .set_number_of_retries(2);
        let mut con = ConnectionManager::new_with_config(client, mcfg)
            .await
            .map_err(|e| StoreConnectError(format!("cannot reach Redis at {addr}: {e}")))?;
        let _: String = redis::cmd("PING")
            .query_async(&mut con)
            .await
            .map_err(|e| StoreConnectError(format!("Redis at {addr} did not answer PING: {e}")))?;
        Ok(RedisStore {
            con,
            cfg,
            put: Script::new(PUT_SCRIPT),
        })
    }

    fn key(&self, id: &str) -> String {
        format!("{}session:{id}", self.cfg.prefix)
    }

    /// The stored version of a session; `None` if Redis does not hold it.
    pub async fn version(&self, id: &str) -> Result<Option<u64>, EngineError> {
        let t = Instant::now();
        let mut con = self.con.clone();
        let r: Result<Option<u64>, _> = redis::cmd("HGET")
            .arg(self.key(id))
            .arg("version")
            .query_async(&mut con)
            .await;
        record("version", if r.is_ok() { "ok" } else { "error" }, t);
        r.map_err(|e| unavailable("HGET version", e))
    }

    /// The tenant that owns a stored session; `None` if Redis does not hold it.
    pub async fn owner(&self, id: &str) -> Result<Option<Tenant>, EngineError> {
        let t = Instant::now();
        let mut con = self.con.clone();
        let r: Result<Option<String>, _> = redis::cmd("HGET")
            .arg(self.key(id))
            .arg("options")
            .query_async(&mut con)
            .await;
        record("owner", if r.is_ok() { "ok" } else { "error" }, t);
        let Some(options) = r.map_err(|e| unavailable("HGET options", e))? else {
            return Ok(None);
        };
        let o: StoredOptions = serde_json::from_str(&options).map_err(|e| {
            EngineError::Internal(format!("session `{id}` in the store: options: {e}"))
        })?;
        Ok(Some(Tenant::named(&o.owner)))
    }

    /// The whole stored session; `None` if Redis does not hold it.
    pub async fn load(&self, id: &str) -> Result<Option<SessionSnapshot>, EngineError> {
        let t = Instant::now();
        let mut con = self.con.clone();
        let r: Result<StoredFields, _> = redis::cmd("HMGET")
            .arg(self.key(id))
            .arg("version")
            .arg("options")
            .arg("episode")
            .arg("last_reply")
            .query_async(&mut con)
            .await;
        record("load", if r.is_ok() { "ok" } else { "error" }, t);
        let (version, options, episode, last_reply) = r.map_err(|e| unavailable("HMGET", e))?;
        let (Some(version), Some(options), Some(episode)) = (version, options, episode) else {
            return Ok(None);
        };
        let bad =
            |what: String| EngineError::Internal(format!("session `{id}` in the store: {what}"));
        let o: StoredOptions =
            serde_json::from_str(&options).map_err(|e| bad(format!("options: {e}")))?;
        let mode = o
            .mode
            .parse()
            .map_err(|e| bad(format!("options.mode: {e}")))?;
        let last_reply = match last_reply.filter(|b| !b.is_empty()) {
            Some(b) => Some(std::sync::Arc::new(ChunkView::from_bytes(&b).map_err(bad)?)),
            None => None,
        };
        Ok(Some(SessionSnapshot {
            version,
            options: SessionOptions {
                owner: Tenant::named(&o.owner),
                mode,
                return_dreams: o.return_dreams,
            },
            episode,
            last_reply,
        }))
    }

    /// Writes `snap` if the stored version is `expected` (`None`: only if the
    /// session is not stored yet). A different stored version is a
    /// [`EngineError::Conflict`].
    pub async fn put(
        &self,
        id: &str,
        expected: Option<u64>,
        snap: &SessionSnapshot,
    ) -> Result<(), EngineError> {
        let t = Instant::now();
        let options = serde_json::to_string(&StoredOptions {
            mode: snap.options.mode.to_string(),
            return_dreams: snap.options.return_dreams,
            owner: snap.options.owner.to_string(),
        })
        .map_err(|e| EngineError::Internal(format!("encoding session options: {e}")))?;
        let last_reply = match &snap.last_reply {
            Some(r) => r.to_bytes().map_err(EngineError::Internal)?,
            None => Vec::new(),
        };
        let mut con = self.con.clone();
        let r: Result<(i64, String), _> = self
            .put
            .key(self.key(id))
            .arg(expected.map(|v| v.to_string()).unwrap_or_default())
            .arg(snap.version)
            .arg(options)
            .arg(snap.episode.as_slice())
            .arg(self.cfg.ttl.as_millis() as u64)
            .arg(last_reply)
            .invoke_async(&mut con)
            .await;
        match r {
            Ok((1, _)) => {
                record("put", "ok", t);
                Ok(())
            }
            Ok((_, stored)) => {
                record("put", "conflict", t);
                Err(EngineError::Conflict {
                    session: id.to_string(),
                    stored: stored.parse().ok(),
                    expected,
                })
            }
            Err(e) => {
                record("put", "error", t);
                Err(unavailable("writing the session", e))
            }
        }
    }

    /// Deletes a session; false if it was not stored.
    pub async fn delete(&self, id: &str) -> Result<bool, EngineError> {
        let t = Instant::now();
        let mut con = self.con.clone();
        let r: Result<u64, _> = redis::cmd("DEL")
            .arg(self.key(id))
            .query_async(&mut con)
            .await;
        record("delete", if r.is_ok() { "ok" } else { "error" }, t);
        Ok(r.map_err(|e| unavailable("DEL", e))? > 0)
    }
}
