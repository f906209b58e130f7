//! Sessions: one per robot or simulated episode stream, kept in a dashmap.
//!
//! A session holds its episode state (task and subtask with their
//! embeddings, the latent history ring, the step counter and seed), its mode
//! and options, and the time it was last used. At most one step per session
//! is in flight: [`SessionStore::begin_step`] hands out a [`StepPermit`], and
//! a second concurrent step gets [`EngineError::Busy`]. The permit commits the
//! next episode state on success; dropped without commit (error, deadline,
//! disconnect) it leaves the session exactly as it was.
//!
//! A session belongs to the API key ([`Tenant`]) that created it: every
//! lookup names the caller, and another tenant's session answers
//! [`EngineError::SessionNotFound`], exactly like one that does not exist,
//! so ids cannot be probed. Besides the server-wide session limit, each
//! tenant may hold at most `max_per_tenant` sessions.
//!
//! A session also keeps the reply of its last committed step, so that a
//! retry of that step (the client names the step it expects) gets the same
//! reply without advancing the episode: exactly-once steps.
//!
//! Each session carries a version: 1 at creation, +1 on every committed
//! step or reset. With a shared store (the `store` module) the version is the
//! one the store holds, and tells a replica whether its copy is current.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use adawam_models::{BoxedEpisode, ReasoningMode};
use dashmap::DashMap;

use crate::auth::Tenant;
use crate::error::EngineError;
use crate::inspector::SessionTrace;
use crate::response::ChunkView;

/// What a client chose when creating the session, and who it was.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionOptions {
    /// The API key that created it; only that key may use it.
    pub owner: Tenant,
    /// How `<TR>` / `<VR>` are decided.
    pub mode: ReasoningMode,
    /// Decode dreamed foresight to PNG frames in the replies.
    pub return_dreams: bool,
}

/// One session.
#[derive(Debug)]
pub struct Session {
    /// Its id.
    pub id: String,
    /// Mode and options.
    pub options: SessionOptions,
    /// The current episode.
    pub episode: BoxedEpisode,
    /// Last time a request used it.
    pub last_active: Instant,
    /// Write counter: 1 at creation, +1 on every committed step or reset.
    pub version: u64,
    /// The reply of the last committed step of this episode (`None` after
    /// creation and reset).
    pub last_reply: Option<Arc<ChunkView>>,
    /// When this server first held it (created, or loaded from the store).
    pub held_since: Instant,
    /// Its recent steps for the inspector (`None` with the inspector off,
    /// and until its first step here).
    pub trace: Option<SessionTrace>,
    in_flight: bool,
}

impl Session {
    /// A new session at step 0, version 1.
    pub fn new(id: String, options: SessionOptions, episode: BoxedEpisode) -> Self {
        Self::restored(id, options, episode, 1, None)
    }

    /// A session at a given version (loaded from the shared store).
    pub fn restored(
        id: String,
        options: SessionOptions,
        episode: BoxedEpisode,
        version: u64,
        last_reply: Option<Arc<ChunkView>>,
    ) -> Self {
        Session {
            id,
            options,
            episode,
            last_active: Instant::now(),
            version,
            last_reply,
            held_since: Instant::now(),
            trace: None,
            in_flight: false,
        }
    }

    /// Whether a step is running for it.
    pub fn in_flight(&self) -> bool {
        self.in_flight
    }
}

type Entry = Arc<Mutex<Session>>;

fn lock(e: &Entry) -> MutexGuard<'_, Session> {
    // A panic while holding the lock cannot leave a session half-updated
    // (updates are single assignments), so a poisoned lock is still usable.
    e.lock().unwrap_or_else(|p| p.into_inner())
}

/// All sessions of this server.
#[derive(Debug)]
pub struct SessionStore {
    map: DashMap<String, Entry>,
    count: AtomicUsize,
    per_tenant: DashMap<Tenant, usize>,
    max: usize,
    bound: String,
    max_per_tenant: usize,
    ttl: Duration,
}

impl SessionStore {
    /// A store of at most `max` sessions that expire after `ttl` idle.
    pub fn new(max: usize, ttl: Duration) -> Self {
        SessionStore {
            map: DashMap::new(),
            count: AtomicUsize::new(0),
            per_tenant: DashMap::new(),
            max,
            bound: "--max-sessions".into(),
            max_per_tenant: usize::MAX,
            ttl,
        }
    }

    /// Says what set the limit, in the error past it (default:
    /// `--max-sessions`).
    pub fn with_bound(mut self, bound: impl Into<String>) -> Self {
        self.bound = bound.into();
        self
    }

