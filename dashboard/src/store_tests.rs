//! The store behind the dashboard: restarts keep what the API showed, one answer per packet
//! across them, retention, damaged files, the standing intents' queryable, and a feed that
//! the database does not slow.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use avery_protocol::{keys, Answer, AnswerBody, Busy, Level, MaskRle, Message, Telemetry};
use axum::http::StatusCode;
use axum::Router;
use serde_json::{json, Value};
use tower::ServiceExt;

use crate::store::{Retention, Store, StoreError};
use crate::tests::{login, lonely_session, request, security, send, ALICE, VICTOR};
use crate::Dashboard;

async fn dashboard_on(store: Store) -> (Arc<Dashboard>, Router) {
    let dash = Dashboard::start(lonely_session().await, "dashboard", store)
        .await
        .unwrap();
    (dash.clone(), crate::router(dash, Arc::new(security())))
}

async fn dashboard_at(dir: &Path) -> (Arc<Dashboard>, Router) {
    dashboard_on(Store::open(dir, Retention::default()).unwrap()).await
}

fn telemetry(uav: &str, group: &str) -> Vec<u8> {
    let t = Telemetry {
        uav: uav.into(),
        group: group.into(),
        at_ms: avery_mesh::now_ms(),
        bandwidth_mbps: 2.5,
        stream: Level::Context,
        tier: None,
        no_feasible_tier: false,
        pps: 1.0,
        edge_ms: 4.0,
        queue_depth: 0,
        intent_id: None,
        link_mbps: Some(3.0),
        needed_mbps: None,
        workers: 2,
        unanswered: 0,
        redispatched: 0,
        refused: 0,
        busy_replies: 0,
        position: None,
        heading_deg: None,
        battery_percent: None,
        battery_v: None,
    };
    avery_protocol::encode(&Message::Telemetry(t)).unwrap()
}

