//! Per-stage timing without allocation: fixed log-spaced histograms
//! (copper-rs monitoring, PX4 perf counters), quantiles read from the bins.

use std::cell::Cell;
use std::time::Instant;

use serde::Serialize;

/// 40 bins per decade (6 % wide) from 1 µs to 10 s.
const PER_DECADE: usize = 40;
const DECADES: usize = 7;
const BINS: usize = PER_DECADE * DECADES;

#[derive(Debug, Clone)]
pub struct Histogram {
    bins: [u32; BINS],
    count: u64,
    max_us: u64,
    sum_us: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self { bins: [0; BINS], count: 0, max_us: 0, sum_us: 0 }
    }
}

/// Median, 90th, 99th percentile and maximum in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Summary {
    pub median: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub count: u64,
}

impl Histogram {
    fn bin(us: u64) -> usize {
        if us <= 1 {
            return 0;
        }
        (((us as f64).log10() * PER_DECADE as f64) as usize).min(BINS - 1)
    }

    pub fn record(&mut self, us: u64) {
        self.bins[Self::bin(us)] += 1;
        self.count += 1;
        self.max_us = self.max_us.max(us);
        self.sum_us += us;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    /// Adds another histogram's samples.
    pub fn merge(&mut self, o: &Histogram) {
        for (a, b) in self.bins.iter_mut().zip(o.bins.iter()) {
            *a += b;
        }
        self.count += o.count;
        self.max_us = self.max_us.max(o.max_us);
        self.sum_us += o.sum_us;
    }

    /// The q-quantile in µs: geometric centre of the bin holding it, never above the maximum.
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0u64;
        for (i, &b) in self.bins.iter().enumerate() {
            seen += u64::from(b);
            if seen >= rank {
                let centre = 10f64.powf((i as f64 + 0.5) / PER_DECADE as f64);
                return centre.min(self.max_us as f64);
            }
        }
        self.max_us as f64
    }

    pub fn summary(&self) -> Summary {
        Summary {
            median: self.quantile_us(0.5) / 1000.0,
            p90: self.quantile_us(0.9) / 1000.0,
            p99: self.quantile_us(0.99) / 1000.0,
            max: self.max_us as f64 / 1000.0,
            count: self.count,
        }
    }
}

/// The stages of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// From the frame's arrival to the start of its processing.
    Wait,
    Pyramid,
    Track,
    Detect,
    Solve,
    Publish,
    /// The whole frame, pyramid to publish.
    Total,
}

impl Stage {
    pub const ALL: [Stage; 7] =
        [Stage::Wait, Stage::Pyramid, Stage::Track, Stage::Detect, Stage::Solve, Stage::Publish, Stage::Total];
    pub fn name(self) -> &'static str {
        match self {
            Stage::Wait => "wait",
            Stage::Pyramid => "pyramid",
            Stage::Track => "track",
            Stage::Detect => "detect",
            Stage::Solve => "solve",
            Stage::Publish => "publish",
            Stage::Total => "total",
        }
    }
}

/// One histogram per stage plus the last frame's figures.
#[derive(Debug, Clone, Default)]
pub struct StageTimes {
    hist: [Histogram; 7],
    /// The last frame's time per stage, µs (indexed like [`Stage::ALL`]).
    pub last_us: [u64; 7],
}

impl StageTimes {
    pub fn record(&mut self, s: Stage, us: u64) {
        self.hist[s as usize].record(us);
        self.last_us[s as usize] = us;
    }
    pub fn get(&self, s: Stage) -> &Histogram {
        &self.hist[s as usize]
    }
    /// Adds another run's histograms.
    pub fn merge(&mut self, o: &StageTimes) {
        for (a, b) in self.hist.iter_mut().zip(o.hist.iter()) {
            a.merge(b);
        }
    }
}

/// How compute time reaches the loop's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Timing {
    /// Compute takes no time on the loop's clock: a simulated run is
    /// deterministic, budgets always hold. Stage times are still measured.
    Free,
    /// The measured compute time times `scale` (1 on the target; in the HIL
    /// `--cpu-scale K` stands in for a CPU K times slower than this one).
    Measured { scale: f64 },
    /// Compute time from the work each stage did ([`CostModel`]) times
    /// `scale`: deterministic on every machine, so an overload case can be
    /// asserted in CI.
    Modelled { model: CostModel, scale: f64 },
}

