//! The JSON API (and the page's route). Bad input gets a 4xx whose message says what to fix,
//! and nothing is published.

use std::convert::Infallible;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use avery_protocol::{AnswerBody, Goal, Intent, Level, Message, Target};
use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRef, Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::{Stream, StreamExt};

use crate::auth::{self, Guard, Operator, Role, Security};
use crate::state::{level, AuditEntry, SentIntent};
use crate::Dashboard;

/// An API error: a status and a message for the operator or integrator (and, for 429, when
/// to retry).
pub struct ApiError {
    status: StatusCode,
    message: String,
    retry_after_s: Option<u64>,
}

impl ApiError {
    /// A status and what to fix.
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            retry_after_s: None,
        }
    }

    /// 429, with `Retry-After`.
    pub fn limited(retry_after_s: u64, message: impl Into<String>) -> Self {
        Self {
            status: StatusCode::TOO_MANY_REQUESTS,
            message: message.into(),
            retry_after_s: Some(retry_after_s),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        match self.retry_after_s {
            Some(s) => (
                self.status,
                [(header::RETRY_AFTER, s.to_string())],
                Json(json!({"error": self.message, "retry_after_s": s})),
            )
                .into_response(),
            None => (self.status, Json(json!({"error": self.message}))).into_response(),
        }
    }
}

fn bad(msg: impl Into<String>) -> ApiError {
    ApiError::new(StatusCode::BAD_REQUEST, msg)
}

/// What every handler sees: the mesh view, the settings, the sessions and rates.
#[derive(Clone)]
pub(crate) struct App {
    pub dash: Arc<Dashboard>,
    pub security: Arc<Security>,
    pub guard: Arc<Guard>,
    pub metrics: Arc<avery_metrics::Exposition>,
}

impl FromRef<App> for Arc<Dashboard> {
    fn from_ref(app: &App) -> Self {
        app.dash.clone()
    }
}

/// Every route, behind the `Host` check, and `/api/*` (but login and this document) behind a
/// session.
pub fn router(dash: Arc<Dashboard>, security: Arc<Security>) -> Router {
    // The intent model trains when first used (well under a second): now, off the request path.
    std::thread::spawn(avery_intent::shipped_model);
    let app = App {
        metrics: crate::metrics::exposition(&dash),
        dash,
        security,
        guard: Arc::new(Guard::new()),
    };
    Router::new()
        .route("/", get(|| async { Html(crate::page::INDEX_HTML) }))
        .route("/api/login", post(auth::login))
        .route("/api/logout", post(auth::logout))
        .route("/api/session", get(auth::session))
        .route("/api/intents", post(post_intent).get(list_intents))
        .route("/api/audit", get(audit))
        .route("/api/classify", get(classify))
        .route("/api/fleet", get(fleet))
        .route("/api/uavs/{id}", get(uav))
        .route("/api/answers", get(answers))
        .route("/api/answers/{id}/mask.png", get(mask_png))
        .route("/api/answers/{id}/overlay.png", get(overlay_png))
        .route("/api/answers/{id}/preview.jpg", get(preview_jpg))
        .route("/api/events", get(events))
        .route(
            "/metrics",
            get(|State(app): State<App>| async move {
                (
                    [(header::CONTENT_TYPE, avery_metrics::CONTENT_TYPE)],
                    app.metrics.render(),
                )
            }),
        )
        .route(
            "/api/openapi.json",
            get(|| async {
                (
                    [(header::CONTENT_TYPE, "application/json")],
                    crate::page::OPENAPI_JSON,
                )
            }),
        )
        .fallback(|| async {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "no such route; see /api/fleet, /api/answers, /api/intents, /api/events",
            )
        })
        .layer(axum::middleware::from_fn_with_state(
            app.clone(),
            auth::guard,
        ))
        .with_state(app)
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum LevelArg {
    Context,
    Insight,
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(rename_all = "lowercase")]
enum GoalArg {
    Accuracy,
    Throughput,
}

