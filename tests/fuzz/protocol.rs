//! The wire layer's targets: valid seeds of every message kind, structure-aware generators of
//! near-valid messages, and one target per decoder a network peer reaches through
//! `avery-protocol` (the envelope, each message's validation, the latent's range coder, the zstd
//! helpers, `MaskRle`, `Q8Rows`, `F16Tensor`). Each target also checks what an accepted input
//! must satisfy (a re-encoding decodes to itself, a size is what the header said).

use avery_protocol::{
    decode, decompress_bounded, decompress_exact, encode, keys, Answer, AnswerBody, Busy,
    ContextFeatures, ContextPacket, Error, F16Tensor, GeoPoint, Goal, InsightPacket, Intent, Level,
    MaskRle, Message, Q8Rows, Target, Telemetry, WorkerStatus, MAX_LATENT_BYTES,
    MAX_TENSOR_ELEMENTS,
};

use crate::engine::{hex, mutate, run, Rng, Tally};

/// The name of a message's variant (an accepted input's label).
pub fn kind(m: &Message) -> &'static str {
    match m {
        Message::Intent(_) => "Intent",
        Message::Context(_) => "Context",
        Message::Insight(_) => "Insight",
        Message::Answer(_) => "Answer",
        Message::Telemetry(_) => "Telemetry",
        Message::WorkerStatus(_) => "WorkerStatus",
        Message::Busy(_) => "Busy",
    }
}

/// The name of an error's variant (a refused input's label).
pub fn error_kind(e: &Error) -> &'static str {
    match e {
        Error::Version { .. } => "Version",
        Error::Decode(_) => "Decode",
        Error::Encode(_) => "Encode",
        Error::TooLarge { .. } => "TooLarge",
        Error::Compression(_) => "Compression",
        Error::Shape(_) => "Shape",
        Error::BadId { .. } => "BadId",
        Error::BadTarget(_) => "BadTarget",
        Error::Content(_) => "Content",
    }
}

/// `avery_protocol::decode`, and what an accepted message must satisfy: it encodes again, and
/// that encoding decodes to a message with the very same encoding.
pub fn decode_checked(bytes: &[u8]) -> Result<&'static str, &'static str> {
    match decode(bytes) {
        Ok(m) => {
            let again = encode(&m).expect("an accepted message encodes again");
            let m2 = decode(&again).expect("the re-encoding of an accepted message decodes");
            assert_eq!(
                encode(&m2).expect("encodes"),
                again,
                "decode(encode(m)) is m"
            );
            Ok(kind(&m))
        }
        Err(e) => Err(error_kind(&e)),
    }
}

// ---------------------------------------------------------------------------------------------
// Valid values.

/// Row-quantized features of `shape` with random values.
pub fn q8(rng: &mut Rng, shape: &[usize]) -> Q8Rows {
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| rng.f32_in(-4.0, 4.0)).collect();
    Q8Rows::encode(shape, &values).expect("valid features encode")
}

/// Context features: avery-tiny's shapes (64 pooled, 65 x 64 tokens), or small random ones.
pub fn features(rng: &mut Rng, tiny: bool) -> ContextFeatures {
    let (p, t, w) = if tiny {
        (64, 65, 64)
    } else {
        (1 + rng.below(16), 1 + rng.below(8), 1 + rng.below(16))
    };
    ContextFeatures {
        pooled: q8(rng, &[p]),
        tokens: q8(rng, &[t, w]),
    }
}

/// A latent in the model's raw `QP` layout: `c x h x w` codes below `levels`, each channel a
/// smooth field, noise or a constant, with one scale shared or one per channel.
pub fn raw_latent(
    rng: &mut Rng,
    c: usize,
    h: usize,
    w: usize,
    levels: usize,
    shared: bool,
) -> Vec<u8> {
    let mut raw = b"QP".to_vec();
    for d in [c, h, w] {
        raw.extend_from_slice(&(d as u16).to_le_bytes());
    }
    let s0 = rng.f32_in(0.01, 1.0);
    for _ in 0..c {
        let s = if shared { s0 } else { rng.f32_in(0.01, 1.0) };
        raw.extend_from_slice(&s.to_le_bytes());
    }
    let zero_points: Vec<u8> = (0..c).map(|_| rng.below(levels) as u8).collect();
    raw.extend_from_slice(&zero_points);
    let style = rng.below(3);
    let (fx, fy, amp) = (
        rng.f32_in(0.1, 1.5),
        rng.f32_in(0.1, 1.5),
        rng.f32_in(0.0, levels as f32 / 2.0),
    );
    for p in 0..h * w {
        let (y, x) = ((p / w) as f32, (p % w) as f32);
        for (ch, &zp) in zero_points.iter().enumerate() {
            let v = match style {
                0 => zp as f32 + amp * (x * fx + ch as f32).sin() * (y * fy).cos(),
                1 => rng.below(levels) as f32,
                _ => zp as f32,
            };
            raw.push(v.round().clamp(0.0, levels as f32 - 1.0) as u8);
        }
    }
    raw
}

