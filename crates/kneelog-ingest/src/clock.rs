//! Device clocks -> one session clock.
//!
//! The session clock is the clock of the *master* domain (the goniometer unit's): its
//! samples keep their device timestamps exactly. Every other clock domain is mapped onto it
//! through the host's receive clock: for each domain a least-squares line
//! `host = a + b (t_dev - t_dev0)` is fitted to the arrival times, and
//! `t_master = t_master0 + (a_d + b_d (t_d - t_d0) - a_m) / b_m`. The network delay common to
//! both domains cancels in that composition; queueing jitter averages out over the fit.
//! Offset and drift of each domain relative to the master are reported in
//! [`DomainEstimate`] and written to the file (`kneelog.clock`).

use std::collections::BTreeMap;

/// Minimum device-time span of both fits before a non-master domain is mapped, ns.
pub const MIN_SPAN_NS: u64 = 1_000_000_000;
/// Minimum number of packets in both fits before a non-master domain is mapped.
pub const MIN_POINTS: u64 = 20;

/// Running least-squares fit of host arrival time against device time for one domain.
#[derive(Debug, Clone)]
pub struct LineFit {
    t0: u64,
    h0: u64,
    t_last: u64,
    n: u64,
    mean_t: f64,
    mean_h: f64,
    c_th: f64,
    m2_t: f64,
}

impl LineFit {
    /// A fit whose first point is (`t_dev_ns`, `host_ns`).
    pub fn new(t_dev_ns: u64, host_ns: u64) -> Self {
        let mut f = Self {
            t0: t_dev_ns,
            h0: host_ns,
            t_last: t_dev_ns,
            n: 0,
            mean_t: 0.0,
            mean_h: 0.0,
            c_th: 0.0,
            m2_t: 0.0,
        };
        f.add(t_dev_ns, host_ns);
        f
    }

    /// Adds one (device time, host arrival time) point (Welford update, stable for hours).
    pub fn add(&mut self, t_dev_ns: u64, host_ns: u64) {
        let t = t_dev_ns as f64 - self.t0 as f64;
        let h = host_ns as f64 - self.h0 as f64;
        self.n += 1;
        let n = self.n as f64;
        let dt = t - self.mean_t;
        self.mean_t += dt / n;
        self.mean_h += (h - self.mean_h) / n;
        self.c_th += dt * (h - self.mean_h);
        self.m2_t += dt * (t - self.mean_t);
        self.t_last = self.t_last.max(t_dev_ns);
    }

    /// Points in the fit.
    pub fn points(&self) -> u64 {
        self.n
    }

    /// Device-time span covered, ns.
    pub fn span_ns(&self) -> u64 {
        self.t_last.saturating_sub(self.t0)
    }

    /// `(a, b)` of `host - h0 = a + b (t_dev - t0)`, or `None` while the slope is undefined.
    pub fn line(&self) -> Option<(f64, f64)> {
        if self.n < 2 || self.m2_t <= 0.0 {
            return None;
        }
        let b = self.c_th / self.m2_t;
        if !(b.is_finite() && b > 0.0) {
            return None;
        }
        Some((self.mean_h - b * self.mean_t, b))
    }

    /// Enough data for a trustworthy slope.
    pub fn ready(&self) -> bool {
        self.n >= MIN_POINTS && self.span_ns() >= MIN_SPAN_NS && self.line().is_some()
    }
}

/// Offset and drift of one clock domain relative to the session (master) clock.
#[derive(Debug, Clone, PartialEq)]
pub struct DomainEstimate {
    /// Domain id.
    pub domain: u32,
    /// `t_session - t_device` at the domain's first timestamp, ns.
    pub offset_ns: f64,
    /// `(dt_session/dt_device - 1) * 1e6`.
    pub drift_ppm: f64,
    /// Packets in the fit.
    pub points: u64,
}

/// Clock mapping of every domain seen in a recording.
#[derive(Debug, Default)]
pub struct ClockMap {
    master: Option<u32>,
    fits: BTreeMap<u32, LineFit>,
    /// Per domain, (device time, host arrival) of its latest-stamped packet.
    latest: BTreeMap<u32, (u64, u64)>,
}

