//! A real uplink: the kernel's transmit counter of the drone's network interface. With a real
//! link (a radio, or a veth the kernel shapes), a packet is put at once and counts as sent when
//! the interface has carried as many bytes and the kernel's TCP send queues hold nothing more to
//! send; what else left meanwhile (telemetry, keepalives, TCP and TLS framing) is part of what
//! the link carried, so the estimator sees the rate the link really gave.
//!
//! Why the send queues too: the framing makes the counter reach the packet's size before its
//! last bytes leave, so counting on the counter alone hands the link the next packet early, and
//! a backlog grows behind every packet until deadlines pass.

use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The longest a packet is waited for before it counts as sent anyway (a dead link).
pub const MAX_WAIT_S: f64 = 30.0;

/// `/sys/class/net/DEV/statistics/tx_bytes` of one interface.
#[derive(Debug, Clone)]
pub struct TxCounter {
    device: String,
    path: PathBuf,
}

impl TxCounter {
    /// The counter of `device`, which must exist in this process's network namespace.
    pub fn open(device: &str) -> Result<Self, crate::Error> {
        let bad = device.is_empty() || device.contains('/') || device.starts_with('.');
        let path = PathBuf::from(format!("/sys/class/net/{device}/statistics/tx_bytes"));
        let counter = Self {
            device: device.to_string(),
            path,
        };
        if bad {
            return Err(crate::Error::Config(format!(
                "{device:?} is not a network interface name"
            )));
        }
        counter.read().map_err(|e| {
            crate::Error::Config(format!(
                "uplink interface {device}: {e} (is it in this network namespace?)"
            ))
        })?;
        Ok(counter)
    }

    /// The interface's name.
    pub fn device(&self) -> &str {
        &self.device
    }

    /// Bytes the interface has transmitted since it came up.
    pub fn read(&self) -> std::io::Result<u64> {
        let text = std::fs::read_to_string(&self.path)?;
        text.trim()
            .parse()
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{e}")))
    }

    /// Waits until the interface has carried `bytes` more than `before` and `unsent` (what the
    /// sockets still hold; see [`tcp_unsent_bytes`]) says nothing is left, polling every
    /// millisecond or two. With the bytes carried it waits for the queues at most as long again
    /// as they took, and not once the counter has stood still for [`STALL_S`] (whatever is
    /// queued is not leaving here). Gives up after [`MAX_WAIT_S`] or when `stop` says so (then
    /// returns what it has).
    pub fn wait_for(
        &self,
        before: u64,
        bytes: u64,
        unsent: impl Fn() -> Option<u64>,
        stop: impl Fn() -> bool,
    ) -> Carried {
        let started = Instant::now();
        let until = started + Duration::from_secs_f64(MAX_WAIT_S);
        let mut first: Option<(u64, Instant)> = None;
        let mut last_move = (0u64, started);
        let mut reached: Option<Instant> = None;
        loop {
            let now = self.read().unwrap_or(before);
            let at = Instant::now();
            let carried = now.saturating_sub(before);
            if carried > 0 && first.is_none() {
                first = Some((carried, at));
            }
            if carried != last_move.0 {
                last_move = (carried, at);
            }
            if carried >= bytes && reached.is_none() {
                reached = Some(at);
            }
            // The queues drained; or they stand still (not leaving here); or the wait for them
            // has lasted as long as the packet's own bytes took (another flow keeps them full:
            // a packet's tail is a fraction of it).
            let done = reached.is_some_and(|r| {
                unsent().is_none_or(|q| q == 0)
                    || (at - last_move.1).as_secs_f64() >= STALL_S
                    || at - r >= r - started
            });
            if done || at >= until || stop() {
                // What left after the first reading, up to the last byte seen: a shaper lets the
                // first frame out at once after an idle moment (its bucket is full), so only the
                // rest shows the rate; the wait for the last acknowledgement is not the link's.
                let sustained = first.and_then(|(b0, t0)| {
                    let (b, s) = (last_move.0 - b0, (last_move.1 - t0).as_secs_f64());
                    (b >= MIN_SAMPLE_BYTES && s > 0.0).then_some((b, s))
                });
                return Carried {
                    bytes: carried,
                    seconds: (at - started).as_secs_f64(),
                    sustained,
                };
            }
            std::thread::sleep(Duration::from_micros(1500));
        }
    }
}

/// Seconds the transmit counter may stand still, with a packet's bytes carried and the send
/// queues not empty, before the packet counts as sent anyway.
pub const STALL_S: f64 = 1.0;