/// The body of `POST /api/intents`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntentRequest {
    /// `"fleet"`, `"group:<name>"` or `"uav:<id>"`.
    target: String,
    /// The operator's words.
    prompt: String,
    /// Override of the detected level.
    #[serde(default, alias = "intent")]
    level: Option<LevelArg>,
    /// Mission goal (default accuracy).
    #[serde(default)]
    goal: Option<GoalArg>,
    /// Minimum update rate `F_I` (default 0.5 for Insight, as in the paper).
    #[serde(default, alias = "min_rate")]
    min_rate_pps: Option<f32>,
    /// Minimum fidelity `Q_I` in `[0, 1]`.
    #[serde(default)]
    min_fidelity: Option<f32>,
    /// Insight: stream for this long (seconds), then stop.
    #[serde(default)]
    duration_s: Option<f32>,
}

static NEXT_INTENT: AtomicU64 = AtomicU64::new(1);

/// `s` cut to at most `max` bytes, on a character boundary (what the audit log keeps of a
/// refused prompt, which nothing else bounded).
fn clip(s: &str, max: usize) -> String {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_string()
}

impl App {
    /// Records a refused intent decision: in the state, the store, the log, the audit file.
    fn audit(&self, entry: AuditEntry) {
        self.log_audit(&entry);
        let mut s = self.dash.state.lock().expect("state lock");
        let r = self.dash.store.put_audit(&entry);
        self.dash.stored(r);
        s.record_audit(entry);
    }

    /// The log line and the audit file's line of a decision.
    fn log_audit(&self, entry: &AuditEntry) {
        tracing::info!(
            target: "audit",
            user = %entry.user, outcome = entry.outcome, to = %entry.target, level = ?entry.level, intent = ?entry.intent_id,
            replaces = ?entry.replaces, prompt = %entry.prompt, "intent"
        );
        self.guard.append_audit(&self.security, entry);
    }
}

fn audit_entry(
    op: &Operator,
    target: &str,
    prompt: &str,
    lvl: Option<Level>,
    outcome: &'static str,
) -> AuditEntry {
    AuditEntry {
        at_ms: avery_mesh::now_ms(),
        user: op.user.clone(),
        role: op.role,
        target: clip(target, 256),
        prompt: clip(prompt, avery_protocol::MAX_TEXT_BYTES),
        level: lvl.map(level),
        intent_id: None,
        key: None,
        outcome,
        replaces: None,
        detail: None,
    }
}