impl ClockMap {
    /// An empty map with no master yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records the arrival of a packet of `domain` stamped `t_dev_ns` at host time `host_ns`.
    pub fn observe(&mut self, domain: u32, t_dev_ns: u64, host_ns: u64) {
        let latest = self.latest.entry(domain).or_insert((t_dev_ns, host_ns));
        if t_dev_ns >= latest.0 {
            *latest = (t_dev_ns, host_ns);
        }
        self.fits
            .entry(domain)
            .and_modify(|f| f.add(t_dev_ns, host_ns))
            .or_insert_with(|| LineFit::new(t_dev_ns, host_ns));
    }

    /// Chooses the master domain (once; later calls are ignored).
    pub fn set_master(&mut self, domain: u32) {
        self.master.get_or_insert(domain);
    }

    /// The master domain, once chosen.
    pub fn master(&self) -> Option<u32> {
        self.master
    }

    /// The lowest domain id seen (the fallback master when no goniometer speaks).
    pub fn lowest_domain(&self) -> Option<u32> {
        self.fits.keys().next().copied()
    }

    /// True when samples of `domain` can be mapped now.
    pub fn can_map(&self, domain: u32) -> bool {
        match self.master {
            None => false,
            Some(m) if m == domain => true,
            Some(m) => {
                self.fits.get(&m).is_some_and(LineFit::ready)
                    && self.fits.get(&domain).is_some_and(LineFit::ready)
            }
        }
    }

    /// Session time of device time `t_dev_ns` of `domain`; `None` while it cannot be mapped
    /// (use [`ClockMap::map_best_effort`] at the end of a recording).
    pub fn map(&self, domain: u32, t_dev_ns: u64) -> Option<u64> {
        if !self.can_map(domain) {
            return None;
        }
        self.map_best_effort(domain, t_dev_ns)
    }

    /// Like [`ClockMap::map`] but with whatever fit exists (slope 1 assumed when a fit has no
    /// slope yet); `None` only without a master or without any packet of `domain`.
    pub fn map_best_effort(&self, domain: u32, t_dev_ns: u64) -> Option<u64> {
        let m = self.master?;
        if m == domain {
            return Some(t_dev_ns);
        }
        let fm = self.fits.get(&m)?;
        let fd = self.fits.get(&domain)?;
        let (am, bm) = fm.line().unwrap_or((0.0, 1.0));
        let (ad, bd) = fd.line().unwrap_or((0.0, 1.0));
        let t_rel = t_dev_ns as f64 - fd.t0 as f64;
        // Host time relative to the master fit's own origin.
        let h = (fd.h0 as f64 - fm.h0 as f64) + ad + bd * t_rel;
        let tm_rel = (h - am) / bm;
        let t = fm.t0 as f64 + tm_rel;
        if !t.is_finite() || t < 0.0 {
            return Some(0);
        }
        Some(t.round() as u64)
    }

    /// Session time at host time `host_ns`: the latest master sample's time, advanced by
    /// the host time since it arrived at the master fit's rate (1 while it has none), so an
    /// operator's mark lands on what was arriving then (a whole-session fit would carry a
    /// sender's uneven start into every mark). `None` before any master packet.
    pub fn session_time_at_host(&self, host_ns: u64) -> Option<u64> {
        let m = self.master?;
        let &(t_last, h_last) = self.latest.get(&m)?;
        let bm = self
            .fits
            .get(&m)
            .and_then(LineFit::line)
            .map_or(1.0, |l| l.1);
        let t = t_last as f64 + (host_ns as f64 - h_last as f64) / bm;
        if !t.is_finite() || t < 0.0 {
            return Some(0);
        }
        Some(t.round() as u64)
    }

    /// Host arrival time of the master's latest-stamped packet.
    pub fn latest_host(&self) -> Option<u64> {
        self.latest.get(&self.master?).map(|l| l.1)
    }

