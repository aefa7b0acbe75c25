//! Which worker gets each packet. Zenoh has no consumer groups, so the drone addresses one live
//! worker per packet (least outstanding among the workers in good standing, then round robin),
//! remembers the packet until its answer comes back, and hands it to another worker when the
//! first one leaves (its liveliness token goes and stays gone for [`LEFT_GRACE_S`]), says it is
//! busy, or misses the packet's deadline: a worker that hangs costs a deadline (about a second), not a Zenoh lease (about
//! ten). The worker drops a packet whose deadline has passed, so the one that hung and resumes
//! adds no duplicate answer; one that slipped through anyway is counted as a duplicate, never
//! accepted twice. Exactly one answer is accepted per packet, and none is lost while some
//! worker is up.
//!
//! Times are seconds on the agent's clock, passed in, so the policy is a pure function of its
//! inputs (and tested that way).

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

/// A packet waiting for its answer.
#[derive(Debug, Clone)]
pub struct Job {
    /// The packet's id (unique per drone, across restarts).
    pub packet_id: u64,
    /// Insight (true) or Context packet.
    pub insight: bool,
    /// The packet; the uplink stamps its deadline each time it is sent.
    pub message: Arc<avery_protocol::Message>,
}

/// How many answered packets the dispatcher remembers the workers of.
const RECENT: usize = 256;

/// A worker that missed a deadline or said it was busy is passed over for this long (while
/// another worker is in good standing).
const SUSPECT_S: f64 = 2.0;

/// A worker whose token goes keeps its packets this long. While the clients reconnect after a
/// router restart a token can go and come back within milliseconds with its worker still
/// holding its packets: handing them over at once made two workers answer one packet. A worker
/// that really went is found by this or by its packets' deadlines, whichever comes first.
pub const LEFT_GRACE_S: f64 = 1.0;

/// What an answer did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Answered {
    /// The first answer to a pending packet, from a worker it was sent to.
    Accepted,
    /// The packet was answered already, and this worker had it too: a duplicate.
    Duplicate,
    /// The packet was never sent to this worker (or never sent at all): a forged or misrouted answer.
    NotAddressed,
}

/// A packet handed to a worker.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Assignment {
    /// Packet.
    pub packet_id: u64,
    /// Worker chosen.
    pub worker: String,
}

#[derive(Debug)]
struct Pending {
    job: Job,
    worker: Option<String>,
    /// Past this (agent seconds) the packet goes to another worker; `None` until sent.
    deadline_s: Option<f64>,
    /// Refused as busy and kept back: `deadline_s` is when to offer it again, not a deadline.
    held: bool,
}

#[derive(Debug, Default)]
struct WorkerState {
    outstanding: usize,
    /// Passed over until then (agent seconds).
    suspect_until_s: f64,
    /// Its token went then (agent seconds): it gets no new work, and keeps what it holds until
    /// [`LEFT_GRACE_S`] later unless its token comes back.
    left_at_s: Option<f64>,
}

/// Live workers and the jobs each holds.
#[derive(Debug, Default)]
pub struct Dispatcher {
    workers: BTreeMap<String, WorkerState>,
    pending: BTreeMap<u64, Pending>,
    /// Every worker each pending packet was ever sent to: only they may answer it.
    addressed: BTreeMap<u64, Vec<String>>,
    /// The same for the last [`RECENT`] answered packets, to tell a duplicate from a forgery.
    recent: VecDeque<(u64, Vec<String>)>,
    waiting: VecDeque<u64>,
    turn: usize,
    max_waiting: usize,
    /// Jobs given to a second worker: theirs left, missed the deadline or was busy.
    pub redispatched: u64,
    /// Deadlines missed.
    pub deadlines_missed: u64,
    /// Busy replies received.
    pub busy_replies: u64,
    /// Jobs dropped because no worker was up and the waiting line was full.
    pub dropped: u64,
}

impl Dispatcher {
    /// Holds at most `max_waiting` jobs while no worker is up.
    pub fn new(max_waiting: usize) -> Self {
        Self {
            max_waiting: max_waiting.max(1),
            ..Self::default()
        }
    }

    /// Live workers (not those whose token went).
    pub fn workers(&self) -> usize {
        self.workers
            .values()
            .filter(|s| s.left_at_s.is_none())
            .count()
    }