/// Coded latents (`InsightPacket::latent_coded`) with their raw length: avery-tiny's three tiers
/// and per-channel and small shapes, alphabets from 1 to 256.
pub fn latent_seeds(rng: &mut Rng) -> Vec<(Vec<u8>, usize)> {
    let mut shapes = vec![
        (24, 16, 16, 24, true),
        (10, 16, 16, 24, true),
        (5, 16, 16, 64, true),
        (24, 16, 16, 256, false),
        (5, 16, 16, 1, true),
    ];
    for _ in 0..27 {
        shapes.push((
            1 + rng.below(8),
            1 + rng.below(9),
            1 + rng.below(9),
            1 + rng.below(256),
            rng.one_in(2),
        ));
    }
    shapes
        .into_iter()
        .map(|(c, h, w, levels, shared)| {
            let raw = raw_latent(rng, c, h, w, levels, shared);
            (
                InsightPacket::compress_latent(&raw).expect("a valid latent codes"),
                raw.len(),
            )
        })
        .collect()
}

fn blob_mask(rng: &mut Rng, width: u32, height: u32) -> MaskRle {
    let (cx, cy, r) = (
        rng.below(width as usize + 1) as i64,
        rng.below(height as usize + 1) as i64,
        rng.below(width.max(height) as usize / 2 + 1) as i64,
    );
    let pixels: Vec<u8> = (0..height as i64)
        .flat_map(|y| {
            (0..width as i64).map(move |x| u8::from((x - cx).pow(2) + (y - cy).pow(2) <= r * r))
        })
        .collect();
    MaskRle::encode(width, height, &pixels).expect("a valid mask encodes")
}

fn preview(rng: &mut Rng) -> Option<Vec<u8>> {
    rng.one_in(2).then(|| {
        let n = rng.size(2048);
        rng.bytes(n)
    })
}

/// Valid messages of every kind, every variant and every optional field both ways.
pub fn seed_messages(rng: &mut Rng) -> Vec<Message> {
    let mut out = Vec::new();
    let targets = [
        Target::Fleet,
        Target::Group("north".into()),
        Target::Uav("uav-1".into()),
    ];
    for (i, target) in targets.iter().enumerate() {
        for level in [Level::Context, Level::Insight] {
            out.push(Message::Intent(Intent {
                id: format!("i-{i}"),
                target: target.clone(),
                prompt: "how many people are on the red roofs?".into(),
                level,
                goal: if rng.one_in(2) {
                    Goal::PrioritizeAccuracy
                } else {
                    Goal::PrioritizeThroughput
                },
                min_rate_pps: 0.5,
                min_fidelity: (level == Level::Insight).then_some(0.6),
                issued_at_ms: 1_700_000_000_000,
                duration_s: rng.one_in(2).then_some(30.0),
                operator: "op-1".into(),
            }));
        }
    }
    for question in [false, true] {
        for tiny in [false, true] {
            out.push(Message::Context(ContextPacket {
                uav: "uav-1".into(),
                frame_id: rng.next_u64() >> 40,
                captured_at_ms: 1_700_000_000_000,
                intent_id: question.then(|| "i-1".into()),
                prompt: question.then(|| "where are the stranded vehicles?".into()),
                features: features(rng, tiny),
                preview_jpeg: preview(rng),
                edge_ms: 12.5,
                packet_id: rng.next_u64(),
                deadline_ms: question.then_some(1_700_000_002_000),
                position: point(rng),
            }));
        }
    }
    for (latent, _) in latent_seeds(rng).into_iter().take(6) {
        out.push(Message::Insight(InsightPacket {
            uav: "uav-2".into(),
            frame_id: 3,
            captured_at_ms: 1_700_000_000_000,
            intent_id: "i-2".into(),
            prompt: "highlight the people on the grey roof".into(),
            tier: "balanced".into(),
            split_block: 1,
            latent_coded: latent,
            features: {
                let tiny = rng.one_in(2);
                features(rng, tiny)
            },
            preview_jpeg: preview(rng),
            edge_ms: 20.0,
            packet_id: rng.next_u64(),
            deadline_ms: rng.one_in(2).then_some(1_700_000_001_000),
            position: point(rng),
        }));
    }
    for (w, h) in [(128, 128), (16, 9), (1, 1), (0, 0)] {
        for mask in [false, true] {
            let body = if mask {
                AnswerBody::Mask {
                    text: "Found 2 people.".into(),
                    mask: blob_mask(rng, w, h),
                }
            } else {
                AnswerBody::Text("3 people.".into())
            };
            out.push(Message::Answer(Answer {
                id: format!("a{:016x}", rng.next_u64()),
                uav: "uav-3".into(),
                intent_id: "i-3".into(),
                frame_id: 9,
                worker: "w-1".into(),
                tier: mask.then(|| "high_accuracy".into()),
                body,
                captured_at_ms: 1,
                answered_at_ms: 2,
                server_ms: 40.0,
                preview_jpeg: preview(rng),
                packet_id: rng.next_u64(),
                position: point(rng),
            }));
        }
    }
    for full in [false, true] {
        out.push(Message::Telemetry(Telemetry {
            uav: "uav-1".into(),
            group: "north".into(),
            at_ms: 5,
            bandwidth_mbps: 3.5,
            stream: if full { Level::Insight } else { Level::Context },
            tier: full.then(|| "balanced".into()),
            no_feasible_tier: !full,
            pps: 0.5,
            edge_ms: 9.0,
            queue_depth: 2,
            intent_id: full.then(|| "i-1".into()),
            link_mbps: full.then_some(4.0),
            needed_mbps: full.then_some(1.0),
            workers: 2,
            unanswered: 1,
            redispatched: 7,
            refused: 3,
            busy_replies: 1,
            position: point(rng),
            heading_deg: Some(271.5),
            battery_percent: Some(64.0),
            battery_v: Some(15.8),
        }));
    }
    out.push(Message::WorkerStatus(WorkerStatus {
        worker: "w-2".into(),
        at_ms: 6,
        processed: 100,
        malformed: 2,
        queue_depth: 1,
        busy: 0.4,
        server_ms: 35.0,
        busy_refusals: 1,
        expired: 0,
    }));
    out.push(Message::Busy(Busy {
        uav: "uav-1".into(),
        packet_id: 77,
        worker: "w-1".into(),
        queue_depth: 8,
        at_ms: 7,
    }));
    out
}

