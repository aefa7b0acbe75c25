//! Round trips of every message, and strict refusal of malformed input.

use avery_protocol::*;

fn features() -> ContextFeatures {
    let tokens: Vec<f32> = (0..65 * 64).map(|i| (i as f32 * 0.01).sin()).collect();
    ContextFeatures {
        pooled: Q8Rows::encode(&[64], &tokens[..64]).unwrap(),
        tokens: Q8Rows::encode(&[65, 64], &tokens).unwrap(),
    }
}

fn intent() -> Intent {
    Intent {
        id: "i-1".into(),
        target: Target::parse("group:north").unwrap(),
        prompt: "highlight the people on the grey roof".into(),
        level: Level::Insight,
        goal: Goal::PrioritizeAccuracy,
        min_rate_pps: 0.5,
        min_fidelity: Some(0.7),
        issued_at_ms: 1,
        duration_s: Some(30.0),
        operator: "op-1".into(),
    }
}

/// A latent in the model's raw `QP` layout (`avery_model::QuantizedLatent::to_bytes`): `code(p, ch)`
/// at position `p`, channel `ch`.
fn raw_latent(
    c: usize,
    h: usize,
    w: usize,
    scales: &[f32],
    zero_points: &[u8],
    code: impl Fn(usize, usize) -> u8,
) -> Vec<u8> {
    let mut raw = b"QP".to_vec();
    for d in [c, h, w] {
        raw.extend_from_slice(&(d as u16).to_le_bytes());
    }
    for ch in 0..c {
        raw.extend_from_slice(&scales[ch % scales.len()].to_le_bytes());
    }
    raw.extend_from_slice(zero_points);
    raw.extend(
        (0..h * w)
            .flat_map(|p| (0..c).map(move |ch| (p, ch)))
            .map(|(p, ch)| code(p, ch)),
    );
    raw
}

/// avery-tiny's High Accuracy shape (24 x 16 x 16, 6272 bytes raw), each channel a smooth field
/// around its zero point as a bottleneck's are.
fn tiny_latent() -> Vec<u8> {
    let smooth = |p: usize, ch: usize| {
        let (y, x) = ((p / 16) as f32, (p % 16) as f32);
        (12.0 + 6.0 * (x / 4.0 + ch as f32).sin() * (y / 5.0).cos()).round() as u8
    };
    raw_latent(24, 16, 16, &[0.25], &[12; 24], smooth)
}

fn insight() -> InsightPacket {
    let q8 = tiny_latent();
    InsightPacket {
        uav: "uav-1".into(),
        frame_id: 7,
        captured_at_ms: 2,
        intent_id: "i-1".into(),
        prompt: "highlight the people".into(),
        tier: "high_accuracy".into(),
        split_block: 1,
        latent_coded: InsightPacket::compress_latent(&q8).unwrap(),
        features: features(),
        preview_jpeg: Some(vec![0xff; 100]),
        edge_ms: 3.5,
        packet_id: 7,
        deadline_ms: None,
        position: Some(GeoPoint {
            lat_deg: -33.9,
            lon_deg: 151.2,
            alt_m: 80.0,
        }),
    }
}

fn context() -> ContextPacket {
    ContextPacket {
        uav: "uav-1".into(),
        frame_id: 1,
        captured_at_ms: 5,
        intent_id: None,
        prompt: None,
        features: features(),
        preview_jpeg: None,
        edge_ms: 1.0,
        packet_id: 1,
        deadline_ms: Some(9),
        position: None,
    }
}

