//! The MAVLink reader against a fake autopilot on loopback: the messages an autopilot sends,
//! through the MAVLink crate's own encoder.

use std::time::{Duration, Instant};

use avery_flight::autopilot::{Autopilot, Listen};
use avery_flight::Pose;
use mavlink::dialects::common::{
    MavBatteryFunction, MavBatteryType, MavMessage, BATTERY_STATUS_DATA, GLOBAL_POSITION_INT_DATA,
};
use mavlink::{MavConnection, MavHeader};

fn position(lat: f64, lon: f64, rel_alt_m: f32, hdg_deg: Option<f32>) -> MavMessage {
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: 1000,
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: 120_000,
        relative_alt: (rel_alt_m * 1000.0) as i32,
        vx: 0,
        vy: 0,
        vz: 0,
        hdg: hdg_deg.map_or(u16::MAX, |h| (h * 100.0).round() as u16),
    })
}

fn battery(percent: i8, cells_mv: &[u16]) -> MavMessage {
    let mut voltages = [u16::MAX; 10];
    voltages[..cells_mv.len()].copy_from_slice(cells_mv);
    MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
        voltages,
        battery_remaining: percent,
        battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
        mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
        ..Default::default()
    })
}

fn header(system: u32) -> MavHeader {
    MavHeader {
        system_id: system,
        component_id: 1,
        sequence: 0,
    }
}

/// Sends `messages` every 50 ms until `done(pose)` holds (at most 5 s).
fn until(
    ap: &Autopilot,
    to: &mavlink::Connection<MavMessage>,
    messages: &[(u32, MavMessage)],
    done: impl Fn(&Pose) -> bool,
) -> Pose {
    let start = Instant::now();
    loop {
        for (system, m) in messages {
            to.send(&header(*system), m).unwrap();
        }
        let pose = ap.pose();
        if done(&pose) {
            return pose;
        }
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "no pose: {pose:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn check_reads_position_and_battery(scheme_in: &str, scheme_out: &str) {
    let ap = Autopilot::connect(&format!("{scheme_in}:127.0.0.1:0"), Listen::Loopback).unwrap();
    let port = ap.local_addr().unwrap().port();
    let to = mavlink::connect::<MavMessage>(&format!("{scheme_out}:127.0.0.1:{port}")).unwrap();
    assert_eq!(ap.pose(), Pose::default(), "a pose before any message");
    let pose = until(
        &ap,
        &to,
        &[
            (1, position(29.7604, -95.3698, 61.5, Some(271.25))),
            (1, battery(57, &[3900, 3910, 3920, 3930])),
        ],
        |p| p.position.is_some() && p.battery_percent.is_some(),
    );
    let p = pose.position.unwrap();
    assert!(
        (p.lat_deg - 29.7604).abs() < 1e-7 && (p.lon_deg + 95.3698).abs() < 1e-7,
        "{p:?}"
    );
    assert!(
        (p.alt_m - 61.5).abs() < 1e-3,
        "relative altitude {}",
        p.alt_m
    );
    assert!((pose.heading_deg.unwrap() - 271.25).abs() < 0.01);
    assert_eq!(pose.battery_percent, Some(57.0));
    assert!(
        (pose.battery_v.unwrap() - 15.66).abs() < 1e-3,
        "{:?}",
        pose.battery_v
    );

    // Another system on the same link (a second vehicle, a ground station) moves nothing.
    for _ in 0..5 {
        to.send(&header(2), &position(10.0, 10.0, 5.0, Some(0.0)))
            .unwrap();
    }
    // "Unknown" fields: no heading, no battery level, no cells.
    let pose = until(
        &ap,
        &to,
        &[
            (1, position(29.7605, -95.3699, 62.0, None)),
            (1, battery(-1, &[])),
        ],
        |p| {
            p.position
                .is_some_and(|q| (q.lat_deg - 29.7605).abs() < 1e-7)
                && p.battery_percent.is_none()
        },
    );
    assert_eq!(pose.heading_deg, None, "UINT16_MAX heading is unknown");
    assert_eq!(pose.battery_v, None);
    assert!(
        ap.stats()
            .ignored
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 5
    );
}

#[test]
fn reads_an_autopilot_over_udp() {
    check_reads_position_and_battery("udpin", "udpout");
}

#[test]
fn reads_an_autopilot_over_tcp() {
    check_reads_position_and_battery("tcpin", "tcpout");
}

#[test]
fn refuses_what_it_cannot_or_should_not_do() {
    let msg = |url: &str, listen| Autopilot::connect(url, listen).err().unwrap().to_string();
    let e = msg("udpin:0.0.0.0:14550", Listen::Loopback);
    assert!(
        e.contains("beyond loopback") && e.contains("--mavlink-insecure"),
        "{e}"
    );
    let e = msg("serial:/dev/ttyACM0:57600", Listen::Loopback);
    assert!(e.contains("not supported"), "{e}");
    let e = msg("127.0.0.1:14550", Listen::Loopback);
    assert!(e.contains("address") || e.contains("scheme"), "{e}");
    let e = msg("udpin:nowhere.invalid:14550", Listen::Loopback);
    assert!(e.contains("nowhere.invalid"), "{e}");
    // A port someone else holds is an error at start, not a silent retry.
    let held = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let e = msg(
        &format!("udpin:{}", held.local_addr().unwrap()),
        Listen::Loopback,
    );
    assert!(e.contains("cannot listen"), "{e}");
    // Allowed when asked for (and stopped at once on drop).
    let ap = Autopilot::connect("udpin:0.0.0.0:0", Listen::Anywhere).unwrap();
    let t = Instant::now();
    drop(ap);
    assert!(t.elapsed() < Duration::from_secs(2));
}
