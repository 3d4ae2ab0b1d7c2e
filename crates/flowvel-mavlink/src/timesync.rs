//! Mapping the autopilot's boot time onto our clock.
//!
//! Offset `o` with `t_autopilot = t_ours + o`. Two estimators, both
//! minimum-delay filters over a sliding window (the sample that travelled
//! fastest is the least biased):
//! - TIMESYNC round trips: we send `ts1 = our ns`, the autopilot answers with
//!   `tc1 = its ns`; `o = tc1 - (ts1 + rtt / 2)`, best = smallest `rtt`.
//! - passive, before the first round trip: every message with a boot time
//!   gives `t_boot - t_arrival = o - delay`; its maximum has the least delay.

use flowvel_msgs::Micros;

const WINDOW: usize = 16;

#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    offset_us: i64,
    cost_us: i64,
}

#[derive(Debug, Clone)]
pub struct TimeSync {
    rtt: [Sample; WINDOW],
    n_rtt: usize,
    next_rtt: usize,
    passive: [Sample; WINDOW],
    n_passive: usize,
    next_passive: usize,
    /// Time of the last passive slot change: one slot per 500 ms, so the window spans ~8 s.
    passive_slot_start: Micros,
    pending: [i64; 4],
    pub round_trips: u64,
}

impl Default for TimeSync {
    fn default() -> Self {
        Self::new()
    }
}

impl TimeSync {
    pub fn new() -> Self {
        Self {
            rtt: [Sample::default(); WINDOW],
            n_rtt: 0,
            next_rtt: 0,
            passive: [Sample::default(); WINDOW],
            n_passive: 0,
            next_passive: 0,
            passive_slot_start: 0,
            pending: [i64::MIN; 4],
            round_trips: 0,
        }
    }

    /// The `ts1` (ns) of a request sent now; remembered to match the answer.
    pub fn request(&mut self, now_us: Micros) -> i64 {
        let ts1 = now_us as i64 * 1000;
        self.pending.rotate_right(1);
        self.pending[0] = ts1;
        ts1
    }

    /// An answer to one of our requests (`tc1 != 0`, `ts1` ours). Returns
    /// false when it does not match a pending request.
    pub fn on_reply(&mut self, tc1_ns: i64, ts1_ns: i64, now_us: Micros) -> bool {
        if tc1_ns == 0 || !self.pending.contains(&ts1_ns) {
            return false;
        }
        let sent_us = ts1_ns / 1000;
        let rtt = now_us as i64 - sent_us;
        if rtt < 0 {
            return false;
        }
        let offset_us = tc1_ns / 1000 - (sent_us + rtt / 2);
        self.rtt[self.next_rtt] = Sample { offset_us, cost_us: rtt };
        self.next_rtt = (self.next_rtt + 1) % WINDOW;
        self.n_rtt = (self.n_rtt + 1).min(WINDOW);
        self.round_trips += 1;
        true
    }

    /// A message stamped `t_boot_us` by the autopilot arrived at `now_us`.
    pub fn on_stamped(&mut self, t_boot_us: u64, now_us: Micros) {
        let o = t_boot_us as i64 - now_us as i64;
        if self.n_passive == 0 || now_us >= self.passive_slot_start + 500_000 {
            self.passive_slot_start = now_us;
            self.passive[self.next_passive] = Sample { offset_us: o, cost_us: -o };
            self.next_passive = (self.next_passive + 1) % WINDOW;
            self.n_passive = (self.n_passive + 1).min(WINDOW);
        } else {
            let cur = (self.next_passive + WINDOW - 1) % WINDOW;
            if o > self.passive[cur].offset_us {
                self.passive[cur] = Sample { offset_us: o, cost_us: -o };
            }
        }
    }

    fn best(s: &[Sample]) -> Option<Sample> {
        s.iter().copied().min_by_key(|x| x.cost_us)
    }

    /// Current offset estimate (autopilot minus ours), µs, if any.
    pub fn offset_us(&self) -> Option<i64> {
        Self::best(&self.rtt[..self.n_rtt]).or_else(|| Self::best(&self.passive[..self.n_passive])).map(|s| s.offset_us)
    }

    /// Whether the offset comes from round trips (true) or arrival times.
    pub fn is_synced(&self) -> bool {
        self.n_rtt > 0
    }

    /// An autopilot boot time in µs on our clock (arrival time if unsynced).
    pub fn to_local(&self, t_boot_us: u64, arrival_us: Micros) -> Micros {
        match self.offset_us() {
            Some(o) => (t_boot_us as i64 - o).max(0) as Micros,
            None => arrival_us,
        }
    }

    /// Our time in the autopilot's boot time, µs (for stamps we send).
    pub fn to_autopilot(&self, t_us: Micros) -> u64 {
        match self.offset_us() {
            Some(o) => (t_us as i64 + o).max(0) as u64,
            None => t_us,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_picks_the_fastest_sample() {
        let mut ts = TimeSync::new();
        let true_offset = 5_000_000i64; // autopilot booted 5 s before us
                                        // Three requests with asymmetric delays; the fastest is 200 us each way.
        for (k, (up, down)) in [(3000, 500), (200, 200), (100, 4000)].iter().enumerate() {
            let sent = 1_000_000 + k as u64 * 100_000;
            let ts1 = ts.request(sent);
            let tc1 = (sent as i64 + up + true_offset) * 1000;
            assert!(ts.on_reply(tc1, ts1, sent + (*up + *down) as u64));
        }
        assert_eq!(ts.offset_us(), Some(true_offset));
        assert!(ts.is_synced());
        assert_eq!(ts.to_local(6_000_000, 0), 1_000_000);
    }

    #[test]
    fn replies_to_others_are_ignored() {
        let mut ts = TimeSync::new();
        assert!(!ts.on_reply(123_000, 42, 10));
        assert!(!ts.on_reply(0, 0, 10));
        assert_eq!(ts.offset_us(), None);
        assert_eq!(ts.to_local(77, 99), 99);
    }

    #[test]
    fn passive_takes_least_delayed_arrival() {
        let mut ts = TimeSync::new();
        // Autopilot clock = ours + 2 s; delays 3 ms, 1 ms, 7 ms.
        for (t, d) in [(10_000u64, 3000u64), (20_000, 1000), (30_000, 7000)] {
            ts.on_stamped(t + 2_000_000, t + d);
        }
        assert_eq!(ts.offset_us(), Some(2_000_000 - 1000));
        assert!(!ts.is_synced());
    }
}