#[test]
fn every_message_round_trips() {
    let mask: Vec<u8> = (0..128 * 128).map(|i| ((i / 7) % 3 == 0) as u8).collect();
    let messages = vec![
        Message::Intent(intent()),
        Message::Context(context()),
        Message::Insight(insight()),
        Message::Answer(Answer {
            id: "a-1".into(),
            uav: "uav-1".into(),
            intent_id: "i-1".into(),
            frame_id: 7,
            worker: "w-1".into(),
            tier: Some("balanced".into()),
            body: AnswerBody::Mask {
                text: "Highlighted: people.".into(),
                mask: MaskRle::encode(128, 128, &mask).unwrap(),
            },
            captured_at_ms: 2,
            answered_at_ms: 9,
            server_ms: 12.0,
            preview_jpeg: Some(vec![1, 2, 3]),
            packet_id: 7,
            position: Some(GeoPoint {
                lat_deg: 29.7604,
                lon_deg: -95.3698,
                alt_m: 61.5,
            }),
        }),
        Message::Telemetry(Telemetry {
            uav: "uav-1".into(),
            group: "north".into(),
            at_ms: 3,
            bandwidth_mbps: 12.5,
            stream: Level::Insight,
            tier: Some("balanced".into()),
            no_feasible_tier: false,
            pps: 0.7,
            edge_ms: 9.0,
            queue_depth: 1,
            intent_id: Some("i-1".into()),
            link_mbps: Some(13.0),
            needed_mbps: None,
            workers: 2,
            unanswered: 1,
            redispatched: 0,
            refused: 3,
            busy_replies: 1,
            position: Some(GeoPoint {
                lat_deg: 29.7604,
                lon_deg: -95.3698,
                alt_m: 61.5,
            }),
            heading_deg: Some(271.0),
            battery_percent: Some(57.0),
            battery_v: Some(15.7),
        }),
        Message::Busy(Busy {
            uav: "uav-1".into(),
            packet_id: 7,
            worker: "w-1".into(),
            queue_depth: 32,
            at_ms: 5,
        }),
        Message::WorkerStatus(WorkerStatus {
            worker: "w-1".into(),
            at_ms: 4,
            processed: 10,
            malformed: 1,
            queue_depth: 0,
            busy: 0.25,
            server_ms: 31.0,
            busy_refusals: 2,
            expired: 1,
        }),
    ];
    for m in messages {
        let bytes = encode(&m).unwrap();
        assert_eq!(decode(&bytes).unwrap(), m);
    }
    let Message::Answer(a) = decode(
        &encode(&Message::Answer(Answer {
            id: "a".into(),
            uav: "u".into(),
            intent_id: "i".into(),
            frame_id: 0,
            worker: "w".into(),
            tier: None,
            body: AnswerBody::Mask {
                text: String::new(),
                mask: MaskRle::encode(128, 128, &mask).unwrap(),
            },
            captured_at_ms: 0,
            answered_at_ms: 0,
            server_ms: 0.0,
            preview_jpeg: None,
            packet_id: 0,
            position: None,
        }))
        .unwrap(),
    )
    .unwrap() else {
        panic!()
    };
    assert_eq!(answer_mask(&a).unwrap().unwrap(), mask);
}

#[test]
fn features_and_latents_survive() {
    let f = features();
    let back = f.tokens.decode().unwrap();
    assert_eq!(back.len(), 65 * 64);
    let values: Vec<f32> = (0..65 * 64).map(|i| (i as f32 * 0.01).sin()).collect();
    for (row, (got, want)) in back.chunks(64).zip(values.chunks(64)).enumerate() {
        let (lo, hi) = want
            .iter()
            .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        let half_step = (hi - lo) / 510.0;
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() <= half_step * 1.001 + 1e-7,
                "row {row}: {g} for {w}, half a step is {half_step}"
            );
        }
        assert!(
            got.contains(&lo) && got.iter().any(|g| (g - hi).abs() <= 1e-6),
            "row {row} keeps its extremes"
        );
    }
    // One byte per value: well under the two of f16.
    let f16 = F16Tensor::encode(&[65, 64], &values).unwrap();
    assert!(
        f.tokens.codes_zstd.len() + 8 * 65 < f16.zstd.len(),
        "{} + header against {}",
        f.tokens.codes_zstd.len(),
        f16.zstd.len()
    );
    let constant = Q8Rows::encode(&[2, 3], &[1.5; 6]).unwrap();
    assert_eq!(constant.decode().unwrap(), vec![1.5; 6]);
    let p = insight();
    assert_eq!(p.latent_bytes().unwrap(), tiny_latent());
}