// ---------------------------------------------------------------------------------------------
// Near-valid values: each field from a mix of valid values and the edges of its checks.

fn wild_string(rng: &mut Rng) -> String {
    match rng.below(12) {
        0..=3 => format!(
            "{}-{}",
            rng.pick(&["uav", "w", "i", "north", "a"]),
            rng.below(100)
        ),
        4 => String::new(),
        5 => "x".repeat(64 + rng.below(2)),
        6 => rng
            .pick(&[
                "uav/1", "*", "$*", "**", "uav 1", "ü", "a:b", "..", "\0", "\u{202e}",
            ])
            .to_string(),
        7 => " \t\n ".into(),
        8 => "y".repeat(4096 + rng.below(3) - 1),
        9 => rng
            .pick(&[
                "how many people?",
                "highlight the boats",
                "summarise the north-west sector",
            ])
            .to_string(),
        _ => {
            let n = rng.size(300);
            (0..n)
                .map(|_| char::from(rng.range(0x20, 0x7f) as u8))
                .collect()
        }
    }
}

fn wild_u64(rng: &mut Rng) -> u64 {
    let random = rng.next_u64();
    *rng.pick(&[
        0,
        1,
        u32::MAX as u64,
        u64::MAX,
        u64::MAX - 1,
        1 << 53,
        random,
    ])
}

fn wild_u32(rng: &mut Rng) -> u32 {
    let random = rng.next_u64() as u32;
    *rng.pick(&[0, 1, 2, 64, 65, 128, 4096, 65536, u32::MAX, random])
}

fn wild_f32(rng: &mut Rng) -> f32 {
    let random = rng.f32_in(-10.0, 10.0);
    *rng.pick(&[
        0.0,
        -0.0,
        1.0,
        -1.0,
        0.5,
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::MAX,
        f32::MIN,
        f32::MIN_POSITIVE,
        1e-45,
        random,
    ])
}

/// Where a valid message says its drone is.
fn point(rng: &mut Rng) -> Option<GeoPoint> {
    (!rng.one_in(4)).then(|| GeoPoint {
        lat_deg: 29.76 + rng.f32_in(-0.01, 0.01) as f64,
        lon_deg: -95.37 + rng.f32_in(-0.01, 0.01) as f64,
        alt_m: rng.f32_in(0.0, 120.0),
    })
}

/// Coordinates at, past and far from the edges of the globe.
fn wild_point(rng: &mut Rng) -> GeoPoint {
    let degrees = |r: &mut Rng| {
        let random = r.f32_in(-400.0, 400.0) as f64;
        *r.pick(&[
            0.0,
            90.0,
            -90.0,
            90.000_001,
            180.0,
            -180.000_001,
            f64::NAN,
            f64::INFINITY,
            random,
        ])
    };
    GeoPoint {
        lat_deg: degrees(rng),
        lon_deg: degrees(rng),
        alt_m: wild_f32(rng),
    }
}

