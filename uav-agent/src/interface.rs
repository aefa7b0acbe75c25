//! A real uplink: the kernel's transmit counter of the drone's network interface. With a real
//! link (a radio, or a veth the kernel shapes), a packet is put at once and counts as sent when
//! the interface has carried as many bytes; what else left meanwhile (telemetry, keepalives,
//! TCP and TLS framing) is part of what the link carried, so the estimator sees the rate the link
//! really gave.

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

    /// Waits until the interface has carried `bytes` more than `before`, polling every
    /// millisecond or two. Gives up after [`MAX_WAIT_S`] or when `stop` says so (then returns
    /// what it has).
    pub fn wait_for(&self, before: u64, bytes: u64, stop: impl Fn() -> bool) -> Carried {
        let started = Instant::now();
        let until = started + Duration::from_secs_f64(MAX_WAIT_S);
        let mut first: Option<(u64, Instant)> = None;
        loop {
            let now = self.read().unwrap_or(before);
            let at = Instant::now();
            let carried = now.saturating_sub(before);
            if carried > 0 && first.is_none() {
                first = Some((carried, at));
            }
            if carried >= bytes || at >= until || stop() {
                // What left after the first reading: a shaper lets the first frame out at once
                // after an idle moment (its bucket is full), so only the rest shows the rate.
                let sustained = first.and_then(|(b0, t0)| {
                    let (b, s) = (carried - b0, (at - t0).as_secs_f64());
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
        assert!(lo.wait_for(before, 1000, || false).bytes >= 1000);
    }

    #[test]
    fn a_missing_or_odd_interface_is_refused() {
        assert!(TxCounter::open("no-such-if0").is_err());
        assert!(TxCounter::open("../etc").is_err());
        assert!(TxCounter::open("").is_err());
    }
}
