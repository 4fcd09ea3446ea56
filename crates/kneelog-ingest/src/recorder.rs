//! The recording engine: datagrams in, a session file out. Transport-free (the UDP loop in
//! [`crate::udp`] feeds it), so it is tested with synthetic arrival times.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use kneelog_mcap::{EventKind, Sample, SampleExt, SessionWriter, WriteStats, meta, topics};

use crate::Error;
use crate::clock::{ClockMap, DomainEstimate};
use crate::protocol::{DecodeError, Packet, Payload};
use crate::reorder::{Admission, Release, ReorderBuffer};

/// Name of the metadata record with the ingest counters, written when the file is finished.
pub const INGEST_RECORD: &str = "kneelog.ingest";
/// Name of the metadata record with the clock estimates, written when the file is finished.
pub const CLOCK_RECORD: &str = "kneelog.clock";
/// `/events` label of a sequence gap (kind MARK).
pub const GAP_LABEL: &str = "gap";
/// `/events` label of a device restart (kind MARK).
pub const RESTART_LABEL: &str = "device_restart";
/// `/events` label of the end-of-recording counters (kind MARK).
pub const SUMMARY_LABEL: &str = "ingest_summary";
/// Detail of the END that closes an operator's window still open when the recording ends
/// (written at the last sample's time, so the window has an end and says it was not marked).
pub const CLOSED_AT_END_DETAIL: &str =
    "not ended by the operator: closed at the end of the recording";
/// `/events` label written once when a datagram of one device id too many came (kind MARK).
pub const DEVICE_LIMIT_LABEL: &str = "device_limit";

/// Recorder settings.
#[derive(Debug, Clone)]
pub struct RecorderOptions {
    /// How long a packet waits for a missing earlier one before a gap is declared, ns.
    pub reorder_window_ns: u64,
    /// Packets a device may have waiting before the oldest is forced out.
    pub max_pending: usize,
    /// Packets all devices together may have waiting (reorder buffers and clock wait);
    /// beyond it the oldest is forced out.
    pub max_pending_total: usize,
    /// Device ids recorded; datagrams of further ids are counted and dropped.
    pub max_devices: usize,
    /// How long (host time) to wait for a goniometer to choose the master clock, ns.
    pub master_wait_ns: u64,
    /// `kneelog.session` fields (source, software_version, ... are filled in if absent).
    pub session: BTreeMap<String, String>,
    /// Two-point goniometer calibration `(theta1_deg, delta_r1, theta2_deg, delta_r2)`.
    pub gonio_calibration: Option<(f64, f64, f64, f64)>,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            reorder_window_ns: 200_000_000,
            max_pending: 4096,
            max_pending_total: 16_384,
            max_devices: 64,
            master_wait_ns: 2_000_000_000,
            session: BTreeMap::new(),
            gonio_calibration: None,
        }
    }
}

/// Counters of one device.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeviceCounts {
    /// `goniometer` or `imu`.
    pub kind: &'static str,
    /// Clock domain.
    pub clock_domain: u32,
    /// Valid packets received (duplicates included).
    pub received: u64,
    /// Packets written.
    pub written: u64,
    /// Duplicates dropped.
    pub duplicates: u64,
    /// Packets that came after their number was declared missing (written anyway).
    pub late: u64,
    /// Sequence gaps declared.
    pub gaps: u64,
    /// Sequence numbers declared missing in total.
    pub missing: u64,
    /// Restarts of the device's numbering.
    pub restarts: u64,
    /// Packets whose values were not all finite (written as they are).
    pub non_finite: u64,
    /// Packets whose kind or segment contradicted the device's first packet (dropped).
    pub conflicting: u64,
}

/// Counters of a recording.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct IngestCounts {
    /// Datagrams received, of any kind.
    pub datagrams: u64,
    /// Datagrams without the kneelog magic (dropped).
    pub foreign: u64,
    /// kneelog datagrams that failed to decode (bad CRC, length, version, kind; dropped).
    pub malformed: u64,
    /// Samples written (one IMU packet may give up to three).
    pub samples_written: u64,
    /// Valid packets of device ids beyond `max_devices` (dropped).
    pub device_limit_dropped: u64,
    /// Datagrams the receive loop dropped because the recorder fell behind (its queue was
    /// full, or they were still queued when a stop was due).
    pub receive_overflow: u64,
    /// Packets written before their reorder window or clock fit was done, because the
    /// waiting packets of all devices reached `max_pending_total`.
    pub forced_early: u64,
    /// Operator marks typed at the recorder (written to `/events`).
    pub operator_marks: u64,
    /// Per device id.
    pub devices: BTreeMap<u32, DeviceCounts>,
}