    /// The most sessions held at once.
    pub fn max(&self) -> usize {
        self.max
    }

    /// What set [`max`](Self::max).
    pub fn bound(&self) -> &str {
        &self.bound
    }

    /// Also limits each tenant to `max` sessions (0: no per-tenant limit).
    pub fn with_tenant_limit(mut self, max: usize) -> Self {
        self.max_per_tenant = if max == 0 { usize::MAX } else { max };
        self
    }

    /// Sessions `tenant` holds here.
    pub fn tenant_len(&self, tenant: &Tenant) -> usize {
        self.per_tenant.get(tenant).map_or(0, |n| *n)
    }

    fn release_tenant(&self, tenant: &Tenant) {
        if let dashmap::mapref::entry::Entry::Occupied(mut e) =
            self.per_tenant.entry(tenant.clone())
        {
            *e.get_mut() -= 1;
            if *e.get() == 0 {
                e.remove();
            }
        }
    }

    /// Sessions held.
    pub fn len(&self) -> usize {
        self.count.load(Ordering::Relaxed)
    }

    /// True when no session is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Reserves room for one more session. The slot is given back when the
    /// [`Reservation`] is dropped, unless it is filled with
    /// [`Reservation::insert`], so a creation that fails or is cancelled (the
    /// client went away mid-request) never leaks a slot.
    pub fn reserve(&self, owner: &Tenant) -> Result<Reservation<'_>, EngineError> {
        {
            let mut n = self.per_tenant.entry(owner.clone()).or_insert(0);
            if *n >= self.max_per_tenant {
                return Err(EngineError::TooManySessionsForKey {
                    tenant: owner.to_string(),
                    max: self.max_per_tenant,
                });
            }
            *n += 1;
        }
        let mut cur = self.count.load(Ordering::Relaxed);
        loop {
            if cur >= self.max {
                self.release_tenant(owner);
                return Err(EngineError::TooManySessions {
                    max: self.max,
                    bound: self.bound.clone(),
                });
            }
            match self.count.compare_exchange_weak(
                cur,
                cur + 1,
                Ordering::AcqRel,
                Ordering::Relaxed,
            ) {
                Ok(_) => {
                    return Ok(Reservation {
                        store: self,
                        owner: owner.clone(),
                        filled: false,
                    })
                }
                Err(now) => cur = now,
            }
        }
    }

    fn entry(&self, id: &str, caller: &Tenant) -> Result<Entry, EngineError> {
        let e = self
            .map
            .get(id)
            .map(|e| Arc::clone(e.value()))
            .ok_or_else(|| EngineError::SessionNotFound(id.to_string()))?;
        let (expired, foreign) = {
            let s = lock(&e);
            (
                !s.in_flight && s.last_active.elapsed() > self.ttl,
                s.options.owner != *caller,
            )
        };
        if foreign {
            return Err(EngineError::SessionNotFound(id.to_string()));
        }
        if expired {
            self.remove(id);
            return Err(EngineError::SessionNotFound(id.to_string()));
        }
        Ok(e)
    }

    /// Runs `f` on `caller`'s session `id`.
    pub fn with<T>(
        &self,
        id: &str,
        caller: &Tenant,
        f: impl FnOnce(&mut Session) -> T,
    ) -> Result<T, EngineError> {
        let e = self.entry(id, caller)?;
        let mut s = lock(&e);
        Ok(f(&mut s))
    }

    /// `f` of each of `caller`'s sessions that has not expired, in no order.
    pub fn list<T>(&self, caller: &Tenant, f: impl Fn(&Session) -> T) -> Vec<T> {
        let entries: Vec<Entry> = self.map.iter().map(|e| Arc::clone(e.value())).collect();
        entries
            .iter()
            .filter_map(|e| {
                let s = lock(e);
                let live = s.in_flight || s.last_active.elapsed() <= self.ttl;
                (live && s.options.owner == *caller).then(|| f(&s))
            })
            .collect()
    }

    /// Removes a session, whoever owns it; false if it was not there.
    /// (Callers check ownership first, with [`with`](Self::with).)
    pub fn remove(&self, id: &str) -> bool {
        match self.map.remove(id) {
            Some((_, e)) => {
                self.count.fetch_sub(1, Ordering::AcqRel);
                let owner = lock(&e).options.owner.clone();
                self.release_tenant(&owner);
                true
            }
            None => false,
        }
    }

    /// Inserts a session loaded from the shared store, unless one with its
    /// id is already held (then that one is kept).
    pub fn adopt(&self, session: Session) -> Result<(), EngineError> {
        if self.map.contains_key(&session.id) {
            return Ok(());
        }
        let slot = self.reserve(&session.options.owner)?;
        match self.map.entry(session.id.clone()) {
            dashmap::mapref::entry::Entry::Occupied(_) => Ok(()),
            dashmap::mapref::entry::Entry::Vacant(v) => {
                v.insert(Arc::new(Mutex::new(session)));
                slot.fill();
                Ok(())
            }
        }
    }

    /// Marks a step in flight and returns the permit with a copy of the
    /// episode, the options and the version.
    pub fn begin_step(&self, id: &str, caller: &Tenant) -> Result<StepStart, EngineError> {
        let e = self.entry(id, caller)?;
        let (episode, options, version, last_reply) = {
            let mut s = lock(&e);
            if s.in_flight {
                return Err(EngineError::Busy(id.to_string()));
            }
            s.in_flight = true;
            s.last_active = Instant::now();
            (
                s.episode.clone(),
                s.options.clone(),
                s.version,
                s.last_reply.clone(),
            )
        };
        Ok(StepStart {
            permit: StepPermit { entry: e },
            episode,
            options,
            version,
            last_reply,
        })
    }

    /// Removes sessions idle past the TTL; returns how many.
    pub fn reap_expired(&self) -> usize {
        let expired: Vec<String> = self
            .map
            .iter()
            .filter(|kv| {
                let s = lock(kv.value());
                !s.in_flight && s.last_active.elapsed() > self.ttl
            })
            .map(|kv| kv.key().clone())
            .collect();
        expired.iter().filter(|id| self.remove(id)).count()
    }
}

