//! A fuzz run over every decoder a network peer can reach (issue 37): the envelope and every
//! message's validation, the Insight latent's range coder, the zstd helpers, `MaskRle`, `Q8Rows`
//! and `F16Tensor`, the key and target parsers, a worker's whole path on a received packet
//! (decode, the packet's checks against the model, the model), intents at a drone, and messages
//! and standing-intent queries at a dashboard. Inputs are seeded mutations of valid encodings of
//! every message kind (bit flips, boundary bytes, truncations, insertions, splices, inflated
//! length prefixes, header fields at their edges), near-valid messages built field by field, and
//! random bytes. Every input runs under `catch_unwind`; the test fails on any panic (a broken
//! property of an accepted input, asserted in the target, is one too), listing the first few
//! inputs as hex, or when the process's RSS grows by more than 256 MiB over the run.
//!
//! CI runs a slice of 50,000 inputs (about 15 s). The long run, 10^6 inputs (about 5 minutes on
//! two cores, most of it the worker's model):
//!
//! ```text
//! AVERY_FUZZ_INPUTS=1000000 cargo test -p avery-e2e --test fuzz -- --nocapture
//! ```
//!
//! `AVERY_FUZZ_SEED=N` runs other inputs (the default seed is fixed, so CI repeats itself).

#[path = "fuzz/engine.rs"]
mod engine;
#[path = "fuzz/protocol.rs"]
mod protocol;

use std::time::Instant;

use avery_model::AveryModel;
use avery_protocol::{decode, encode, keys, AnswerBody, Message, Q8Rows};
use engine::{hex, mutate, rss_kib, run, Rng, Tally};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

/// Inputs in all when `AVERY_FUZZ_INPUTS` is not set (the CI slice).
const CI_INPUTS: u64 = 50_000;
/// RSS growth allowed over the whole run.
const RSS_BOUND_MIB: u64 = 256;

/// Each target's share of the inputs, in per mille. The worker runs the model on every input
/// that gets deep, so it gets few.
const SHARES: [(&str, u64); 11] = [
    ("envelope", 300),
    ("messages", 150),
    ("latent", 150),
    ("zstd", 40),
    ("mask_rle", 40),
    ("q8rows", 40),
    ("f16", 10),
    ("keys", 10),
    ("worker", 10),
    ("intent_at_drone", 125),
    ("dashboard", 125),
];

fn share(total: u64, name: &str) -> u64 {
    let per_mille = SHARES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
        .unwrap_or(0);
    (total * per_mille / 1000).max(1)
}