#[test]
fn the_latent_coder_gives_back_every_byte() {
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    // Smooth planes like a bottleneck's, noise, one code everywhere, the extremes of the alphabet,
    // per-channel and shared scales, a single position and a single channel.
    let mut cases = vec![
        tiny_latent(),
        raw_latent(24, 16, 16, &[0.25], &[0; 24], |_, _| 0),
        raw_latent(3, 1, 1, &[1.0, 2.0, 3.0], &[0, 1, 255], |_, ch| {
            [7, 0, 255][ch]
        }),
        raw_latent(1, 5, 9, &[0.5], &[2], |p, _| (p % 3) as u8),
        raw_latent(5, 16, 16, &[0.1, 0.2], &[31, 30, 29, 28, 27], |p, ch| {
            (31 + (p / 16 + p % 16) % 7 - ch) as u8
        }),
    ];
    for _ in 0..40 {
        let (c, h, w) = (
            1 + next() as usize % 12,
            1 + next() as usize % 20,
            1 + next() as usize % 20,
        );
        let levels = 2 + next() as usize % 255;
        let zero_points: Vec<u8> = (0..c).map(|_| (next() as usize % levels) as u8).collect();
        let noise: Vec<u8> = (0..c * h * w)
            .map(|_| (next() as usize % levels) as u8)
            .collect();
        cases.push(raw_latent(c, h, w, &[0.3, 0.7], &zero_points, |p, ch| {
            noise[p * c + ch]
        }));
    }
    for raw in &cases {
        let coded = InsightPacket::compress_latent(raw).unwrap();
        let p = InsightPacket {
            latent_coded: coded,
            ..insight()
        };
        assert_eq!(&p.latent_bytes().unwrap(), raw);
    }
    // A smooth latent takes a fraction of its raw bytes; noise over 256 codes about all of them.
    let smooth = InsightPacket::compress_latent(&cases[0]).unwrap().len();
    assert!(
        smooth * 4 < cases[0].len(),
        "{smooth} B of {}",
        cases[0].len()
    );
}

#[test]
fn a_damaged_latent_is_an_error_never_a_wrong_latent() {
    let raw = tiny_latent();
    let coded = InsightPacket::compress_latent(&raw).unwrap();
    let latent = |bytes: Vec<u8>| {
        InsightPacket {
            latent_coded: bytes,
            ..insight()
        }
        .latent_bytes()
    };
    for n in 0..coded.len() {
        assert!(latent(coded[..n].to_vec()).is_err(), "prefix {n} decoded");
    }
    // The last word's low bits can be slack in the range coder: flipped, they may give back the
    // same latent, which is right too. Anything else is refused.
    let mut refused = 0;
    for i in 0..coded.len() {
        for bit in [0x01u8, 0x80] {
            let mut flipped = coded.clone();
            flipped[i] ^= bit;
            match latent(flipped) {
                Err(_) => refused += 1,
                Ok(back) => assert_eq!(
                    back, raw,
                    "byte {i} flipped by {bit:#x} decoded to another latent"
                ),
            }
        }
    }
    assert!(
        refused >= 2 * (coded.len() - 4),
        "{refused} of {} flips refused",
        2 * coded.len()
    );
    for tail in [&[0u8; 4][..], &[0xab; 4], &[1, 2, 3], &[0xff; 64]] {
        let mut longer = coded.clone();
        longer.extend_from_slice(tail);
        if let Ok(back) = latent(longer) {
            assert_eq!(back, raw, "{tail:?} appended decoded to another latent");
        }
    }
    // Only the raw layout is coded: version 3's zstd frames and channel-major bytes are not it.
    assert!(matches!(
        InsightPacket::compress_latent(&zstd::bulk::compress(&raw, 3).unwrap()),
        Err(Error::Shape(_))
    ));
    let mut channel_major = raw.clone();
    channel_major[..2].copy_from_slice(b"Q8");
    assert!(InsightPacket::compress_latent(&channel_major).is_err());
    assert!(InsightPacket::compress_latent(&raw[..raw.len() - 1]).is_err());
    assert!(InsightPacket::compress_latent(&raw_latent(0, 16, 16, &[1.0], &[], |_, _| 0)).is_err());
    // A header that claims more than the cap is refused before any work.
    let mut huge = coded.clone();
    huge[2..8].copy_from_slice(&[0xff; 6]);
    assert!(matches!(latent(huge), Err(Error::TooLarge { .. })));
    // And one that claims more than the reader's own bound (a worker's tier size).
    let p = InsightPacket {
        latent_coded: coded.clone(),
        ..insight()
    };
    assert!(
        matches!(p.latent_bytes_within(raw.len() - 1), Err(Error::TooLarge { limit, .. }) if limit == raw.len() - 1)
    );
    assert_eq!(p.latent_bytes_within(raw.len()).unwrap(), raw);
}