    /// Jobs sent and not answered, plus those waiting for a worker.
    pub fn unanswered(&self) -> usize {
        self.pending.len()
    }

    /// The next time [`Dispatcher::expire`] has something to do: a deadline, the end of a
    /// hold, or a gone worker's grace.
    pub fn next_due_s(&self) -> Option<f64> {
        let deadlines = self.pending.values().filter_map(|p| p.deadline_s);
        let graces = self
            .workers
            .values()
            .filter_map(|s| s.left_at_s.map(|t| t + LEFT_GRACE_S));
        deadlines.chain(graces).min_by(f64::total_cmp)
    }

    /// Jobs currently held by workers.
    pub fn in_flight(&self) -> usize {
        self.pending.values().filter(|p| p.worker.is_some()).count()
    }

    /// This drone's packets `worker` holds.
    pub fn outstanding(&self, worker: &str) -> usize {
        self.workers.get(worker).map_or(0, |s| s.outstanding)
    }

    /// The job of a packet, if still pending.
    pub fn job(&self, packet_id: u64) -> Option<&Job> {
        self.pending.get(&packet_id).map(|p| &p.job)
    }

    /// Least outstanding among the workers in good standing at `now` (all of them if none
    /// is), never `except`, round robin among ties.
    fn choose(&mut self, now: f64, except: Option<&str>) -> Option<String> {
        let eligible = |w: &str, s: &WorkerState| except != Some(w) && s.left_at_s.is_none();
        let good: Vec<&String> = self
            .workers
            .iter()
            .filter(|(w, s)| eligible(w, s) && s.suspect_until_s <= now)
            .map(|(w, _)| w)
            .collect();
        let pool: Vec<&String> = if good.is_empty() {
            self.workers
                .iter()
                .filter(|(w, s)| eligible(w, s))
                .map(|(w, _)| w)
                .collect()
        } else {
            good
        };
        let least = pool.iter().map(|w| self.workers[*w].outstanding).min()?;
        let tied: Vec<&String> = pool
            .into_iter()
            .filter(|w| self.workers[*w].outstanding == least)
            .collect();
        let w = tied[self.turn % tied.len()].clone();
        self.turn = self.turn.wrapping_add(1);
        self.workers
            .get_mut(&w)
            .expect("chosen from the map")
            .outstanding += 1;
        Some(w)
    }

    fn release(&mut self, worker: &str) {
        if let Some(s) = self.workers.get_mut(worker) {
            s.outstanding = s.outstanding.saturating_sub(1);
        }
    }

    fn assign(&mut self, packet_id: u64, worker: String) -> Assignment {
        if let Some(p) = self.pending.get_mut(&packet_id) {
            p.worker = Some(worker.clone());
            p.deadline_s = None;
            p.held = false;
        }
        let to = self.addressed.entry(packet_id).or_default();
        if !to.contains(&worker) {
            to.push(worker.clone());
        }
        Assignment { packet_id, worker }
    }

    /// A new job: where to send it, or `None` if it waits for a worker.
    pub fn submit(&mut self, job: Job, now: f64) -> Option<Assignment> {
        let packet_id = job.packet_id;
        self.pending.insert(
            packet_id,
            Pending {
                job,
                worker: None,
                deadline_s: None,
                held: false,
            },
        );
        match self.choose(now, None) {
            Some(w) => Some(self.assign(packet_id, w)),
            None => {
                if self.waiting.len() >= self.max_waiting {
                    if let Some(old) = self.waiting.pop_front() {
                        self.pending.remove(&old);
                        self.addressed.remove(&old);
                        self.dropped += 1;
                    }
                }
                self.waiting.push_back(packet_id);
                None
            }
        }
    }

    /// The packet went out to `worker`; it must be answered by `deadline_s`.
    pub fn sent(&mut self, packet_id: u64, worker: &str, deadline_s: f64) {
        if let Some(p) = self.pending.get_mut(&packet_id) {
            if p.worker.as_deref() == Some(worker) {
                p.deadline_s = Some(deadline_s);
            }
        }
    }