fn wild_option<T>(rng: &mut Rng, f: impl FnOnce(&mut Rng) -> T) -> Option<T> {
    (!rng.one_in(3)).then(|| f(rng))
}

/// Q8 rows with shapes, per-row parameters and frames that agree or not.
pub fn wild_q8(rng: &mut Rng) -> Q8Rows {
    let mut q = if rng.one_in(2) {
        let dims = 1 + rng.below(3);
        let shape: Vec<usize> = (0..dims).map(|_| rng.size(70)).collect();
        q8(rng, &shape)
    } else {
        let dims = rng.below(5);
        let shape = (0..dims).map(|_| wild_u32(rng)).collect();
        let rows = rng.size(70);
        let offsets = (0..rows).map(|_| wild_f32(rng)).collect();
        let steps = (0..rows).map(|_| wild_f32(rng)).collect();
        let frame_len = rng.size(4096);
        let codes_zstd = if rng.one_in(2) {
            zstd::bulk::compress(&rng.bytes(frame_len), 1).unwrap()
        } else {
            rng.bytes(frame_len.min(64))
        };
        Q8Rows {
            shape,
            offsets,
            steps,
            codes_zstd,
        }
    };
    match rng.below(8) {
        0 => {
            if let Some(d) = q.shape.last_mut() {
                *d = wild_u32(rng);
            }
        }
        1 => {
            if let Some(v) = q.offsets.first_mut() {
                *v = wild_f32(rng);
            }
        }
        2 => {
            if let Some(v) = q.steps.last_mut() {
                *v = wild_f32(rng);
            }
        }
        3 => {
            q.steps.pop();
        }
        4 => q.shape.push(wild_u32(rng)),
        5 => {
            let at = rng.below(q.codes_zstd.len() + 1);
            q.codes_zstd.truncate(at);
        }
        _ => {}
    }
    q
}

fn wild_features(rng: &mut Rng) -> ContextFeatures {
    if rng.one_in(2) {
        let tiny = rng.one_in(4);
        features(rng, tiny)
    } else {
        ContextFeatures {
            pooled: wild_q8(rng),
            tokens: wild_q8(rng),
        }
    }
}

/// Run-length masks whose runs cover their size, or do not.
pub fn wild_mask(rng: &mut Rng) -> MaskRle {
    let mut m = if rng.one_in(2) {
        let (w, h) = (rng.size(130) as u32, rng.size(130) as u32);
        blob_mask(rng, w, h)
    } else {
        let (w, h) = (wild_u32(rng), wild_u32(rng));
        let runs = match rng.below(4) {
            0 => vec![w.wrapping_mul(h)],
            1 => vec![0, w.wrapping_mul(h)],
            2 => (0..rng.size(64)).map(|_| wild_u32(rng)).collect(),
            _ => vec![],
        };
        MaskRle {
            width: w,
            height: h,
            runs,
        }
    };
    match rng.below(8) {
        0 => {
            if let Some(r) = m.runs.last_mut() {
                *r = r.wrapping_add(1);
            }
        }
        1 => {
            if let Some(r) = m.runs.first_mut() {
                *r = r.wrapping_sub(1);
            }
        }
        2 => m.runs.push(wild_u32(rng)),
        3 => m.runs.push(0),
        4 => std::mem::swap(&mut m.width, &mut m.height),
        5 => m.width = wild_u32(rng),
        6 => {
            let at = rng.below(m.runs.len() + 1);
            m.runs.insert(at, u32::MAX);
        }
        _ => {}
    }
    m
}

fn wild_latent(rng: &mut Rng, seeds: &[(Vec<u8>, usize)]) -> Vec<u8> {
    match rng.below(4) {
        0 => rng.pick(seeds).0.clone(),
        1 => {
            let s = rng.pick(seeds).0.clone();
            mutate(rng, &s, &[], 0)
        }
        2 => Vec::new(),
        _ => {
            let n = rng.size(256);
            rng.bytes(n)
        }
    }
}

