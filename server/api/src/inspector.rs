//! The live session inspector at `/ui`: the page and its bundled script
//! (built from `ui/` by `build.rs` and served from the binary), and the
//! JSON and server-sent-event routes it reads, behind the API keys.
//!
//! | route | what |
//! |---|---|
//! | `GET /ui` | the page (no data in it; no key needed) |
//! | `GET /ui/assets/app.js`, `app.css` | its script and styles |
//! | `GET /ui/api/sessions` | the caller's sessions on this server |
//! | `GET /ui/api/sessions/{id}/events` | SSE: `snapshot` (the ring), then one `step` per committed step, `dropped` when the page fell behind |
//! | `GET /ui/api/server` | the executor's load: queue, backlogs, batches per stage, degrade and refuse counts |
//!
//! An unknown session and another key's session get the API's 404. Each
//! page's events come through a bounded per-session buffer
//! (`--inspector-events`); a page that falls behind loses the oldest and is
//! told how many, and the count goes to
//! `adawam_inspector_events_dropped_total`.

use std::convert::Infallible;

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Extension, Json, Router};
use futures::{stream, Stream, StreamExt};
use serde::Serialize;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
use tokio_stream::wrappers::BroadcastStream;

use adawam_engine::auth::Tenant;
use adawam_engine::error::EngineError;
use adawam_engine::inspector::{SessionSummary, StepRecord};
use adawam_engine::scheduler::LoadSnapshot;

use crate::http::{authorize, err, Format, HttpState};

const INDEX_HTML: &str = include_str!(concat!(env!("OUT_DIR"), "/ui/index.html"));
const APP_JS: &str = include_str!(concat!(env!("OUT_DIR"), "/ui/app.js"));
const APP_CSS: &str = include_str!(concat!(env!("OUT_DIR"), "/ui/app.css"));

/// The inspector's routes (merged into the HTTP router when it is on).
pub fn router(state: HttpState) -> Router<HttpState> {
    let api = Router::new()
        .route("/ui/api/sessions", get(sessions))
        .route("/ui/api/sessions/{id}/events", get(events))
        .route("/ui/api/server", get(server))
        .route_layer(axum::middleware::from_fn_with_state(state, authorize));
    Router::new()
        .route("/ui", get(page))
        .route("/ui/", get(page))
        .route("/ui/assets/app.js", get(script))
        .route("/ui/assets/app.css", get(styles))
        .merge(api)
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn page() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

async fn script() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

async fn styles() -> Response {
    asset("text/css; charset=utf-8", APP_CSS)
}

async fn sessions(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
) -> Json<Vec<SessionSummary>> {
    Json(st.core.inspect_sessions(&caller))
}

/// The server-wide view.
#[derive(Debug, Serialize)]
struct ServerView {
    model: String,
    uptime_s: f64,
    sessions: usize,
    pages: u64,
    events_dropped: u64,
    inspector_bytes: u64,
    ring_steps: usize,
    dream_every: u64,
    load: LoadSnapshot,
}

async fn server(State(st): State<HttpState>) -> Response {
    let Some(inspector) = st.core.inspector() else {
        // Not reached: the routes are mounted only with the inspector on.
        return err(
            Format::Json,
            &EngineError::Internal("the inspector is off".into()),
        )
        .into_response();
    };
    let spec = &st.core.model_info().spec;
    Json(ServerView {
        model: format!("{} / {}", spec.family, spec.name),
        uptime_s: inspector.uptime().as_secs_f64(),
        sessions: st.core.sessions().len(),
        pages: inspector.pages(),
        events_dropped: inspector.events_dropped(),
        inspector_bytes: inspector.memory_bytes(),
        ring_steps: inspector.config().steps,
        dream_every: inspector.config().dream_every,
        load: st.core.executor_load(),
    })
    .into_response()
}

/// The first event of a session's stream.
#[derive(Debug, Serialize)]
struct Snapshot<'a> {
    session: SessionSummary,
    ring_steps: usize,
    dream_every: u64,
    steps: Vec<&'a StepRecord>,
}

fn json_event(name: &'static str, value: &impl Serialize) -> Event {
    Event::default()
        .event(name)
        .json_data(value)
        .unwrap_or_else(|e| Event::default().event("error").data(e.to_string()))
}

async fn events(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
    Path(id): Path<String>,
) -> Response {
    let (Some(inspector), Ok((summary, sub))) =
        (st.core.inspector(), st.core.inspect_session(&caller, &id))
    else {
        return err(Format::Json, &EngineError::SessionNotFound(id)).into_response();
    };
    let cfg = inspector.config();
    let first = json_event(
        "snapshot",
        &Snapshot {
            session: summary,
            ring_steps: cfg.steps,
            dream_every: cfg.dream_every,
            steps: sub.steps.iter().map(|r| &**r).collect(),
        },
    );
    drop(sub.steps);
    let page = inspector.page_opened();
    let live = BroadcastStream::new(sub.events).map(move |r| {
        Ok::<_, Infallible>(match r {
            Ok(record) => json_event("step", &*record),
            Err(BroadcastStreamRecvError::Lagged(n)) => {
                page.dropped(n);
                Event::default().event("dropped").data(n.to_string())
            }
        })
    });
    let stream: std::pin::Pin<Box<dyn Stream<Item = Result<Event, Infallible>> + Send>> =
        Box::pin(stream::once(async move { Ok(first) }).chain(live));
    Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response()
}