    /// Worker `worker` answered `packet_id`: accepted only from a worker the packet was sent to.
    pub fn answered(&mut self, packet_id: u64, worker: &str) -> Answered {
        let Some(p) = self.pending.get(&packet_id) else {
            // Answered already: a duplicate if this worker had it, else refused (so is an
            // answer to a packet never sent, or one too old to remember).
            let had_it = self
                .recent
                .iter()
                .any(|(f, ws)| *f == packet_id && ws.iter().any(|w| w == worker));
            return if had_it {
                Answered::Duplicate
            } else {
                Answered::NotAddressed
            };
        };
        let addressed = p.worker.as_deref() == Some(worker)
            || self
                .addressed
                .get(&packet_id)
                .is_some_and(|ws| ws.iter().any(|w| w == worker));
        if !addressed {
            return Answered::NotAddressed;
        }
        let p = self.pending.remove(&packet_id).expect("looked up above");
        if self.recent.len() >= RECENT {
            self.recent.pop_front();
        }
        self.recent.push_back((
            packet_id,
            self.addressed.remove(&packet_id).unwrap_or_default(),
        ));
        match p.worker {
            Some(w) => self.release(&w),
            None => self.waiting.retain(|&f| f != packet_id),
        }
        // It answers: whatever it missed before, it is working.
        if let Some(s) = self.workers.get_mut(worker) {
            s.suspect_until_s = 0.0;
        }
        Answered::Accepted
    }

    /// `worker` has no room for `packet_id`: another worker gets it now, or, when every worker
    /// is busy, the packet is offered again `retry_s` later.
    pub fn busy(
        &mut self,
        packet_id: u64,
        worker: &str,
        now: f64,
        retry_s: f64,
    ) -> Option<Assignment> {
        let holds = self
            .pending
            .get(&packet_id)
            .is_some_and(|p| p.worker.as_deref() == Some(worker));
        if !holds {
            return None;
        }
        self.busy_replies += 1;
        if let Some(s) = self.workers.get_mut(worker) {
            s.suspect_until_s = now + SUSPECT_S / 4.0;
        }
        // At once only to a worker in good standing: one that was just busy too would send it
        // back as fast, and two full workers played a packet between them (10,000 busy replies
        // in 10 s at 100 drones).
        let other_good = self
            .workers
            .iter()
            .any(|(w, s)| w != worker && s.left_at_s.is_none() && s.suspect_until_s <= now);
        if !other_good {
            self.release(worker);
            return self.keep_until(packet_id, worker, now, now + retry_s);
        }
        self.move_job(packet_id, worker, now, now + retry_s)
    }

    /// Packets whose deadline has passed at `now`, and those of workers gone for
    /// [`LEFT_GRACE_S`]: each goes to another worker (or, with no other, to the same one again
    /// with a fresh deadline, since it drops the late copy; or waits, if that one is gone).
    pub fn expire(&mut self, now: f64) -> Vec<Assignment> {
        let gone: Vec<String> = self
            .workers
            .iter()
            .filter(|(_, s)| s.left_at_s.is_some_and(|t| t + LEFT_GRACE_S <= now))
            .map(|(w, _)| w.clone())
            .collect();
        let mut out = Vec::new();
        for w in gone {
            out.extend(self.hand_over(&w, now));
        }
        let late: Vec<(u64, String, bool)> = self
            .pending
            .iter()
            .filter(|(_, p)| p.deadline_s.is_some_and(|d| d <= now))
            .filter_map(|(&f, p)| p.worker.clone().map(|w| (f, w, p.held)))
            .collect();
        for (packet_id, worker, held) in late {
            // A packet held back after a busy reply is only due again; the rest missed.
            if !held {
                self.deadlines_missed += 1;
                if let Some(s) = self.workers.get_mut(&worker) {
                    s.suspect_until_s = now + SUSPECT_S;
                }
            }
            out.extend(self.move_job(packet_id, &worker, now, now));
        }
        out
    }

    /// Takes `packet_id` from `from` and gives it to another worker; with no other worker, to
    /// `from` again, but not before `retry_at`.
    fn move_job(
        &mut self,
        packet_id: u64,
        from: &str,
        now: f64,
        retry_at: f64,
    ) -> Option<Assignment> {
        self.release(from);
        if let Some(w) = self.choose(now, Some(from)) {
            self.redispatched += 1;
            return Some(self.assign(packet_id, w));
        }
        if self
            .workers
            .get(from)
            .is_some_and(|s| s.left_at_s.is_some())
        {
            // Its worker's token went and nobody else is up: it waits for a worker.
            self.send_to_waiting_line(packet_id);
            return None;
        }
        self.keep_until(packet_id, from, now, retry_at)
    }

