//! The fuzz run's engine: a seeded generator, a byte mutator that knows what postcard and the
//! latent's headers are made of (varint length prefixes, little-endian u16/u32 fields), and a
//! runner that catches every panic, counts outcomes by label and samples the process's RSS.

use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::panic::{self, AssertUnwindSafe};
use std::sync::Once;
use std::time::Instant;

/// SplitMix64: tiny, seeded, the same stream on every platform and build.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// A generator of its own, seeded from this one (so each target's stream does not depend on
    /// how many numbers another target drew).
    pub fn fork(&mut self) -> Rng {
        Rng(self.next_u64())
    }

    /// Uniform in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    /// Uniform in `lo..hi` (`lo` when the range is empty).
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        lo + self.below(hi.saturating_sub(lo))
    }

    /// True once in `n`.
    pub fn one_in(&mut self, n: usize) -> bool {
        self.below(n) == 0
    }

    /// One of `xs` (which must not be empty).
    pub fn pick<'a, T>(&mut self, xs: &'a [T]) -> &'a T {
        &xs[self.below(xs.len())]
    }

    /// `n` random bytes.
    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next_u64() as u8).collect()
    }

    /// A size in `0..=max`, log-uniform: mostly small, now and then near `max`.
    pub fn size(&mut self, max: usize) -> usize {
        let bits = usize::BITS - max.leading_zeros();
        let cap = (1usize << self.below(bits as usize + 1)).min(max);
        self.below(cap + 1)
    }

    /// A uniform f32 in `[lo, hi)`.
    pub fn f32_in(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32)
    }
}

/// Bytes a mutation sets a byte to: the edges of a varint's continuation bit, of a signed and an
/// unsigned byte, and postcard's small enum tags.
const BOUNDARY_BYTES: [u8; 10] = [0x00, 0x01, 0x02, 0x06, 0x07, 0x3f, 0x7f, 0x80, 0xfe, 0xff];

/// Varints a length prefix is inflated to: 16 KiB, 2 MiB, just under and over 4 GiB, and the
/// longest (and an over-long) u64.
const BIG_VARINTS: [&[u8]; 7] = [
    &[0x80, 0x80, 0x01],
    &[0x80, 0x80, 0x80, 0x01],
    &[0xff, 0xff, 0xff, 0x7f],
    &[0xff, 0xff, 0xff, 0xff, 0x0f],
    &[0x80, 0x80, 0x80, 0x80, 0x10],
    &[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01],
    &[
        0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f,
    ],
];

/// Little-endian u16/u32 values a header field is set to.
const BOUNDARY_WORDS: [u32; 12] = [
    0,
    1,
    2,
    15,
    16,
    17,
    255,
    256,
    257,
    0x7fff,
    0xffff,
    0xffff_ffff,
];

/// Mutates `input` one to eight times (geometric). Positions fall in `region..` nine times in
/// ten (so inputs keep their valid header fields and get deep); `others` are splice partners.
/// Half the inputs get only mutations that keep the length (so every length prefix still
/// frames its field and the input reaches the checks after the layout's).
pub fn mutate(rng: &mut Rng, input: &[u8], others: &[Vec<u8>], region: usize) -> Vec<u8> {
    let mut out = input.to_vec();
    let mut n = 1;
    while n < 8 && rng.one_in(2) {
        n += 1;
    }
    let keep_length = rng.one_in(2);
    for _ in 0..n {
        mutate_once(rng, &mut out, others, region, keep_length);
    }
    out
}

/// The operations of [`mutate_once`] that keep an input's length.
const SAME_LENGTH: [usize; 8] = [0, 1, 2, 3, 4, 11, 12, 12];

fn position(rng: &mut Rng, len: usize, region: usize) -> usize {
    if region < len && !rng.one_in(10) {
        rng.range(region, len)
    } else {
        rng.below(len)
    }
}

