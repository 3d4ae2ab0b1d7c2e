//! Per-stage timing without allocation: fixed log-spaced histograms
//! (copper-rs monitoring, PX4 perf counters), quantiles read from the bins.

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
}
