//! A real autopilot's position and battery, read from its MAVLink stream
//! (`GLOBAL_POSITION_INT` and `BATTERY_STATUS`) by a thread that keeps the newest of each.
//!
//! Connection strings are MAVLink's own: `udpin:HOST:PORT` (listen for the autopilot, the
//! usual companion-computer set-up), `udpout:HOST:PORT`, `tcpin:HOST:PORT`, `tcpout:HOST:PORT`.
//! MAVLink has no authentication here, so listening beyond loopback takes an explicit
//! [`Listen::Anywhere`] (the CLI's `--mavlink-insecure`, which warns).

use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ::mavlink::dialects::common::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
};
use ::mavlink::error::MessageReadError;
use ::mavlink::{Connectable, MavConnection, MavHeader, TcpConfig, UdpConfig, UdpMode};
use avery_protocol::GeoPoint;

use crate::{Error, Pose};

/// A reading older than this is dropped from the pose: a frozen position shown as live is
/// worse than none.
pub const STALE: Duration = Duration::from_secs(5);
/// How often the reader looks up from a quiet link (to stop, and to send its heartbeat).
const POLL: Duration = Duration::from_millis(200);
/// MAVLink system id of this companion computer (ground stations use 255).
const OUR_SYSTEM: u32 = 191;

/// Where a `*in:` connection may listen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Listen {
    /// Loopback only (the autopilot, or mavlink-router, on this machine).
    Loopback,
    /// Any address: MAVLink carries no authentication, so anyone on that network can feed
    /// the drone a position.
    Anywhere,
}

/// The newest readings, and where they came from.
#[derive(Debug, Default)]
struct Latest {
    /// The autopilot heard first: later messages from other systems are ignored.
    system: Option<u32>,
    position: Option<(GeoPoint, Option<f32>, Instant)>,
    battery: Option<(Option<f32>, Option<f32>, Instant)>,
}

/// Counters of the reader.
#[derive(Debug, Default)]
pub struct AutopilotStats {
    /// `GLOBAL_POSITION_INT` messages used.
    pub positions: AtomicU64,
    /// `BATTERY_STATUS` messages used.
    pub batteries: AtomicU64,
    /// Frames that did not parse (bad CRC, unknown message) or came from another system.
    pub ignored: AtomicU64,
}

/// A running reader of one autopilot.
pub struct Autopilot {
    url: String,
    latest: Arc<Mutex<Latest>>,
    stats: Arc<AutopilotStats>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    local: Option<SocketAddr>,
}

impl Autopilot {
    /// Starts reading `url`; fails at once on a malformed string, an unsupported scheme or a
    /// listen address that `listen` does not allow (the link itself may come up later).
    pub fn connect(url: &str, listen: Listen) -> Result<Self, Error> {
        let endpoint = Endpoint::parse(url, listen)?;
        let latest = Arc::new(Mutex::new(Latest::default()));
        let stats = Arc::new(AutopilotStats::default());
        let stop = Arc::new(AtomicBool::new(false));
        // Bind a listening socket now, so a busy port is an error at start, not a log line.
        let bound = endpoint.bind().map_err(|message| Error::Mavlink {
            url: url.to_string(),
            message,
        })?;
        let local = match &bound {
            Bound::Udp(s) => s.local_addr().ok(),
            Bound::Tcp(l) => l.local_addr().ok(),
            Bound::None => None,
        };
        let thread = {
            let (latest, stats, stop, url) =
                (latest.clone(), stats.clone(), stop.clone(), url.to_string());
            std::thread::Builder::new()
                .name("mavlink".into())
                .spawn(move || read_loop(&url, endpoint, bound, &latest, &stats, &stop))
                .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
        };
        Ok(Autopilot {
            url: url.to_string(),
            latest,
            stats,
            stop,
            thread: Some(thread),
            local,
        })
    }

    /// The connection string.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The reader's counters.
    pub fn stats(&self) -> &AutopilotStats {
        &self.stats
    }

    /// The newest pose; readings older than [`STALE`] read as unknown.
    pub fn pose(&self) -> Pose {
        let latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let fresh = |at: Instant| at.elapsed() <= STALE;
        let mut pose = Pose::default();
        if let Some((p, heading, at)) = latest.position {
            if fresh(at) {
                pose.position = Some(p);
                pose.heading_deg = heading;
            }
        }
        if let Some((percent, volts, at)) = latest.battery {
            if fresh(at) {
                pose.battery_percent = percent;
                pose.battery_v = volts;
            }
        }
        pose
    }

    /// The local address a `*in:` connection listens on (port 0 picks one).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local
    }
}