async fn post_intent(
    State(app): State<App>,
    Extension(op): Extension<Operator>,
    body: Result<Json<IntentRequest>, JsonRejection>,
) -> Result<Json<Value>, ApiError> {
    if op.role != Role::Operator {
        let (target, prompt) = body
            .as_ref()
            .map(|Json(r)| {
                (
                    r.target.trim(),
                    clip(r.prompt.trim(), avery_protocol::MAX_TEXT_BYTES),
                )
            })
            .unwrap_or_default();
        let lvl = (!prompt.is_empty()).then(|| avery_intent::classify(&prompt).level);
        app.audit(audit_entry(&op, target, &prompt, lvl, "forbidden"));
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!("{} is a viewer: viewers see the fleet and the answers but cannot send intents; log in as an operator", op.user),
        ));
    }
    let d = &app.dash;
    let Json(req) = body.map_err(|r| {
        ApiError::new(r.status(), format!("{}: send JSON like {{\"target\": \"fleet\", \"prompt\": \"are there people on the roofs?\"}}", r.body_text()))
    })?;
    let target = Target::parse(req.target.trim()).map_err(|e| bad(e.to_string()))?;
    let prompt = req.prompt.trim().to_string();
    if prompt.is_empty() {
        return Err(bad("prompt is empty: say what you want to know or see"));
    }
    if prompt.len() > avery_protocol::MAX_TEXT_BYTES {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!(
                "prompt is {} bytes; keep it under {}",
                prompt.len(),
                avery_protocol::MAX_TEXT_BYTES
            ),
        ));
    }
    if let Some(r) = req.min_rate_pps {
        if !(r.is_finite() && (0.0..=1000.0).contains(&r)) {
            return Err(bad(format!(
                "min_rate_pps {r} must be between 0 and 1000 packets per second"
            )));
        }
    }
    if let Some(q) = req.min_fidelity {
        if !(0.0..=1.0).contains(&q) {
            return Err(bad(format!(
                "min_fidelity {q} must be in [0, 1] (an Average IoU)"
            )));
        }
    }
    if let Some(s) = req.duration_s {
        if !(s.is_finite() && s > 0.0) {
            return Err(bad(format!(
                "duration_s {s} must be a number of seconds > 0"
            )));
        }
    }
    {
        let s = d.state.lock().expect("state lock");
        let known = match &target {
            Target::Fleet => true,
            Target::Uav(u) => s.uavs.contains_key(u),
            Target::Group(g) => s.uavs.values().any(|u| &u.group == g),
        };
        if !known {
            let uavs: Vec<&str> = s.uavs.keys().map(String::as_str).collect();
            let mut groups: Vec<&str> = s
                .uavs
                .values()
                .map(|u| u.group.as_str())
                .filter(|g| !g.is_empty())
                .collect();
            groups.sort();
            groups.dedup();
            return Err(ApiError::new(
                StatusCode::NOT_FOUND,
                format!("unknown target {target}: drones {uavs:?}, groups {groups:?}"),
            ));
        }
    }
    let classified = avery_intent::classify(&prompt);
    let detected = classified.level;
    let level_used = match req.level {
        Some(LevelArg::Context) => Level::Context,
        Some(LevelArg::Insight) => Level::Insight,
        None => detected,
    };
    // Only a valid intent takes from the bucket: a typo costs the operator nothing.
    if let Err(wait) = app
        .guard
        .take_intent(&op.user, &app.security, std::time::Instant::now())
    {
        let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
        app.audit(audit_entry(
            &op,
            &target.to_string(),
            &prompt,
            Some(level_used),
            "rate_limited",
        ));
        return Err(ApiError::limited(
            secs,
            format!(
                "too many intents: {} may send {} a minute (bursts of {}); nothing was sent, retry in {secs} s",
                op.user, app.security.intents_per_minute, app.security.intent_burst
            ),
        ));
    }
    let issued_at_ms = avery_mesh::now_ms();
    let id = format!(
        "i{:x}-{}",
        issued_at_ms,
        NEXT_INTENT.fetch_add(1, Ordering::Relaxed)
    );
    let intent = Intent {
        id: id.clone(),
        target: target.clone(),
        prompt: prompt.clone(),
        level: level_used,
        goal: match req.goal.unwrap_or(GoalArg::Accuracy) {
            GoalArg::Accuracy => Goal::PrioritizeAccuracy,
            GoalArg::Throughput => Goal::PrioritizeThroughput,
        },
        min_rate_pps: req.min_rate_pps.unwrap_or(if level_used == Level::Insight {
            0.5
        } else {
            0.0
        }),
        min_fidelity: req.min_fidelity,
        issued_at_ms,
        duration_s: req.duration_s,
        // The logged-in user: drones and workers can tell who asked.
        operator: op.user.clone(),
    };
    let key = target.key();
    let mut entry = audit_entry(
        &op,
        &target.to_string(),
        &prompt,
        Some(level_used),
        "accepted",
    );
    entry.intent_id = Some(id.clone());
    entry.key = Some(key.clone());
    let bytes =
        avery_protocol::encode(&Message::Intent(intent.clone())).map_err(|e| bad(e.to_string()))?;
    // An Insight intent stands for drones that join later (the queryable serves it): from
    // before it is published, so a drone that joins meanwhile gets it one way or the other.
    let before = (level_used == Level::Insight).then(|| {
        d.state
            .lock()
            .expect("state lock")
            .standing_insight
            .insert(key.clone(), intent.clone())
    });
    if let Err(e) = d
        .session
        .put_async(&key, bytes, avery_mesh::Stream::Intent)
        .await
    {
        if let Some(before) = before {
            let mut s = d.state.lock().expect("state lock");
            match before {
                Some(i) => s.standing_insight.insert(key.clone(), i),
                None => s.standing_insight.remove(&key),
            };
        }
        entry.outcome = "failed";
        entry.detail = Some(e.to_string());
        app.audit(entry);
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("the mesh refused the intent: {e}"),
        ));
    }
    let (ev, replaces, committed) = {
        let mut s = d.state.lock().expect("state lock");
        // A new intent on a key is the standing one there: drones drop the one before.
        let replaces = s.standing.insert(key.clone(), id.clone());
        let ev = s.sent(SentIntent::of(&intent, replaces.clone()));
        entry.replaces = replaces.clone();
        // The intent and its audit entry, then a commit point: the 200 waits for the disk.
        let queued = d
            .store
            .put_intent(&intent, replaces.clone())
            .and_then(|()| d.store.put_audit(&entry));
        let committed = d.store.committed();
        s.record_audit(entry.clone());
        (ev, replaces, queued.map(|()| committed))
    };
    app.log_audit(&entry);
    let _ = d.events.send(ev);
    if let Err(e) = async { committed?.await }.await {
        return Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("intent {id} was sent to the mesh but could not be recorded: {e}; check the dashboard's --data"),
        ));
    }
    Ok(Json(json!({
        "id": id, "level": level(level_used), "detected_level": level(detected), "detected_confidence": classified.confidence,
        "detected_unsure": classified.unsure, "overridden": req.level.is_some(),
        "target": target.to_string(), "key": key, "issued_at": issued_at_ms, "operator": op.user, "replaces": replaces,
    })))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AuditQuery {
    user: Option<String>,
    limit: Option<usize>,
}