#[test]
fn garbage_truncation_and_wrong_versions_are_typed_errors() {
    let good = encode(&Message::Insight(insight())).unwrap();
    for n in 0..good.len().min(400) {
        assert!(decode(&good[..n]).is_err(), "prefix {n} decoded");
    }
    let mut rng = 0x1234_5678u64;
    for _ in 0..2000 {
        let len = (rng % 300) as usize;
        let bytes: Vec<u8> = (0..len)
            .map(|_| {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                rng as u8
            })
            .collect();
        let _ = decode(&bytes); // must not panic
    }
    // Every earlier version is refused by number: version 2's latent bytes were channel-major,
    // version 3's zstd-compressed, version 4's intents had no operator, version 5's packets no
    // packet id or deadline, version 6's no positions.
    assert_eq!(VERSION, 7);
    for old in [1u8, 2, 3, 4, 5, 6] {
        let mut earlier = good.clone();
        earlier[0] = old;
        assert!(
            matches!(decode(&earlier), Err(Error::Version { got, expected: 7 }) if got == old as u16)
        );
    }
    assert!(matches!(
        decode(&vec![0u8; MAX_MESSAGE_BYTES + 1]),
        Err(Error::TooLarge { .. })
    ));
}

fn stored_answer(position: Option<GeoPoint>) -> Answer {
    Answer {
        id: "a-9".into(),
        uav: "uav-2".into(),
        intent_id: "i-3".into(),
        frame_id: 11,
        worker: "w-2".into(),
        tier: None,
        body: AnswerBody::Text("Two people on the red roof.".into()),
        captured_at_ms: 1_700_000_000_000,
        answered_at_ms: 1_700_000_000_420,
        server_ms: 31.5,
        preview_jpeg: Some(vec![0xff, 0xd8, 0xff]),
        packet_id: 1_700_000_000_000_000_001,
        position,
    }
}

#[test]
fn a_store_reads_its_answers_of_version_6_and_7() {
    let here = GeoPoint {
        lat_deg: 29.7604,
        lon_deg: -95.3698,
        alt_m: 61.5,
    };
    let now = encode(&Message::Answer(stored_answer(Some(here)))).unwrap();
    assert_eq!(
        decode_stored_answer(&now).unwrap(),
        stored_answer(Some(here))
    );
    // Version 6 laid an answer out as version 7 does, less the position at its end: the
    // same bytes with the old version number and without the final `None` tag.
    let without = encode(&Message::Answer(stored_answer(None))).unwrap();
    assert_eq!((without[0], *without.last().unwrap()), (7, 0));
    let mut v6 = without[..without.len() - 1].to_vec();
    v6[0] = 6;
    assert!(
        matches!(decode(&v6), Err(Error::Version { got: 6, .. })),
        "the wire stays strict"
    );
    assert_eq!(decode_stored_answer(&v6).unwrap(), stored_answer(None));
    // Not an answer, too old, or damaged: an error, never a wrong answer.
    let mut v6_intent = encode(&Message::Intent(intent())).unwrap();
    v6_intent[0] = 6;
    assert!(decode_stored_answer(&v6_intent).is_err());
    assert!(decode_stored_answer(&encode(&Message::Intent(intent())).unwrap()).is_err());
    let mut v5 = v6.clone();
    v5[0] = 5;
    assert!(matches!(
        decode_stored_answer(&v5),
        Err(Error::Version { got: 5, .. })
    ));
    for n in 0..v6.len() {
        assert!(decode_stored_answer(&v6[..n]).is_err(), "prefix {n} read");
    }
}