/// Where a stretch of compute started. With a scale other than 1 it also
/// holds the thread's CPU time, because only that stands for work a core
/// `scale` times slower does `scale` times slower: the rest of the wall time
/// (the thread preempted, a VM's stolen time) is added once, not `scale`
/// times. On the target (scale 1) it is the wall clock alone.
///
/// Reading the thread's CPU clock is a system call (about 1 µs on this
/// project's x86 VM, against 30 ns for the wall clock); the loop reads it a
/// dozen times a frame. Those reads are the instrument, not the loop's work,
/// and the target never makes them, so they count once, not `scale` times.
#[derive(Debug, Clone, Copy)]
pub struct Mark {
    wall: Instant,
    cpu_ns: Option<u64>,
    /// This thread's CPU-clock reads before this mark's own.
    reads: u64,
}

impl Mark {
    pub fn now(timing: &Timing) -> Self {
        let reads = CPU_READS.with(Cell::get);
        let cpu_ns = match timing {
            Timing::Measured { scale } if *scale != 1.0 => thread_cpu_ns(),
            _ => None,
        };
        Self { wall: Instant::now(), cpu_ns, reads }
    }

    /// Wall time since the mark, µs.
    pub fn wall_us(&self) -> f64 {
        self.wall.elapsed().as_secs_f64() * 1e6
    }

    /// The time since the mark on a core `scale` times slower, µs: CPU
    /// time x scale plus the wall time the thread did not run. The CPU-clock
    /// reads since the mark (half of its own, those in between, half of
    /// this one's) are taken out of the CPU time and left in once.
    pub fn scaled_us(&self, scale: f64) -> f64 {
        let wall = self.wall_us();
        let c1 = thread_cpu_ns();
        self.scaled_at(wall, c1, CPU_READS.with(Cell::get), scale)
    }

    /// [`Mark::scaled_us`] with the clocks read by the caller: `wall` µs
    /// since the mark, the thread's CPU clock `c1` ns and its read count
    /// `reads_now` (which includes the read of `c1`). Split out so the rule
    /// is tested with clocks that do not depend on the host's load.
    fn scaled_at(&self, wall: f64, c1: Option<u64>, reads_now: u64, scale: f64) -> f64 {
        match (self.cpu_ns, c1) {
            (Some(c0), Some(c1)) => {
                let reads = reads_now.saturating_sub(self.reads + 1);
                let cpu = (c1.saturating_sub(c0) as f64 * 1e-3).min(wall);
                scale_work(wall, cpu, reads as f64 * cpu_read_us(), scale)
            }
            _ => wall * scale,
        }
    }
}

/// Wall time `wall` of which `cpu` was the thread's CPU time and `reads_us`
/// of that the clock's own reads, on a core `scale` times slower, µs.
fn scale_work(wall: f64, cpu: f64, reads_us: f64, scale: f64) -> f64 {
    let work = (cpu - reads_us).max(0.0);
    work * scale + (wall - work)
}

thread_local! {
    /// CPU-clock reads made by this thread (see [`Mark`]).
    static CPU_READS: Cell<u64> = const { Cell::new(0) };
    /// What one read costs this thread, µs, measured at its first use.
    static CPU_READ_US: Cell<Option<f64>> = const { Cell::new(None) };
}

/// The CPU time one read of the thread's CPU clock takes, µs: the smallest
/// of 32 back-to-back differences (a difference is one read's cost; the
/// smallest is one the thread was not interrupted in).
fn cpu_read_us() -> f64 {
    CPU_READ_US.with(|c| {
        if let Some(v) = c.get() {
            return v;
        }
        let mut prev = thread_cpu_ns();
        let mut best = u64::MAX;
        for _ in 0..32 {
            let now = thread_cpu_ns();
            if let (Some(a), Some(b)) = (prev, now) {
                best = best.min(b.saturating_sub(a));
            }
            prev = now;
        }
        let v = if best == u64::MAX { 0.0 } else { best as f64 * 1e-3 };
        c.set(Some(v));
        v
    })
}