    /// `packet_id` (released from `from`) goes to `from` again at `retry_at`: now, or held
    /// with it until then.
    fn keep_until(
        &mut self,
        packet_id: u64,
        from: &str,
        now: f64,
        retry_at: f64,
    ) -> Option<Assignment> {
        if retry_at <= now {
            let w = self.choose(now, None)?;
            return Some(self.assign(packet_id, w));
        }
        if let Some(s) = self.workers.get_mut(from) {
            s.outstanding += 1;
        }
        if let Some(p) = self.pending.get_mut(&packet_id) {
            p.deadline_s = Some(retry_at);
            p.held = true;
        }
        None
    }

    /// A worker's token appeared: it takes load at once, starting with the waiting jobs. One
    /// whose token went less than [`LEFT_GRACE_S`] ago is back with the packets it held.
    pub fn worker_joined(&mut self, worker: &str, now: f64) -> Vec<Assignment> {
        self.workers
            .entry(worker.to_string())
            .or_default()
            .left_at_s = None;
        self.assign_waiting(now)
    }

    /// A worker's token disappeared: it gets no new work, and its jobs go to the others (or
    /// wait) unless its token is back within [`LEFT_GRACE_S`] ([`Dispatcher::expire`] moves
    /// them).
    pub fn worker_left(&mut self, worker: &str, now: f64) {
        if let Some(s) = self.workers.get_mut(worker) {
            s.left_at_s.get_or_insert(now);
        }
    }

    /// Gone for good: `worker`'s jobs go to the others (or wait).
    fn hand_over(&mut self, worker: &str, now: f64) -> Vec<Assignment> {
        if self.workers.remove(worker).is_none() {
            return Vec::new();
        }
        let orphans: Vec<u64> = self
            .pending
            .iter()
            .filter(|(_, p)| p.worker.as_deref() == Some(worker))
            .map(|(&f, _)| f)
            .collect();
        // Oldest first, ahead of anything that was already waiting.
        for &f in orphans.iter().rev() {
            self.send_to_waiting_line(f);
            self.redispatched += 1;
        }
        self.assign_waiting(now)
    }

    /// `packet_id` is held by no worker: first in the waiting line.
    fn send_to_waiting_line(&mut self, packet_id: u64) {
        if let Some(p) = self.pending.get_mut(&packet_id) {
            p.worker = None;
            p.deadline_s = None;
            p.held = false;
        }
        self.waiting.push_front(packet_id);
    }

    fn assign_waiting(&mut self, now: f64) -> Vec<Assignment> {
        let mut out = Vec::new();
        while self.workers() > 0 {
            let Some(packet_id) = self.waiting.pop_front() else {
                break;
            };
            if !self.pending.contains_key(&packet_id) {
                continue;
            }
            let Some(worker) = self.choose(now, None) else {
                self.waiting.push_front(packet_id);
                break;
            };
            out.push(self.assign(packet_id, worker));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use avery_protocol::{Busy, Message};

    fn job(f: u64) -> Job {
        let stub = Busy {
            uav: "u".into(),
            packet_id: f,
            worker: "w".into(),
            queue_depth: 0,
            at_ms: 0,
        };
        Job {
            packet_id: f,
            insight: true,
            message: Arc::new(Message::Busy(stub)),
        }
    }

    #[test]
    fn spreads_over_workers_and_acks() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let a1 = d.submit(job(1), 0.0).unwrap();
        let a2 = d.submit(job(2), 0.0).unwrap();
        assert_ne!(a1.worker, a2.worker, "least outstanding first");
        assert_eq!(d.answered(1, &a1.worker), Answered::Accepted);
        assert_eq!(
            d.answered(1, &a1.worker),
            Answered::Duplicate,
            "a second answer is a duplicate"
        );
        let a3 = d.submit(job(3), 0.0).unwrap();
        assert_eq!(a3.worker, a1.worker, "the idle worker takes the next job");
        assert_eq!(d.unanswered(), 2);
    }

    #[test]
    fn a_leaving_worker_hands_its_jobs_over() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let jobs: Vec<Assignment> = (0..4).map(|f| d.submit(job(f), 0.0).unwrap()).collect();
        let of_a: Vec<u64> = jobs
            .iter()
            .filter(|a| a.worker == "a")
            .map(|a| a.packet_id)
            .collect();
        d.worker_left("a", 0.0);
        assert_eq!(d.workers(), 1, "it gets no new work at once");
        assert_eq!(d.submit(job(9), 0.1).unwrap().worker, "b");
        assert!(
            d.expire(LEFT_GRACE_S - 0.01).is_empty(),
            "it may yet come back"
        );
        let moved = d.expire(LEFT_GRACE_S);
        assert_eq!(moved.iter().map(|a| a.packet_id).collect::<Vec<_>>(), of_a);
        assert!(moved.iter().all(|a| a.worker == "b"));
        assert_eq!(d.redispatched, of_a.len() as u64);
        assert_eq!(d.unanswered(), 5);
    }

