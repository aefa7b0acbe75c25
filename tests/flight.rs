//! Where the drones are, end to end: a drone flying its survey cell and a drone reading a
//! (fake) autopilot over MAVLink stamp their telemetry and every frame they send, and the
//! answers come back pinned where their frames were taken.

use std::time::Duration;

use avery_agent::flight::autopilot::Listen;
use avery_agent::flight::{local, FlightPlan, Survey, SurveyArea};
use avery_e2e::{
    drone, init_logs, intent, lut, model, put_intent, serial, wait_until, Mesh, Observer,
};
use avery_protocol::{GeoPoint, Level, Target};
use mavlink::dialects::common::{MavMessage, BATTERY_STATUS_DATA, GLOBAL_POSITION_INT_DATA};
use mavlink::{MavConnection, MavHeader};

const T: Duration = Duration::from_secs(60);

fn alive(obs: &Observer, n: usize) -> bool {
    wait_until(T, || {
        obs.session()
            .alive_now("avery/v1/alive/**")
            .is_ok_and(|up| up.len() >= n)
    })
}

#[test]
fn a_surveying_drone_moves_over_its_cell_and_its_answers_are_pinned_on_its_path() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let area = SurveyArea::DEFAULT;
    let mut cfg = drone("uav-s", "north", 16.0);
    cfg.flight = FlightPlan::Survey(Survey::new(area, 2, 4).unwrap());
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let agent = avery_agent::spawn(cfg, mesh.client_as("uav-s"), model(), lut()).unwrap();
    assert!(alive(&obs, 2));
    put_intent(
        obs.session(),
        &intent(
            "q-s",
            Target::Uav("uav-s".into()),
            "How many boats are there?",
            Level::Context,
        ),
    );
    assert!(wait_until(T, || obs
        .answers()
        .iter()
        .any(|a| a.intent_id == "q-s")));
    assert!(wait_until(T, || obs.telemetry.lock().unwrap().len() >= 3));
    let seen = obs.telemetry.lock().unwrap().clone();
    let points: Vec<GeoPoint> = seen.iter().filter_map(|t| t.position).collect();
    assert_eq!(points.len(), seen.len(), "every sample has a position");
    // Cell 2 of 4 is the north-west quarter (a 2 x 2 grid, row 0 in the south, column 0 in
    // the west).
    for p in &points {
        let (e, n) = local(area.centre, *p);
        assert!(
            (-1000.0..0.0).contains(&e) && (0.0..1000.0).contains(&n),
            "{e:.0},{n:.0}"
        );
    }
    let first = points[0];
    let last = *points.last().unwrap();
    let (de, dn) = local(first, last);
    assert!(de.hypot(dn) > 5.0, "it flies: {de:.1},{dn:.1} m");
    assert!(seen
        .iter()
        .all(|t| t.heading_deg.is_some() && t.battery_percent.is_some()));
    // The answer's pin is where the drone was at capture: within a second's flight of a sample.
    let answer = obs
        .answers()
        .into_iter()
        .find(|a| a.intent_id == "q-s")
        .unwrap();
    let pin = answer
        .position
        .expect("the answer carries its frame's position");
    let nearest = points
        .iter()
        .map(|p| {
            let (e, n) = local(*p, pin);
            e.hypot(n)
        })
        .fold(f64::INFINITY, f64::min);
    assert!(
        nearest < 60.0,
        "pinned {nearest:.0} m from every telemetry sample"
    );
    agent.stop();
    worker.stop();
}

fn header() -> MavHeader {
    MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    }
}

#[test]
fn a_drone_on_a_mavlink_autopilot_reports_the_autopilot_s_position_and_battery() {
    let _s = serial();
    init_logs();
    let port = {
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        probe.local_addr().unwrap().port()
    };
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let mut cfg = drone("uav-m", "north", 16.0);
    cfg.flight = FlightPlan::Mavlink {
        url: format!("udpin:127.0.0.1:{port}"),
        listen: Listen::Loopback,
    };
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let agent = avery_agent::spawn(cfg, mesh.client_as("uav-m"), model(), lut()).unwrap();
    assert!(alive(&obs, 2));
    // The autopilot's stream: position and battery a few times a second.
    let autopilot = mavlink::connect::<MavMessage>(&format!("udpout:127.0.0.1:{port}")).unwrap();
    let position = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: 5000,
        lat: 297_604_000,
        lon: -953_698_000,
        alt: 75_000,
        relative_alt: 48_500,
        vx: 0,
        vy: 0,
        vz: 0,
        hdg: 13_500,
    });
    let mut voltages = [u16::MAX; 10];
    voltages[..4].copy_from_slice(&[3950, 3950, 3950, 3950]);
    let battery = MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
        voltages,
        battery_remaining: 64,
        ..Default::default()
    });
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let _ = autopilot.send(&header(), &position);
                let _ = autopilot.send(&header(), &battery);
                std::thread::sleep(Duration::from_millis(200));
            }
        })
    };
    let reported = wait_until(T, || {
        obs.telemetry.lock().unwrap().iter().any(|t| {
            t.uav == "uav-m"
                && t.position.is_some_and(|p| {
                    (p.lat_deg - 29.7604).abs() < 1e-7
                        && (p.lon_deg + 95.3698).abs() < 1e-7
                        && (p.alt_m - 48.5).abs() < 1e-3
                })
                && t.heading_deg == Some(135.0)
                && t.battery_percent == Some(64.0)
                && t.battery_v.is_some_and(|v| (v - 15.8).abs() < 1e-3)
        })
    });
    assert!(
        reported,
        "telemetry: {:?}",
        obs.telemetry.lock().unwrap().last()
    );
    put_intent(
        obs.session(),
        &intent(
            "q-m",
            Target::Uav("uav-m".into()),
            "Is the bridge standing?",
            Level::Context,
        ),
    );
    assert!(wait_until(T, || obs
        .answers()
        .iter()
        .any(|a| a.intent_id == "q-m")));
    let a = obs
        .answers()
        .into_iter()
        .find(|a| a.intent_id == "q-m")
        .unwrap();
    let pin = a.position.expect("pinned");
    assert!((pin.lat_deg - 29.7604).abs() < 1e-7 && (pin.alt_m - 48.5).abs() < 1e-3);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    sender.join().unwrap();
    agent.stop();
    worker.stop();
}
