//! Which worker gets each packet. Zenoh has no consumer groups, so the drone addresses one live
//! worker per packet (least outstanding, then round robin), remembers the packet until its
//! answer comes back, and hands it to another worker when the first one's liveliness token
//! disappears. Exactly one worker gets each packet while workers stay up; none is lost when
//! one crashes.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

/// A packet waiting for its answer.
#[derive(Debug, Clone)]
pub struct Job {
    /// Frame the packet carries (unique per drone).
    pub frame_id: u64,
    /// Insight (true) or Context packet.
    pub insight: bool,
    /// The encoded message.
    pub payload: Arc<Vec<u8>>,
}

/// Where a job should go now.
/// How many answered packets the dispatcher remembers the workers of.
const RECENT: usize = 256;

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
    /// Frame.
    pub frame_id: u64,
    /// Worker chosen.
    pub worker: String,
}

/// Live workers and the jobs each holds.
#[derive(Debug, Default)]
pub struct Dispatcher {
    workers: BTreeMap<String, usize>,
    pending: BTreeMap<u64, (Job, Option<String>)>,
    /// Every worker each pending packet was ever sent to: only they may answer it.
    addressed: BTreeMap<u64, Vec<String>>,
    /// The same for the last [`RECENT`] answered packets, to tell a duplicate from a forgery.
    recent: VecDeque<(u64, Vec<String>)>,
    waiting: VecDeque<u64>,
    turn: usize,
    max_waiting: usize,
    /// Jobs given to a second worker because the first left.
    pub redispatched: u64,
    /// Jobs dropped because no worker was up and the waiting line was full.
    pub dropped: u64,
}

impl Dispatcher {
    /// Holds at most `max_waiting` jobs while no worker is up.
    pub fn new(max_waiting: usize) -> Self {
        Self { max_waiting: max_waiting.max(1), ..Self::default() }
    }

    /// Live workers.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    /// Jobs sent and not answered, plus those waiting for a worker.
    pub fn unanswered(&self) -> usize {
        self.pending.len()
    }

    /// Jobs currently held by workers.
    pub fn in_flight(&self) -> usize {
        self.pending.values().filter(|(_, w)| w.is_some()).count()
    }

    /// The job of a frame, if still pending.
    pub fn job(&self, frame_id: u64) -> Option<&Job> {
        self.pending.get(&frame_id).map(|(j, _)| j)
    }

    fn choose(&mut self) -> Option<String> {
        let least = *self.workers.values().min()?;
        let tied: Vec<&String> = self.workers.iter().filter(|(_, &n)| n == least).map(|(w, _)| w).collect();
        let w = tied[self.turn % tied.len()].clone();
        self.turn = self.turn.wrapping_add(1);
        *self.workers.get_mut(&w).expect("chosen from the map") += 1;
        Some(w)
    }

    /// A new job: where to send it, or `None` if it waits for a worker.
    pub fn submit(&mut self, job: Job) -> Option<Assignment> {
        let frame_id = job.frame_id;
        let worker = self.choose();
        if worker.is_none() {
            if self.waiting.len() >= self.max_waiting {
                if let Some(old) = self.waiting.pop_front() {
                    self.pending.remove(&old);
                    self.addressed.remove(&old);
                    self.dropped += 1;
                }
            }
            self.waiting.push_back(frame_id);
        }
        if let Some(w) = &worker {
            self.addressed.entry(frame_id).or_default().push(w.clone());
        }
        self.pending.insert(frame_id, (job, worker.clone()));
        worker.map(|worker| Assignment { frame_id, worker })
    }

    /// Worker `worker` answered `frame_id`: accepted only from a worker the packet was sent to.
    pub fn answered(&mut self, frame_id: u64, worker: &str) -> Answered {
        let Some((_, current)) = self.pending.get(&frame_id) else {
            // Answered already: a duplicate if this worker had it, else refused (so is an
            // answer to a packet never sent, or one too old to remember).
            let had_it = self.recent.iter().any(|(f, ws)| *f == frame_id && ws.iter().any(|w| w == worker));
            return if had_it { Answered::Duplicate } else { Answered::NotAddressed };
        };
        let addressed = current.as_deref() == Some(worker) || self.addressed.get(&frame_id).is_some_and(|ws| ws.iter().any(|w| w == worker));
        if !addressed {
            return Answered::NotAddressed;
        }
        let (_, current) = self.pending.remove(&frame_id).expect("looked up above");
        if self.recent.len() >= RECENT {
            self.recent.pop_front();
        }
        self.recent.push_back((frame_id, self.addressed.remove(&frame_id).unwrap_or_default()));
        match current {
            Some(w) => {
                if let Some(n) = self.workers.get_mut(&w) {
                    *n = n.saturating_sub(1);
                }
            }
            None => self.waiting.retain(|&f| f != frame_id),
        }
        Answered::Accepted
    }