/// Bytes this network namespace's established TCP connections to other hosts have written
/// and not yet had acknowledged (`tx_queue` in `/proc/net/tcp` and `tcp6`; loopback
/// connections never use the uplink). `None` when the tables cannot be read.
pub fn tcp_unsent_bytes() -> Option<u64> {
    let mut total = None;
    for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
        if let Ok(text) = std::fs::read_to_string(table) {
            *total.get_or_insert(0) += unsent_in(&text);
        }
    }
    total
}

/// The sum of `tx_queue` over a `/proc/net/tcp{,6}` table's established rows whose remote
/// address is not loopback.
fn unsent_in(table: &str) -> u64 {
    table
        .lines()
        .skip(1)
        .filter_map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            let (remote, state, queues) = (f.get(2)?, f.get(3)?, f.get(4)?);
            let host = remote.split(':').next()?;
            // 127.0.0.0/8 is stored little-endian (`0100007F`); ::1 and ::ffff:127.x as 32 digits.
            let loopback = (host.len() == 8 && host.ends_with("7F"))
                || host == "00000000000000000000000001000000"
                || (host.len() == 32
                    && host.starts_with("0000000000000000FFFF0000")
                    && host.ends_with("7F"));
            let tx = u64::from_str_radix(queues.split(':').next()?, 16).ok()?;
            (*state == "01" && !loopback).then_some(tx)
        })
        .sum()
}

/// Bytes below which what followed a packet's first frame is too little to time.
pub const MIN_SAMPLE_BYTES: u64 = 256;

/// What the interface carried while a packet left.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Carried {
    /// Bytes, the packet's and whatever else left meanwhile.
    pub bytes: u64,
    /// From the put to the last byte.
    pub seconds: f64,
    /// Bytes and seconds after the first frame: the link's own rate (none for a packet that
    /// left in one frame).
    pub sustained: Option<(u64, f64)>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_counts_what_it_sends() {
        // `lo` exists in every network namespace.
        let lo = TxCounter::open("lo").unwrap();
        let before = lo.read().unwrap();
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = socket.local_addr().unwrap();
        socket.send_to(&[7u8; 1000], to).unwrap();
        assert!(lo.wait_for(before, 1000, || Some(0), || false).bytes >= 1000);
    }

    #[test]
    fn unsent_bytes_count_established_remote_connections_only() {
        let table = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100000A:9C40 0101640A:1D17 01 00000A00:00000000 01:00000014 00000000     0        0 1 1 0
   1: 0100007F:1F90 0100007F:A2B4 01 00000100:00000000 00:00000000 00000000     0        0 2 1 0
   2: 00000000:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 3 1 0
   3: 0100000A:9C41 0101640A:1D17 08 00000200:00000000 00:00000000 00000000     0        0 4 1 0
   4: 0100000A:9C42 0201640A:1D17 01 00000010:00000000 00:00000000 00000000     0        0 5 1 0
";
        // Rows 0 and 4: established, to 10.100.1.1 and .2; row 1 is loopback, 2 listens, 3 closes.
        assert_eq!(unsent_in(table), 0xA00 + 0x10);
        let v6 = "  sl  local_address                         remote_address                        st tx_queue rx_queue
   0: 00000000000000000000000001000000:1F90 00000000000000000000000001000000:A2B4 01 00000100:00000000
   1: 0000000000000000FFFF00000100007F:1F90 0000000000000000FFFF00000100007F:A2B5 01 00000100:00000000
   2: 0000000000000000FFFF00000201640A:1F90 0000000000000000FFFF00000101640A:1D17 01 00000005:00000000
";
        assert_eq!(unsent_in(v6), 5);
        assert!(tcp_unsent_bytes().is_some());
    }

    #[test]
    fn queues_another_flow_keeps_full_do_not_hold_a_packet_for_long() {
        use std::sync::atomic::{AtomicBool, Ordering};
        let lo = TxCounter::open("lo").unwrap();
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = socket.local_addr().unwrap();
        // Another flow keeps loopback's counter moving (no stall) and "the queues" never drain:
        // the wait ends about as long after the packet's bytes as they took.
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let flow = {
            let (socket, stop) = (socket.try_clone().unwrap(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let _ = socket.send_to(&[1u8; 100], to);
                    std::thread::sleep(std::time::Duration::from_millis(2));
                }
            })
        };
        let before = lo.read().unwrap();
        let t = std::time::Instant::now();
        let c = lo.wait_for(before, 20_000, || Some(1), || false);
        let took = t.elapsed().as_secs_f64();
        stop.store(true, Ordering::Relaxed);
        flow.join().unwrap();
        assert!(c.bytes >= 20_000);
        assert!(took < 10.0, "held {took} s by a queue that never drains");
    }

    #[test]
    fn a_missing_or_odd_interface_is_refused() {
        assert!(TxCounter::open("no-such-if0").is_err());
        assert!(TxCounter::open("../etc").is_err());
        assert!(TxCounter::open("").is_err());
    }
}