impl IngestCounts {
    /// Sum over devices of the missing sequence numbers.
    pub fn missing(&self) -> u64 {
        self.devices
            .values()
            .fold(0u64, |acc, d| acc.saturating_add(d.missing))
    }
    /// Sum over devices of the dropped duplicates.
    pub fn duplicates(&self) -> u64 {
        self.devices.values().map(|d| d.duplicates).sum()
    }
    /// Sum over devices of the late packets.
    pub fn late(&self) -> u64 {
        self.devices.values().map(|d| d.late).sum()
    }

    /// The counters as metadata fields (`device.<id>.<counter>` per device).
    pub fn to_fields(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("datagrams".into(), self.datagrams.to_string());
        m.insert("foreign".into(), self.foreign.to_string());
        m.insert("malformed".into(), self.malformed.to_string());
        m.insert("samples_written".into(), self.samples_written.to_string());
        m.insert(
            "device_limit_dropped".into(),
            self.device_limit_dropped.to_string(),
        );
        m.insert("receive_overflow".into(), self.receive_overflow.to_string());
        m.insert("forced_early".into(), self.forced_early.to_string());
        m.insert("operator_marks".into(), self.operator_marks.to_string());
        for (id, d) in &self.devices {
            let mut put = |k: &str, v: String| {
                m.insert(format!("device.{id}.{k}"), v);
            };
            put("kind", d.kind.to_string());
            put("clock_domain", d.clock_domain.to_string());
            put("received", d.received.to_string());
            put("written", d.written.to_string());
            put("duplicates", d.duplicates.to_string());
            put("late", d.late.to_string());
            put("gaps", d.gaps.to_string());
            put("missing", d.missing.to_string());
            put("restarts", d.restarts.to_string());
            put("non_finite", d.non_finite.to_string());
            put("conflicting", d.conflicting.to_string());
        }
        m
    }

    /// One line for the summary event and the status display.
    pub fn summary_line(&self) -> String {
        let mut line = format!(
            "datagrams={} samples={} missing={} duplicates={} late={} malformed={} foreign={}",
            self.datagrams,
            self.samples_written,
            self.missing(),
            self.duplicates(),
            self.late(),
            self.malformed,
            self.foreign
        );
        // Only when they happened: they mean the recorder was overrun.
        for (k, v) in [
            ("device_limit_dropped", self.device_limit_dropped),
            ("receive_overflow", self.receive_overflow),
            ("forced_early", self.forced_early),
        ] {
            if v > 0 {
                line.push_str(&format!(" {k}={v}"));
            }
        }
        line
    }
}

/// What `finish` reports.
#[derive(Debug, Clone)]
pub struct RecordReport {
    /// Ingest counters.
    pub counts: IngestCounts,
    /// Clock estimates, one per domain.
    pub clocks: Vec<DomainEstimate>,
    /// Master clock domain, if any packet came.
    pub master_domain: Option<u32>,
    /// Writer statistics.
    pub write: WriteStats,
}

#[derive(Debug)]
struct Device {
    kind: u8,
    segment: Option<kneelog_mcap::Segment>,
    domain: u32,
    buffer: ReorderBuffer<Packet>,
}

/// A released packet or gap waiting for its clock domain to become mappable.
#[derive(Debug)]
enum Held {
    Packet(Packet),
    Gap {
        device: u32,
        first: u64,
        count: u64,
        domain: u32,
        t_dev_ns: u64,
    },
}

impl Held {
    fn domain(&self) -> u32 {
        match self {
            Held::Packet(p) => p.clock_domain,
            Held::Gap { domain, .. } => *domain,
        }
    }
}

/// Turns datagrams into a session file.
pub struct Recorder<W: Write + Seek> {
    writer: SessionWriter<W>,
    opts: RecorderOptions,
    devices: BTreeMap<u32, Device>,
    clock: ClockMap,
    counts: IngestCounts,
    held: Vec<Held>,
    /// Clock domains with items in `held` (a domain's later items must queue behind them).
    held_domains: std::collections::BTreeSet<u32>,
    first_host_ns: Option<u64>,
    last_t_ns: u64,
    scratch: Vec<Release<Packet>>,
    tap: Option<SampleTap>,
    marks: Option<std::sync::mpsc::Receiver<crate::marks::OperatorMark>>,
    /// Labels of the operator's windows begun and not yet ended.
    open_windows: std::collections::BTreeSet<String>,
}

/// Sees every sample right after it is written (a live viewer); it must not block.
pub type SampleTap = Box<dyn FnMut(&Sample) + Send>;

