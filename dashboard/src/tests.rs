//! The router in process (`tower::ServiceExt::oneshot`) on a standalone Zenoh peer: login,
//! sessions, roles, rates, the audit log, the `Host` check, and the answers' origin.

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use avery_protocol::{keys, Answer, AnswerBody, Message};
use axum::body::Body;
use axum::extract::ConnectInfo;
use axum::http::{header, HeaderMap, Request, StatusCode};
use axum::Router;
use serde_json::{json, Value};
use tower::ServiceExt;

use crate::auth::{Guard, Role, Security, Users};
use crate::Dashboard;

pub(crate) const HOST: &str = "127.0.0.1:8080";
pub(crate) const ALICE: (&str, &str) = ("alice", "alice-password-1");
pub(crate) const VICTOR: (&str, &str) = ("victor", "victor-password-1");

/// An operator and a viewer, hashed once for every test (argon2 is slow on purpose).
pub(crate) fn users() -> Users {
    static USERS: OnceLock<Users> = OnceLock::new();
    USERS
        .get_or_init(|| {
            let mut u = Users::default();
            u.add(ALICE.0, Role::Operator, ALICE.1).unwrap();
            u.add(VICTOR.0, Role::Viewer, VICTOR.1).unwrap();
            u
        })
        .clone()
}

pub(crate) fn security() -> Security {
    Security::new(users(), HOST.parse().unwrap())
}

/// A Zenoh peer that knows nobody (no scouting, no endpoints).
pub(crate) async fn lonely_session() -> avery_mesh::Mesh {
    let mut c = avery_mesh::Config::default();
    c.set("scouting/multicast/enabled", "false").unwrap();
    c.set("listen/endpoints", "[]").unwrap();
    c.set("connect/endpoints", "[]").unwrap();
    avery_mesh::Mesh::open(c).unwrap()
}

/// A dashboard on a Zenoh peer that knows nobody, with a store in memory.
async fn dashboard() -> Arc<Dashboard> {
    let store = crate::Store::in_memory(crate::Retention::default()).unwrap();
    Dashboard::start(lonely_session().await, "dashboard", store)
        .await
        .unwrap()
}

async fn app(security: Security) -> (Arc<Dashboard>, Router) {
    let dash = dashboard().await;
    (dash.clone(), crate::router(dash, Arc::new(security)))
}

pub(crate) fn request(
    method: &str,
    path: &str,
    auth: Option<&str>,
    body: Option<Value>,
) -> Request<Body> {
    let mut r = Request::builder()
        .method(method)
        .uri(path)
        .header(header::HOST, HOST);
    if let Some(token) = auth {
        r = r.header(header::AUTHORIZATION, format!("Bearer {token}"));
    }
    match body {
        Some(b) => r
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(b.to_string()))
            .unwrap(),
        None => r.body(Body::empty()).unwrap(),
    }
}