/// A message of a random kind, each field near its valid range or at the edge of a check.
pub fn wild_message(rng: &mut Rng, latents: &[(Vec<u8>, usize)]) -> Message {
    // How often an id or a prompt is wild: always, or one field in a few (so the other checks
    // are reached too).
    let p = *rng.pick(&[1, 4, 16]);
    let id = |rng: &mut Rng| {
        if rng.one_in(p) {
            wild_string(rng)
        } else {
            format!(
                "{}-{}",
                rng.pick(&["uav", "w", "i", "north"]),
                rng.below(1000)
            )
        }
    };
    let text = |rng: &mut Rng| {
        if rng.one_in(p) {
            wild_string(rng)
        } else {
            rng.pick(&["how many people?", "highlight the boats", "Found 2 people."])
                .to_string()
        }
    };
    match rng.below(7) {
        0 => Message::Intent(Intent {
            id: id(rng),
            target: match rng.below(3) {
                0 => Target::Fleet,
                1 => Target::Group(id(rng)),
                _ => Target::Uav(id(rng)),
            },
            prompt: text(rng),
            level: if rng.one_in(2) {
                Level::Context
            } else {
                Level::Insight
            },
            goal: if rng.one_in(2) {
                Goal::PrioritizeAccuracy
            } else {
                Goal::PrioritizeThroughput
            },
            min_rate_pps: wild_f32(rng),
            min_fidelity: wild_option(rng, wild_f32),
            issued_at_ms: wild_u64(rng),
            duration_s: wild_option(rng, wild_f32),
            operator: id(rng),
        }),
        1 => Message::Context(ContextPacket {
            uav: id(rng),
            frame_id: wild_u64(rng),
            captured_at_ms: wild_u64(rng),
            intent_id: wild_option(rng, id),
            prompt: wild_option(rng, text),
            features: wild_features(rng),
            preview_jpeg: wild_option(rng, |r| {
                let n = r.size(9000);
                r.bytes(n)
            }),
            edge_ms: wild_f32(rng),
            packet_id: wild_u64(rng),
            deadline_ms: wild_option(rng, wild_u64),
            position: wild_option(rng, wild_point),
        }),
        2 => Message::Insight(InsightPacket {
            uav: id(rng),
            frame_id: wild_u64(rng),
            captured_at_ms: wild_u64(rng),
            intent_id: id(rng),
            prompt: text(rng),
            tier: id(rng),
            split_block: wild_u32(rng) as u16,
            latent_coded: wild_latent(rng, latents),
            features: wild_features(rng),
            preview_jpeg: wild_option(rng, |r| {
                let n = r.size(9000);
                r.bytes(n)
            }),
            edge_ms: wild_f32(rng),
            packet_id: wild_u64(rng),
            deadline_ms: wild_option(rng, wild_u64),
            position: wild_option(rng, wild_point),
        }),
        3 => Message::Answer(Answer {
            id: id(rng),
            uav: id(rng),
            intent_id: id(rng),
            frame_id: wild_u64(rng),
            worker: id(rng),
            tier: wild_option(rng, id),
            body: if rng.one_in(3) {
                AnswerBody::Text(text(rng))
            } else {
                AnswerBody::Mask {
                    text: text(rng),
                    mask: wild_mask(rng),
                }
            },
            captured_at_ms: wild_u64(rng),
            answered_at_ms: wild_u64(rng),
            server_ms: wild_f32(rng),
            preview_jpeg: wild_option(rng, |r| {
                let n = r.size(9000);
                r.bytes(n)
            }),
            packet_id: wild_u64(rng),
            position: wild_option(rng, wild_point),
        }),
        4 => Message::Telemetry(Telemetry {
            uav: id(rng),
            group: id(rng),
            at_ms: wild_u64(rng),
            bandwidth_mbps: wild_f32(rng),
            stream: if rng.one_in(2) {
                Level::Context
            } else {
                Level::Insight
            },
            tier: wild_option(rng, id),
            no_feasible_tier: rng.one_in(2),
            pps: wild_f32(rng),
            edge_ms: wild_f32(rng),
            queue_depth: wild_u32(rng),
            intent_id: wild_option(rng, id),
            link_mbps: wild_option(rng, wild_f32),
            needed_mbps: wild_option(rng, wild_f32),
            workers: wild_u32(rng),
            unanswered: wild_u32(rng),
            redispatched: wild_u64(rng),
            refused: wild_u64(rng),
            busy_replies: wild_u64(rng),
            position: wild_option(rng, wild_point),
            heading_deg: wild_option(rng, wild_f32),
            battery_percent: wild_option(rng, wild_f32),
            battery_v: wild_option(rng, wild_f32),
        }),
        5 => Message::WorkerStatus(WorkerStatus {
            worker: id(rng),
            at_ms: wild_u64(rng),
            processed: wild_u64(rng),
            malformed: wild_u64(rng),
            queue_depth: wild_u32(rng),
            busy: wild_f32(rng),
            server_ms: wild_f32(rng),
            busy_refusals: wild_u64(rng),
            expired: wild_u64(rng),
        }),
        _ => Message::Busy(Busy {
            uav: id(rng),
            packet_id: wild_u64(rng),
            worker: id(rng),
            queue_depth: wild_u32(rng),
            at_ms: wild_u64(rng),
        }),
    }
}