/// This thread's CPU time, µs (`None` where the platform has no such clock).
pub fn thread_cpu_us() -> Option<f64> {
    thread_cpu_ns().map(|ns| ns as f64 * 1e-3)
}

/// This thread's CPU time, ns (CLOCK_THREAD_CPUTIME_ID); counts the read.
#[cfg(unix)]
fn thread_cpu_ns() -> Option<u64> {
    CPU_READS.with(|c| c.set(c.get() + 1));
    let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID).ok()?;
    Some(u64::try_from(t.tv_sec()).ok()? * 1_000_000_000 + u64::try_from(t.tv_nsec()).ok()?)
}

#[cfg(not(unix))]
fn thread_cpu_ns() -> Option<u64> {
    None
}

impl Timing {
    pub fn scale(&self) -> f64 {
        match self {
            Self::Free => 1.0,
            Self::Measured { scale } | Self::Modelled { scale, .. } => *scale,
        }
    }
    /// Whether compute advances the loop's clock.
    pub fn takes_time(&self) -> bool {
        !matches!(self, Self::Free)
    }
}

/// The work of one stage, as counted by the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Work {
    /// Pixels of the pyramid levels built (base plus the levels above).
    Pyramid { pixels: usize },
    /// Point-levels tracked (each point once per pyramid level it was
    /// tracked on), and pyramid pixels the fallback built on demand.
    Track { point_levels: usize, pyramid_pixels: usize },
    /// Pixels scored by the top-up (their gradients included).
    Detect { pixels: usize },
    /// Points into the solve and the rejection's hypotheses.
    Solve { points: usize, hypotheses: usize },
    /// Reading the link and the sonar, building and sending messages.
    Io,
}

/// Per-unit costs in µs on the reference machine (this project's 2-core
/// x86 CI machine, release build; `scale` stretches them to a slower CPU).
/// Pyramid, track and detect: the medians over the frames of a
/// deterministic `dash200` flight (`scripts/fit-cost-model.py` on its
/// `--report` frames.csv, 2026-12-21; the same host's 10th percentiles were
/// 250 µs/Mpx, 2.4 µs and 4400 µs/Mpx, its speed varies by half from hour
/// to hour). Solve and I/O from the first fit (issue 17); the solve's
/// 1.4 µs per point at 34 hypotheses matches that flight's 1.3.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostModel {
    pub pyramid_us_per_mpx: f64,
    pub track_us_per_point_level: f64,
    pub detect_us_per_mpx: f64,
    pub solve_us_per_point: f64,
    pub solve_us_per_hypothesis_point: f64,
    pub io_us: f64,
}

impl Default for CostModel {
    fn default() -> Self {
        Self {
            pyramid_us_per_mpx: 375.0,
            track_us_per_point_level: 3.5,
            detect_us_per_mpx: 6200.0,
            solve_us_per_point: 0.4,
            solve_us_per_hypothesis_point: 0.03,
            io_us: 20.0,
        }
    }
}