/// The audit log, newest first.
async fn audit(
    State(d): State<Arc<Dashboard>>,
    q: Result<Query<AuditQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
    let Query(q) = q.map_err(|r| bad(format!("{}: use ?user=NAME&limit=N", r.body_text())))?;
    let limit = q.limit.unwrap_or(200).min(crate::state::MAX_AUDIT);
    let s = d.state.lock().expect("state lock");
    let list: Vec<&AuditEntry> = s
        .audit
        .iter()
        .rev()
        .filter(|e| q.user.as_ref().is_none_or(|u| &e.user == u))
        .take(limit)
        .collect();
    Ok(Json(json!({"audit": list, "total": s.audit.len()})))
}

#[derive(Debug, Deserialize)]
struct ClassifyQuery {
    prompt: String,
}

/// The level the composer shows before sending (nothing is published).
async fn classify(
    q: Result<Query<ClassifyQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
    let Query(q) = q.map_err(|r| bad(format!("{}: use ?prompt=TEXT", r.body_text())))?;
    if q.prompt.len() > avery_protocol::MAX_TEXT_BYTES {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("prompt is over {} bytes", avery_protocol::MAX_TEXT_BYTES),
        ));
    }
    let c = avery_intent::classify(&q.prompt);
    let why: Vec<Value> = c
        .reasons
        .iter()
        .take(4)
        .map(|r| json!({"why": r.describe(), "pull": r.pull}))
        .collect();
    Ok(Json(json!({
        "level": level(c.level),
        "confidence": c.confidence,
        "unsure": c.unsure,
        "why": why,
        "cues": c.cues,
        "insight_score": c.insight_score,
        "context_score": c.context_score,
    })))
}

async fn list_intents(State(d): State<Arc<Dashboard>>) -> Json<Value> {
    let s = d.state.lock().expect("state lock");
    Json(json!({"intents": s.intents.iter().rev().collect::<Vec<_>>()}))
}

async fn fleet(State(d): State<Arc<Dashboard>>) -> Json<Value> {
    let s = d.state.lock().expect("state lock");
    Json(json!({
        "uavs": s.uavs.values().collect::<Vec<_>>(),
        "workers": s.workers.values().collect::<Vec<_>>(),
        "answers_total": s.answers.len(),
        "malformed_messages": d.malformed.load(Ordering::Relaxed),
        "forged_answers": d.forged.load(Ordering::Relaxed),
        "duplicate_answers": s.duplicate_answers,
        "busy_replies": s.busy_replies,
        "store": d.store.stats(),
    }))
}