fn jpeg() -> Vec<u8> {
    let img = image::RgbImage::from_fn(16, 16, |x, y| {
        image::Rgb([(x * 16) as u8, (y * 16) as u8, 90])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut out, image::ImageFormat::Jpeg)
        .unwrap();
    out.into_inner()
}

/// An answer of `worker` to packet `packet_id` of `uav`: a mask with a preview for even
/// packets, text for odd ones.
fn answer(uav: &str, worker: &str, packet_id: u64) -> Answer {
    let body = if packet_id.is_multiple_of(2) {
        let pixels: Vec<u8> = (0..32 * 24)
            .map(|i| u8::from((i + packet_id as usize) % 7 < 3))
            .collect();
        AnswerBody::Mask {
            mask: MaskRle::encode(32, 24, &pixels).unwrap(),
            text: format!("Found {packet_id} people"),
        }
    } else {
        AnswerBody::Text(format!("{packet_id} boats"))
    };
    Answer {
        id: format!("a-{uav}-{packet_id}"),
        uav: uav.into(),
        intent_id: "i1".into(),
        frame_id: packet_id,
        worker: worker.into(),
        tier: (packet_id.is_multiple_of(2)).then(|| "balanced".to_string()),
        body,
        captured_at_ms: 1_700_000_000_000 + packet_id,
        answered_at_ms: 1_700_000_000_100 + packet_id,
        server_ms: 12.5 + packet_id as f32 / 3.0,
        preview_jpeg: (packet_id.is_multiple_of(2)).then(jpeg),
        packet_id,
        position: None,
    }
}

fn ingest_answer(dash: &Dashboard, a: Answer) {
    let key = keys::answer(&a.uav, &a.intent_id, &a.worker);
    dash.ingest(&key, &avery_protocol::encode(&Message::Answer(a)).unwrap());
}

/// Status and body bytes.
async fn get_bytes(app: &Router, path: &str, token: &str) -> (StatusCode, Vec<u8>) {
    let r = app
        .clone()
        .oneshot(request("GET", path, Some(token), None))
        .await
        .unwrap();
    let status = r.status();
    (
        status,
        axum::body::to_bytes(r.into_body(), 1 << 24)
            .await
            .unwrap()
            .to_vec(),
    )
}

/// What the API shows of the history: answers, intents, audit, and every image of the answers.
async fn history(
    app: &Router,
    token: &str,
) -> (Value, Value, Value, Vec<(String, StatusCode, Vec<u8>)>) {
    let (_, _, answers) = send(
        app,
        request("GET", "/api/answers?limit=2000", Some(token), None),
    )
    .await;
    let (_, _, intents) = send(app, request("GET", "/api/intents", Some(token), None)).await;
    let (_, _, audit) = send(
        app,
        request("GET", "/api/audit?limit=10000", Some(token), None),
    )
    .await;
    let mut images = Vec::new();
    for a in answers["answers"].as_array().unwrap() {
        let id = a["id"].as_str().unwrap();
        for what in ["mask.png", "overlay.png", "preview.jpg"] {
            let path = format!("/api/answers/{id}/{what}");
            let (status, bytes) = get_bytes(app, &path, token).await;
            images.push((path, status, bytes));
        }
    }
    (answers, intents, audit, images)
}

async fn post(app: &Router, token: &str, body: Value) -> Value {
    let (status, _, v) = send(
        app,
        request("POST", "/api/intents", Some(token), Some(body)),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_keeps_every_answer_intent_and_audit_entry_and_one_answer_per_packet() {
    let dir = tempfile::tempdir().unwrap();
    let (dash, app) = dashboard_at(dir.path()).await;
    dash.ingest(&keys::telemetry("uav-1"), &telemetry("uav-1", "north"));
    dash.ingest(&keys::telemetry("uav-2"), &telemetry("uav-2", "south"));
    for p in 0..6 {
        ingest_answer(
            &dash,
            answer(if p % 3 == 0 { "uav-2" } else { "uav-1" }, "w-1", p),
        );
    }
    // A second answer to packet 4 of uav-1, from the other worker (it resumed): dropped.
    ingest_answer(&dash, answer("uav-1", "w-2", 4));
    assert_eq!(
        dash.with_state(|s| (s.answers.len(), s.duplicate_answers)),
        (6, 1)
    );

    let token = login(&app, ALICE).await;
    let first = post(
        &app,
        &token,
        json!({"target": "fleet", "prompt": "How many people are on the roofs?"}),
    )
    .await;
    post(&app, &token, json!({"target": "uav:uav-1", "prompt": "Highlight the boats", "min_rate_pps": 0.5, "duration_s": 600})).await;
    let third = post(&app, &token, json!({"target": "fleet", "prompt": "Segment the flooded cars", "level": "insight", "goal": "throughput"})).await;
    assert_eq!(third["replaces"], first["id"]);
    let viewer = login(&app, VICTOR).await;
    assert_eq!(
        send(
            &app,
            request(
                "POST",
                "/api/intents",
                Some(&viewer),
                Some(json!({"target": "fleet", "prompt": "x"}))
            )
        )
        .await
        .0,
        StatusCode::FORBIDDEN
    );
    // The 200 came after the commit: the intents are on disk already.
    let stats = dash.store().stats();
    assert!(stats.committed >= 3 + 3, "{stats:?}");

    let before = history(&app, &token).await;
    assert_eq!(before.0["answers"].as_array().unwrap().len(), 6);
    assert_eq!(before.1["intents"].as_array().unwrap().len(), 3);
    assert_eq!(before.2["total"], 4);
    let masks = before
        .3
        .iter()
        .filter(|(p, s, _)| p.ends_with("mask.png") && *s == StatusCode::OK)
        .count();
    assert_eq!(masks, 3, "packets 0, 2 and 4 have masks");
    let (_, _, fleet_before) = send(&app, request("GET", "/api/fleet", Some(&token), None)).await;

    dash.close().await.unwrap();
    drop((dash, app));

    let (dash, app) = dashboard_at(dir.path()).await;
    let token = login(&app, ALICE).await;
    let after = history(&app, &token).await;
    assert_eq!(after.0, before.0, "answers");
    assert_eq!(after.1, before.1, "intents");
    assert_eq!(after.2, before.2, "audit");
    assert_eq!(after.3, before.3, "masks, overlays and previews");
    // The drones seen before are listed, offline until their tokens reappear, in their groups.
    let (_, _, fleet) = send(&app, request("GET", "/api/fleet", Some(&token), None)).await;
    let uavs: Vec<(&str, &str, bool)> = fleet["uavs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| {
            (
                u["id"].as_str().unwrap(),
                u["group"].as_str().unwrap(),
                u["online"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(uavs, [("uav-1", "north", false), ("uav-2", "south", false)]);
    assert_eq!(
        fleet["uavs"][0]["last_answer"],
        fleet_before["uavs"][0]["last_answer"]
    );
    // A known target still: an intent for uav-2 is accepted, and replaces nothing.
    let v = post(
        &app,
        &token,
        json!({"target": "uav:uav-2", "prompt": "How many boats?"}),
    )
    .await;
    assert!(v["replaces"].is_null());
    // A new fleet intent replaces the one before the restart.
    let v = post(
        &app,
        &token,
        json!({"target": "fleet", "prompt": "How many boats?"}),
    )
    .await;
    assert_eq!(v["replaces"], third["id"]);

    // Packets answered before the restart stay answered: late answers to them are dropped.
    ingest_answer(&dash, answer("uav-1", "w-2", 1));
    ingest_answer(&dash, answer("uav-2", "w-1", 3));
    ingest_answer(&dash, answer("uav-1", "w-1", 7));
    assert_eq!(
        dash.with_state(|s| (s.answers.len(), s.duplicate_answers)),
        (7, 2)
    );
    dash.flush().await.unwrap();
    assert_eq!(dash.store().answer_count().unwrap(), 7);
    assert!(
        dash.store().has_answer("uav-1", 7).unwrap()
            && !dash.store().has_answer("uav-1", 8).unwrap()
    );
    dash.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn five_thousand_answers_do_not_wait_for_the_disk_and_all_reach_it() {
    let dir = tempfile::tempdir().unwrap();
    let (dash, app) = dashboard_at(dir.path()).await;
    let n = 5000u64;
    let messages: Vec<(String, Vec<u8>)> = (0..n)
        .map(|p| {
            let a = answer(&format!("uav-{}", p % 3), "w-1", p);
            (
                keys::answer(&a.uav, "i1", "w-1"),
                avery_protocol::encode(&Message::Answer(a)).unwrap(),
            )
        })
        .collect();
    let started = Instant::now();
    for (key, bytes) in &messages {
        dash.ingest(key, bytes);
    }
    let took = started.elapsed();
    // One commit per answer would be 5,000 fsyncs; the feed only queues.
    assert!(took < Duration::from_secs(5), "{took:?}");
    assert_eq!(
        dash.with_state(|s| s.answers.len()),
        crate::state::MAX_ANSWERS,
        "memory stays bounded"
    );
    dash.flush().await.unwrap();
    let stats = dash.store().stats();
    assert_eq!(
        (stats.committed, stats.dropped, stats.failed),
        (n, 0, 0),
        "{stats:?}"
    );
    assert!(stats.batches <= n / 20, "batched: {stats:?}");
    assert_eq!(dash.store().answer_count().unwrap(), n);

    // The oldest answer is no longer in memory: its images come from the store.
    let token = login(&app, ALICE).await;
    let first = &messages[0];
    assert!(dash.with_state(|s| s.answers.iter().all(|a| a.answer.packet_id != 0)));
    let id = "a-uav-0-0";
    let (status, png) = get_bytes(&app, &format!("/api/answers/{id}/mask.png"), &token).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(
        get_bytes(&app, &format!("/api/answers/{id}/preview.jpg"), &token)
            .await
            .1,
        jpeg()
    );
    assert_eq!(
        get_bytes(&app, "/api/answers/a-nobody-1/mask.png", &token)
            .await
            .0,
        StatusCode::NOT_FOUND
    );
    let before = send(
        &app,
        request("GET", "/api/answers?limit=2000", Some(&token), None),
    )
    .await
    .2;
    dash.close().await.unwrap();

    // Every packet stays answered across a restart, and the newest answers come back.
    let (dash, app) = dashboard_at(dir.path()).await;
    assert_eq!(dash.with_state(|s| s.answered_packets()), n as usize);
    dash.ingest(&first.0, &first.1);
    assert_eq!(dash.with_state(|s| s.duplicate_answers), 1);
    let token = login(&app, ALICE).await;
    assert_eq!(
        send(
            &app,
            request("GET", "/api/answers?limit=2000", Some(&token), None)
        )
        .await
        .2,
        before
    );
    dash.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_drops_the_oldest_answers_past_the_count_and_everything_past_the_age() {
    let dir = tempfile::tempdir().unwrap();
    let (dash, app) = dashboard_on(Store::open(dir.path(), Retention::new(1, 10)).unwrap()).await;
    dash.ingest(&keys::telemetry("uav-1"), &telemetry("uav-1", "north"));
    for p in 0..25 {
        ingest_answer(&dash, answer("uav-1", "w-1", p));
    }
    let token = login(&app, ALICE).await;
    post(
        &app,
        &token,
        json!({"target": "fleet", "prompt": "How many boats?"}),
    )
    .await;
    let store = dash.store();
    store.flush().unwrap();
    assert_eq!(store.answer_count().unwrap(), 25);
    let now = avery_mesh::now_ms();
    assert_eq!(store.prune_at(now).unwrap(), 15, "the 15 oldest answers");
    assert_eq!(store.answer_count().unwrap(), 10);
    assert!(
        !store.has_answer("uav-1", 14).unwrap()
            && store.has_answer("uav-1", 15).unwrap()
            && store.has_answer("uav-1", 24).unwrap()
    );
    assert_eq!(store.prune_at(now).unwrap(), 0);
    dash.close().await.unwrap();

    // At open, with a smaller limit: the newest 4 are left, and they are what the API shows.
    let (dash, app) = dashboard_on(Store::open(dir.path(), Retention::new(1, 4)).unwrap()).await;
    assert_eq!(dash.store().answer_count().unwrap(), 4);
    let token = login(&app, ALICE).await;
    let (_, _, v) = send(&app, request("GET", "/api/answers", Some(&token), None)).await;
    let ids: Vec<&str> = v["answers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["id"].as_str().unwrap())
        .collect();
    assert_eq!(
        ids,
        ["a-uav-1-24", "a-uav-1-23", "a-uav-1-22", "a-uav-1-21"]
    );
    assert_eq!(
        send(&app, request("GET", "/api/intents", Some(&token), None))
            .await
            .2["intents"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    // Two days on, with one day kept: answers, intents, audit entries, events and members go.
    let store = dash.store();
    assert!(
        store.events(10).unwrap().is_empty(),
        "no token came, so no fleet event"
    );
    assert_eq!(
        store
            .prune_at(avery_mesh::now_ms() + 2 * 86_400_000)
            .unwrap(),
        4 + 1 + 1 + 1,
        "answers, the intent, its audit entry, the drone"
    );
    assert_eq!(store.answer_count().unwrap(), 0);
    dash.close().await.unwrap();
    let (dash, app) = dashboard_at(dir.path()).await;
    let token = login(&app, ALICE).await;
    let (_, _, fleet) = send(&app, request("GET", "/api/fleet", Some(&token), None)).await;
    assert_eq!(
        fleet["uavs"],
        json!([]),
        "a drone not seen for the age limit is forgotten too"
    );
    assert_eq!(
        send(&app, request("GET", "/api/intents", Some(&token), None))
            .await
            .2["intents"],
        json!([])
    );
    assert_eq!(
        send(&app, request("GET", "/api/audit", Some(&token), None))
            .await
            .2["total"],
        0
    );
    dash.close().await.unwrap();
}

#[test]
fn a_damaged_foreign_or_busy_file_is_a_clear_error_never_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let open = |d: &Path| Store::open(d, Retention::default());

    // Not a database at all.
    let junk = dir.path().join("junk");
    std::fs::create_dir(&junk).unwrap();
    std::fs::write(
        junk.join(crate::store::FILE),
        b"these are the operator's notes, not a database\n".repeat(200),
    )
    .unwrap();
    let e = open(&junk).unwrap_err();
    assert!(matches!(e, StoreError::Unreadable { .. }), "{e:?}");
    assert!(
        e.to_string().contains("junk/dashboard.redb")
            && e.to_string().contains("not a dashboard store"),
        "{e}"
    );

    // Another program's redb database.
    let other = dir.path().join("other");
    std::fs::create_dir(&other).unwrap();
    {
        let db = redb::Database::create(other.join(crate::store::FILE)).unwrap();
        let w = db.begin_write().unwrap();
        w.open_table(redb::TableDefinition::<&str, u64>::new("inventory"))
            .unwrap()
            .insert("boats", &3)
            .unwrap();
        w.commit().unwrap();
    }
    let e = open(&other).unwrap_err();
    assert!(
        matches!(&e, StoreError::Foreign { tables, .. } if tables == &["inventory"]),
        "{e:?}"
    );

    // A store of ours, damaged on disk.
    let good = dir.path().join("good");
    {
        let store = open(&good).unwrap();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let dash = Dashboard::start(lonely_session().await, "dashboard", store)
                .await
                .unwrap();
            for p in 0..200 {
                ingest_answer(&dash, answer("uav-1", "w-1", p));
            }
            dash.close().await.unwrap();
        });
    }
    let file = good.join(crate::store::FILE);
    let bytes = std::fs::read(&file).unwrap();
    for (name, damage) in [("flipped", 0usize), ("truncated", 1)] {
        let d = dir.path().join(name);
        std::fs::create_dir(&d).unwrap();
        let mut b = bytes.clone();
        if damage == 0 {
            // Every byte of a page in the middle (data, not the header).
            let at = (b.len() / 2) & !4095;
            for x in &mut b[at..at + 4096] {
                *x ^= 0x5a;
            }
        } else {
            b.truncate(b.len() / 3);
        }
        std::fs::write(d.join(crate::store::FILE), &b).unwrap();
        let e = open(&d).unwrap_err();
        assert!(
            matches!(e, StoreError::Unreadable { .. }) && e.to_string().contains("is damaged"),
            "{name}: {e:?}"
        );
    }

    // One dashboard per directory; a file where the directory should be.
    let held = open(&good).unwrap();
    assert!(matches!(open(&good).unwrap_err(), StoreError::InUse { .. }));
    drop(held);
    assert!(open(&good).is_ok(), "released on drop");
    let e = open(&file).unwrap_err();
    assert!(matches!(e, StoreError::Io { .. }), "{e:?}");
}

/// The intents the queryable gives to a get on `selector`: (key, intent id).
async fn standing(session: &avery_mesh::Mesh, selector: &str) -> Vec<(String, String)> {
    let replies = session.ask_all(selector, Duration::from_secs(2)).unwrap();
    let mut out = Vec::new();
    for (key, payload) in replies {
        match avery_protocol::decode(&payload).unwrap() {
            Message::Intent(i) => {
                assert_eq!(i.target.key(), key, "on its own key");
                out.push((key, i.id));
            }
            m => panic!("not an intent: {m:?}"),
        }
    }
    out.sort();
    out
}

/// A Zenoh peer that listens on `listen` or dials `connect` (loopback), and nothing else.
async fn peer(listen: Option<u16>, connect: Option<u16>) -> avery_mesh::Mesh {
    let mut c = avery_mesh::Config::default();
    c.set("scouting/multicast/enabled", "false").unwrap();
    let endpoints =
        |p: Option<u16>| p.map_or_else(|| "[]".to_string(), |p| format!("[\"tcp/127.0.0.1:{p}\"]"));
    c.set("listen/endpoints", &endpoints(listen)).unwrap();
    c.set("connect/endpoints", &endpoints(connect)).unwrap();
    avery_mesh::Mesh::open(c).unwrap()
}

/// A dashboard on a peer that listens on a free loopback port, and a drone's peer dialling it,
/// once the drone sees the dashboard's token.
async fn dashboard_and_drone(dir: &Path) -> (Arc<Dashboard>, Router, avery_mesh::Mesh) {
    let port = avery_mesh::free_loopback_port().unwrap();
    let dash = Dashboard::start(
        peer(Some(port), None).await,
        "dashboard",
        Store::open(dir, Retention::default()).unwrap(),
    )
    .await
    .unwrap();
    let drone = peer(None, Some(port)).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let seen = drone.alive_now(keys::ALL_ALIVE_DASHBOARDS).unwrap();
        if !seen.is_empty() {
            assert_eq!(seen, [keys::alive_dashboard("dashboard")]);
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the drone never saw the dashboard's token"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (
        dash.clone(),
        crate::router(dash, Arc::new(security())),
        drone,
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queryable_serves_each_keys_latest_live_insight_intent_and_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let (dash, app, drone) = dashboard_and_drone(dir.path()).await;
    dash.ingest(&keys::telemetry("uav-1"), &telemetry("uav-1", "north"));
    let token = login(&app, ALICE).await;
    let a = post(
        &app,
        &token,
        json!({"target": "fleet", "prompt": "Segment the people on the roofs"}),
    )
    .await;
    assert_eq!(a["level"], "insight");
    let b = post(
        &app,
        &token,
        json!({"target": "fleet", "prompt": "Segment the flooded cars", "duration_s": 3600}),
    )
    .await;
    assert_eq!(b["replaces"], a["id"]);
    // A question after it replaces it in the list, but is one-shot: B still stands.
    let c = post(
        &app,
        &token,
        json!({"target": "fleet", "prompt": "How many boats are there?"}),
    )
    .await;
    assert_eq!(
        (c["level"].as_str(), c["replaces"].as_str()),
        (Some("context"), b["id"].as_str())
    );
    post(
        &app,
        &token,
        json!({"target": "group:north", "prompt": "How many people?"}),
    )
    .await;
    let d = post(
        &app,
        &token,
        json!({"target": "uav:uav-1", "prompt": "Highlight the boats", "duration_s": 0.5}),
    )
    .await;
    let id = |v: &Value| v["id"].as_str().unwrap().to_string();

    let fleet = keys::INTENT_FLEET.to_string();
    let mine = keys::intent_uav("uav-1");
    assert_eq!(
        standing(&drone, keys::ALL_INTENTS).await,
        [(fleet.clone(), id(&b)), (mine.clone(), id(&d))]
    );
    assert_eq!(standing(&drone, &mine).await, [(mine.clone(), id(&d))]);
    assert_eq!(
        standing(&drone, &keys::intent_group("north")).await,
        [],
        "a Context question is never replayed"
    );
    assert_eq!(standing(&drone, &keys::intent_uav("uav-2")).await, []);
    // The three keys a drone asks for, one get each, as a drone does.
    let mut all = Vec::new();
    for key in keys::intent_subscriptions("uav-1", "north") {
        all.extend(standing(&drone, &key).await);
    }
    assert_eq!(all, [(fleet.clone(), id(&b)), (mine.clone(), id(&d))]);

    // D's half second runs out: it is not served any more.
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(
        standing(&drone, keys::ALL_INTENTS).await,
        [(fleet.clone(), id(&b))]
    );
    dash.close().await.unwrap();
    drop((dash, app, drone));

    let (dash, _app, drone) = dashboard_and_drone(dir.path()).await;
    assert_eq!(standing(&drone, keys::ALL_INTENTS).await, [(fleet, id(&b))]);
    assert_eq!(
        dash.with_state(|s| s.standing.get(keys::INTENT_FLEET).cloned()),
        Some(id(&c)),
        "replaces still sees the last of any level"
    );
    dash.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn busy_replies_are_counted_per_worker_and_forged_ones_refused() {
    let (dash, app) = dashboard_on(Store::in_memory(Retention::default()).unwrap()).await;
    let busy = |worker: &str| {
        avery_protocol::encode(&Message::Busy(Busy {
            uav: "uav-1".into(),
            packet_id: 9,
            worker: worker.into(),
            queue_depth: 8,
            at_ms: 1,
        }))
        .unwrap()
    };
    dash.ingest(&keys::answer("uav-1", "i1", "w-1"), &busy("w-1"));
    dash.ingest(&keys::answer("uav-1", "i1", "w-1"), &busy("w-1"));
    dash.ingest(&keys::answer("uav-1", "i1", "w-2"), &busy("w-1"));
    dash.ingest("avery/v1/answer/uav-1/i1", &busy("w-1"));
    assert_eq!(
        dash.refused(),
        (0, 2),
        "not malformed; forged when the key names another worker"
    );
    assert!(
        dash.with_state(|s| s.answers.is_empty() && s.duplicate_answers == 0),
        "not answers"
    );
    let token = login(&app, ALICE).await;
    let (_, _, fleet) = send(&app, request("GET", "/api/fleet", Some(&token), None)).await;
    assert_eq!(
        (
            fleet["workers"][0]["id"].as_str(),
            fleet["workers"][0]["busy_replies"].as_u64()
        ),
        (Some("w-1"), Some(2))
    );
    assert_eq!(
        (
            fleet["busy_replies"].as_u64(),
            fleet["forged_answers"].as_u64()
        ),
        (Some(2), Some(2))
    );
    // The packet is still unanswered: its answer counts.
    ingest_answer(&dash, answer("uav-1", "w-2", 9));
    assert_eq!(dash.with_state(|s| s.answers.len()), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ingest_takes_any_bytes_on_any_key_without_panicking() {
    let (dash, _app) = dashboard_on(Store::in_memory(Retention::default()).unwrap()).await;
    let valid: Vec<Vec<u8>> = vec![
        avery_protocol::encode(&Message::Answer(answer("uav-1", "w-1", 2))).unwrap(),
        avery_protocol::encode(&Message::Answer(answer("uav-1", "w-1", 3))).unwrap(),
        telemetry("uav-1", "north"),
        avery_protocol::encode(&Message::Busy(Busy {
            uav: "uav-1".into(),
            packet_id: 9,
            worker: "w-1".into(),
            queue_depth: 8,
            at_ms: 1,
        }))
        .unwrap(),
    ];
    let keys_tried = [
        keys::answer("uav-1", "i1", "w-1"),
        keys::telemetry("uav-1"),
        "avery/v1/answer/é/ü/w-1".to_string(),
        String::new(),
    ];
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    for i in 0..4000 {
        let mut b = valid[i % valid.len()].clone();
        match next() % 3 {
            0 => {
                for _ in 0..1 + next() % 4 {
                    let at = (next() as usize) % b.len();
                    b[at] ^= 1 << (next() % 8);
                }
            }
            1 => b.truncate((next() as usize) % b.len()),
            _ => b = (0..next() % 64).map(|_| next() as u8).collect(),
        }
        dash.ingest(&keys_tried[i % keys_tried.len()], &b);
    }
    let (malformed, forged) = dash.refused();
    assert!(malformed > 1000, "{malformed} {forged}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn telemetry_and_status_for_someone_else_than_the_key_are_refused() {
    let (dash, _) = dashboard_on(Store::in_memory(Retention::default()).unwrap()).await;
    // A drone may put only under its own id: telemetry naming another drone would invent it.
    for i in 0..50 {
        dash.ingest(
            &keys::telemetry("uav-1"),
            &telemetry(&format!("ghost-{i}"), "north"),
        );
    }
    dash.ingest(&keys::telemetry("uav-1"), &telemetry("uav-1", "north"));
    assert_eq!(
        dash.with_state(|s| s.uavs.keys().cloned().collect::<Vec<_>>()),
        ["uav-1"]
    );
    assert_eq!(dash.refused().1, 50);
}