fn mutate_once(
    rng: &mut Rng,
    out: &mut Vec<u8>,
    others: &[Vec<u8>],
    region: usize,
    keep_length: bool,
) {
    let len = out.len();
    if len == 0 {
        if !keep_length {
            let extra = rng.size(64);
            out.extend(rng.bytes(extra));
        }
        return;
    }
    let at = position(rng, len, region);
    let op = if keep_length {
        *rng.pick(&SAME_LENGTH)
    } else {
        rng.below(13)
    };
    match op {
        // One bit.
        0 | 1 => out[at] ^= 1 << rng.below(8),
        // A boundary byte.
        2 => out[at] = *rng.pick(&BOUNDARY_BYTES),
        // A random byte.
        3 => out[at] = rng.next_u64() as u8,
        // A small step up or down (enum tags, lengths, counts).
        4 => {
            let step = 1 + rng.below(16) as u8;
            out[at] = if rng.one_in(2) {
                out[at].wrapping_add(step)
            } else {
                out[at].wrapping_sub(step)
            };
        }
        // Truncation.
        5 => out.truncate(at),
        // Random bytes inserted.
        6 => {
            let extra = 1 + rng.size(32);
            let bytes = rng.bytes(extra);
            out.splice(at..at, bytes);
        }
        // A range deleted.
        7 => {
            let end = (at + 1 + rng.size(64)).min(len);
            out.drain(at..end);
        }
        // A range duplicated elsewhere.
        8 => {
            let end = (at + 1 + rng.size(64)).min(len);
            let chunk = out[at..end].to_vec();
            let to = rng.below(len + 1);
            out.splice(to..to, chunk);
        }
        // A splice: this input up to `at`, another from a point of its own.
        9 => {
            if let Some(other) = (!others.is_empty()).then(|| rng.pick(others)) {
                let from = rng.below(other.len() + 1);
                out.truncate(at);
                out.extend_from_slice(&other[from..]);
            }
        }
        // A length prefix inflated: one byte replaced by a big varint.
        10 => {
            let big = *rng.pick(&BIG_VARINTS);
            out.splice(at..at + 1, big.iter().copied());
        }
        // A little-endian u16 or u32 header field set to a boundary value, or to one off it.
        11 => {
            let mut v = *rng.pick(&BOUNDARY_WORDS);
            if rng.one_in(3) {
                v = v.wrapping_add(if rng.one_in(2) { 1 } else { u32::MAX });
            }
            let width = if rng.one_in(2) { 2 } else { 4 };
            for (i, b) in v.to_le_bytes().iter().take(width).enumerate() {
                if let Some(slot) = out.get_mut(at + i) {
                    *slot = *b;
                }
            }
        }
        // A run of one byte value (zeros or 0xff: empty or huge counts).
        _ => {
            let v = if rng.one_in(2) { 0 } else { 0xff };
            let end = (at + 1 + rng.size(16)).min(len);
            out[at..end].fill(v);
        }
    }
}

/// What one target's run came to.
#[derive(Debug, Clone)]
pub struct Tally {
    /// The target.
    pub name: &'static str,
    /// Inputs tried.
    pub inputs: u64,
    /// Inputs accepted, by label.
    pub ok: BTreeMap<&'static str, u64>,
    /// Inputs refused, by label (the error's kind).
    pub err: BTreeMap<&'static str, u64>,
    /// Inputs that panicked (a panic is also how a broken property is reported).
    pub panics: u64,
    /// The first few panics: the message and the input.
    pub first_panics: Vec<String>,
    /// Wall time, s.
    pub secs: f64,
    /// RSS before and after, KiB.
    pub rss_kib: (u64, u64),
    /// The slowest input, s.
    pub slowest_s: f64,
}

impl Tally {
    /// Accepted inputs.
    pub fn oks(&self) -> u64 {
        self.ok.values().sum()
    }

    /// Refused inputs.
    pub fn errs(&self) -> u64 {
        self.err.values().sum()
    }