impl<W: Write + Seek> Recorder<W> {
    /// Starts a recording: writes `kneelog.session` (and the calibration when given) first,
    /// so that even a crashed file says what it is.
    pub fn new(mut writer: SessionWriter<W>, opts: RecorderOptions) -> Result<Self, Error> {
        let mut session = opts.session.clone();
        session
            .entry(meta::session::SOURCE.into())
            .or_insert_with(|| "udp".into());
        session
            .entry(meta::session::SOFTWARE_VERSION.into())
            .or_insert_with(|| kneelog_mcap::LIBRARY.into());
        writer.write_metadata(meta::SESSION, &session)?;
        if let Some((t1, r1, t2, r2)) = opts.gonio_calibration {
            writer.write_metadata(
                meta::GONIOMETER_CALIBRATION,
                &crate::calibration_fields(t1, r1, t2, r2),
            )?;
        }
        Ok(Self {
            writer,
            opts,
            devices: BTreeMap::new(),
            clock: ClockMap::new(),
            counts: IngestCounts::default(),
            held: Vec::new(),
            held_domains: Default::default(),
            first_host_ns: None,
            last_t_ns: 0,
            scratch: Vec::new(),
            tap: None,
            marks: None,
            open_windows: Default::default(),
        })
    }

    /// Hands every sample written from now on to `tap` too (in file order).
    pub fn set_tap(&mut self, tap: SampleTap) {
        self.tap = Some(tap);
    }

    /// Takes operator marks from `rx` at every [`Recorder::poll`] (so within a poll
    /// interval of the key press) and writes them to `/events`.
    pub fn set_marks(&mut self, rx: std::sync::mpsc::Receiver<crate::marks::OperatorMark>) {
        self.marks = Some(rx);
    }

    /// Writes an operator mark made at host time `host_ns`, stamped with the session time
    /// of the master sample arriving then (the latest written time before any came).
    pub fn mark(&mut self, m: crate::marks::OperatorMark, host_ns: u64) -> Result<(), Error> {
        let t_ns = self
            .clock
            .session_time_at_host(host_ns)
            .unwrap_or(self.last_t_ns);
        self.counts.operator_marks += 1;
        match m.kind {
            EventKind::Begin => {
                self.open_windows.insert(m.label.clone());
            }
            EventKind::End => {
                self.open_windows.remove(&m.label);
            }
            EventKind::Mark => {}
        }
        self.put(&Sample::Event {
            t_ns,
            kind: m.kind,
            label: m.label,
            detail: m.detail,
        })
    }

    fn take_marks(&mut self, host_ns: u64) -> Result<(), Error> {
        let marks: Vec<_> = self
            .marks
            .as_ref()
            .map(|rx| rx.try_iter().collect())
            .unwrap_or_default();
        for m in marks {
            self.mark(m, host_ns)?;
        }
        Ok(())
    }

    /// Writes `s` and shows it to the tap.
    fn put(&mut self, s: &Sample) -> Result<(), Error> {
        s.write_to(&mut self.writer)?;
        if let Some(tap) = self.tap.as_mut() {
            tap(s);
        }
        Ok(())
    }

    /// Counters so far.
    pub fn counts(&self) -> &IngestCounts {
        &self.counts
    }

    /// Writer statistics so far.
    pub fn write_stats(&self) -> &WriteStats {
        self.writer.stats()
    }

    /// Packets waiting in reorder buffers or for a clock mapping.
    pub fn buffered(&self) -> usize {
        self.devices
            .values()
            .map(|d| d.buffer.pending())
            .sum::<usize>()
            + self.held.len()
    }

    /// Handles one datagram received at host time `host_ns` (monotonic). Bad datagrams are
    /// counted and dropped; only I/O errors of the output file are returned.
    pub fn datagram(&mut self, bytes: &[u8], host_ns: u64) -> Result<(), Error> {
        self.counts.datagrams += 1;
        self.first_host_ns.get_or_insert(host_ns);
        let packet = match Packet::decode(bytes) {
            Ok(p) => p,
            Err(DecodeError::Foreign) => {
                self.counts.foreign += 1;
                return self.poll(host_ns);
            }
            Err(_) => {
                self.counts.malformed += 1;
                return self.poll(host_ns);
            }
        };
        self.packet(packet, host_ns)
    }

    /// Sets the count of datagrams the transport dropped because this recorder fell behind.
    pub fn set_receive_overflow(&mut self, n: u64) {
        self.counts.receive_overflow = n;
    }