    /// Offset and drift of every domain relative to the master, in domain order.
    pub fn estimates(&self) -> Vec<DomainEstimate> {
        let Some(m) = self.master else {
            return Vec::new();
        };
        let bm = self
            .fits
            .get(&m)
            .and_then(LineFit::line)
            .map_or(1.0, |l| l.1);
        self.fits
            .iter()
            .map(|(&d, f)| {
                if d == m {
                    return DomainEstimate {
                        domain: d,
                        offset_ns: 0.0,
                        drift_ppm: 0.0,
                        points: f.points(),
                    };
                }
                let bd = f.line().map_or(1.0, |l| l.1);
                let t0 = f.t0;
                let offset = self
                    .map_best_effort(d, t0)
                    .map_or(0.0, |t| t as f64 - t0 as f64);
                DomainEstimate {
                    domain: d,
                    offset_ns: offset,
                    drift_ppm: (bd / bm - 1.0) * 1e6,
                    points: f.points(),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random jitter in [0, 1).
    fn jitter(i: u64) -> f64 {
        let mut x = i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
        x ^= x >> 29;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^= x >> 32;
        (x >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn host_time_maps_to_the_latest_master_sample() {
        let mut c = ClockMap::new();
        assert_eq!(c.session_time_at_host(5), None);
        c.set_master(0);
        // A sender at 20x real time that stalled for 1 s of host time after its first packet.
        let t0 = 1_000_000_000_000u64;
        c.observe(0, t0, 0);
        for k in 1..=100u64 {
            c.observe(0, t0 + k * 10_000_000, 1_000_000_000 + k * 500_000);
        }
        let t = c.session_time_at_host(1_050_000_000 + 1_000_000).unwrap();
        // 1 ms after the last arrival is 20 ms of session time at 20x; the stall bends the
        // fitted rate (to ~1/9), so 9 ms are added: 11 ms off, where the whole-session fit
        // would put the mark 190 ms early.
        let want = t0 + 1_000_000_000 + 20_000_000;
        assert!(t.abs_diff(want) < 15_000_000, "{t} vs {want}");
        assert_eq!(
            c.session_time_at_host(1_050_000_000),
            Some(t0 + 1_000_000_000)
        );
    }

    #[test]
    fn recovers_offset_and_drift_of_a_second_domain() {
        // Master: session clock starting at 1e18; slave: offset -5 s, runs 100 ppm fast.
        let (offset_ns, drift_ppm) = (-5.0e9, 100.0);
        let mut c = ClockMap::new();
        c.set_master(0);
        let t_start = 1_000_000_000_000_000_000u64;
        let host0 = 777_000_000u64;
        let mut worst: f64 = 0.0;
        let mut probe = Vec::new();
        for k in 0..6000u64 {
            let t = t_start + k * 10_000_000;
            // True session time t maps to host time (t - t_start) + 2 ms delay + jitter.
            let host = |i: u64| host0 + (t - t_start) + 2_000_000 + (jitter(i) * 300_000.0) as u64;
            c.observe(0, t, host(2 * k));
            let t_dev = ((t - t_start) as f64 * (1.0 + drift_ppm * 1e-6) + t_start as f64
                - offset_ns) as u64;
            c.observe(1, t_dev, host(2 * k + 1));
            probe.push((t, t_dev));
        }
        assert!(c.can_map(1));
        for (t, t_dev) in probe.iter().step_by(97) {
            let m = c.map(1, *t_dev).unwrap() as f64;
            worst = worst.max((m - *t as f64).abs());
        }
        assert!(worst < 50_000.0, "worst mapping error {worst} ns");
        let e = c.estimates();
        assert_eq!(e.len(), 2);
        assert!((e[1].offset_ns - offset_ns).abs() < 50_000.0, "{:?}", e[1]);
        // The slave runs fast: session time advances (1/(1+d)) per device tick.
        let expected = (1.0 / (1.0 + drift_ppm * 1e-6) - 1.0) * 1e6;
        assert!((e[1].drift_ppm - expected).abs() < 2.0, "{:?}", e[1]);
        assert_eq!(c.map(0, 42), Some(42));
    }

    #[test]
    fn unmapped_until_both_fits_are_ready() {
        let mut c = ClockMap::new();
        c.observe(1, 100, 5);
        assert_eq!(c.map(1, 100), None);
        c.set_master(0);
        assert_eq!(c.map(1, 100), None);
        assert_eq!(c.map_best_effort(1, 100), None);
        c.observe(0, 1000, 6);
        assert!(!c.can_map(1));
        assert!(c.map_best_effort(1, 100).is_some());
    }
}
