//! Rolling statistics (hz, delay) and drop counting from sequence gaps.

use std::collections::{HashMap, VecDeque};

/// The last `cap` values of a series.
#[derive(Debug, Clone)]
pub struct Window {
    cap: usize,
    v: VecDeque<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub min: f64,
    pub max: f64,
    pub std: f64,
    pub p50: f64,
    pub p99: f64,
}

impl Window {
    pub fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(1),
            v: VecDeque::new(),
        }
    }

    pub fn push(&mut self, x: f64) {
        if self.v.len() == self.cap {
            self.v.pop_front();
        }
        self.v.push_back(x);
    }

    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }

    pub fn clear(&mut self) {
        self.v.clear();
    }

    pub fn summary(&self) -> Option<Summary> {
        let n = self.v.len();
        if n == 0 {
            return None;
        }
        let mean = self.v.iter().sum::<f64>() / n as f64;
        let var = self.v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let mut s: Vec<f64> = self.v.iter().copied().collect();
        s.sort_by(f64::total_cmp);
        Some(Summary {
            n,
            mean,
            min: s[0],
            max: s[n - 1],
            std: var.sqrt(),
            p50: percentile(&s, 0.50),
            p99: percentile(&s, 0.99),
        })
    }
}

/// Nearest-rank percentile of sorted data.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Counts messages lost between a publisher and us: gaps in the header sequence, per producer
/// generation (a restarted or swapped instance starts its own sequence).
#[derive(Debug, Default, Clone)]
pub struct DropCounter {
    last: HashMap<u32, u64>,
    pub received: u64,
    pub dropped: u64,
}

impl DropCounter {
    pub fn observe(&mut self, generation: u32, seq: u64) {
        self.received += 1;
        // A sequence going backwards is a new instance with the same generation (or a replay
        // loop): start over rather than count a huge gap.
        if let Some(&last) = self.last.get(&generation)
            && seq > last + 1
        {
            self.dropped += seq - last - 1;
        }
        self.last.insert(generation, seq);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_summary() {
        let mut w = Window::new(4);
        for x in [10.0, 1.0, 2.0, 3.0, 4.0] {
            w.push(x);
        }
        let s = w.summary().unwrap();
        assert_eq!((s.n, s.min, s.max, s.mean), (4, 1.0, 4.0, 2.5));
        assert!((s.std - 1.118).abs() < 1e-3);
        assert_eq!(s.p50, 2.0);
        assert_eq!(s.p99, 4.0);
        assert!(Window::new(3).summary().is_none());
    }

    #[test]
    fn drops_from_gaps_per_generation() {
        let mut d = DropCounter::default();
        for s in [5, 6, 9, 10] {
            d.observe(0, s);
        }
        d.observe(1, 1); // new generation: no gap against generation 0
        d.observe(1, 3);
        d.observe(0, 2); // restarted: no negative gap
        assert_eq!((d.received, d.dropped), (7, 3));
    }
}