    /// Handles one decoded packet received at host time `host_ns`.
    pub fn packet(&mut self, p: Packet, host_ns: u64) -> Result<(), Error> {
        self.first_host_ns.get_or_insert(host_ns);
        // Every device id costs a buffer and counters: a sender cycling through ids must
        // not grow memory without bound.
        if !self.devices.contains_key(&p.device_id) && self.devices.len() >= self.opts.max_devices {
            self.counts.device_limit_dropped += 1;
            if self.counts.device_limit_dropped == 1 {
                let ev = Sample::Event {
                    t_ns: self.last_t_ns,
                    kind: EventKind::Mark,
                    label: DEVICE_LIMIT_LABEL.into(),
                    detail: format!(
                        "device={}: more than {} device ids; packets of further ids are dropped (counted as device_limit_dropped)",
                        p.device_id, self.opts.max_devices
                    ),
                };
                self.put(&ev)?;
            }
            return self.poll(host_ns);
        }
        let (kind, segment) = match &p.payload {
            Payload::Goniometer { .. } => (crate::protocol::KIND_GONIOMETER, None),
            Payload::Imu { segment, .. } => (crate::protocol::KIND_IMU, Some(*segment)),
            Payload::Event { .. } => (crate::protocol::KIND_EVENT, None),
        };
        let opts = &self.opts;
        let dev = self.devices.entry(p.device_id).or_insert_with(|| Device {
            kind,
            segment,
            domain: p.clock_domain,
            buffer: ReorderBuffer::new(opts.reorder_window_ns, opts.max_pending),
        });
        let dc = self
            .counts
            .devices
            .entry(p.device_id)
            .or_insert_with(|| DeviceCounts {
                kind: match kind {
                    crate::protocol::KIND_GONIOMETER => "goniometer",
                    crate::protocol::KIND_EVENT => "event",
                    _ => "imu",
                },
                clock_domain: p.clock_domain,
                ..DeviceCounts::default()
            });
        if dev.kind != kind || dev.segment != segment || dev.domain != p.clock_domain {
            dc.conflicting += 1;
            return self.poll(host_ns);
        }
        dc.received += 1;
        if !payload_finite(&p.payload) {
            dc.non_finite += 1;
        }
        if kind == crate::protocol::KIND_GONIOMETER {
            self.clock.set_master(p.clock_domain);
        }
        self.clock
            .observe(p.clock_domain, p.device_time_ns, host_ns);
        let device = p.device_id;
        let seq = p.sequence;
        let mut out = std::mem::take(&mut self.scratch);
        match dev.buffer.push(seq, p, host_ns, &mut out) {
            Admission::Accepted => {}
            Admission::Duplicate => dc.duplicates += 1,
            Admission::Late => dc.late += 1,
            Admission::Restart => dc.restarts += 1,
        }
        self.route(device, &mut out)?;
        self.scratch = out;
        self.bound_pending()?;
        self.poll(host_ns)
    }

    /// Forces out the oldest waiting packets until all devices together hold at most
    /// `max_pending_total` (each buffer alone is bounded by `max_pending`).
    fn bound_pending(&mut self) -> Result<(), Error> {
        let cap = self.opts.max_pending_total.max(1);
        while self.buffered() > cap {
            if !self.held.is_empty() {
                // Waiting for a clock fit: the oldest are written with the best estimate
                // there is, an eighth of the cap at a time (not one memmove per packet).
                let n = self.held.len().min(self.buffered() - cap + cap / 8);
                let forced: Vec<Held> = self.held.drain(..n).collect();
                self.counts.forced_early += n as u64;
                for h in forced {
                    self.write_held(h, true)?;
                }
                self.held_domains = self.held.iter().map(Held::domain).collect();
                continue;
            }
            let oldest = self
                .devices
                .iter()
                .filter_map(|(id, d)| d.buffer.head_arrival().map(|t| (t, *id)))
                .min();
            let Some((_, id)) = oldest else { break };
            let mut out = std::mem::take(&mut self.scratch);
            if let Some(d) = self.devices.get_mut(&id) {
                d.buffer.release_head(&mut out);
            }
            self.counts.forced_early += out
                .iter()
                .filter(|r| matches!(r, Release::Item(..)))
                .count() as u64;
            self.route(id, &mut out)?;
            self.scratch = out;
        }
        Ok(())
    }