/// A reserved session slot (see [`SessionStore::reserve`]).
#[derive(Debug)]
pub struct Reservation<'a> {
    store: &'a SessionStore,
    owner: Tenant,
    filled: bool,
}

impl Reservation<'_> {
    /// Fills the slot with `session`.
    pub fn insert(self, session: Session) {
        self.store
            .map
            .insert(session.id.clone(), Arc::new(Mutex::new(session)));
        self.fill();
    }

    fn fill(mut self) {
        self.filled = true;
    }
}

impl Drop for Reservation<'_> {
    fn drop(&mut self) {
        if !self.filled {
            self.store.count.fetch_sub(1, Ordering::AcqRel);
            self.store.release_tenant(&self.owner);
        }
    }
}

/// What [`SessionStore::begin_step`] hands out: the permit and the state
/// the step starts from.
#[derive(Debug)]
pub struct StepStart {
    /// The right to commit.
    pub permit: StepPermit,
    /// The episode the step starts from.
    pub episode: BoxedEpisode,
    /// The session's options.
    pub options: SessionOptions,
    /// The version the step starts from.
    pub version: u64,
    /// The reply of the last committed step.
    pub last_reply: Option<Arc<ChunkView>>,
}

/// The right to run one step of a session. Dropping it without
/// [`commit`](Self::commit) clears the in-flight mark and keeps the state.
#[derive(Debug)]
pub struct StepPermit {
    entry: Entry,
}

impl StepPermit {
    /// Stores the episode state the step produced, with its options,
    /// version and reply (`None` for a reset).
    pub fn commit(
        self,
        next: BoxedEpisode,
        options: SessionOptions,
        version: u64,
        reply: Option<Arc<ChunkView>>,
    ) {
        self.commit_and(next, options, version, reply, |_| ());
    }

    /// [`commit`](Self::commit), then `then` on the committed session under
    /// the same lock (the inspector's record of the step, so that records
    /// are in commit order).
    pub fn commit_and(
        self,
        next: BoxedEpisode,
        options: SessionOptions,
        version: u64,
        reply: Option<Arc<ChunkView>>,
        then: impl FnOnce(&mut Session),
    ) {
        let mut s = lock(&self.entry);
        s.episode = next;
        s.options = options;
        s.version = version;
        s.last_reply = reply;
        s.last_active = Instant::now();
        then(&mut s);
        // in_flight is cleared by Drop.
    }
}