#[test]
fn positions_off_the_globe_are_refused() {
    let bad = [
        (91.0, 0.0, 0.0),
        (-90.5, 0.0, 0.0),
        (0.0, 180.5, 0.0),
        (f64::NAN, 0.0, 0.0),
        (0.0, f64::INFINITY, 0.0),
        (0.0, 0.0, f32::NAN),
        (0.0, 0.0, 2.0e5),
    ];
    for (lat, lon, alt) in bad {
        let p = GeoPoint {
            lat_deg: lat,
            lon_deg: lon,
            alt_m: alt,
        };
        let insight = InsightPacket {
            position: Some(p),
            ..insight()
        };
        let e = decode(&encode(&Message::Insight(insight)).unwrap()).unwrap_err();
        assert!(matches!(e, Error::Content(_)), "{lat},{lon},{alt}: {e}");
        let answer = stored_answer(Some(p));
        assert!(decode(&encode(&Message::Answer(answer)).unwrap()).is_err());
    }
    let mut t = match decode(&encode(&Message::Telemetry(telemetry())).unwrap()).unwrap() {
        Message::Telemetry(t) => t,
        _ => unreachable!(),
    };
    for (heading, battery, volts) in [
        (360.5, 50.0, 15.0),
        (90.0, 101.0, 15.0),
        (90.0, 50.0, -1.0),
        (f32::NAN, 50.0, 15.0),
    ] {
        t.heading_deg = Some(heading);
        t.battery_percent = Some(battery);
        t.battery_v = Some(volts);
        let e = decode(&encode(&Message::Telemetry(t.clone())).unwrap()).unwrap_err();
        assert!(
            matches!(e, Error::Content(_)),
            "{heading} {battery} {volts}: {e}"
        );
    }
    // The edges themselves are on the globe.
    t.position = Some(GeoPoint {
        lat_deg: -90.0,
        lon_deg: 180.0,
        alt_m: -10.0,
    });
    t.heading_deg = Some(0.0);
    t.battery_percent = Some(100.0);
    t.battery_v = None;
    assert!(decode(&encode(&Message::Telemetry(t)).unwrap()).is_ok());
}

fn telemetry() -> Telemetry {
    Telemetry {
        uav: "uav-1".into(),
        group: "north".into(),
        at_ms: 3,
        bandwidth_mbps: 12.5,
        stream: Level::Context,
        tier: None,
        no_feasible_tier: false,
        pps: 0.7,
        edge_ms: 9.0,
        queue_depth: 1,
        intent_id: None,
        link_mbps: None,
        needed_mbps: None,
        workers: 2,
        unanswered: 1,
        redispatched: 0,
        refused: 0,
        busy_replies: 0,
        position: None,
        heading_deg: None,
        battery_percent: None,
        battery_v: None,
    }
}

#[test]
fn a_zstd_bomb_is_refused_without_allocating_it() {
    let huge = vec![0u8; 64 << 20]; // compresses to a few KB
    let frame = zstd::bulk::compress(&huge, 19).unwrap();
    assert!(frame.len() < 1 << 20);
    let p = InsightPacket {
        latent_coded: frame.clone(),
        ..insight()
    };
    let bytes = encode(&Message::Insight(p)).unwrap();
    let Message::Insight(p) = decode(&bytes).unwrap() else {
        panic!()
    };
    assert!(matches!(p.latent_bytes(), Err(Error::Compression(_))));
    let t = F16Tensor {
        shape: vec![65, 64],
        zstd: frame.clone(),
    };
    assert!(t.decode().is_err());
    let t = F16Tensor {
        shape: vec![u32::MAX, u32::MAX],
        zstd: vec![],
    };
    assert!(matches!(t.decode(), Err(Error::TooLarge { .. })));
    let q = Q8Rows {
        shape: vec![65, 64],
        offsets: vec![0.0; 65],
        steps: vec![1.0; 65],
        codes_zstd: frame,
    };
    assert!(q.decode().is_err());
    let q = Q8Rows {
        shape: vec![u32::MAX, u32::MAX],
        offsets: vec![],
        steps: vec![],
        codes_zstd: vec![],
    };
    assert!(matches!(q.decode(), Err(Error::TooLarge { .. })));
}