    /// Releases what has waited long enough; call it regularly even when nothing arrives.
    pub fn poll(&mut self, host_ns: u64) -> Result<(), Error> {
        // Marks wait for the first master packet: before it there is no session time.
        if self.clock.session_time_at_host(host_ns).is_some() {
            self.take_marks(host_ns)?;
        }
        if self.clock.master().is_none()
            && let Some(first) = self.first_host_ns
            && host_ns.saturating_sub(first) >= self.opts.master_wait_ns
            && let Some(d) = self.clock.lowest_domain()
        {
            self.clock.set_master(d);
        }
        let ids: Vec<u32> = self.devices.keys().copied().collect();
        let mut out = std::mem::take(&mut self.scratch);
        for id in ids {
            if let Some(dev) = self.devices.get_mut(&id) {
                dev.buffer.poll(host_ns, &mut out);
            }
            self.route(id, &mut out)?;
        }
        self.scratch = out;
        self.drain_held(false)
    }

    /// Flushes every buffer, writes the summary event and records, and closes the file.
    pub fn finish(mut self) -> Result<RecordReport, Error> {
        if self.clock.master().is_none()
            && let Some(d) = self.clock.lowest_domain()
        {
            self.clock.set_master(d);
        }
        let ids: Vec<u32> = self.devices.keys().copied().collect();
        let mut out = std::mem::take(&mut self.scratch);
        for id in ids {
            if let Some(dev) = self.devices.get_mut(&id) {
                dev.buffer.flush(&mut out);
            }
            self.route(id, &mut out)?;
        }
        self.drain_held(true)?;
        // Marks typed before any packet came, at the last time there is.
        let last_host = self.clock.latest_host().unwrap_or(0);
        self.take_marks(last_host)?;
        for label in std::mem::take(&mut self.open_windows) {
            self.put(&Sample::Event {
                t_ns: self.last_t_ns,
                kind: EventKind::End,
                label,
                detail: CLOSED_AT_END_DETAIL.into(),
            })?;
        }
        let counts = self.counts.clone();
        let summary = Sample::Event {
            t_ns: self.last_t_ns,
            kind: EventKind::Mark,
            label: SUMMARY_LABEL.into(),
            detail: counts.summary_line(),
        };
        self.put(&summary)?;
        self.writer
            .write_metadata(INGEST_RECORD, &counts.to_fields())?;
        let clocks = self.clock.estimates();
        let mut cf = BTreeMap::new();
        if let Some(m) = self.clock.master() {
            cf.insert("master_domain".to_string(), m.to_string());
        }
        for e in &clocks {
            cf.insert(
                format!("domain.{}.offset_ns", e.domain),
                format!("{:?}", e.offset_ns),
            );
            cf.insert(
                format!("domain.{}.drift_ppm", e.domain),
                format!("{:?}", e.drift_ppm),
            );
            cf.insert(format!("domain.{}.points", e.domain), e.points.to_string());
        }
        self.writer.write_metadata(CLOCK_RECORD, &cf)?;
        let master_domain = self.clock.master();
        let write = self.writer.finish()?;
        Ok(RecordReport {
            counts: self.counts,
            clocks,
            master_domain,
            write,
        })
    }

    fn route(&mut self, device: u32, out: &mut Vec<Release<Packet>>) -> Result<(), Error> {
        let Some(domain) = self.devices.get(&device).map(|d| d.domain) else {
            out.clear();
            return Ok(());
        };
        let mut drained = std::mem::take(out);
        // A gap is stamped with the device time of the packet that follows it.
        let mut gap_times = vec![None; drained.len()];
        let mut following = None;
        for (i, r) in drained.iter().enumerate().rev() {
            match r {
                Release::Item(_, p) => following = Some(p.device_time_ns),
                Release::Gap { .. } => gap_times[i] = following,
            }
        }
        let mut gap_times = gap_times.into_iter();
        for r in drained.drain(..) {
            let next_time = gap_times.next().flatten();
            match r {
                Release::Item(_, p) => {
                    if !self.held_domains.contains(&domain) && self.clock.can_map(domain) {
                        self.write_packet(p)?;
                    } else {
                        self.held_domains.insert(domain);
                        self.held.push(Held::Packet(p));
                    }
                }
                Release::Gap { first, count } => {
                    let t_dev_ns = next_time.unwrap_or(0);
                    let h = Held::Gap {
                        device,
                        first,
                        count,
                        domain,
                        t_dev_ns,
                    };
                    if !self.held_domains.contains(&domain) && self.clock.can_map(domain) {
                        self.write_held(h, false)?;
                    } else {
                        self.held_domains.insert(domain);
                        self.held.push(h);
                    }
                }
            }
        }
        *out = drained;
        Ok(())
    }