    /// A worker's token appeared: it takes load at once, starting with the waiting jobs.
    pub fn worker_joined(&mut self, worker: &str) -> Vec<Assignment> {
        self.workers.entry(worker.to_string()).or_insert(0);
        self.assign_waiting()
    }

    /// A worker's token disappeared: its jobs go to the others (or wait).
    pub fn worker_left(&mut self, worker: &str) -> Vec<Assignment> {
        if self.workers.remove(worker).is_none() {
            return Vec::new();
        }
        let orphans: Vec<u64> = self.pending.iter().filter(|(_, (_, w))| w.as_deref() == Some(worker)).map(|(&f, _)| f).collect();
        // Oldest first, ahead of anything that was already waiting.
        for &f in orphans.iter().rev() {
            if let Some(entry) = self.pending.get_mut(&f) {
                entry.1 = None;
            }
            self.waiting.push_front(f);
            self.redispatched += 1;
        }
        self.assign_waiting()
    }

    fn assign_waiting(&mut self) -> Vec<Assignment> {
        let mut out = Vec::new();
        while !self.workers.is_empty() {
            let Some(frame_id) = self.waiting.pop_front() else { break };
            let Some(worker) = self.choose() else { break };
            if let Some(entry) = self.pending.get_mut(&frame_id) {
                entry.1 = Some(worker.clone());
                self.addressed.entry(frame_id).or_default().push(worker.clone());
                out.push(Assignment { frame_id, worker });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(f: u64) -> Job {
        Job { frame_id: f, insight: true, payload: Arc::new(vec![f as u8]) }
    }

    #[test]
    fn spreads_over_workers_and_acks() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a");
        d.worker_joined("b");
        let a1 = d.submit(job(1)).unwrap();
        let a2 = d.submit(job(2)).unwrap();
        assert_ne!(a1.worker, a2.worker, "least outstanding first");
        assert_eq!(d.answered(1, &a1.worker), Answered::Accepted);
        assert_eq!(d.answered(1, &a1.worker), Answered::Duplicate, "a second answer is a duplicate");
        let a3 = d.submit(job(3)).unwrap();
        assert_eq!(a3.worker, a1.worker, "the idle worker takes the next job");
        assert_eq!(d.unanswered(), 2);
    }

    #[test]
    fn a_leaving_worker_hands_its_jobs_over() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a");
        d.worker_joined("b");
        let jobs: Vec<Assignment> = (0..4).map(|f| d.submit(job(f)).unwrap()).collect();
        let of_a: Vec<u64> = jobs.iter().filter(|a| a.worker == "a").map(|a| a.frame_id).collect();
        let moved = d.worker_left("a");
        assert_eq!(moved.iter().map(|a| a.frame_id).collect::<Vec<_>>(), of_a);
        assert!(moved.iter().all(|a| a.worker == "b"));
        assert_eq!(d.redispatched, of_a.len() as u64);
        assert_eq!(d.unanswered(), 4);
    }

    #[test]
    fn jobs_wait_for_the_first_worker_and_the_line_is_bounded() {
        let mut d = Dispatcher::new(2);
        assert!(d.submit(job(1)).is_none());
        assert!(d.submit(job(2)).is_none());
        assert!(d.submit(job(3)).is_none());
        assert_eq!(d.dropped, 1, "the oldest waiting job is dropped and counted");
        let got = d.worker_joined("w");
        assert_eq!(got.iter().map(|a| a.frame_id).collect::<Vec<_>>(), vec![2, 3]);
        assert!(d.job(1).is_none());
    }

    #[test]
    fn only_a_worker_the_packet_was_sent_to_may_answer_it() {
        let mut d = Dispatcher::new(4);
        d.worker_joined("a");
        d.worker_joined("b");
        let a1 = d.submit(job(1)).unwrap();
        let other = if a1.worker == "a" { "b" } else { "a" };
        assert_eq!(d.answered(1, other), Answered::NotAddressed, "a worker that never got the packet");
        assert_eq!(d.answered(1, "evil"), Answered::NotAddressed, "a worker nobody knows");
        assert_eq!(d.answered(99, &a1.worker), Answered::NotAddressed, "a packet never sent");
        assert_eq!(d.unanswered(), 1, "a refused answer leaves the packet pending");
        // Handed over when its worker leaves: the new worker may answer, and so may the first
        // (it got the packet too, and may only have been partitioned).
        let moved = d.worker_left(&a1.worker);
        assert_eq!(moved[0].worker, other);
        assert_eq!(d.answered(1, &a1.worker), Answered::Accepted);
        assert_eq!(d.answered(1, other), Answered::Duplicate, "the second worker's answer, once answered");
        assert_eq!(d.answered(1, "evil"), Answered::NotAddressed, "still refused once answered");
    }
}