impl Drop for StepPermit {
    fn drop(&mut self) {
        let mut s = lock(&self.entry);
        s.in_flight = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_models::{AdaWam, RuntimeOptions};

    fn concrete() -> adawam_models::EpisodeState {
        let m = AdaWam::load_embedded(&RuntimeOptions::default()).unwrap();
        m.new_episode("put the red cube in the basket", 1).unwrap()
    }

    fn episode() -> BoxedEpisode {
        Box::new(concrete())
    }

    fn anon() -> Tenant {
        Tenant::anonymous()
    }

    fn opts() -> SessionOptions {
        SessionOptions {
            owner: anon(),
            mode: ReasoningMode::Adaptive,
            return_dreams: false,
        }
    }

    #[test]
    fn one_step_in_flight_and_drop_keeps_state() {
        let store = SessionStore::new(4, Duration::from_secs(60));
        store
            .reserve(&anon())
            .unwrap()
            .insert(Session::new("a".into(), opts(), episode()));
        let first = store.begin_step("a", &anon()).unwrap();
        assert_eq!(first.version, 1);
        assert_eq!(
            store.begin_step("a", &anon()).unwrap_err(),
            EngineError::Busy("a".into())
        );
        let ep = first.episode.clone();
        drop(first);
        let again = store.begin_step("a", &anon()).unwrap();
        let mut next = concrete();
        next.step = 5;
        again
            .permit
            .commit(Box::new(next), opts(), again.version + 1, None);
        assert_eq!(
            store
                .with("a", &anon(), |s| (
                    s.episode.step(),
                    s.version,
                    s.in_flight()
                ))
                .unwrap(),
            (5, 2, false)
        );
        // Adopting a session already held keeps the held one.
        store
            .adopt(Session::restored("a".into(), opts(), ep.clone(), 9, None))
            .unwrap();
        assert_eq!(store.with("a", &anon(), |s| s.version).unwrap(), 2);
        store
            .adopt(Session::restored("b".into(), opts(), ep, 9, None))
            .unwrap();
        assert_eq!(
            (
                store.len(),
                store.with("b", &anon(), |s| s.version).unwrap()
            ),
            (2, 9)
        );
    }

    #[test]
    fn limit_ttl_and_removal() {
        let store = SessionStore::new(1, Duration::from_millis(30));
        let r = store.reserve(&anon()).unwrap();
        assert_eq!(
            store.reserve(&anon()).unwrap_err(),
            EngineError::TooManySessions {
                max: 1,
                bound: "--max-sessions".into()
            }
        );
        drop(r);
        assert_eq!(store.len(), 0, "an unused reservation gives its slot back");
        store
            .reserve(&anon())
            .unwrap()
            .insert(Session::new("a".into(), opts(), episode()));
        assert_eq!(store.len(), 1);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(
            store.begin_step("a", &anon()).unwrap_err(),
            EngineError::SessionNotFound("a".into())
        );
        assert_eq!(store.len(), 0, "an expired session frees its slot");
        store
            .reserve(&anon())
            .unwrap()
            .insert(Session::new("b".into(), opts(), episode()));
        assert!(store.remove("b"));
        assert!(!store.remove("b"));
        assert!(store.is_empty());
    }

    #[test]
    fn sessions_are_private_to_their_tenant_and_counted_per_tenant() {
        let (a, b) = (Tenant::named("a"), Tenant::named("b"));
        let store = SessionStore::new(10, Duration::from_secs(60)).with_tenant_limit(2);
        let owned = |owner: &Tenant| SessionOptions {
            owner: owner.clone(),
            ..opts()
        };
        for id in ["a1", "a2"] {
            store
                .reserve(&a)
                .unwrap()
                .insert(Session::new(id.into(), owned(&a), episode()));
        }
        assert_eq!(
            store.reserve(&a).unwrap_err(),
            EngineError::TooManySessionsForKey {
                tenant: "a".into(),
                max: 2
            }
        );
        assert_eq!(
            store.tenant_len(&a),
            2,
            "a refused reservation takes nothing"
        );
        // Another tenant sees a's sessions as absent, and has its own quota.
        assert_eq!(
            store.begin_step("a1", &b).unwrap_err(),
            EngineError::SessionNotFound("a1".into())
        );
        assert!(store.with("a1", &b, |_| ()).is_err());
        assert!(store.with("a1", &a, |_| ()).is_ok());
        store
            .reserve(&b)
            .unwrap()
            .insert(Session::new("b1".into(), owned(&b), episode()));
        assert!(store.remove("a1"));
        assert_eq!(
            (store.tenant_len(&a), store.tenant_len(&b), store.len()),
            (1, 1, 2)
        );
        drop(store.reserve(&a).unwrap());
        assert_eq!(
            store.tenant_len(&a),
            1,
            "an unused reservation gives its slot back"
        );
    }
}