    /// Writes held items in order as far as their domains can be mapped (all at the end).
    fn drain_held(&mut self, force: bool) -> Result<(), Error> {
        // Cheap unless some waiting domain has just become mappable.
        if self.held.is_empty()
            || (!force && !self.held_domains.iter().any(|d| self.clock.can_map(*d)))
        {
            return Ok(());
        }
        let held = std::mem::take(&mut self.held);
        self.held_domains.clear();
        let mut rest = Vec::new();
        for h in held {
            let domain = match &h {
                Held::Packet(p) => p.clock_domain,
                Held::Gap { domain, .. } => *domain,
            };
            if force || self.clock.can_map(domain) {
                self.write_held(h, force)?;
            } else {
                self.held_domains.insert(domain);
                rest.push(h);
            }
        }
        self.held = rest;
        Ok(())
    }

    fn write_held(&mut self, h: Held, best_effort: bool) -> Result<(), Error> {
        match h {
            Held::Packet(p) => self.write_packet_with(p, best_effort),
            Held::Gap {
                device,
                first,
                count,
                domain,
                t_dev_ns,
            } => {
                let t_ns = self.map_time(domain, t_dev_ns, best_effort);
                if let Some(dc) = self.counts.devices.get_mut(&device) {
                    dc.gaps = dc.gaps.saturating_add(1);
                    // Sequence jumps of a broken sender can sum past u64: saturate, never wrap.
                    dc.missing = dc.missing.saturating_add(count);
                }
                let ev = Sample::Event {
                    t_ns,
                    kind: EventKind::Mark,
                    label: GAP_LABEL.into(),
                    detail: format!("device={device} first_missing={first} missing={count}"),
                };
                self.put(&ev)?;
                Ok(())
            }
        }
    }

    fn map_time(&self, domain: u32, t_dev_ns: u64, best_effort: bool) -> u64 {
        let m = if best_effort {
            self.clock.map_best_effort(domain, t_dev_ns)
        } else {
            self.clock.map(domain, t_dev_ns)
        };
        m.unwrap_or(t_dev_ns)
    }

    fn write_packet(&mut self, p: Packet) -> Result<(), Error> {
        self.write_packet_with(p, false)
    }

    fn write_packet_with(&mut self, p: Packet, best_effort: bool) -> Result<(), Error> {
        let t_ns = self.map_time(p.clock_domain, p.device_time_ns, best_effort);
        let sequence = p.sequence;
        let mut n = 0;
        match p.payload {
            Payload::Goniometer { delta_r } => {
                self.put(&Sample::Goniometer {
                    t_ns,
                    delta_r,
                    sequence,
                })?;
                n += 1;
            }
            Payload::Imu {
                segment,
                accel,
                gyro,
                orientation,
            } => {
                if let Some(v) = accel {
                    self.put(&Sample::Accel {
                        segment,
                        t_ns,
                        v,
                        sequence,
                    })?;
                    n += 1;
                }
                if let Some(v) = gyro {
                    self.put(&Sample::Gyro {
                        segment,
                        t_ns,
                        v,
                        sequence,
                    })?;
                    n += 1;
                }
                if let Some(q) = orientation {
                    self.put(&Sample::Orientation { segment, t_ns, q })?;
                    n += 1;
                }
            }
            Payload::Event {
                kind,
                label,
                detail,
            } => {
                // An event is no sample: counted per device (`written`), not in samples.
                self.put(&Sample::Event {
                    t_ns,
                    kind,
                    label,
                    detail,
                })?;
            }
        }
        self.last_t_ns = self.last_t_ns.max(t_ns);
        self.counts.samples_written += n;
        if let Some(dc) = self.counts.devices.get_mut(&p.device_id) {
            dc.written += 1;
        }
        Ok(())
    }
}

fn payload_finite(p: &Payload) -> bool {
    match p {
        Payload::Event { .. } => true,
        Payload::Goniometer { delta_r } => delta_r.is_finite(),
        Payload::Imu {
            accel,
            gyro,
            orientation,
            ..
        } => {
            accel.iter().flatten().all(|x| x.is_finite())
                && gyro.iter().flatten().all(|x| x.is_finite())
                && orientation.iter().flatten().all(|x| x.is_finite())
        }
    }
}