/// Encoded bytes from mutated seeds, fully random bytes, random bodies behind a valid version
/// and variant tag, and seeds under another envelope version.
pub fn envelope_input(rng: &mut Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    match rng.below(100) {
        0..=79 => {
            let seed = rng.pick(seeds);
            mutate(rng, seed, seeds, 0)
        }
        80..=87 => {
            let n = rng.size(512);
            rng.bytes(n)
        }
        88..=95 => {
            let n = rng.size(512);
            let mut b = vec![avery_protocol::VERSION as u8, rng.below(8) as u8];
            b.extend(rng.bytes(n));
            b
        }
        _ => {
            let mut b = rng.pick(seeds).clone();
            let versions: [&[u8]; 6] = [
                &[0x00],
                &[0x05],
                &[0x07],
                &[0x86, 0x00],
                &[0xff, 0xff, 0x03],
                &[0xff, 0xff, 0xff],
            ];
            let version = *rng.pick(&versions);
            b.splice(0..1, version.iter().copied());
            b
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Targets.

/// `decode` on inputs built from the encodings of `seeds`.
pub fn envelope(n: u64, rng: &mut Rng, seeds: &[Message]) -> Tally {
    let seeds: Vec<Vec<u8>> = seeds
        .iter()
        .map(|m| encode(m).expect("seeds encode"))
        .collect();
    run(
        "envelope: decode(mutated seeds)",
        n,
        rng,
        |r| envelope_input(r, &seeds),
        |b| decode_checked(b),
        |b| hex(b),
    )
}

/// `decode` on the encodings of structure-generated messages (every variant's validation).
pub fn messages(n: u64, rng: &mut Rng) -> Tally {
    let latents = latent_seeds(rng);
    run(
        "messages: decode(generated)",
        n,
        rng,
        |r| {
            let m = wild_message(r, &latents);
            encode(&m).unwrap_or_else(|_| {
                encode(&Message::Busy(Busy {
                    uav: "u".into(),
                    packet_id: 0,
                    worker: "w".into(),
                    queue_depth: 0,
                    at_ms: 0,
                }))
                .unwrap()
            })
        },
        |b| decode_checked(b),
        |b| hex(b),
    )
}

/// A coded latent and the bound it is decoded under.
#[derive(Debug)]
pub struct LatentInput {
    coded: Vec<u8>,
    limit: usize,
}

/// `InsightPacket::latent_bytes_within` (and `latent_bytes`, one input in 64) on mutated coded
/// latents; an accepted latent is within its bound, starts `QP`, and codes back to itself.
pub fn latent(n: u64, rng: &mut Rng) -> Tally {
    let seeds = latent_seeds(rng);
    let coded: Vec<Vec<u8>> = seeds.iter().map(|(c, _)| c.clone()).collect();
    let template = match seed_messages(rng)
        .into_iter()
        .find(|m| matches!(m, Message::Insight(_)))
    {
        Some(Message::Insight(p)) => p,
        _ => unreachable!("the seeds hold an Insight packet"),
    };
    run(
        "latent: latent_bytes_within",
        n,
        rng,
        |r| {
            let (seed, raw_len) = r.pick(&seeds);
            let coded_input = match r.below(20) {
                0 => {
                    let mut b = b"QR".to_vec();
                    b.extend(r.bytes(13));
                    let n = r.size(512);
                    b.extend(r.bytes(n));
                    b
                }
                1 => seed.clone(),
                _ => {
                    let mut b = mutate(r, seed, &coded, 0);
                    // Half the time keep the body whole 32-bit words, as the decoder wants, so the
                    // input gets past the length check to the range coder.
                    if r.one_in(2) && b.len() >= 15 {
                        let fix = (b.len() + 4 - seed.len() % 4) % 4;
                        b.truncate(b.len() - fix);
                    }
                    b
                }
            };
            let limit = match r.below(64) {
                0 => MAX_LATENT_BYTES,
                1..=20 => *raw_len,
                21..=25 => raw_len - 1,
                26..=40 => 6272,
                41..=55 => 1 << 16,
                _ => 1 << 20,
            };
            LatentInput {
                coded: coded_input,
                limit,
            }
        },
        |input| {
            let packet = InsightPacket {
                latent_coded: input.coded.clone(),
                ..template.clone()
            };
            let decoded = if input.limit == MAX_LATENT_BYTES {
                packet.latent_bytes()
            } else {
                packet.latent_bytes_within(input.limit)
            };
            match decoded {
                Ok(raw) => {
                    assert!(
                        raw.len() <= input.limit,
                        "{} raw bytes under a limit of {}",
                        raw.len(),
                        input.limit
                    );
                    assert_eq!(&raw[..2], b"QP");
                    let again = InsightPacket::compress_latent(&raw)
                        .expect("an accepted latent codes again");
                    let back = InsightPacket {
                        latent_coded: again,
                        ..template.clone()
                    }
                    .latent_bytes()
                    .expect("and decodes");
                    assert!(back == raw, "a decoded latent codes back to itself");
                    Ok("latent")
                }
                Err(Error::Compression(m)) if m.contains("checksum") => {
                    Err("Compression: checksum")
                }
                Err(Error::Compression(m)) if m.contains("left over") => {
                    Err("Compression: bytes left over")
                }
                Err(Error::Compression(m)) if m.contains("header") => Err("Compression: header"),
                Err(e) => Err(error_kind(&e)),
            }
        },
        |i| format!("limit {} coded {}", i.limit, hex(&i.coded)),
    )
}

/// A zstd frame and the size it is decompressed to (exactly, or at most).
#[derive(Debug)]
pub struct ZstdInput {
    frame: Vec<u8>,
    size: usize,
    exact: bool,
}

/// `decompress_exact` and `decompress_bounded` on mutated frames (and a 40 MiB bomb) under
/// bounds near the true size, far under it and up to `MAX_LATENT_BYTES`.
pub fn zstd(n: u64, rng: &mut Rng) -> Tally {
    let mut seeds: Vec<(Vec<u8>, usize)> = Vec::new();
    for _ in 0..24 {
        let len = rng.size(1 << 17);
        let data = match rng.below(3) {
            0 => vec![0u8; len],
            1 => rng.bytes(len),
            _ => (0..len).map(|i| (i % 7) as u8 * 31).collect(),
        };
        let level = *rng.pick(&[1, 3, 9, 19]);
        seeds.push((zstd::bulk::compress(&data, level).unwrap(), len));
    }
    seeds.push((
        zstd::bulk::compress(&vec![0u8; 40 << 20], 3).unwrap(),
        40 << 20,
    ));
    let frames: Vec<Vec<u8>> = seeds.iter().map(|(f, _)| f.clone()).collect();
    run(
        "zstd: decompress_exact/_bounded",
        n,
        rng,
        |r| {
            let (seed, len) = r.pick(&seeds);
            let frame = match r.below(10) {
                0 => seed.clone(),
                1 => {
                    let n = r.size(256);
                    r.bytes(n)
                }
                _ => mutate(r, seed, &frames, 0),
            };
            let size = match r.below(32) {
                0 => MAX_LATENT_BYTES,
                1..=12 => *len,
                13..=16 => len.saturating_sub(1),
                17..=20 => len + 1,
                21..=22 => 0,
                _ => r.size(1 << 20),
            };
            ZstdInput {
                frame,
                size,
                exact: r.one_in(2),
            }
        },
        |i| {
            if i.exact {
                match decompress_exact(&i.frame, i.size) {
                    Ok(v) => {
                        assert_eq!(v.len(), i.size);
                        Ok("exact")
                    }
                    Err(e) => Err(error_kind(&e)),
                }
            } else {
                match decompress_bounded(&i.frame, i.size) {
                    Ok(v) => {
                        assert!(
                            v.len() <= i.size,
                            "{} bytes over a bound of {}",
                            v.len(),
                            i.size
                        );
                        Ok("bounded")
                    }
                    Err(e) => Err(error_kind(&e)),
                }
            }
        },
        |i| {
            format!(
                "{} {} frame {}",
                if i.exact { "exact" } else { "bounded" },
                i.size,
                hex(&i.frame)
            )
        },
    )
}

/// `MaskRle::decode`; an accepted mask has `width * height` pixels of 0 or 1 and encodes back.
pub fn mask_rle(n: u64, rng: &mut Rng) -> Tally {
    run(
        "MaskRle::decode",
        n,
        rng,
        wild_mask,
        |m| match m.decode() {
            Ok(pixels) => {
                assert_eq!(pixels.len(), m.width as usize * m.height as usize);
                assert!(pixels.iter().all(|&p| p <= 1));
                let again = MaskRle::encode(m.width, m.height, &pixels).expect("encodes again");
                assert!(again.decode().expect("decodes again") == pixels);
                Ok("mask")
            }
            Err(e) => Err(error_kind(&e)),
        },
        |m| format!("{m:?}").chars().take(4096).collect(),
    )
}

/// `Q8Rows::decode` (what a worker runs on every packet's features); an accepted tensor has the
/// elements its shape says, and `check` accepted it too.
pub fn q8rows(n: u64, rng: &mut Rng) -> Tally {
    run(
        "Q8Rows::decode",
        n,
        rng,
        |r| {
            let mut q = wild_q8(r);
            if r.one_in(3) {
                q.codes_zstd = mutate(r, &q.codes_zstd, &[], 0);
            }
            q
        },
        |q| match q.decode() {
            Ok(v) => {
                assert!(q.check().is_ok());
                assert_eq!(
                    v.len() as u64,
                    q.shape.iter().map(|&d| d as u64).product::<u64>()
                );
                assert!(v.len() <= MAX_TENSOR_ELEMENTS);
                Ok(if v.iter().all(|x| x.is_finite()) {
                    "finite"
                } else {
                    "not finite"
                })
            }
            Err(e) => Err(error_kind(&e)),
        },
        |q| format!("{q:?}").chars().take(4096).collect(),
    )
}

/// `F16Tensor::decode` (no message carries one today; decoded as if one did).
pub fn f16(n: u64, rng: &mut Rng) -> Tally {
    run(
        "F16Tensor::decode",
        n,
        rng,
        |r| {
            let mut t = if r.one_in(2) {
                let shape: Vec<usize> = (0..1 + r.below(3)).map(|_| r.size(40)).collect();
                let values: Vec<f32> = (0..shape.iter().product())
                    .map(|_| r.f32_in(-100.0, 100.0))
                    .collect();
                F16Tensor::encode(&shape, &values).unwrap()
            } else {
                let n = r.size(4096);
                F16Tensor {
                    shape: (0..r.below(4)).map(|_| wild_u32(r)).collect(),
                    zstd: zstd::bulk::compress(&r.bytes(n), 1).unwrap(),
                }
            };
            match r.below(4) {
                0 => t.zstd = mutate(r, &t.zstd, &[], 0),
                1 => t.shape.push(wild_u32(r)),
                2 => {
                    if let Some(d) = t.shape.first_mut() {
                        *d = wild_u32(r);
                    }
                }
                _ => {}
            }
            t
        },
        |t| match t.decode() {
            Ok(v) => {
                assert_eq!(Ok(v.len()), t.len());
                Ok("f16")
            }
            Err(e) => Err(error_kind(&e)),
        },
        |t| format!("{t:?}").chars().take(4096).collect(),
    )
}

/// A key expression a peer put or declared on: an answer, liveliness or work key, mutated.
fn key_input(rng: &mut Rng) -> String {
    let seeds = [
        keys::answer("uav-1", "i-1", "w-1"),
        keys::alive_worker("w-2"),
        keys::alive_uav("uav-3"),
        keys::alive_dashboard("dashboard"),
        keys::insight_work("uav-1", "w-1"),
        keys::telemetry("uav-2"),
        "group:north".to_string(),
        "uav:uav-1".to_string(),
        "fleet".to_string(),
    ];
    let seed = rng.pick(&seeds).clone().into_bytes();
    let bytes = if rng.one_in(8) {
        let n = rng.size(128);
        rng.bytes(n)
    } else {
        let others: Vec<Vec<u8>> = seeds.iter().map(|s| s.clone().into_bytes()).collect();
        mutate(rng, &seed, &others, 0)
    };
    String::from_utf8_lossy(&bytes).into_owned()
}

/// The parsers of keys and targets (`keys::answer_worker`, `keys::id_after`, `Target::parse`):
/// what they accept is a valid id, the key's last chunk, and a target that prints back to itself.
pub fn keys_and_targets(n: u64, rng: &mut Rng) -> Tally {
    run(
        "keys: ids, answer keys, targets",
        n,
        rng,
        key_input,
        |k| {
            let mut accepted = None;
            if let Some(w) = keys::answer_worker(k) {
                assert!(
                    keys::check_id("worker", &w).is_ok() && k.ends_with(&format!("/{w}")),
                    "answer_worker({k:?}) = {w:?}"
                );
                accepted = Some("answer key");
            }
            for prefix in [
                "avery/v1/alive/worker",
                "avery/v1/alive/uav",
                "avery/v1/alive/dashboard",
                "avery/v1/uav",
            ] {
                if let Some(id) = keys::id_after(k, prefix) {
                    assert!(
                        keys::check_id("id", &id).is_ok()
                            && k.starts_with(&format!("{prefix}/{id}")),
                        "id_after({k:?}, {prefix:?}) = {id:?}"
                    );
                    accepted = accepted.or(Some("id"));
                }
            }
            if let Ok(t) = Target::parse(k) {
                assert_eq!(
                    Target::parse(&t.to_string()).as_ref(),
                    Ok(&t),
                    "a target prints back to itself"
                );
                accepted = accepted.or(Some("target"));
            }
            accepted.ok_or("refused")
        },
        |k| format!("{k:?}"),
    )
}