impl CostModel {
    /// Modelled µs of one stage's work (unscaled).
    pub fn cost_us(&self, w: Work) -> f64 {
        match w {
            Work::Pyramid { pixels } => self.pyramid_us_per_mpx * pixels as f64 * 1e-6,
            Work::Track { point_levels, pyramid_pixels } => {
                self.track_us_per_point_level * point_levels as f64
                    + self.pyramid_us_per_mpx * pyramid_pixels as f64 * 1e-6
            }
            Work::Detect { pixels } => self.detect_us_per_mpx * pixels as f64 * 1e-6,
            Work::Solve { points, hypotheses } => {
                self.solve_us_per_point * points as f64
                    + self.solve_us_per_hypothesis_point * (points * hypotheses) as f64
            }
            Work::Io => self.io_us,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_within_a_bin() {
        let mut h = Histogram::default();
        for us in 1..=1000u64 {
            h.record(us * 10); // 10 µs .. 10 ms uniform
        }
        let med = h.quantile_us(0.5);
        assert!((med / 5000.0 - 1.0).abs() < 0.07, "{med}");
        let p90 = h.quantile_us(0.9);
        assert!((p90 / 9000.0 - 1.0).abs() < 0.07, "{p90}");
        assert_eq!(h.summary().max, 10.0);
        assert_eq!(Histogram::default().summary().median, 0.0);
    }

    #[test]
    fn a_scaled_mark_scales_the_threads_work_not_its_waiting() {
        let m = Mark::now(&Timing::Measured { scale: 8.0 });
        let c0 = m.cpu_ns;
        assert!(c0.is_some(), "this platform has a thread CPU clock");
        let c0 = c0.unwrap_or(0);
        let read = cpu_read_us();
        // Asleep (injected clocks: 20 ms of wall, 5 µs of CPU, the read of
        // c1 the only one): 20 ms stay about 20 ms, not 160.
        let asleep = m.scaled_at(20_000.0, Some(c0 + 5_000), m.reads + 1, 8.0);
        assert!((asleep - (20_000.0 + 7.0 * 5.0)).abs() < 1e-6, "{asleep}");
        // Busy (20 ms of wall, 20 ms of CPU): x 8.
        let busy = m.scaled_at(20_000.0, Some(c0 + 20_000_000), m.reads + 1, 8.0);
        assert!((busy - 160_000.0).abs() < 1e-6, "{busy}");
        // Half of it preempted: the work x 8, the rest once.
        let half = m.scaled_at(20_000.0, Some(c0 + 10_000_000), m.reads + 1, 8.0);
        assert!((half - 90_000.0).abs() < 1e-6, "{half}");
        // 100 reads in between count once: 100 x read off the x 8.
        let reads = m.scaled_at(20_000.0, Some(c0 + 20_000_000), m.reads + 101, 8.0);
        assert!((reads - (160_000.0 - 700.0 * read)).abs() < 1e-6, "{reads}");
        // A CPU clock ahead of the wall (a coarse clock) is capped at the wall.
        let ahead = m.scaled_at(20_000.0, Some(c0 + 30_000_000), m.reads + 1, 8.0);
        assert!((ahead - 160_000.0).abs() < 1e-6, "{ahead}");
        // Without a CPU clock at the end: the wall x scale.
        assert!((m.scaled_at(1_000.0, None, 0, 8.0) - 8_000.0).abs() < 1e-9);
        // Unscaled (the target), the mark is the wall clock alone.
        let u = Mark::now(&Timing::Measured { scale: 1.0 });
        assert!(u.cpu_ns.is_none());
        // Work counts x scale: spin until the thread has used 2 ms of CPU.
        let w = Mark::now(&Timing::Measured { scale: 8.0 });
        let c0 = w.cpu_ns.unwrap_or(0);
        // (The real clocks only here: spinning for 2 ms of CPU is a lower
        // bound the host's load cannot break.)
        // Work, not clock reads (those count once): check the clock rarely.
        let mut x = 1u64;
        while thread_cpu_ns().unwrap_or(u64::MAX) < c0 + 2_000_000 {
            for _ in 0..200_000 {
                x = std::hint::black_box(x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1));
            }
        }
        // 2 ms x 8, less the few reads in between (a few µs x 8).
        assert!(w.scaled_us(8.0) >= 15_000.0, "{}", w.scaled_us(8.0));
    }

    /// Without timing anything (a timed check is flaky on a shared machine):
    /// every read is counted, and the reads' time counts once, the rest x scale.
    #[test]
    fn the_clocks_own_reads_count_once() {
        let before = CPU_READS.with(Cell::get);
        for _ in 0..2000 {
            std::hint::black_box(thread_cpu_ns());
        }
        assert_eq!(CPU_READS.with(Cell::get) - before, 2000);
        assert!(cpu_read_us() > 0.0, "a read costs something");
        // 2.4 ms of wall, all of it CPU, 2 ms of it reads: 0.4 x 8 + 2.0.
        assert!((scale_work(2400.0, 2400.0, 2000.0, 8.0) - 5200.0).abs() < 1e-9);
        // Nothing but reads: the wall time once.
        assert!((scale_work(2400.0, 2400.0, 2400.0, 8.0) - 2400.0).abs() < 1e-9);
        // A read estimate above the CPU time never makes the work negative.
        assert!((scale_work(2400.0, 2000.0, 3000.0, 8.0) - 2400.0).abs() < 1e-9);
    }
}