    #[test]
    fn a_token_that_blinks_keeps_its_jobs() {
        // Seen on router restarts: a worker's token goes and comes back within milliseconds
        // while the worker still holds its packets. Handing them over made duplicate answers.
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let first = d.submit(job(1), 0.0).unwrap();
        d.sent(1, &first.worker, 5.0);
        d.worker_left(&first.worker, 0.10);
        d.worker_joined(&first.worker, 0.12);
        d.worker_left(&first.worker, 0.13);
        d.worker_joined(&first.worker, 0.60);
        assert!(d.expire(3.0).is_empty(), "nothing moves: it is back");
        assert_eq!(d.redispatched, 0);
        assert_eq!(d.outstanding(&first.worker), 1, "it still holds the packet");
        assert_eq!(d.answered(1, &first.worker), Answered::Accepted);
    }

    #[test]
    fn a_gone_workers_jobs_move_at_their_deadline_or_wait_for_a_worker() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let first = d.submit(job(1), 0.0).unwrap();
        let other = if first.worker == "a" { "b" } else { "a" };
        d.sent(1, &first.worker, 0.5);
        d.worker_left(&first.worker, 0.2);
        assert_eq!(
            d.expire(0.5),
            vec![Assignment {
                packet_id: 1,
                worker: other.to_string()
            }],
            "the deadline comes before the grace"
        );
        // Every token gone (a router restart): the packet waits, and is sent once one is back.
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.submit(job(1), 0.0).unwrap();
        d.sent(1, "a", 0.5);
        d.worker_left("a", 0.2);
        assert!(d.expire(0.5).is_empty());
        assert!(d.expire(LEFT_GRACE_S + 1.0).is_empty());
        assert_eq!(d.workers(), 0);
        assert_eq!(d.unanswered(), 1, "nothing is dropped");
        assert!(d.submit(job(2), 2.0).is_none(), "no worker: it waits");
        let got = d.worker_joined("b", 3.0);
        assert_eq!(
            got.iter().map(|a| a.packet_id).collect::<Vec<_>>(),
            vec![1, 2]
        );
    }

    #[test]
    fn jobs_wait_for_the_first_worker_and_the_line_is_bounded() {
        let mut d = Dispatcher::new(2);
        assert!(d.submit(job(1), 0.0).is_none());
        assert!(d.submit(job(2), 0.0).is_none());
        assert!(d.submit(job(3), 0.0).is_none());
        assert_eq!(
            d.dropped, 1,
            "the oldest waiting job is dropped and counted"
        );
        let got = d.worker_joined("w", 0.0);
        assert_eq!(
            got.iter().map(|a| a.packet_id).collect::<Vec<_>>(),
            vec![2, 3]
        );
        assert!(d.job(1).is_none());
    }

    #[test]
    fn only_a_worker_the_packet_was_sent_to_may_answer_it() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let a1 = d.submit(job(1), 0.0).unwrap();
        let other = if a1.worker == "a" { "b" } else { "a" };
        assert_eq!(
            d.answered(1, other),
            Answered::NotAddressed,
            "a worker that never got the packet"
        );
        assert_eq!(
            d.answered(1, "evil"),
            Answered::NotAddressed,
            "a worker nobody knows"
        );
        assert_eq!(
            d.answered(99, &a1.worker),
            Answered::NotAddressed,
            "a packet never sent"
        );
        assert_eq!(
            d.unanswered(),
            1,
            "a refused answer leaves the packet pending"
        );
        // Handed over when its worker leaves: the new worker may answer, and so may the first
        // (it got the packet too, and may only have been partitioned).
        d.worker_left(&a1.worker, 0.0);
        let moved = d.expire(LEFT_GRACE_S);
        assert_eq!(moved[0].worker, other);
        assert_eq!(d.answered(1, &a1.worker), Answered::Accepted);
        assert_eq!(
            d.answered(1, other),
            Answered::Duplicate,
            "the second worker's answer, once answered"
        );
        assert_eq!(
            d.answered(1, "evil"),
            Answered::NotAddressed,
            "still refused once answered"
        );
    }

    #[test]
    fn a_missed_deadline_moves_the_packet_and_the_hung_worker_is_passed_over() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let first = d.submit(job(1), 0.0).unwrap();
        let other = if first.worker == "a" { "b" } else { "a" };
        d.sent(1, &first.worker, 1.0);
        assert!(d.expire(0.9).is_empty(), "not before its deadline");
        let moved = d.expire(1.0);
        assert_eq!(
            moved,
            vec![Assignment {
                packet_id: 1,
                worker: other.to_string()
            }]
        );
        assert_eq!((d.deadlines_missed, d.redispatched), (1, 1));
        assert!(
            d.expire(5.0).is_empty(),
            "no deadline until the new copy is sent"
        );
        // New work avoids the worker that hung, while the other is in good standing.
        for f in 2..6 {
            assert_eq!(d.submit(job(f), 1.5).unwrap().worker, other);
        }
        // One answer per packet: the second worker's is accepted, a late one from the first is a duplicate.
        assert_eq!(d.answered(1, other), Answered::Accepted);
        assert_eq!(d.answered(1, &first.worker), Answered::Duplicate);
        // Its standing comes back with time.
        let later = d.submit(job(9), 10.0).unwrap();
        assert_eq!(
            later.worker, first.worker,
            "least outstanding again once the suspicion lapsed"
        );
    }

    #[test]
    fn with_one_worker_a_missed_deadline_resends_to_it() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.submit(job(1), 0.0).unwrap();
        d.sent(1, "a", 1.0);
        assert_eq!(
            d.expire(1.0),
            vec![Assignment {
                packet_id: 1,
                worker: "a".into()
            }],
            "it dropped the late copy, so it gets a fresh one"
        );
        assert_eq!(d.redispatched, 0);
        assert_eq!(d.in_flight(), 1);
    }

    #[test]
    fn busy_hands_over_at_once_or_retries_after_the_hold() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.worker_joined("b", 0.0);
        let first = d.submit(job(1), 0.0).unwrap();
        let other = if first.worker == "a" { "b" } else { "a" };
        assert_eq!(
            d.busy(1, other, 0.0, 0.25),
            None,
            "a busy reply from a worker that does not hold the packet is ignored"
        );
        assert_eq!(
            d.busy(1, &first.worker, 0.0, 0.25),
            Some(Assignment {
                packet_id: 1,
                worker: other.to_string()
            })
        );
        // Now both say busy: it stays put and is offered again after the hold, not played
        // back to the first, which was just busy too.
        assert_eq!(d.busy(1, other, 0.1, 0.25), None);
        assert!(d.expire(0.3).is_empty(), "held until 0.35");
        assert_eq!(d.deadlines_missed, 0, "a hold is not a missed deadline");
        let again = d.expire(0.35);
        assert_eq!(again.len(), 1, "offered again after the hold: {again:?}");
        assert_eq!(
            again[0].worker, first.worker,
            "to the other worker than the one that held it"
        );
        // Once the first one's suspicion is over, a busy reply hands over at once again.
        assert_eq!(
            d.busy(1, &first.worker, 1.0, 0.25),
            Some(Assignment {
                packet_id: 1,
                worker: other.to_string()
            })
        );
        let mut d = Dispatcher::new(4);
        d.worker_joined("a", 0.0);
        d.submit(job(1), 0.0).unwrap();
        assert_eq!(
            d.busy(1, "a", 0.0, 0.8),
            None,
            "the only worker is busy: wait"
        );
        assert!(d.expire(0.5).is_empty(), "not before the hold it was given");
        assert_eq!(
            d.expire(0.8),
            vec![Assignment {
                packet_id: 1,
                worker: "a".into()
            }],
            "offered again"
        );
        assert_eq!(d.busy_replies, 1);
        assert_eq!(d.deadlines_missed, 0, "a hold is not a missed deadline");
        assert_eq!(d.unanswered(), 1, "nothing is dropped");
    }
}