#[test]
fn bad_content_is_refused() {
    let bad_id = Intent {
        id: "a/b".into(),
        ..intent()
    };
    assert!(matches!(
        decode(&encode(&Message::Intent(bad_id)).unwrap()),
        Err(Error::BadId { .. })
    ));
    let wildcard = Intent {
        target: Target::Uav("*".into()),
        ..intent()
    };
    assert!(decode(&encode(&Message::Intent(wildcard)).unwrap()).is_err());
    let empty = Intent {
        prompt: "  ".into(),
        ..intent()
    };
    assert!(matches!(
        decode(&encode(&Message::Intent(empty)).unwrap()),
        Err(Error::Content(_))
    ));
    let nan = Intent {
        min_rate_pps: f32::NAN,
        ..intent()
    };
    let nobody = Intent {
        operator: String::new(),
        ..intent()
    };
    assert!(
        matches!(
            decode(&encode(&Message::Intent(nobody)).unwrap()),
            Err(Error::BadId { .. })
        ),
        "an intent names its operator"
    );
    assert!(decode(&encode(&Message::Intent(nan)).unwrap()).is_err());
    let big_preview = InsightPacket {
        preview_jpeg: Some(vec![0; MAX_PREVIEW_BYTES + 1]),
        ..insight()
    };
    assert!(matches!(
        decode(&encode(&Message::Insight(big_preview)).unwrap()),
        Err(Error::TooLarge {
            what: "preview",
            ..
        })
    ));
    let bad_shape = InsightPacket {
        features: ContextFeatures {
            pooled: Q8Rows::encode(&[2, 2], &[0.0; 4]).unwrap(),
            ..features()
        },
        ..insight()
    };
    assert!(matches!(
        decode(&encode(&Message::Insight(bad_shape)).unwrap()),
        Err(Error::Shape(_))
    ));
    let mut short = features();
    short.tokens.steps.pop();
    let bad_rows = InsightPacket {
        features: short,
        ..insight()
    };
    assert!(matches!(
        decode(&encode(&Message::Insight(bad_rows)).unwrap()),
        Err(Error::Shape(_))
    ));
    let mut nan = features();
    nan.tokens.offsets[3] = f32::NAN;
    assert!(matches!(
        decode(
            &encode(&Message::Insight(InsightPacket {
                features: nan,
                ..insight()
            }))
            .unwrap()
        ),
        Err(Error::Content(_))
    ));
    let mut negative = features();
    negative.pooled.steps[0] = -1.0;
    assert!(matches!(
        decode(
            &encode(&Message::Context(ContextPacket {
                features: negative,
                ..context()
            }))
            .unwrap()
        ),
        Err(Error::Content(_))
    ));
    // Finite parameters whose top code overflows (the fuzz run found these).
    let mut overflow = features();
    overflow.pooled.offsets[0] = f32::MAX;
    overflow.pooled.steps[0] = f32::MAX / 100.0;
    assert!(matches!(
        decode(
            &encode(&Message::Context(ContextPacket {
                features: overflow,
                ..context()
            }))
            .unwrap()
        ),
        Err(Error::Content(_))
    ));
    assert!(Q8Rows::encode(&[3], &[1.0, 2.0]).is_err());
    assert!(Q8Rows::encode(&[2], &[1.0, f32::INFINITY]).is_err());
    let runs = MaskRle {
        width: 4,
        height: 4,
        runs: vec![3, 3],
    };
    assert!(runs.decode().is_err());
    assert!(F16Tensor::encode(&[3], &[1.0, 2.0]).is_err());
}