impl Drop for Autopilot {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A parsed connection string.
#[derive(Debug, Clone)]
enum Endpoint {
    UdpIn(SocketAddr),
    UdpOut(SocketAddr),
    TcpIn(SocketAddr),
    TcpOut(SocketAddr),
}

/// A socket bound at start (the `*in:` kinds).
enum Bound {
    Udp(UdpSocket),
    Tcp(TcpListener),
    None,
}

impl Endpoint {
    fn parse(url: &str, listen: Listen) -> Result<Self, Error> {
        let bad = |message: String| Error::Mavlink {
            url: url.to_string(),
            message,
        };
        let (scheme, address) = url
            .split_once(':')
            .ok_or_else(|| bad("not SCHEME:HOST:PORT (udpin, udpout, tcpin or tcpout)".into()))?;
        let make: fn(SocketAddr) -> Endpoint = match scheme {
            "udpin" => Endpoint::UdpIn,
            "udpout" => Endpoint::UdpOut,
            "tcpin" => Endpoint::TcpIn,
            "tcpout" => Endpoint::TcpOut,
            other => {
                return Err(bad(format!(
                    "scheme {other:?} is not supported (udpin, udpout, tcpin, tcpout; a serial \
                     autopilot goes through mavlink-router)"
                )))
            }
        };
        let addr = address
            .to_socket_addrs()
            .map_err(|e| bad(format!("address {address:?}: {e}")))?
            .next()
            .ok_or_else(|| bad(format!("address {address:?} resolves to nothing")))?;
        let endpoint = make(addr);
        if let Endpoint::UdpIn(a) | Endpoint::TcpIn(a) = endpoint {
            if !a.ip().is_loopback() && listen == Listen::Loopback {
                return Err(bad(format!(
                    "listening on {a} reaches beyond loopback, and MAVLink has no \
                     authentication: listen on 127.0.0.1, or pass --mavlink-insecure"
                )));
            }
        }
        Ok(endpoint)
    }