#[test]
fn every_decoder_a_peer_reaches_survives_a_fuzz_run() {
    avery_e2e::init_logs();
    let total = engine::total_inputs(CI_INPUTS);
    let seed = engine::seed();
    let started = Instant::now();
    let mut rng = Rng::new(seed);

    // Set-up first (the model, a router and a dashboard, every seed), then the baseline: the run
    // must not grow the process by more than the bound, whatever it feeds it.
    let model = avery_e2e::model();
    let seeds = protocol::seed_messages(&mut rng.fork());
    let work = worker_seeds(&model);
    let mesh = avery_e2e::Mesh::start();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("a runtime");
    let _entered = runtime.enter();
    let store =
        avery_dashboard::store::Store::temporary(avery_dashboard::store::Retention::new(1, 500))
            .expect("a store");
    let session = avery_mesh::open(mesh.client_as("dashboard")).expect("dashboard session");
    let dashboard = runtime
        .block_on(avery_dashboard::Dashboard::start(
            session,
            "dashboard",
            store,
        ))
        .expect("dashboard starts");
    for (key, bytes, _) in &work {
        avery_worker::answer(&model, "w-1", key, bytes).expect("every worker seed is answered");
    }
    let rss_start = rss_kib();
    eprintln!(
        "fuzz: {total} inputs, seed {seed}, set-up {:.1} s, RSS {} MiB",
        started.elapsed().as_secs_f64(),
        rss_start / 1024
    );

    let mut tallies = Vec::new();
    let mut report = |t: Tally| {
        eprintln!("{}", t.summary());
        tallies.push(t);
    };
    report(protocol::envelope(
        share(total, "envelope"),
        &mut rng.fork(),
        &seeds,
    ));
    report(protocol::messages(
        share(total, "messages"),
        &mut rng.fork(),
    ));
    report(protocol::latent(share(total, "latent"), &mut rng.fork()));
    report(protocol::zstd(share(total, "zstd"), &mut rng.fork()));
    report(protocol::mask_rle(
        share(total, "mask_rle"),
        &mut rng.fork(),
    ));
    report(protocol::q8rows(share(total, "q8rows"), &mut rng.fork()));
    report(protocol::f16(share(total, "f16"), &mut rng.fork()));
    report(protocol::keys_and_targets(
        share(total, "keys"),
        &mut rng.fork(),
    ));
    report(worker(
        share(total, "worker"),
        &mut rng.fork(),
        &model,
        &work,
    ));
    report(intent_at_drone(
        share(total, "intent_at_drone"),
        &mut rng.fork(),
        &seeds,
    ));
    report(at_dashboard(
        share(total, "dashboard"),
        &mut rng.fork(),
        &dashboard,
        &seeds,
    ));

    let rss_end = rss_kib();
    let (malformed, forged) = dashboard.refused();
    let (uavs, workers, answers) =
        dashboard.with_state(|s| (s.uavs.len(), s.workers.len(), s.answers.len()));
    eprintln!(
        "fuzz: {} inputs in {:.1} s; RSS {} -> {} MiB (peak {} MiB); dashboard refused {malformed} malformed and {forged} forged, holds {uavs} drones, {workers} workers, {answers} answers",
        tallies.iter().map(|t| t.inputs).sum::<u64>(),
        started.elapsed().as_secs_f64(),
        rss_start / 1024,
        rss_end / 1024,
        engine::peak_rss_kib() / 1024,
    );
    runtime
        .block_on(dashboard.close())
        .expect("the dashboard closes");

    let panics: Vec<&String> = tallies.iter().flat_map(|t| &t.first_panics).collect();
    assert!(
        panics.is_empty(),
        "{} inputs panicked; the first:\n{}",
        tallies.iter().map(|t| t.panics).sum::<u64>(),
        panics
            .iter()
            .map(|p| p.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    );
    let grown_mib = rss_end.saturating_sub(rss_start) / 1024;
    assert!(
        grown_mib <= RSS_BOUND_MIB,
        "RSS grew by {grown_mib} MiB over the run (bound {RSS_BOUND_MIB} MiB)"
    );
}

// ---------------------------------------------------------------------------------------------
// The worker: `avery_worker::answer` on mutated packets of the shipped model.

/// Valid addressed packets for the shipped model, each with its key and the offset its header
/// fields end at (mutations fall after it nine times in ten, so most inputs reach the checks
/// against the model and many the model itself): an Insight packet per tier and Context
/// questions of each kind.
fn worker_seeds(model: &AveryModel) -> Vec<(String, Vec<u8>, usize)> {
    let size = model.config().image.img_size as u32;
    let mut out = Vec::new();
    let questions = [
        "how many people are stranded?",
        "where are the submerged vehicles?",
        "summarise the north-west sector",
        "is the road to the hospital flooded?",
    ];
    for (i, tier) in model.config().tiers.iter().enumerate() {
        let frame = Scene::generate(
            scene_seed(Split::Val, 0, i as u64),
            &SceneConfig {
                width: size,
                height: size,
            },
        )
        .image;
        let latent = model.insight_head(&frame, &tier.name).expect("head");
        let features = model.context_features(&frame).expect("features");
        let mut p = avery_packets::insight_packet(
            model,
            "uav-1",
            i as u64,
            1,
            "i-1",
            "highlight the people on the roofs",
            &tier.name,
            &latent,
            &features,
            1.0,
        )
        .expect("an Insight packet");
        p.packet_id = 100 + i as u64;
        p.deadline_ms = Some(u64::MAX / 2);
        let bytes = encode(&Message::Insight(p.clone())).expect("encodes");
        let region = find(&bytes, &p.latent_coded).saturating_sub(2);
        out.push((keys::insight_work("uav-1", "w-1"), bytes, region));
        let q = &questions[i % questions.len()];
        let mut c =
            avery_packets::context_packet("uav-2", i as u64, 1, Some(("i-2", q)), &features, 1.0)
                .expect("a Context packet");
        c.packet_id = 200 + i as u64;
        let bytes = encode(&Message::Context(c)).expect("encodes");
        let region = find(&bytes, q.as_bytes()) + q.len();
        out.push((keys::context_work("uav-2", "w-1"), bytes, region));
    }
    out
}

fn find(haystack: &[u8], needle: &[u8]) -> usize {
    haystack
        .windows(needle.len())
        .position(|w| w == needle)
        .unwrap_or(0)
}

/// A received packet: where it was put and its bytes.
struct Work {
    key: String,
    bytes: Vec<u8>,
}

/// A seed changed field by field and encoded again: the features' codes replaced by other valid
/// frames, their parameters at the edges of what is finite, the tier, split, latent or prompt
/// swapped for another's or a wild one.
fn restructure(
    rng: &mut Rng,
    bytes: &[u8],
    others: &[(String, Vec<u8>, usize)],
) -> Option<Vec<u8>> {
    let other_latent = || {
        others.iter().filter_map(|(_, b, _)| match decode(b) {
            Ok(Message::Insight(p)) => Some(p.latent_coded),
            _ => None,
        })
    };
    let mut message = decode(bytes).ok()?;
    let features = match &mut message {
        Message::Insight(p) => {
            match rng.below(6) {
                0 => {
                    p.tier = rng
                        .pick(&["high_accuracy", "balanced", "high_throughput", "fast", ""])
                        .to_string()
                }
                1 => p.split_block = *rng.pick(&[0, 2, 4, 5, u16::MAX]),
                2 => p.latent_coded = rng.pick(&other_latent().collect::<Vec<_>>()).clone(),
                3 => p.prompt = wild_prompt(rng),
                _ => {}
            }
            &mut p.features
        }
        Message::Context(c) => {
            if rng.one_in(2) {
                c.prompt = Some(wild_prompt(rng));
            }
            &mut c.features
        }
        _ => return None,
    };
    let q = if rng.one_in(2) {
        &mut features.pooled
    } else {
        &mut features.tokens
    };
    match rng.below(5) {
        0 => {
            let n: usize = q.shape.iter().map(|&d| d as usize).product();
            q.codes_zstd = zstd::bulk::compress(&rng.bytes(n), 1).expect("compresses");
        }
        1 => {
            let big = *rng.pick(&[f32::MAX, f32::MIN, 1e30, -1e30, f32::MIN_POSITIVE, 0.0]);
            let row = rng.below(q.offsets.len());
            q.offsets[row] = big;
        }
        2 => {
            let big = *rng.pick(&[f32::MAX, 1e30, 1e-30, 0.0]);
            q.steps.iter_mut().for_each(|s| *s = big);
        }
        3 => {
            let (n, rows) = (
                q.shape.iter().map(|&d| d as usize).product::<usize>(),
                q.offsets.len(),
            );
            let cols = n / rows.max(1);
            let values: Vec<f32> = (0..n).map(|_| rng.f32_in(-1e3, 1e3)).collect();
            let shape = if q.shape.len() == 1 {
                vec![cols]
            } else {
                vec![rows, cols]
            };
            *q = Q8Rows::encode(&shape, &values).expect("encodes");
        }
        _ => {}
    }
    encode(&message).ok()
}

fn wild_prompt(rng: &mut Rng) -> String {
    match rng.below(6) {
        0 => String::new(),
        1 => " ".repeat(rng.size(64)),
        2 => "people ".repeat(585),
        3 => "\u{1F6A8}ü\u{200B}\u{202E}çà 漢字 ".repeat(1 + rng.below(50)),
        4 => (0..rng.size(300))
            .map(|_| char::from(rng.range(0x20, 0x7f) as u8))
            .collect(),
        _ => rng
            .pick(&[
                "how many boats?",
                "highlight every vehicle in the south-east",
                "what colour are the roofs?",
                "count",
                "?",
            ])
            .to_string(),
    }
}

fn worker(n: u64, rng: &mut Rng, model: &AveryModel, seeds: &[(String, Vec<u8>, usize)]) -> Tally {
    let all: Vec<Vec<u8>> = seeds.iter().map(|(_, b, _)| b.clone()).collect();
    run(
        "worker: avery_worker::answer",
        n,
        rng,
        |r| {
            let (key, seed, region) = r.pick(seeds);
            let bytes = match r.below(10) {
                0..=1 => restructure(r, seed, seeds).unwrap_or_else(|| seed.clone()),
                2 => {
                    let again = restructure(r, seed, seeds).unwrap_or_else(|| seed.clone());
                    mutate(r, &again, &all, *region)
                }
                _ => mutate(r, seed, &all, *region),
            };
            let key = match r.below(40) {
                0 => keys::insight_work("uav-9", "w-1"),
                1 => "avery/v1/uav".into(),
                _ => key.clone(),
            };
            Work { key, bytes }
        },
        |w| match avery_worker::answer(model, "w-1", &w.key, &w.bytes) {
            Ok(a) => {
                // What a worker publishes is what every consumer accepts, and names its packet.
                let sent = encode(&Message::Answer(a.clone())).expect("an answer encodes");
                assert!(
                    matches!(decode(&sent), Ok(Message::Answer(_))),
                    "a worker's answer decodes: {:?}",
                    decode(&sent).err()
                );
                let packet_id = match decode(&w.bytes) {
                    Ok(Message::Insight(p)) => p.packet_id,
                    Ok(Message::Context(c)) => c.packet_id,
                    other => panic!("answered a {other:?}"),
                };
                assert_eq!(a.packet_id, packet_id, "the answer names its packet");
                Ok(match a.body {
                    AnswerBody::Text(_) => "Text",
                    AnswerBody::Mask { .. } => "Mask",
                })
            }
            Err(avery_worker::PacketError::Protocol(e)) => Err(protocol::error_kind(&e)),
            Err(avery_worker::PacketError::Packet(avery_packets::Error::Protocol(e))) => {
                Err(protocol::error_kind(&e))
            }
            Err(avery_worker::PacketError::Packet(avery_packets::Error::Mismatch(_))) => {
                Err("packet: mismatch")
            }
            Err(avery_worker::PacketError::Packet(_)) => Err("packet: model"),
            Err(avery_worker::PacketError::Model(_)) => Err("model"),
            Err(avery_worker::PacketError::Unexpected(_)) => Err("unexpected"),
        },
        |w| format!("key {:?} bytes {}", w.key, hex(&w.bytes)),
    )
}

// ---------------------------------------------------------------------------------------------
// A drone's intent keys: `avery_agent::accept_intent`.

/// Intent bytes and the drone that receives them.
struct AtDrone {
    bytes: Vec<u8>,
    uav: &'static str,
    group: &'static str,
}

fn intent_at_drone(n: u64, rng: &mut Rng, seeds: &[Message]) -> Tally {
    // Intents (for the fleet, a group, a drone) weigh most; every other kind is there too.
    let mut encoded: Vec<Vec<u8>> = seeds
        .iter()
        .filter(|m| matches!(m, Message::Intent(_)))
        .map(|m| encode(m).unwrap())
        .collect();
    encoded = [encoded.clone(), encoded.clone(), encoded].concat();
    encoded.extend(
        seeds
            .iter()
            .filter(|m| !matches!(m, Message::Intent(_)))
            .map(|m| encode(m).unwrap()),
    );
    let drones = [
        ("uav-1", "north"),
        ("uav-2", "south"),
        ("uav-1", "south"),
        ("uav-7", "north"),
    ];
    run(
        "drone: accept_intent",
        n,
        rng,
        |r| {
            let (uav, group) = *r.pick(&drones);
            AtDrone {
                bytes: protocol::envelope_input(r, &encoded),
                uav,
                group,
            }
        },
        |d| match avery_agent::accept_intent(&d.bytes, d.uav, d.group) {
            Ok(i) => {
                let addressed = match &i.target {
                    avery_protocol::Target::Fleet => true,
                    avery_protocol::Target::Group(g) => g == d.group,
                    avery_protocol::Target::Uav(u) => u == d.uav,
                };
                assert!(
                    addressed,
                    "accepted an intent for {} at {} of {}",
                    i.target, d.uav, d.group
                );
                Ok("Intent")
            }
            Err(avery_agent::IntentRefusal::Malformed(e)) => Err(protocol::error_kind(&e)),
            Err(avery_agent::IntentRefusal::NotAnIntent(_)) => Err("not an intent"),
            Err(avery_agent::IntentRefusal::NotAddressed(_)) => Err("not addressed"),
        },
        |d| format!("at {} of {}: {}", d.uav, d.group, hex(&d.bytes)),
    )
}

// ---------------------------------------------------------------------------------------------
// A dashboard's subscriptions: `Dashboard::ingest`.

/// A message where the dashboard's subscribers get it, and now and then the selector of a
/// drone's query for the standing intents.
struct AtDashboard {
    key: String,
    bytes: Vec<u8>,
    selector: Option<String>,
}

fn at_dashboard(
    n: u64,
    rng: &mut Rng,
    dashboard: &avery_dashboard::Dashboard,
    seeds: &[Message],
) -> Tally {
    // What the dashboard subscribes to (answers, busy replies, telemetry, worker status) weighs
    // three times what it does not.
    let encoded: Vec<Vec<u8>> = seeds
        .iter()
        .flat_map(|m| match m {
            Message::Intent(_) => vec![],
            Message::Context(_) | Message::Insight(_) => vec![m],
            _ => vec![m; 3],
        })
        .map(|m| encode(m).unwrap())
        .collect();
    let fresh = seeds
        .iter()
        .filter(|m| {
            matches!(
                m,
                Message::Answer(_)
                    | Message::Telemetry(_)
                    | Message::WorkerStatus(_)
                    | Message::Busy(_)
            )
        })
        .cloned()
        .collect::<Vec<_>>();
    run(
        "dashboard: Dashboard::ingest",
        n,
        rng,
        |r| {
            // One input in eight is valid, from a drone or worker id never seen before: whatever
            // the dashboard keeps per id must stay bounded too.
            let bytes = if r.one_in(8) {
                let id = format!("fz-{:x}", r.next_u64());
                let mut m = r.pick(&fresh).clone();
                match &mut m {
                    Message::Answer(a) => a.uav = id,
                    Message::Telemetry(t) => t.uav = id,
                    Message::WorkerStatus(w) => w.worker = id,
                    Message::Busy(b) => b.worker = id,
                    _ => {}
                }
                encode(&m).unwrap()
            } else {
                protocol::envelope_input(r, &encoded)
            };
            // Mostly on the key the message belongs on, so it gets past the key checks.
            let key = match (r.below(8), decode(&bytes)) {
                (0, _) => keys::answer("uav-3", "i-3", "w-2"),
                (1, _) => r
                    .pick(&[
                        "",
                        "avery/v1/answer",
                        "avery/v1/answer/a/b/c/d",
                        "avery/v1/uav/uav-1/telemetry",
                    ])
                    .to_string(),
                (_, Ok(Message::Answer(a))) => keys::answer(&a.uav, &a.intent_id, &a.worker),
                (_, Ok(Message::Busy(b))) => keys::answer(&b.uav, "i-1", &b.worker),
                (_, Ok(Message::Telemetry(t))) => keys::telemetry(&t.uav),
                (_, Ok(Message::WorkerStatus(w))) => keys::worker_status(&w.worker),
                _ => keys::answer("uav-3", "i-3", "w-1"),
            };
            let selector = r.one_in(16).then(|| {
                let s = r.pick(&[
                    "avery/v1/intent/**",
                    "avery/v1/intent/fleet",
                    "avery/v1/intent/uav/uav-1",
                    "avery/v1/intent/group/*",
                    "avery/v1/**",
                ]);
                let mutated = mutate(r, s.as_bytes(), &[], 0);
                String::from_utf8_lossy(&mutated).into_owned()
            });
            AtDashboard {
                key,
                bytes,
                selector,
            }
        },
        |d| {
            if let Some(s) = &d.selector {
                for (key, bytes) in dashboard.standing_replies(s) {
                    assert!(
                        matches!(decode(&bytes), Ok(Message::Intent(_))),
                        "the standing reply on {key} is an intent"
                    );
                }
            }
            dashboard.ingest(&d.key, &d.bytes);
            match decode(&d.bytes) {
                Ok(m) => Ok(protocol::kind(&m)),
                Err(e) => Err(protocol::error_kind(&e)),
            }
        },
        |d| {
            format!(
                "key {:?} selector {:?} bytes {}",
                d.key,
                d.selector,
                hex(&d.bytes)
            )
        },
    )
}