/// Topics a recorder can write (the protocol's channels plus `/events`).
pub const RECORDED_TOPICS: &[&str] = &[
    topics::GONIOMETER,
    topics::THIGH_ACCEL,
    topics::SHANK_ACCEL,
    topics::THIGH_GYRO,
    topics::SHANK_GYRO,
    topics::THIGH_ORIENTATION,
    topics::SHANK_ORIENTATION,
    topics::EVENTS,
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::Packet;
    use kneelog_mcap::{Filter, Segment, SessionReader, labels};
    use std::io::Cursor;

    fn gonio(seq: u64, t: u64) -> Packet {
        Packet {
            device_id: 1,
            clock_domain: 0,
            sequence: seq,
            device_time_ns: t,
            payload: Payload::Goniometer {
                delta_r: seq as f64,
            },
        }
    }

    fn imu(seq: u64, t: u64, domain: u32) -> Packet {
        Packet {
            device_id: 2,
            clock_domain: domain,
            sequence: seq,
            device_time_ns: t,
            payload: Payload::Imu {
                segment: Segment::Thigh,
                accel: Some([9.81, 0.0, seq as f64]),
                gyro: None,
                orientation: None,
            },
        }
    }

    fn bytes(p: &Packet) -> Vec<u8> {
        let mut b = Vec::new();
        p.encode(&mut b);
        b
    }

    fn read(buf: Vec<u8>) -> (Vec<Sample>, tempfile::NamedTempFile) {
        let f = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(f.path(), buf).unwrap();
        let r = SessionReader::open(f.path()).unwrap();
        let s = r
            .samples(&Filter::default())
            .unwrap()
            .map(|s| s.unwrap())
            .collect();
        (s, f)
    }

    fn recorder() -> Recorder<Cursor<Vec<u8>>> {
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        Recorder::new(w, RecorderOptions::default()).unwrap()
    }

    #[test]
    fn counts_every_kind_of_fault_and_writes_gap_events() {
        let mut r = recorder();
        let ms = 1_000_000;
        let mut corrupt = bytes(&gonio(3, 30));
        corrupt[20] ^= 0x40;
        let seqs = [0u64, 1, 2, 4, 4, 6, 5, 9];
        for (i, s) in seqs.iter().enumerate() {
            r.datagram(&bytes(&gonio(*s, s * 10)), i as u64 * ms)
                .unwrap();
        }
        r.datagram(&corrupt, 9 * ms).unwrap();
        r.datagram(b"GET / HTTP/1.1", 10 * ms).unwrap();
        // Long after the window: 7 and 8 are declared missing; 3 was corrupted.
        r.poll(2_000 * ms).unwrap();
        r.datagram(&bytes(&gonio(8, 80)), 2_001 * ms).unwrap();
        let c = r.counts().clone();
        assert_eq!((c.datagrams, c.foreign, c.malformed), (11, 1, 1));
        let d = &c.devices[&1];
        assert_eq!((d.duplicates, d.late, d.received), (1, 1, 9));
        let rep = r.finish().unwrap();
        assert_eq!(rep.counts.devices[&1].missing, 3);
        assert_eq!(rep.counts.devices[&1].gaps, 2);
    }

    #[test]
    fn finish_declares_the_remaining_holes() {
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let mut r = Recorder::new(w, RecorderOptions::default()).unwrap();
        for (i, s) in [0u64, 2, 1].iter().enumerate() {
            r.packet(gonio(*s, 1_000 + s * 10), i as u64).unwrap();
        }
        // The first packets wait the window (one may still be overtaken), then leave.
        let window = RecorderOptions::default().reorder_window_ns;
        r.poll(window).unwrap();
        r.packet(gonio(5, 1_050), window + 1).unwrap();
        let rep = r.finish().unwrap();
        assert_eq!(rep.counts.devices[&1].missing, 2);
        assert_eq!(rep.counts.samples_written, 4);
    }

    #[test]
    fn second_domain_waits_for_the_clock_and_is_mapped() {
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let mut r = Recorder::new(w, RecorderOptions::default()).unwrap();
        let ms = 1_000_000u64;
        // Device domain 7 runs 3 s behind; host time = session time + 1 ms.
        for k in 0..300u64 {
            let t = 10_000 * ms + k * 10 * ms;
            r.packet(gonio(k, t), t - 10_000 * ms + ms).unwrap();
            r.packet(imu(k, t - 3_000 * ms, 7), t - 10_000 * ms + ms)
                .unwrap();
            if k == 50 {
                assert!(r.buffered() > 0, "domain 7 must wait for its clock fit");
            }
        }
        assert_eq!(r.buffered(), 0);
        let rep = r.finish().unwrap();
        let e = rep.clocks.iter().find(|e| e.domain == 7).unwrap();
        assert!((e.offset_ns - 3e9).abs() < 1e3, "{e:?}");
        assert!(e.drift_ppm.abs() < 1e-3, "{e:?}");
        assert_eq!(rep.master_domain, Some(0));
    }

    #[test]
    fn device_ids_and_waiting_packets_are_capped() {
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let opts = RecorderOptions {
            max_devices: 4,
            max_pending_total: 100,
            ..RecorderOptions::default()
        };
        let mut r = Recorder::new(w, opts).unwrap();
        let labels = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let seen = std::sync::Arc::clone(&labels);
        r.set_tap(Box::new(move |s| {
            if let Sample::Event { label, .. } = s {
                seen.lock().unwrap().push(label.clone());
            }
        }));
        let with_id = |id: u32, seq: u64| Packet {
            device_id: id,
            ..gonio(seq, 1_000 + seq * 10)
        };
        // A sender cycling through ids: four are recorded, the rest counted once each.
        for id in 0..1000u32 {
            r.packet(with_id(id, 0), 1).unwrap();
        }
        assert_eq!((r.devices.len(), r.counts().devices.len()), (4, 4));
        assert_eq!(r.counts().device_limit_dropped, 996);
        // Each of the four then has a hole at 1 and 199 packets behind it: no more than 100
        // wait in all, and every one is written.
        for seq in 2..201u64 {
            for id in 0..4u32 {
                r.packet(with_id(id, seq), 2).unwrap();
                assert!(r.buffered() <= 100, "{}", r.buffered());
            }
        }
        let rep = r.finish().unwrap();
        for id in 0..4u32 {
            assert_eq!(rep.counts.devices[&id].written, 200, "device {id}");
        }
        assert!(rep.counts.forced_early > 0);
        let labels = labels.lock().unwrap();
        let limit = labels.iter().filter(|l| *l == DEVICE_LIMIT_LABEL).count();
        assert_eq!(limit, 1, "{labels:?}");
    }

    #[test]
    fn conflicting_device_packets_are_dropped() {
        let mut r = recorder();
        r.packet(gonio(0, 0), 0).unwrap();
        let mut p = imu(1, 10, 0);
        p.device_id = 1;
        r.packet(p, 1).unwrap();
        assert_eq!(r.counts().devices[&1].conflicting, 1);
        let rep = r.finish().unwrap();
        assert_eq!(rep.counts.samples_written, 1);
    }

    #[test]
    fn a_window_still_open_at_the_end_is_closed_at_the_last_sample() {
        let mut r = recorder();
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let tap = std::sync::Arc::clone(&seen);
        r.set_tap(Box::new(move |s: &Sample| {
            tap.lock().unwrap().push(s.clone())
        }));
        let mark = |kind, label: &str| crate::marks::OperatorMark {
            kind,
            label: label.into(),
            detail: String::new(),
        };
        r.packet(gonio(0, 1_000), 0).unwrap();
        r.mark(mark(EventKind::Begin, labels::STATIC_STAND), 1)
            .unwrap();
        r.mark(mark(EventKind::End, labels::STATIC_STAND), 2)
            .unwrap();
        r.mark(mark(EventKind::Begin, "trial:walk"), 3).unwrap();
        for s in 1..5 {
            r.packet(gonio(s, 1_000 + s * 10), 4 + s).unwrap();
        }
        r.finish().unwrap();
        let ends: Vec<(u64, String, String)> = seen
            .lock()
            .unwrap()
            .iter()
            .filter_map(|s| match s {
                Sample::Event {
                    t_ns,
                    kind: EventKind::End,
                    label,
                    detail,
                } => Some((*t_ns, label.clone(), detail.clone())),
                _ => None,
            })
            .collect();
        assert_eq!(ends.len(), 2, "{ends:?}");
        assert_eq!(ends[0].1, labels::STATIC_STAND);
        assert_eq!(ends[0].2, "");
        assert_eq!(
            ends[1],
            (1_040, "trial:walk".into(), CLOSED_AT_END_DETAIL.into())
        );
    }

    #[test]
    fn file_content_matches_releases() {
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let mut r = Recorder::new(w, RecorderOptions::default()).unwrap();
        for (i, s) in [0u64, 2, 1].iter().enumerate() {
            r.packet(gonio(*s, 1_000 + s * 10), i as u64).unwrap();
        }
        // The first packets wait the window (one may still be overtaken), then leave.
        let window = RecorderOptions::default().reorder_window_ns;
        r.poll(window).unwrap();
        r.packet(gonio(5, 1_050), window + 1).unwrap();
        let Recorder { writer, .. } = r;
        let (cursor, _) = writer.finish_into_inner().unwrap();
        let (samples, _f) = read(cursor.into_inner());
        let seqs: Vec<u64> = samples
            .iter()
            .filter_map(|s| match s {
                Sample::Goniometer { sequence, .. } => Some(*sequence),
                _ => None,
            })
            .collect();
        // 5 still waits in the buffer (no finish): 0, 1, 2 only.
        assert_eq!(seqs, vec![0, 1, 2]);
    }
}