    /// One line per target, then its labels.
    pub fn summary(&self) -> String {
        let mut s = format!(
            "{:<34} {:>9} inputs  ok {:>8}  err {:>8}  panics {:>3}  {:>8.1} s  slowest {:>6.3} s  RSS {} -> {} MiB",
            self.name,
            self.inputs,
            self.oks(),
            self.errs(),
            self.panics,
            self.secs,
            self.slowest_s,
            self.rss_kib.0 / 1024,
            self.rss_kib.1 / 1024
        );
        let labels = |m: &BTreeMap<&str, u64>| {
            m.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let _ = write!(
            s,
            "\n{:<36}ok: {}\n{:<36}err: {}",
            "",
            labels(&self.ok),
            "",
            labels(&self.err)
        );
        s
    }
}

thread_local! {
    static QUIET: Cell<bool> = const { Cell::new(false) };
    static LAST_PANIC: RefCell<String> = const { RefCell::new(String::new()) };
}

/// While a target runs on this thread, a panic's message is kept (for the report) instead of
/// printed: a run that finds one bug should not print a million lines.
fn install_hook() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let default = panic::take_hook();
        panic::set_hook(Box::new(move |info| {
            if QUIET.with(Cell::get) {
                LAST_PANIC.with(|l| *l.borrow_mut() = info.to_string());
            } else {
                default(info)
            }
        }));
    });
}

/// The process's resident set, KiB (`VmRSS` in /proc/self/status; 0 where there is none).
pub fn rss_kib() -> u64 {
    status_kib("VmRSS:")
}

/// The process's peak resident set so far, KiB.
pub fn peak_rss_kib() -> u64 {
    status_kib("VmHWM:")
}

fn status_kib(field: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// Hex of `bytes`; past 2 KiB the whole input goes to a file in the temp dir and the line says
/// where.
pub fn hex(bytes: &[u8]) -> String {
    let full: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    if bytes.len() <= 2048 {
        return full;
    }
    let path = std::env::temp_dir().join(format!(
        "avery-fuzz-{}-{:016x}.hex",
        std::process::id(),
        crc(bytes)
    ));
    let _ = std::fs::write(&path, &full);
    format!(
        "{}... ({} bytes; all of it in {})",
        &full[..512],
        bytes.len(),
        path.display()
    )
}

fn crc(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Runs `target` on `n` inputs from `generate`, each under `catch_unwind`. `target` says
/// `Ok(label)` or `Err(label)`; a panic (or a broken property, asserted inside `target`) is
/// counted and the first five are kept with `show(input)`.
pub fn run<I>(
    name: &'static str,
    n: u64,
    rng: &mut Rng,
    mut generate: impl FnMut(&mut Rng) -> I,
    target: impl Fn(&I) -> Result<&'static str, &'static str>,
    show: impl Fn(&I) -> String,
) -> Tally {
    install_hook();
    let mut tally = Tally {
        name,
        inputs: 0,
        ok: BTreeMap::new(),
        err: BTreeMap::new(),
        panics: 0,
        first_panics: Vec::new(),
        secs: 0.0,
        rss_kib: (rss_kib(), 0),
        slowest_s: 0.0,
    };
    let started = Instant::now();
    for index in 0..n {
        let input = generate(rng);
        let one = Instant::now();
        QUIET.with(|q| q.set(true));
        let outcome = panic::catch_unwind(AssertUnwindSafe(|| target(&input)));
        QUIET.with(|q| q.set(false));
        tally.slowest_s = tally.slowest_s.max(one.elapsed().as_secs_f64());
        tally.inputs += 1;
        match outcome {
            Ok(Ok(label)) => *tally.ok.entry(label).or_default() += 1,
            Ok(Err(label)) => *tally.err.entry(label).or_default() += 1,
            Err(_) => {
                tally.panics += 1;
                if tally.first_panics.len() < 5 {
                    let message = LAST_PANIC.with(|l| std::mem::take(&mut *l.borrow_mut()));
                    tally.first_panics.push(format!(
                        "{name} input #{index}: {message}\n    input: {}",
                        show(&input)
                    ));
                }
            }
        }
    }
    tally.secs = started.elapsed().as_secs_f64();
    tally.rss_kib.1 = rss_kib();
    tally
}

/// How many inputs the run tries in all: `AVERY_FUZZ_INPUTS`, or `default`.
pub fn total_inputs(default: u64) -> u64 {
    std::env::var("AVERY_FUZZ_INPUTS")
        .ok()
        .and_then(|v| v.replace('_', "").parse().ok())
        .unwrap_or(default)
}

/// The run's seed: `AVERY_FUZZ_SEED`, or a fixed one (so CI runs the same inputs each time).
pub fn seed() -> u64 {
    std::env::var("AVERY_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0xa7e2_f022)
}