#[test]
fn targets_and_keys() {
    assert_eq!(
        Target::parse("fleet").unwrap().key(),
        "avery/v1/intent/fleet"
    );
    assert_eq!(
        Target::parse("group:north").unwrap().key(),
        "avery/v1/intent/group/north"
    );
    assert_eq!(
        Target::parse("uav:uav-3").unwrap().key(),
        "avery/v1/intent/uav/uav-3"
    );
    for bad in ["", "fleet:x", "uav:", "group:a/b", "drone:1", "uav:**"] {
        assert!(Target::parse(bad).is_err(), "{bad:?}");
    }
    assert_eq!(
        Target::parse("group:north").unwrap().to_string(),
        "group:north"
    );
    assert_eq!(
        keys::intent_subscriptions("uav-1", "north"),
        [
            "avery/v1/intent/fleet".to_string(),
            "avery/v1/intent/group/north".into(),
            "avery/v1/intent/uav/uav-1".into()
        ]
    );
    assert_eq!(
        keys::id_after("avery/v1/alive/worker/w-2", "avery/v1/alive/worker").as_deref(),
        Some("w-2")
    );
    assert_eq!(
        keys::id_after("avery/v1/uav/u-1/insight", "avery/v1/uav").as_deref(),
        Some("u-1")
    );
    assert_eq!(keys::id_after("elsewhere/x", "avery/v1/uav"), None);
    // Each parser reads back what its builder spells, and nothing else.
    assert_eq!(
        keys::uav_of(&keys::telemetry("u-1")).as_deref(),
        Some("u-1")
    );
    assert_eq!(
        keys::uav_of(&keys::insight_work("u-1", "w-1")).as_deref(),
        Some("u-1")
    );
    assert_eq!(
        keys::worker_of(&keys::worker_status("w-2")).as_deref(),
        Some("w-2")
    );
    assert_eq!(
        keys::alive_uav_id(&keys::alive_uav("u-3")).as_deref(),
        Some("u-3")
    );
    assert_eq!(
        keys::alive_worker_id(&keys::alive_worker("w-3")).as_deref(),
        Some("w-3")
    );
    assert_eq!(
        keys::alive_dashboard_id(&keys::alive_dashboard("d-1")).as_deref(),
        Some("d-1")
    );
    assert_eq!(keys::alive_worker_id(&keys::alive_uav("u-3")), None);
    assert_eq!(keys::uav_of(&keys::worker_status("w-2")), None);
    assert_eq!(keys::uav_of("avery/v1/uav/*/telemetry"), None);
    // An answer's key names its author last; nothing else is an answer key.
    assert_eq!(
        keys::answer("uav-1", "i-1", "w-2"),
        "avery/v1/answer/uav-1/i-1/w-2"
    );
    assert_eq!(
        keys::answer_worker(&keys::answer("uav-1", "i-1", "w-2")).as_deref(),
        Some("w-2")
    );
    assert_eq!(keys::answer_worker("avery/v1/answer/uav-1/i-1"), None);
    assert_eq!(keys::answer_worker("avery/v1/answer/uav-1/i-1/w-2/x"), None);
    assert_eq!(keys::answer_worker("avery/v1/answer/uav-1/i-1/*"), None);
}

#[test]
fn mask_rle_edge_cases() {
    for mask in [
        vec![0u8; 16],
        vec![1u8; 16],
        {
            let mut m = vec![0u8; 16];
            m[15] = 1;
            m
        },
        {
            let mut m = vec![1u8; 16];
            m[0] = 0;
            m
        },
    ] {
        let r = MaskRle::encode(4, 4, &mask).unwrap();
        assert_eq!(r.decode().unwrap(), mask);
    }
    assert!(MaskRle::encode(4, 4, &[0; 15]).is_err());
}