    fn bind(&self) -> Result<Bound, String> {
        match *self {
            Endpoint::UdpIn(a) => UdpSocket::bind(a)
                .map(Bound::Udp)
                .map_err(|e| format!("cannot listen on {a}: {e}")),
            Endpoint::TcpIn(a) => TcpListener::bind(a)
                .and_then(|l| l.set_nonblocking(true).map(|_| l))
                .map(Bound::Tcp)
                .map_err(|e| format!("cannot listen on {a}: {e}")),
            _ => Ok(Bound::None),
        }
    }
}

type Link = Box<dyn MavConnection<MavMessage> + Send + Sync>;

fn read_loop(
    url: &str,
    endpoint: Endpoint,
    mut bound: Bound,
    latest: &Mutex<Latest>,
    stats: &AutopilotStats,
    stop: &AtomicBool,
) {
    let mut warned = false;
    while !stop.load(Ordering::Relaxed) {
        let link = match open(&endpoint, &mut bound, stop) {
            Ok(Some(link)) => link,
            Ok(None) => return,
            Err(e) => {
                if !warned {
                    tracing::warn!("MAVLink {url}: {e}; retrying every second");
                    warned = true;
                }
                std::thread::sleep(Duration::from_secs(1));
                continue;
            }
        };
        tracing::info!("MAVLink {url}: connected");
        warned = false;
        let mut last_heartbeat: Option<Instant> = None;
        loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            // A heartbeat a second: a `udpout` autopilot learns where to send, and any
            // autopilot sees its companion computer.
            if last_heartbeat.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                let _ = link.send(&our_header(), &heartbeat());
                last_heartbeat = Some(Instant::now());
            }
            match link.recv() {
                Ok((header, message)) => use_message(header, message, latest, stats),
                Err(MessageReadError::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(MessageReadError::Io(e)) => {
                    tracing::warn!("MAVLink {url}: {e}; reconnecting");
                    break;
                }
                Err(MessageReadError::Parse(_)) => {
                    stats.ignored.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        if matches!(endpoint, Endpoint::UdpIn(_) | Endpoint::UdpOut(_)) {
            // A UDP socket does not "close"; an error on it is worth a pause, not a spin.
            std::thread::sleep(POLL);
        }
    }
}

/// Opens the link; `Ok(None)` when told to stop while waiting for a TCP peer.
fn open(endpoint: &Endpoint, bound: &mut Bound, stop: &AtomicBool) -> Result<Option<Link>, String> {
    let link: Link = match *endpoint {
        Endpoint::UdpIn(a) => {
            let socket = match std::mem::replace(bound, Bound::None) {
                Bound::Udp(s) => s,
                _ => UdpSocket::bind(a).map_err(|e| e.to_string())?,
            };
            udp_link(socket, UdpMode::Udpin)?
        }
        Endpoint::UdpOut(a) => {
            let any: SocketAddr = if a.is_ipv4() {
                ([0, 0, 0, 0], 0).into()
            } else {
                (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
            };
            let socket = UdpSocket::bind(any).map_err(|e| e.to_string())?;
            socket.connect(a).map_err(|e| e.to_string())?;
            udp_link(socket, UdpMode::Udpout)?
        }
        Endpoint::TcpIn(_) => {
            // Bound at start and kept: each reconnection accepts on the same listener.
            let Bound::Tcp(listener) = bound else {
                return Err("the TCP listener is gone".into());
            };
            let stream = loop {
                if stop.load(Ordering::Relaxed) {
                    return Ok(None);
                }
                match listener.accept() {
                    Ok((s, _)) => break s,
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(POLL)
                    }
                    Err(e) => return Err(e.to_string()),
                }
            };
            tcp_link(stream)?
        }
        Endpoint::TcpOut(a) => tcp_link(
            TcpStream::connect_timeout(&a, Duration::from_secs(2)).map_err(|e| e.to_string())?,
        )?,
    };
    Ok(Some(link))
}

fn udp_link(socket: UdpSocket, mode: UdpMode) -> Result<Link, String> {
    socket
        .set_read_timeout(Some(POLL))
        .map_err(|e| e.to_string())?;
    Ok(Box::new(
        UdpConfig::from_socket(socket, mode)
            .and_then(|c| c.connect::<MavMessage>())
            .map_err(|e| e.to_string())?,
    ))
}

fn tcp_link(stream: TcpStream) -> Result<Link, String> {
    stream.set_nonblocking(false).map_err(|e| e.to_string())?;
    stream
        .set_read_timeout(Some(POLL))
        .map_err(|e| e.to_string())?;
    Ok(Box::new(
        TcpConfig::from_stream(stream)
            .and_then(|c| c.connect::<MavMessage>())
            .map_err(|e| e.to_string())?,
    ))
}

fn use_message(
    header: MavHeader,
    message: MavMessage,
    latest: &Mutex<Latest>,
    stats: &AutopilotStats,
) {
    let mut latest = latest.lock().unwrap_or_else(|p| p.into_inner());
    let wanted = matches!(
        message,
        MavMessage::GLOBAL_POSITION_INT(_) | MavMessage::BATTERY_STATUS(_)
    );
    if !wanted {
        return;
    }
    if *latest.system.get_or_insert(header.system_id) != header.system_id {
        stats.ignored.fetch_add(1, Ordering::Relaxed);
        return;
    }
    match message {
        MavMessage::GLOBAL_POSITION_INT(p) => {
            let point = GeoPoint {
                lat_deg: p.lat as f64 / 1e7,
                lon_deg: p.lon as f64 / 1e7,
                alt_m: p.relative_alt as f32 / 1000.0,
            };
            let valid = (-90.0..=90.0).contains(&point.lat_deg)
                && (-180.0..=180.0).contains(&point.lon_deg);
            if !valid {
                stats.ignored.fetch_add(1, Ordering::Relaxed);
                return;
            }
            // `hdg` is centidegrees, UINT16_MAX when unknown.
            let heading = (p.hdg != u16::MAX)
                .then(|| (p.hdg as f32 / 100.0).rem_euclid(360.0))
                .filter(|h| *h < 360.0);
            latest.position = Some((point, heading, Instant::now()));
            stats.positions.fetch_add(1, Ordering::Relaxed);
        }
        MavMessage::BATTERY_STATUS(b) => {
            // -1 is "unknown"; cells at UINT16_MAX are absent; the voltages are millivolts.
            let percent = (0..=100)
                .contains(&b.battery_remaining)
                .then_some(b.battery_remaining as f32);
            let cells: Vec<f32> = b
                .voltages
                .iter()
                .filter(|&&mv| mv != u16::MAX)
                .map(|&mv| mv as f32 / 1000.0)
                .collect();
            let volts = (!cells.is_empty()).then(|| cells.iter().sum::<f32>());
            latest.battery = Some((percent, volts, Instant::now()));
            stats.batteries.fetch_add(1, Ordering::Relaxed);
        }
        _ => {}
    }
}

fn our_header() -> MavHeader {
    MavHeader {
        system_id: OUR_SYSTEM,
        component_id: 191, // MAV_COMP_ID_ONBOARD_COMPUTER
        sequence: 0,
    }
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}