async fn uav(
    State(d): State<Arc<Dashboard>>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let s = d.state.lock().expect("state lock");
    let u = s
        .uavs
        .get(&id)
        .ok_or_else(|| ApiError::new(StatusCode::NOT_FOUND, format!("no drone {id:?} is known")))?;
    let mut v = serde_json::to_value(u).unwrap_or(Value::Null);
    v["history"] = Value::Array(u.history());
    let answers: Vec<Value> = s
        .answers
        .iter()
        .rev()
        .filter(|a| a.answer.uav == id)
        .take(20)
        .map(|a| a.to_json())
        .collect();
    v["answers"] = Value::Array(answers);
    Ok(Json(v))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AnswerQuery {
    uav: Option<String>,
    intent: Option<String>,
    since: Option<u64>,
    limit: Option<usize>,
}

async fn answers(
    State(d): State<Arc<Dashboard>>,
    q: Result<Query<AnswerQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
    let Query(q) = q.map_err(|r| {
        bad(format!(
            "{}: use ?uav=ID&intent=ID&since=MS&limit=N",
            r.body_text()
        ))
    })?;
    let limit = q.limit.unwrap_or(100).min(crate::state::MAX_ANSWERS);
    let s = d.state.lock().expect("state lock");
    let list: Vec<Value> = s
        .answers
        .iter()
        .rev()
        .filter(|a| q.uav.as_ref().is_none_or(|u| &a.answer.uav == u))
        .filter(|a| q.intent.as_ref().is_none_or(|i| &a.answer.intent_id == i))
        .filter(|a| q.since.is_none_or(|t| a.answer.answered_at_ms >= t))
        .take(limit)
        .map(|a| a.to_json())
        .collect();
    Ok(Json(json!({"answers": list})))
}

/// `f` of the answer `id`: from memory, else from the store (an older one).
fn find_answer<T>(
    d: &Dashboard,
    id: &str,
    f: impl FnOnce(&avery_protocol::Answer) -> Option<T>,
) -> Result<T, ApiError> {
    let no_image = || {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("answer {id:?} has no such image"),
        )
    };
    {
        let s = d.state.lock().expect("state lock");
        if let Some(a) = s.answers.iter().rev().find(|a| a.answer.id == id) {
            return f(&a.answer).ok_or_else(no_image);
        }
    }
    match d.store.answer(id) {
        Ok(Some(a)) => f(&a.answer).ok_or_else(no_image),
        Ok(None) => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no answer {id:?}"),
        )),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            e.to_string(),
        )),
    }
}

fn mask_of(a: &avery_protocol::Answer) -> Option<(u32, u32, Vec<u8>)> {
    match &a.body {
        AnswerBody::Mask { mask, .. } => mask.decode().ok().map(|m| (mask.width, mask.height, m)),
        AnswerBody::Text(_) => None,
    }
}

fn png(img: image::DynamicImage) -> Result<Response, ApiError> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/png"),
            (header::CACHE_CONTROL, "max-age=3600"),
        ],
        out.into_inner(),
    )
        .into_response())
}

async fn mask_png(
    State(d): State<Arc<Dashboard>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (w, h, m) = find_answer(&d, &id, mask_of)?;
    let pixels: Vec<u8> = m.iter().map(|&v| if v != 0 { 255 } else { 0 }).collect();
    let img = image::GrayImage::from_raw(w, h, pixels)
        .ok_or_else(|| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "mask size"))?;
    png(image::DynamicImage::ImageLuma8(img))
}

async fn overlay_png(
    State(d): State<Arc<Dashboard>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let ((w, h, m), preview) =
        find_answer(&d, &id, |a| Some((mask_of(a)?, a.preview_jpeg.clone())))?;
    let mut base = match preview.and_then(|p| image::load_from_memory(&p).ok()) {
        Some(img) => {
            image::imageops::resize(&img.to_rgb8(), w, h, image::imageops::FilterType::Triangle)
        }
        None => image::RgbImage::from_pixel(w, h, image::Rgb([40, 40, 40])),
    };
    for (i, p) in base.pixels_mut().enumerate() {
        if m.get(i).is_some_and(|&v| v != 0) {
            p.0 = [
                ((p.0[0] as u16 + 255 * 2) / 3) as u8,
                (p.0[1] as u16 / 3) as u8,
                (p.0[2] as u16 / 3) as u8,
            ];
        }
    }
    png(image::DynamicImage::ImageRgb8(base))
}

async fn preview_jpg(
    State(d): State<Arc<Dashboard>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let jpeg = find_answer(&d, &id, |a| a.preview_jpeg.clone())?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/jpeg"),
            (header::CACHE_CONTROL, "max-age=3600"),
        ],
        jpeg,
    )
        .into_response())
}

async fn events(
    State(d): State<Arc<Dashboard>>,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    let stream = BroadcastStream::new(d.subscribe()).filter_map(|r| {
        let e = r.ok()?;
        Some(Ok(SseEvent::default()
            .event(e.kind)
            .data(e.data.to_string())))
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}