pub(crate) async fn send(app: &Router, req: Request<Body>) -> (StatusCode, HeaderMap, Value) {
    let what = format!("{} {}", req.method(), req.uri());
    let r = app.clone().oneshot(req).await.unwrap();
    let (parts, body) = r.into_parts();
    // An open event stream never ends: a timeout, not a hung test.
    let bytes = tokio::time::timeout(Duration::from_secs(10), axum::body::to_bytes(body, 1 << 24))
        .await
        .unwrap_or_else(|_| panic!("{what}: {} and a body that does not end", parts.status))
        .unwrap();
    (
        parts.status,
        parts.headers,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

pub(crate) async fn login(app: &Router, (user, password): (&str, &str)) -> String {
    let (status, _, v) = send(
        app,
        request(
            "POST",
            "/api/login",
            None,
            Some(json!({"user": user, "password": password})),
        ),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    v["token"].as_str().unwrap().to_string()
}

fn intent(prompt: &str) -> Value {
    json!({"target": "fleet", "prompt": prompt})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn login_gives_a_token_and_an_http_only_strict_cookie_that_open_the_api() {
    let (_dash, app) = app(security()).await;
    let (status, headers, v) = send(
        &app,
        request(
            "POST",
            "/api/login",
            None,
            Some(json!({"user": "alice", "password": ALICE.1})),
        ),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let token = v["token"].as_str().unwrap();
    assert!(
        token.len() == 64 && token.bytes().all(|b| b.is_ascii_hexdigit()),
        "32 bytes in hex: {token}"
    );
    assert_eq!(
        (v["user"].as_str(), v["role"].as_str()),
        (Some("alice"), Some("operator"))
    );
    let cookie = headers.get(header::SET_COOKIE).unwrap().to_str().unwrap();
    let attrs: Vec<&str> = cookie.split(';').map(str::trim).collect();
    assert_eq!(attrs[0], format!("avery_session={token}"));
    for a in ["HttpOnly", "SameSite=Strict", "Path=/"] {
        assert!(attrs.contains(&a), "{a} in {cookie}");
    }

    // The bearer token and the cookie both work; a second login is another session.
    assert_eq!(
        send(&app, request("GET", "/api/fleet", Some(token), None))
            .await
            .0,
        StatusCode::OK
    );
    let mut r = request("GET", "/api/fleet", None, None);
    r.headers_mut().insert(
        header::COOKIE,
        format!("theme=dark; avery_session={token}")
            .parse()
            .unwrap(),
    );
    assert_eq!(send(&app, r).await.0, StatusCode::OK);
    let (_, _, me) = send(&app, request("GET", "/api/session", Some(token), None)).await;
    assert_eq!(
        (me["user"].as_str(), me["role"].as_str()),
        (Some("alice"), Some("operator"))
    );
    let other = login(&app, ALICE).await;
    assert_ne!(other, token, "every login draws a new token");

    // Logging out ends that session only, and clears the cookie.
    let (status, headers, _) = send(&app, request("POST", "/api/logout", Some(token), None)).await;
    assert_eq!(status, StatusCode::OK);
    assert!(headers
        .get(header::SET_COOKIE)
        .unwrap()
        .to_str()
        .unwrap()
        .contains("Max-Age=0"));
    assert_eq!(
        send(&app, request("GET", "/api/fleet", Some(token), None))
            .await
            .0,
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        send(&app, request("GET", "/api/fleet", Some(&other), None))
            .await
            .0,
        StatusCode::OK
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_session_every_api_route_but_login_and_the_document_is_401() {
    let (_dash, app) = app(security()).await;
    for (method, path) in [
        ("GET", "/api/fleet"),
        ("GET", "/api/answers"),
        ("GET", "/api/intents"),
        ("POST", "/api/intents"),
        ("GET", "/api/events"),
        ("GET", "/api/audit"),
        ("GET", "/api/session"),
        ("GET", "/api/uavs/uav-1"),
        ("GET", "/api/classify?prompt=hi"),
        ("GET", "/api/answers/a1/mask.png"),
        ("POST", "/api/logout"),
    ] {
        let body = (method == "POST").then(|| intent("any people?"));
        for token in [None, Some("0".repeat(64).as_str())] {
            let (status, headers, v) = send(&app, request(method, path, token, body.clone())).await;
            assert_eq!(
                status,
                StatusCode::UNAUTHORIZED,
                "{method} {path} with {token:?}"
            );
            assert!(
                v["error"].as_str().is_some_and(|m| m.contains("log in")),
                "{method} {path}: {v}"
            );
            assert!(headers.contains_key(header::WWW_AUTHENTICATE));
        }
    }
    // The page (which shows the login form) and the API's description stay public.
    assert_eq!(
        send(&app, request("GET", "/", None, None)).await.0,
        StatusCode::OK
    );
    let (status, _, doc) = send(&app, request("GET", "/api/openapi.json", None, None)).await;
    assert_eq!(
        (status, doc["openapi"].as_str()),
        (StatusCode::OK, Some("3.0.3"))
    );
    // And with a session the stream opens.
    let token = login(&app, VICTOR).await;
    let r = app
        .clone()
        .oneshot(request("GET", "/api/events", Some(&token), None))
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()[header::CONTENT_TYPE], "text/event-stream");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_passwords_are_401_then_429_even_for_the_right_password() {
    let (_dash, app) = app(security()).await;
    let attempt = |user: &str, password: &str, ip: [u8; 4]| {
        let mut r = request(
            "POST",
            "/api/login",
            None,
            Some(json!({"user": user, "password": password})),
        );
        r.extensions_mut()
            .insert(ConnectInfo(SocketAddr::from((ip, 40000))));
        r
    };
    // An unknown user and a wrong password get the same answer.
    let (status, _, unknown) = send(&app, attempt("mallory", "whatever", [10, 0, 0, 9])).await;
    let (_, _, wrong) = send(&app, attempt("alice", "wrong", [10, 0, 0, 9])).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert_eq!(unknown, wrong);
    for _ in 1..crate::auth::LOGIN_FAILURES {
        assert_eq!(
            send(&app, attempt("alice", "wrong", [10, 0, 0, 1])).await.0,
            StatusCode::UNAUTHORIZED
        );
    }
    // The fifth failure from 10.0.0.1, for another user.
    assert_eq!(
        send(&app, attempt("bob", "wrong", [10, 0, 0, 1])).await.0,
        StatusCode::UNAUTHORIZED
    );
    // Five failures for alice: now even her password is refused, from anywhere.
    let (status, headers, v) = send(&app, attempt("alice", ALICE.1, [10, 0, 0, 2])).await;
    assert_eq!(status, StatusCode::TOO_MANY_REQUESTS, "{v}");
    let retry: u64 = headers[header::RETRY_AFTER]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=60).contains(&retry), "Retry-After {retry}");
    assert!(
        v["error"]
            .as_str()
            .unwrap()
            .contains("too many failed logins"),
        "{v}"
    );
    // Others may still log in, but not from an address that failed five times (10.0.0.9 has 2).
    assert_eq!(
        send(&app, attempt("victor", VICTOR.1, [10, 0, 0, 9]))
            .await
            .0,
        StatusCode::OK
    );
    assert_eq!(
        send(&app, attempt("victor", VICTOR.1, [10, 0, 0, 1]))
            .await
            .0,
        StatusCode::TOO_MANY_REQUESTS
    );
}

#[test]
fn login_failures_expire_after_the_window() {
    let guard = Guard::new();
    let t0 = Instant::now();
    for i in 0..crate::auth::LOGIN_FAILURES as u64 {
        assert!(guard
            .login_blocked("alice", None, t0 + Duration::from_secs(i))
            .is_none());
        guard.login_failed("alice", None, t0 + Duration::from_secs(i));
    }
    let wait = guard
        .login_blocked("alice", None, t0 + Duration::from_secs(10))
        .unwrap();
    assert_eq!(
        wait,
        Duration::from_secs(50),
        "until the first failure is a minute old"
    );
    assert!(guard
        .login_blocked("bob", None, t0 + Duration::from_secs(10))
        .is_none());
    assert!(guard
        .login_blocked("alice", None, t0 + Duration::from_secs(61))
        .is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_viewer_cannot_post_intents_and_the_refusal_is_audited() {
    let (dash, app) = app(security()).await;
    let token = login(&app, VICTOR).await;
    let (status, _, v) = send(
        &app,
        request(
            "POST",
            "/api/intents",
            Some(&token),
            Some(intent("Highlight the boats")),
        ),
    )
    .await;
    assert_eq!(status, StatusCode::FORBIDDEN, "{v}");
    assert!(v["error"].as_str().unwrap().contains("viewer"), "{v}");
    // Even a malformed body is a 403 for a viewer: the role is checked first.
    assert_eq!(
        send(
            &app,
            request("POST", "/api/intents", Some(&token), Some(json!({"x": 1})))
        )
        .await
        .0,
        StatusCode::FORBIDDEN
    );
    assert!(dash.with_state(|s| s.intents.is_empty()), "nothing sent");
    // Viewers read everything, the audit log included.
    for path in [
        "/api/fleet",
        "/api/answers",
        "/api/intents",
        "/api/classify?prompt=hi",
    ] {
        assert_eq!(
            send(&app, request("GET", path, Some(&token), None)).await.0,
            StatusCode::OK,
            "{path}"
        );
    }
    let (status, _, audit) = send(&app, request("GET", "/api/audit", Some(&token), None)).await;
    assert_eq!(status, StatusCode::OK);
    let e = &audit["audit"][1];
    assert_eq!(
        (
            e["user"].as_str(),
            e["role"].as_str(),
            e["outcome"].as_str()
        ),
        (Some("victor"), Some("viewer"), Some("forbidden"))
    );
    assert_eq!(
        (
            e["target"].as_str(),
            e["prompt"].as_str(),
            e["level"].as_str()
        ),
        (Some("fleet"), Some("Highlight the boats"), Some("insight"))
    );
    assert!(e["intent_id"].is_null() && e["at_ms"].as_u64().unwrap() > 1_600_000_000_000);
    assert_eq!(audit["total"], 2);
}

/// The composer shows the level with a confidence, and says when it is unsure, before sending.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn classify_gives_a_confidence_and_flags_a_doubtful_prompt() {
    let (_dash, app) = app(security()).await;
    let token = login(&app, VICTOR).await;
    let get = |prompt: &str| {
        request(
            "GET",
            &format!("/api/classify?prompt={}", prompt.replace(' ', "%20")),
            Some(&token),
            None,
        )
    };
    let (status, _, sure) = send(&app, get("highlight the people on the red roof")).await;
    assert_eq!(status, StatusCode::OK, "{sure}");
    assert_eq!(
        (sure["level"].as_str(), sure["unsure"].as_bool()),
        (Some("insight"), Some(false)),
        "{sure}"
    );
    assert!(
        sure["confidence"].as_f64().unwrap() >= f64::from(avery_intent::UNSURE_BELOW),
        "{sure}"
    );
    assert!(!sure["why"].as_array().unwrap().is_empty(), "{sure}");
    // A prompt with nothing either way is a guess, and is shown as one.
    let (_, _, doubt) = send(&app, get("hello")).await;
    assert_eq!(doubt["unsure"].as_bool(), Some(true), "{doubt}");
    assert!(
        doubt["confidence"].as_f64().unwrap() < f64::from(avery_intent::UNSURE_BELOW),
        "{doubt}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_operators_flood_is_429_past_the_burst_publishes_nothing_more_and_is_audited() {
    let audit_dir = tempfile::tempdir().unwrap();
    let audit_file = audit_dir.path().join("audit.jsonl");
    let sec = security()
        .with_intent_rate(30, 4)
        .with_audit_file(&audit_file);
    let (dash, app) = app(sec).await;
    // What reaches the mesh (the same session delivers its own puts to its subscribers).
    let published = Arc::new(std::sync::Mutex::new(Vec::new()));
    let p = published.clone();
    let _sub = dash
        .session
        .subscribe("avery/v1/intent/**", move |s| {
            if let Ok(Message::Intent(i)) = avery_protocol::decode(s.payload()) {
                p.lock().unwrap().push(i);
            }
        })
        .unwrap();
    let mut events = dash.subscribe();
    let token = login(&app, ALICE).await;
    let mut ids = Vec::new();
    for n in 0..6 {
        let (status, headers, v) = send(
            &app,
            request(
                "POST",
                "/api/intents",
                Some(&token),
                Some(intent(&format!("How many boats, take {n}?"))),
            ),
        )
        .await;
        if n < 4 {
            assert_eq!(status, StatusCode::OK, "{n}: {v}");
            assert_eq!(v["operator"], "alice");
            ids.push(v["id"].as_str().unwrap().to_string());
        } else {
            assert_eq!(status, StatusCode::TOO_MANY_REQUESTS, "{n}: {v}");
            let retry: u64 = headers[header::RETRY_AFTER]
                .to_str()
                .unwrap()
                .parse()
                .unwrap();
            assert!(
                (1..=2).contains(&retry),
                "30 a minute: one every 2 s ({retry})"
            );
            assert!(
                v["error"]
                    .as_str()
                    .unwrap()
                    .contains(&format!("retry in {retry} s")),
                "{v}"
            );
        }
    }
    // A bad request costs no token and is not an intent decision.
    assert_eq!(
        send(
            &app,
            request("POST", "/api/intents", Some(&token), Some(intent("  ")))
        )
        .await
        .0,
        StatusCode::BAD_REQUEST
    );

    let deadline = Instant::now() + Duration::from_secs(5);
    while published.lock().unwrap().len() < 4 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let published = published.lock().unwrap().clone();
    assert_eq!(
        published.iter().map(|i| i.id.clone()).collect::<Vec<_>>(),
        ids,
        "the refused ones were not published"
    );
    assert!(
        published.iter().all(|i| i.operator == "alice"),
        "the intent names its operator"
    );

    let ev = events.recv().await.unwrap();
    assert_eq!(
        (ev.kind, ev.data["operator"].as_str()),
        ("intent", Some("alice"))
    );
    let (_, _, list) = send(&app, request("GET", "/api/intents", Some(&token), None)).await;
    assert!(list["intents"]
        .as_array()
        .unwrap()
        .iter()
        .all(|i| i["operator"] == "alice"));

    // Every decision is in the audit log, each accepted one replacing the one before.
    let (_, _, audit) = send(
        &app,
        request("GET", "/api/audit?user=alice", Some(&token), None),
    )
    .await;
    let mut entries = audit["audit"].as_array().unwrap().clone();
    entries.reverse();
    let outcomes: Vec<&str> = entries
        .iter()
        .map(|e| e["outcome"].as_str().unwrap())
        .collect();
    assert_eq!(
        outcomes,
        [
            "accepted",
            "accepted",
            "accepted",
            "accepted",
            "rate_limited",
            "rate_limited"
        ]
    );
    for (i, e) in entries.iter().take(4).enumerate() {
        assert_eq!(e["intent_id"].as_str(), Some(ids[i].as_str()));
        assert_eq!(e["key"].as_str(), Some(keys::INTENT_FLEET));
        assert_eq!(
            e["replaces"].as_str(),
            i.checked_sub(1).map(|j| ids[j].as_str()),
            "entry {i}"
        );
        assert_eq!(e["level"], "context");
    }
    assert!(entries[4]["intent_id"].is_null() && entries[4]["prompt"] == "How many boats, take 4?");
    let lines: Vec<Value> = std::fs::read_to_string(&audit_file)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines, entries, "the audit file has the same entries");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(
            std::fs::metadata(&audit_file).unwrap().permissions().mode() & 0o777,
            0o600
        );
    }
}

#[test]
fn the_intent_bucket_refills_at_the_rate() {
    let guard = Guard::new();
    let sec = security().with_intent_rate(60, 2);
    let t0 = Instant::now();
    assert!(guard.take_intent("alice", &sec, t0).is_ok());
    assert!(guard.take_intent("alice", &sec, t0).is_ok());
    let wait = guard.take_intent("alice", &sec, t0).unwrap_err();
    assert!((wait.as_secs_f64() - 1.0).abs() < 1e-6, "{wait:?}");
    assert!(
        guard.take_intent("bob", &sec, t0).is_ok(),
        "buckets are per operator"
    );
    assert!(guard
        .take_intent("alice", &sec, t0 + Duration::from_millis(1001))
        .is_ok());
    assert!(guard
        .take_intent("alice", &sec, t0 + Duration::from_millis(1002))
        .is_err());
    // Idle for long: back to a full burst, no more.
    let later = t0 + Duration::from_secs(600);
    assert!(
        guard.take_intent("alice", &sec, later).is_ok()
            && guard.take_intent("alice", &sec, later).is_ok()
    );
    assert!(guard.take_intent("alice", &sec, later).is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_host_header_is_421_on_every_route() {
    let (_dash, app) = app(security().with_host("Dashboard.Example.org")).await;
    let token = login(&app, ALICE).await;
    for path in [
        "/",
        "/api/openapi.json",
        "/api/login",
        "/api/fleet",
        "/nowhere",
    ] {
        for host in [
            Some("evil.example:8080"),
            Some("127.0.0.1:9999"),
            Some("127.0.0.1.evil.example:8080"),
            None,
        ] {
            let mut r = request("GET", path, Some(&token), None);
            match host {
                Some(h) => r.headers_mut().insert(header::HOST, h.parse().unwrap()),
                None => r.headers_mut().remove(header::HOST),
            };
            let (status, _, v) = send(&app, r).await;
            assert_eq!(
                status,
                StatusCode::MISDIRECTED_REQUEST,
                "{path} for {host:?}"
            );
            assert!(
                v["error"]
                    .as_str()
                    .unwrap()
                    .contains("http://127.0.0.1:8080/"),
                "{v}"
            );
        }
    }
    for host in ["localhost:8080", "LOCALHOST:8080", "dashboard.example.org"] {
        let mut r = request("GET", "/api/fleet", Some(&token), None);
        r.headers_mut().insert(header::HOST, host.parse().unwrap());
        assert_eq!(send(&app, r).await.0, StatusCode::OK, "{host}");
    }
}

#[test]
fn allowed_hosts_are_the_bound_address_forms() {
    let s = Security::new(Users::default(), "127.0.0.1:8080".parse().unwrap());
    assert_eq!(s.allowed_hosts, ["127.0.0.1:8080", "localhost:8080"]);
    let s =
        Security::new(Users::default(), "0.0.0.0:80".parse().unwrap()).with_host("ops.example.org");
    for h in [
        "127.0.0.1",
        "127.0.0.1:80",
        "localhost",
        "localhost:80",
        "[::1]:80",
        "ops.example.org",
    ] {
        assert!(s.host_allowed(Some(h)), "{h} in {:?}", s.allowed_hosts);
    }
    let mut s = Security::new(Users::default(), "192.168.1.5:0".parse().unwrap())
        .with_host("ops.example.org:8443");
    s.bound_to("192.168.1.5:40123".parse().unwrap());
    assert_eq!(
        s.allowed_hosts,
        [
            "ops.example.org:8443",
            "127.0.0.1:40123",
            "localhost:40123",
            "192.168.1.5:40123"
        ]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_on_port_0_answers_for_the_bound_port_and_the_client_logs_in() {
    use crate::client;
    let dash = dashboard().await;
    let (tx, rx) = tokio::sync::oneshot::channel();
    let security = Security::new(users(), "127.0.0.1:0".parse().unwrap());
    tokio::spawn(crate::serve(
        dash,
        security,
        "127.0.0.1:0".parse().unwrap(),
        Some(tx),
        std::future::pending(),
    ));
    let addr = rx.await.unwrap();
    tokio::task::spawn_blocking(move || {
        assert_eq!(client::get(addr, "/").unwrap().status, 200);
        let localhost = format!("localhost:{}", addr.port());
        assert_eq!(
            client::request_with(addr, "GET", "/", None, &[], &[("Host", &localhost)])
                .unwrap()
                .status,
            200
        );
        let r = client::request_with(addr, "GET", "/", None, &[], &[("Host", "attacker.example")])
            .unwrap();
        assert_eq!(r.status, 421);
        assert_eq!(client::get(addr, "/api/fleet").unwrap().status, 401);
        assert!(
            client::sse(addr, "/api/events", Duration::from_secs(1), |_, _| true).is_err(),
            "no stream without a session"
        );
        let e = client::login(addr, ALICE.0, "nope").unwrap_err();
        assert!(e.to_string().contains("401"), "{e}");
        let token = client::login(addr, ALICE.0, ALICE.1).unwrap();
        assert_eq!(
            client::get_auth(addr, "/api/fleet", &token).unwrap().status,
            200
        );
        let r = client::post_json_auth(addr, "/api/intents", &intent("How many boats?"), &token)
            .unwrap();
        assert_eq!(r.status, 200, "{:?}", r.json());
        assert_eq!(
            client::sse_auth(
                addr,
                "/api/events",
                &token,
                Duration::from_millis(500),
                |_, _| true
            )
            .unwrap(),
            0
        );
        // The cookie as a browser sends it back.
        let r = client::post_json(
            addr,
            "/api/login",
            &json!({"user": ALICE.0, "password": ALICE.1}),
        )
        .unwrap();
        let cookie = r
            .header("set-cookie")
            .unwrap()
            .split(';')
            .next()
            .unwrap()
            .to_string();
        let r = client::request_with(addr, "GET", "/api/audit", None, &[], &[("Cookie", &cookie)])
            .unwrap();
        assert_eq!(r.status, 200);
        assert_eq!(r.json()["audit"][0]["outcome"], "accepted");
    })
    .await
    .unwrap();
}

fn answer(worker: &str, id: &str) -> Vec<u8> {
    let a = Answer {
        packet_id: id.bytes().map(u64::from).sum(),
        id: id.into(),
        uav: "uav-1".into(),
        intent_id: "i1".into(),
        frame_id: 7,
        worker: worker.into(),
        tier: None,
        body: AnswerBody::Text("three boats".into()),
        captured_at_ms: 1,
        answered_at_ms: 2,
        server_ms: 3.0,
        preview_jpeg: None,
        position: None,
    };
    avery_protocol::encode(&Message::Answer(a)).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn answers_count_only_on_their_own_workers_key() {
    let dash = dashboard().await;
    let mut events = dash.subscribe();
    // Another worker's key, no worker chunk, a key that is not an answer key: refused.
    dash.ingest(&keys::answer("uav-1", "i1", "w-2"), &answer("w-1", "a1"));
    dash.ingest("avery/v1/answer/uav-1/i1", &answer("w-1", "a2"));
    dash.ingest(&keys::telemetry("uav-1"), &answer("w-1", "a3"));
    assert_eq!(dash.refused(), (0, 3));
    assert!(
        dash.with_state(|s| s.answers.is_empty() && s.uavs.is_empty()),
        "not stored, no drone invented"
    );
    assert!(events.try_recv().is_err(), "not shown");
    // Its own key: stored and shown.
    dash.ingest(&keys::answer("uav-1", "i1", "w-1"), &answer("w-1", "a4"));
    assert_eq!(
        dash.with_state(|s| s
            .answers
            .iter()
            .map(|a| a.answer.id.clone())
            .collect::<Vec<_>>()),
        ["a4"]
    );
    assert_eq!(events.try_recv().unwrap().kind, "answer");
    dash.ingest(&keys::answer("uav-1", "i1", "w-1"), b"junk");
    assert_eq!(dash.refused(), (1, 3));
}

mod users_file {
    use super::*;
    use crate::auth::Error;

    fn write(dir: &std::path::Path, text: &str) -> std::path::PathBuf {
        let p = dir.join("users.json");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_generated_operator_round_trips_through_a_private_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("users.json");
        let (users, password) = Users::generated_operator("operator");
        assert_eq!(password.len(), 20);
        assert!(
            password
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit()),
            "{password}"
        );
        assert_ne!(Users::generated_operator("x").1, password, "random");
        users.save(&path).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(
                std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
                0o600
            );
        }
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(!text.contains(&password), "only the hash is stored");
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(
            (
                v["users"][0]["user"].as_str(),
                v["users"][0]["role"].as_str()
            ),
            (Some("operator"), Some("operator"))
        );
        assert!(v["users"][0]["password_hash"]
            .as_str()
            .unwrap()
            .starts_with("$argon2id$v=19$"));

        let mut loaded = Users::load(&path).unwrap();
        assert_eq!(loaded.verify("operator", &password), Some(Role::Operator));
        assert_eq!(loaded.verify("operator", "wrong"), None);
        assert_eq!(loaded.verify("nobody", &password), None);
        // Add a viewer (reusing a hash keeps the test fast), save over it, load again.
        let hash = loaded.get("operator").unwrap().password_hash.clone();
        assert!(matches!(
            loaded.add("operator", Role::Viewer, "long enough"),
            Err(Error::Duplicate { .. })
        ));
        assert!(matches!(
            loaded.add("bob", Role::Viewer, "short"),
            Err(Error::Password { .. })
        ));
        assert!(matches!(
            loaded.add("bob smith", Role::Viewer, "long enough"),
            Err(Error::UserName { .. })
        ));
        std::fs::write(
            &path,
            json!({"users": [{"user": "operator", "role": "operator", "password_hash": hash}, {"user": "bob", "role": "viewer", "password_hash": hash}]})
                .to_string(),
        )
        .unwrap();
        let two = Users::load(&path).unwrap();
        two.save(&path).unwrap();
        let again = Users::load(&path).unwrap();
        assert_eq!(
            again
                .iter()
                .map(|u| (u.user.as_str(), u.role))
                .collect::<Vec<_>>(),
            [("operator", Role::Operator), ("bob", Role::Viewer)]
        );
        assert_eq!(again.verify("bob", &password), Some(Role::Viewer));
    }

    #[test]
    fn bad_files_are_refused_with_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let missing = Users::load(dir.path().join("absent.json")).unwrap_err();
        assert!(
            matches!(missing, Error::Missing { .. }) && missing.to_string().contains("absent.json"),
            "{missing}"
        );
        // A real argon2id hash (of "password"), and others that are not.
        let good = &crate::auth::hash_password("password").unwrap();
        let user = |name: &str, role: &str, hash: &str| json!({"user": name, "role": role, "password_hash": hash});
        let cases: Vec<(String, &str)> = vec![
            ("{\"users\": [".into(), "bad JSON"),
            (json!({"people": []}).to_string(), "bad JSON"),
            (json!({"users": []}).to_string(), "lists no users"),
            (json!({"users": [user("alice", "admin", good)]}).to_string(), "role \"admin\""),
            (json!({"users": [user("alice", "operator", "hunter2")]}).to_string(), "not an argon2id PHC string"),
            (json!({"users": [user("alice", "operator", "$2b$12$R9h/cIPz0gi.URNNX3kh2OPST9/PgBkqquzi.Ss7KIUgO2t0jWMUW")]}).to_string(), "not an argon2id"),
            (json!({"users": [user("alice", "operator", &good.replace("argon2id", "argon2i"))]}).to_string(), "algorithm argon2i"),
            (json!({"users": [user("alice", "operator", good), user("alice", "viewer", good)]}).to_string(), "listed twice"),
            (json!({"users": [user("al/ice", "operator", good)]}).to_string(), "user name \"al/ice\""),
            (json!({"users": [user("", "operator", good)]}).to_string(), "user name \"\""),
            (json!({"users": [user(&"a".repeat(65), "operator", good)]}).to_string(), "1 to 64"),
        ];
        for (text, want) in cases {
            let path = write(dir.path(), &text);
            let e = Users::load(&path).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("users.json"), "{text}: {e}");
        }
        let path = write(
            dir.path(),
            &json!({"users": [user("alice", "viewer", good)]}).to_string(),
        );
        let users = Users::load(&path).unwrap();
        assert_eq!(users.verify("alice", "password"), Some(Role::Viewer));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_are_prometheus_text_behind_the_login() {
    let (_dash, app) = app(security()).await;
    let (status, _, _) = send(&app, request("GET", "/metrics", None, None)).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED, "no login, no metrics");
    let token = login(&app, VICTOR).await;
    let r = app
        .clone()
        .oneshot(request("GET", "/metrics", Some(&token), None))
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r.headers()[header::CONTENT_TYPE]
        .to_str()
        .unwrap()
        .starts_with("application/openmetrics-text"));
    let body = axum::body::to_bytes(r.into_body(), 1 << 20).await.unwrap();
    let text = String::from_utf8(body.to_vec()).unwrap();
    let scrape = prometheus_parse::Scrape::parse(text.lines().map(|l| Ok(l.to_string()))).unwrap();
    let names: Vec<&str> = scrape.samples.iter().map(|s| s.metric.as_str()).collect();
    for expected in [
        "avery_dashboard_malformed_messages_total",
        "avery_dashboard_duplicate_answers_total",
        "avery_dashboard_uavs_online",
        "avery_dashboard_workers_online",
        "avery_dashboard_store_commits_total",
    ] {
        assert!(names.contains(&expected), "{expected} missing from {text}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn positions_reach_the_fleet_its_trails_the_events_and_the_answers() {
    use avery_protocol::{GeoPoint, Level, Telemetry};
    let dash = dashboard().await;
    let mut events = dash.subscribe();
    let at = |k: usize| GeoPoint {
        lat_deg: 29.76 + k as f64 * 1e-4,
        lon_deg: -95.37,
        alt_m: 60.0,
    };
    let sample = |k: usize| Telemetry {
        uav: "uav-1".into(),
        group: "north".into(),
        at_ms: 1_000 + k as u64,
        bandwidth_mbps: 1.0,
        stream: Level::Context,
        tier: None,
        no_feasible_tier: false,
        pps: 1.0,
        edge_ms: 5.0,
        queue_depth: 0,
        intent_id: None,
        link_mbps: None,
        needed_mbps: None,
        workers: 1,
        unanswered: 0,
        redispatched: 0,
        refused: 0,
        busy_replies: 0,
        // The same place twice in a row (a hover) adds one trail point.
        position: Some(at(k / 2)),
        heading_deg: Some(90.0),
        battery_percent: Some(80.0 - k as f32 * 0.1),
        battery_v: Some(15.9),
    };
    let samples = 2 * (crate::state::TRAIL + 10);
    for k in 0..samples {
        dash.ingest(
            &keys::telemetry("uav-1"),
            &avery_protocol::encode(&Message::Telemetry(sample(k))).unwrap(),
        );
    }
    let e = events.try_recv().unwrap();
    assert_eq!(
        (e.kind, e.data["position"]["lat_deg"].as_f64()),
        ("telemetry", Some(29.76))
    );
    assert_eq!(e.data["heading_deg"], 90.0);
    let u = dash.with_state(|s| serde_json::to_value(&s.uavs["uav-1"]).unwrap());
    let last = samples - 1;
    assert_eq!(
        u["position"]["lat_deg"].as_f64(),
        Some(at(last / 2).lat_deg)
    );
    assert!((u["battery_percent"].as_f64().unwrap() - (80.0 - last as f64 * 0.1)).abs() < 1e-3);
    let trail = u["trail"].as_array().unwrap();
    assert_eq!(trail.len(), crate::state::TRAIL, "bounded");
    assert_eq!(
        trail.last().unwrap()[0].as_f64(),
        Some(at(last / 2).lat_deg),
        "newest last"
    );
    assert_eq!(
        trail[0][0].as_f64(),
        Some(at(last / 2 + 1 - crate::state::TRAIL).lat_deg)
    );
    // An answer carries where its frame was taken.
    let mut a = avery_protocol::decode(&answer("w-1", "a9")).unwrap();
    if let Message::Answer(x) = &mut a {
        x.position = Some(at(3));
    }
    dash.ingest(
        &keys::answer("uav-1", "i1", "w-1"),
        &avery_protocol::encode(&a).unwrap(),
    );
    let json = dash.with_state(|s| s.answers.back().unwrap().to_json());
    assert_eq!(json["position"]["lat_deg"].as_f64(), Some(at(3).lat_deg));
    assert_eq!(json["position"]["alt_m"].as_f64(), Some(60.0));
}
