//! UDP transport: the receive loop of `kneelog record udp` and the reference sender of
//! `kneelog replay` (with fault injection for tests).

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use kneelog_mcap::{Filter, Sample, Segment, SessionReader};

use crate::Error;
use crate::protocol::{MAGIC, MAX_DATAGRAM, Packet, Payload};
use crate::recorder::{RecordReport, Recorder};

/// Binds a UDP socket and asks for a receive buffer of `recv_buffer_bytes`; returns the
/// socket and the buffer size the kernel granted.
pub fn bind(addr: SocketAddr, recv_buffer_bytes: usize) -> Result<(UdpSocket, usize), Error> {
    let domain = socket2::Domain::for_address(addr);
    let s = socket2::Socket::new(domain, socket2::Type::DGRAM, Some(socket2::Protocol::UDP))?;
    // Best effort: the kernel caps it at net.core.rmem_max.
    let _ = s.set_recv_buffer_size(recv_buffer_bytes);
    s.bind(&addr.into())?;
    let granted = s.recv_buffer_size().unwrap_or(0);
    Ok((s.into(), granted))
}

/// Bytes of received datagrams that may wait for the recorder; beyond it datagrams are
/// dropped and counted (`receive_overflow`) instead of growing memory without bound.
pub const MAX_QUEUED_BYTES: usize = 64 << 20;
/// Bookkeeping bytes charged per queued datagram (a 0-byte datagram is not free).
const QUEUE_OVERHEAD: usize = 64;
/// Longest stretch of datagram work between two looks at the stop flag.
const MAX_BATCH: Duration = Duration::from_millis(50);
/// After Ctrl-C or SIGTERM, how long what is still queued is written before the rest is
/// counted as `receive_overflow`: the signal is obeyed within a second even behind a large
/// backlog. (At the end of `duration` or `idle_stop` everything queued is written.)
const STOP_DRAIN: Duration = Duration::from_millis(300);

/// Settings of the receive loop.
#[derive(Debug, Clone)]
pub struct LoopOptions {
    /// How often buffers are polled and the stop flag is checked.
    pub poll_interval: Duration,
    /// Interval of the status callback.
    pub status_interval: Duration,
    /// Stop after this long (host time).
    pub duration: Option<Duration>,
    /// Stop when nothing has arrived for this long, once something has.
    pub idle_stop: Option<Duration>,
}

impl Default for LoopOptions {
    fn default() -> Self {
        Self {
            poll_interval: Duration::from_millis(20),
            status_interval: Duration::from_secs(1),
            duration: None,
            idle_stop: None,
        }
    }
}

/// What the status callback sees.
#[derive(Debug, Clone)]
pub struct Status {
    /// Host time since the loop started.
    pub elapsed: Duration,
    /// Datagrams per second over the last status interval.
    pub datagram_rate: f64,
    /// Samples per second written over the last status interval.
    pub sample_rate: f64,
    /// Counters so far.
    pub counts: crate::recorder::IngestCounts,
    /// Packets waiting in buffers.
    pub buffered: usize,
}

/// Receives datagrams on `socket` into `recorder` until `stop` is set (Ctrl-C, SIGTERM) or a
/// limit of `opts` is reached, then finishes the file. A dedicated thread only receives, so
/// chunk compression never delays the socket.
pub fn record<W: Write + Seek>(
    socket: UdpSocket,
    mut recorder: Recorder<W>,
    stop: &AtomicBool,
    opts: &LoopOptions,
    mut status: impl FnMut(&Status),
) -> Result<RecordReport, Error> {
    let start = Instant::now();
    let host_ns = move || start.elapsed().as_nanos() as u64;
    socket.set_read_timeout(Some(opts.poll_interval))?;
    let rx_stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel::<(Vec<u8>, u64)>();
    let thread_stop = Arc::clone(&rx_stop);
    let queued = Arc::new(AtomicUsize::new(0));
    let overflow = Arc::new(AtomicU64::new(0));
    let (rx_queued, rx_overflow) = (Arc::clone(&queued), Arc::clone(&overflow));
    let receiver = std::thread::Builder::new()
        .name("kneelog-udp-rx".into())
        .spawn(move || -> std::io::Result<()> {
            let mut buf = vec![0u8; 65_536];
            while !thread_stop.load(Ordering::Relaxed) {
                match socket.recv_from(&mut buf) {
                    Ok((n, _)) => {
                        let cost = n + QUEUE_OVERHEAD;
                        if rx_queued.load(Ordering::Relaxed) + cost > MAX_QUEUED_BYTES {
                            rx_overflow.fetch_add(1, Ordering::Relaxed);
                            continue;
                        }
                        rx_queued.fetch_add(cost, Ordering::Relaxed);
                        if tx.send((buf[..n].to_vec(), host_ns())).is_err() {
                            return Ok(());
                        }
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock
                                | std::io::ErrorKind::TimedOut
                                | std::io::ErrorKind::Interrupted
                                | std::io::ErrorKind::ConnectionRefused
                        ) => {}
                    Err(e) => return Err(e),
                }
            }
            Ok(())
        })?;
    let mut last_status = Duration::ZERO;
    let mut last_dgrams = 0u64;
    let mut last_samples = 0u64;
    let mut last_arrival: Option<Duration> = None;
    let mut result = Ok(());
    let take = |bytes: &[u8]| {
        queued.fetch_sub(bytes.len() + QUEUE_OVERHEAD, Ordering::Relaxed);
    };
    loop {
        match rx.recv_timeout(opts.poll_interval) {
            Ok((bytes, t)) => {
                take(&bytes);
                last_arrival = Some(start.elapsed());
                if let Err(e) = recorder.datagram(&bytes, t) {
                    result = Err(e);
                    break;
                }
                // Take what is already queued before polling again, but not for so long
                // that a backlog (the sender outruns the recorder) hides the stop flag.
                let batch = Instant::now();
                while batch.elapsed() < MAX_BATCH
                    && let Ok((bytes, t)) = rx.try_recv()
                {
                    take(&bytes);
                    if let Err(e) = recorder.datagram(&bytes, t) {
                        result = Err(e);
                        break;
                    }
                }
                if result.is_err() {
                    break;
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        recorder.set_receive_overflow(overflow.load(Ordering::Relaxed));
        let now = start.elapsed();
        if let Err(e) = recorder.poll(now.as_nanos() as u64) {
            result = Err(e);
            break;
        }
        if now - last_status >= opts.status_interval {
            let dt = (now - last_status).as_secs_f64().max(1e-9);
            let c = recorder.counts();
            status(&Status {
                elapsed: now,
                datagram_rate: (c.datagrams - last_dgrams) as f64 / dt,
                sample_rate: (c.samples_written - last_samples) as f64 / dt,
                counts: c.clone(),
                buffered: recorder.buffered(),
            });
            last_dgrams = c.datagrams;
            last_samples = c.samples_written;
            last_status = now;
        }
        if stop.load(Ordering::Relaxed)
            || opts.duration.is_some_and(|d| now >= d)
            || opts
                .idle_stop
                .zip(last_arrival)
                .is_some_and(|(idle, last)| now - last >= idle)
        {
            break;
        }
    }
    rx_stop.store(true, Ordering::Relaxed);
    let joined = receiver.join();
    // What the receiver queued before it stopped still goes into the file; after a signal
    // only as much as fits in STOP_DRAIN, the rest is counted, never silently lost.
    let drain = Instant::now();
    let mut left = 0u64;
    while let Ok((bytes, t)) = rx.try_recv() {
        let hurry = stop.load(Ordering::Relaxed) && drain.elapsed() >= STOP_DRAIN;
        if result.is_ok() && !hurry {
            result = recorder.datagram(&bytes, t);
        } else {
            left += 1;
        }
    }
    recorder.set_receive_overflow(overflow.load(Ordering::Relaxed) + left);
    result?;
    match joined {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(Error::Io(e)),
        Err(_) => return Err(Error::Internal("the receive thread panicked".into())),
    }
    recorder.finish()
}

/// Device ids and clock domains the replay sender uses.
#[derive(Debug, Clone)]
pub struct DeviceIds {
    /// Goniometer unit's device id.
    pub goniometer: u32,
    /// Thigh IMU's device id.
    pub thigh: u32,
    /// Shank IMU's device id.
    pub shank: u32,
    /// Clock domain of the goniometer.
    pub goniometer_domain: u32,
    /// Clock domain of both IMUs.
    pub imu_domain: u32,
    /// Device id of the session's `/events` (sent in the goniometer's clock domain).
    pub events: u32,
}

impl Default for DeviceIds {
    fn default() -> Self {
        Self {
            goniometer: 1,
            thigh: 2,
            shank: 3,
            goniometer_domain: 0,
            imu_domain: 0,
            events: 4,
        }
    }
}

/// A simulated device clock error applied to the IMU timestamps:
/// `t_dev = t0 + (t - t0) (1 + drift_ppm 1e-6) - offset_ns`, so that the true mapping
/// back to the session clock has the given offset (at t0) and drift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockSkew {
    /// `t_session - t_device` at the first sample, ns.
    pub offset_ns: i64,
    /// How much faster the device clock runs, ppm.
    pub drift_ppm: f64,
}

/// Packets (with their session times) a session file turns into, in time order, as the devices would send them:
/// one goniometer packet per `/goniometer` sample, one IMU packet per segment and time
/// (acceleration, angular velocity and orientation of that instant together).
pub struct PacketSource<'r> {
    samples: kneelog_mcap::SampleIter<'r>,
    ids: DeviceIds,
    skew: Option<ClockSkew>,
    t0: Option<u64>,
    pending: BTreeMap<Segment, (u64, Payload, Option<u64>)>,
    out: std::collections::VecDeque<(Packet, u64)>,
    last_seq: BTreeMap<u32, u64>,
    done: bool,
    /// Packets whose source sequence did not increase and were renumbered.
    pub renumbered: u64,
    /// Event packets made (one per `/events` entry).
    pub events: u64,
    /// Events whose label and detail were cut to fit a datagram (docs/protocol.md).
    pub events_cut: u64,
    /// The earlier recorder's `ingest_summary` events, not sent: the recorder that receives
    /// the replay writes its own.
    pub summaries_skipped: u64,
}

impl<'r> PacketSource<'r> {
    /// Reads the protocol's channels of `reader`.
    pub fn new(
        reader: &'r SessionReader,
        ids: DeviceIds,
        skew: Option<ClockSkew>,
    ) -> Result<Self, Error> {
        let filter = Filter::topics(crate::recorder::RECORDED_TOPICS.iter().copied());
        Ok(Self {
            samples: reader.samples(&filter)?,
            ids,
            skew,
            t0: None,
            pending: BTreeMap::new(),
            out: Default::default(),
            last_seq: BTreeMap::new(),
            done: false,
            renumbered: 0,
            events: 0,
            events_cut: 0,
            summaries_skipped: 0,
        })
    }

    fn device(&self, segment: Segment) -> u32 {
        match segment {
            Segment::Thigh => self.ids.thigh,
            Segment::Shank => self.ids.shank,
        }
    }

    fn emit(&mut self, device: u32, domain: u32, t_ns: u64, seq: Option<u64>, payload: Payload) {
        let prev = self.last_seq.get(&device).copied();
        let sequence = match (seq, prev) {
            (Some(s), Some(p)) if s > p => s,
            (Some(s), None) => s,
            (_, Some(p)) => {
                self.renumbered += 1;
                p + 1
            }
            (None, None) => 0,
        };
        self.last_seq.insert(device, sequence);
        let t0 = *self.t0.get_or_insert(t_ns);
        let device_time_ns = match (
            self.skew,
            domain == self.ids.imu_domain && device != self.ids.goniometer,
        ) {
            (Some(s), true) => {
                let rel = (t_ns as f64 - t0 as f64) * (1.0 + s.drift_ppm * 1e-6);
                (t0 as f64 + rel - s.offset_ns as f64).round().max(0.0) as u64
            }
            _ => t_ns,
        };
        self.out.push_back((
            Packet {
                device_id: device,
                clock_domain: domain,
                sequence,
                device_time_ns,
                payload,
            },
            t_ns,
        ));
    }

    fn flush_segment(&mut self, segment: Segment) {
        if let Some((t, payload, seq)) = self.pending.remove(&segment) {
            let dev = self.device(segment);
            let dom = self.ids.imu_domain;
            self.emit(dev, dom, t, seq, payload);
        }
    }

    fn add_imu(&mut self, segment: Segment, t_ns: u64, part: ImuPart, seq: Option<u64>) {
        if let Some((t, _, _)) = self.pending.get(&segment)
            && *t != t_ns
        {
            self.flush_segment(segment);
        }
        let entry = self.pending.entry(segment).or_insert_with(|| {
            (
                t_ns,
                Payload::Imu {
                    segment,
                    accel: None,
                    gyro: None,
                    orientation: None,
                },
                None,
            )
        });
        if let Payload::Imu {
            accel,
            gyro,
            orientation,
            ..
        } = &mut entry.1
        {
            // A second value of the same part at the same instant starts a new packet.
            let taken = match part {
                ImuPart::Accel(_) => accel.is_some(),
                ImuPart::Gyro(_) => gyro.is_some(),
                ImuPart::Orientation(_) => orientation.is_some(),
            };
            if taken {
                self.flush_segment(segment);
                return self.add_imu(segment, t_ns, part, seq);
            }
            match part {
                ImuPart::Accel(v) => *accel = Some(v),
                ImuPart::Gyro(v) => *gyro = Some(v),
                ImuPart::Orientation(q) => *orientation = Some(q),
            }
        }
        if entry.2.is_none() {
            entry.2 = seq;
        }
    }
}

impl PacketSource<'_> {
    /// One event packet, numbered in its own sequence, after the IMU packets of earlier
    /// instants (so packets stay in time order).
    fn add_event(&mut self, t_ns: u64, kind: kneelog_mcap::EventKind, label: &str, detail: &str) {
        for seg in [Segment::Thigh, Segment::Shank] {
            if self.pending.get(&seg).is_some_and(|p| p.0 < t_ns) {
                self.flush_segment(seg);
            }
        }
        let (l, d) = crate::protocol::event_text(label, detail);
        if (l.len(), d.len()) != (label.len(), detail.len()) {
            self.events_cut += 1;
        }
        let payload = Payload::Event {
            kind,
            label: l.to_string(),
            detail: d.to_string(),
        };
        let (dev, dom, seq) = (self.ids.events, self.ids.goniometer_domain, self.events);
        self.events += 1;
        self.emit(dev, dom, t_ns, Some(seq), payload);
    }
}

enum ImuPart {
    Accel([f64; 3]),
    Gyro([f64; 3]),
    Orientation([f64; 4]),
}

impl Iterator for PacketSource<'_> {
    /// A packet and its session time (ns; the device time differs under a [`ClockSkew`]).
    type Item = Result<(Packet, u64), Error>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(p) = self.out.pop_front() {
                return Some(Ok(p));
            }
            if self.done {
                return None;
            }
            match self.samples.next() {
                None => {
                    self.done = true;
                    for seg in [Segment::Thigh, Segment::Shank] {
                        self.flush_segment(seg);
                    }
                }
                Some(Err(e)) => return Some(Err(e.into())),
                Some(Ok(s)) => match s {
                    Sample::Goniometer {
                        t_ns,
                        delta_r,
                        sequence,
                    } => {
                        // IMU packets of earlier instants go out first.
                        for seg in [Segment::Thigh, Segment::Shank] {
                            if self.pending.get(&seg).is_some_and(|p| p.0 < t_ns) {
                                self.flush_segment(seg);
                            }
                        }
                        let (d, dom) = (self.ids.goniometer, self.ids.goniometer_domain);
                        self.emit(
                            d,
                            dom,
                            t_ns,
                            Some(sequence),
                            Payload::Goniometer { delta_r },
                        );
                    }
                    Sample::Accel {
                        segment,
                        t_ns,
                        v,
                        sequence,
                    } => self.add_imu(segment, t_ns, ImuPart::Accel(v), Some(sequence)),
                    Sample::Gyro {
                        segment,
                        t_ns,
                        v,
                        sequence,
                    } => self.add_imu(segment, t_ns, ImuPart::Gyro(v), Some(sequence)),
                    Sample::Orientation { segment, t_ns, q } => {
                        self.add_imu(segment, t_ns, ImuPart::Orientation(q), None)
                    }
                    Sample::Event { label, .. } if label == crate::recorder::SUMMARY_LABEL => {
                        self.summaries_skipped += 1;
                    }
                    Sample::Event {
                        t_ns,
                        kind,
                        label,
                        detail,
                    } => self.add_event(t_ns, kind, &label, &detail),
                    _ => {}
                },
            }
        }
    }
}

/// Faults injected at the sending socket, each a probability per packet (one fault at most
/// per packet), drawn from a seeded generator so a plan always does the same thing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultPlan {
    /// Seed of the fault generator.
    pub seed: u64,
    /// Packet not sent.
    pub drop: f64,
    /// Packet sent twice.
    pub duplicate: f64,
    /// Packet held back and sent after the next `reorder_depth` packets.
    pub reorder: f64,
    /// How many packets a reordered one is overtaken by.
    pub reorder_depth: usize,
    /// One byte after the magic flipped (the CRC catches it).
    pub corrupt: f64,
    /// A foreign datagram (no magic) sent before the packet.
    pub foreign: f64,
}

impl FaultPlan {
    /// True when the plan injects nothing.
    pub fn is_clean(&self) -> bool {
        self.drop <= 0.0
            && self.duplicate <= 0.0
            && self.reorder <= 0.0
            && self.corrupt <= 0.0
            && self.foreign <= 0.0
    }
}

/// What a replay sent, and exactly which faults it injected.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayReport {
    /// Packets generated from the session.
    pub packets: u64,
    /// Datagrams sent (faults included).
    pub datagrams_sent: u64,
    /// (device, sequence) of dropped packets.
    pub dropped: Vec<(u32, u64)>,
    /// (device, sequence) of corrupted packets.
    pub corrupted: Vec<(u32, u64)>,
    /// (device, sequence) of duplicated packets.
    pub duplicated: Vec<(u32, u64)>,
    /// Packets sent out of order.
    pub reordered: u64,
    /// Foreign datagrams sent.
    pub foreign: u64,
    /// Packets whose source sequence did not increase and were renumbered.
    pub renumbered: u64,
    /// Event packets among `packets` (the session's `/events`).
    pub events: u64,
    /// Events whose text was cut to fit a datagram.
    pub events_cut: u64,
    /// The source's `ingest_summary` events (an earlier recorder's), not sent.
    pub summaries_skipped: u64,
    /// First and last sequence sent intact, per device.
    pub sent_range: BTreeMap<u32, (u64, u64)>,
    /// Session time span replayed, s.
    pub session_s: f64,
    /// Host time the replay took, s.
    pub wall_s: f64,
}

/// Replay settings.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Speed factor over real time; `None` sends as fast as possible.
    pub speed: Option<f64>,
    /// Device ids and clock domains.
    pub ids: DeviceIds,
    /// Clock error applied to the IMU timestamps.
    pub skew: Option<ClockSkew>,
    /// Faults to inject.
    pub faults: FaultPlan,
}

struct SplitMix(u64);
impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Sends the session at `path` to `to` as its devices would, paced at `opts.speed`.
pub fn replay(
    path: &Path,
    to: SocketAddr,
    opts: &ReplayOptions,
    stop: Option<&AtomicBool>,
) -> Result<ReplayReport, Error> {
    let reader = SessionReader::open(path)?;
    let bind: SocketAddr = if to.is_ipv4() {
        ([127, 0, 0, 1], 0).into()
    } else {
        (std::net::Ipv6Addr::LOCALHOST, 0).into()
    };
    let bind = if to.ip().is_loopback() {
        bind
    } else if to.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let socket = UdpSocket::bind(bind)?;
    let mut src = PacketSource::new(&reader, opts.ids.clone(), opts.skew)?;
    let mut rng = SplitMix(opts.faults.seed ^ 0x6B6E_6565_6C6F_6721);
    let mut report = ReplayReport::default();
    let start = Instant::now();
    let mut t_first: Option<u64> = None;
    let mut t_last = 0u64;
    let mut buf = Vec::with_capacity(MAX_DATAGRAM);
    // Reordered packets: (packets still to overtake it, bytes).
    let mut held: Vec<(usize, Vec<u8>)> = Vec::new();
    let f = &opts.faults;
    let send = |b: &[u8], report: &mut ReplayReport| -> Result<(), Error> {
        send_retrying(&socket, b, to)?;
        report.datagrams_sent += 1;
        Ok(())
    };
    for p in src.by_ref() {
        if stop.is_some_and(|s| s.load(Ordering::Relaxed)) {
            break;
        }
        // The session clock, not the (possibly skewed) device clock, paces the replay.
        let (p, t) = p?;
        report.packets += 1;
        let t0 = *t_first.get_or_insert(t);
        t_last = t_last.max(t);
        if let Some(speed) = opts.speed {
            let due = Duration::from_secs_f64(t.saturating_sub(t0) as f64 * 1e-9 / speed);
            let now = start.elapsed();
            if due > now + Duration::from_micros(200) {
                std::thread::sleep(due - now);
            }
        }
        p.encode(&mut buf);
        let key = (p.device_id, p.sequence);
        let u = if f.is_clean() { 1.0 } else { rng.unit() };
        let mut acc = 0.0;
        let mut pick = |pr: f64| {
            acc += pr.max(0.0);
            u < acc
        };
        let mut intact = true;
        if pick(f.drop) {
            report.dropped.push(key);
            intact = false;
        } else if pick(f.duplicate) {
            send(&buf, &mut report)?;
            send(&buf, &mut report)?;
            report.duplicated.push(key);
        } else if pick(f.reorder) {
            held.push((f.reorder_depth.max(1), buf.clone()));
            report.reordered += 1;
        } else if pick(f.corrupt) {
            let mut b = buf.clone();
            let i = MAGIC.len() + (rng.next() as usize) % (b.len() - MAGIC.len());
            b[i] ^= 1 << (rng.next() % 8);
            send(&b, &mut report)?;
            report.corrupted.push(key);
            intact = false;
        } else if pick(f.foreign) {
            let n = 1 + (rng.next() as usize % 120);
            let mut b: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            if b.starts_with(&MAGIC[..1]) {
                b[0] = b'X';
            }
            send(&b, &mut report)?;
            report.foreign += 1;
            send(&buf, &mut report)?;
        } else {
            send(&buf, &mut report)?;
        }
        if intact {
            let r = report
                .sent_range
                .entry(p.device_id)
                .or_insert((p.sequence, p.sequence));
            r.0 = r.0.min(p.sequence);
            r.1 = r.1.max(p.sequence);
        }
        // Packets held back go out once enough others have overtaken them.
        let mut i = 0;
        while i < held.len() {
            if held[i].0 == 0 {
                let (_, b) = held.remove(i);
                send(&b, &mut report)?;
            } else {
                held[i].0 -= 1;
                i += 1;
            }
        }
    }
    for (_, b) in held {
        send(&b, &mut report)?;
    }
    report.renumbered = src.renumbered;
    report.events = src.events;
    report.events_cut = src.events_cut;
    report.summaries_skipped = src.summaries_skipped;
    report.session_s = t_first.map_or(0.0, |t0| (t_last - t0) as f64 * 1e-9);
    report.wall_s = start.elapsed().as_secs_f64();
    Ok(report)
}

fn send_retrying(socket: &UdpSocket, b: &[u8], to: SocketAddr) -> Result<(), Error> {
    // ENOBUFS / WouldBlock on a saturated interface: wait a little instead of losing it.
    for _ in 0..1000 {
        match socket.send_to(b, to) {
            Ok(_) => return Ok(()),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
                ) || e.raw_os_error() == Some(105) =>
            {
                std::thread::sleep(Duration::from_micros(100));
            }
            // Nobody listening yet (ICMP port unreachable on loopback): the datagram is
            // gone, as it would be on a real network.
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => return Ok(()),
            Err(e) => return Err(e.into()),
        }
    }
    Err(Error::Internal(
        "the network stayed saturated for 100 ms".into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recorder::RecorderOptions;
    use kneelog_mcap::SessionWriter;
    use std::io::Cursor;

    /// Sends `n` goniometer packets to `to` as fast as the socket goes.
    fn flood(to: SocketAddr, n: u64) -> std::thread::JoinHandle<()> {
        std::thread::spawn(move || {
            let s = UdpSocket::bind("127.0.0.1:0").unwrap();
            let mut buf = Vec::new();
            for seq in 0..n {
                Packet {
                    device_id: 1,
                    clock_domain: 0,
                    sequence: seq,
                    device_time_ns: seq * 1_000_000,
                    payload: Payload::Goniometer { delta_r: 1.0 },
                }
                .encode(&mut buf);
                let _ = s.send_to(&buf, to);
            }
        })
    }

    #[test]
    fn the_end_of_a_duration_writes_the_whole_backlog() {
        let (socket, _) = bind(([127, 0, 0, 1], 0).into(), 8 << 20).unwrap();
        let to = socket.local_addr().unwrap();
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let mut rec = Recorder::new(w, RecorderOptions::default()).unwrap();
        rec.set_tap(Box::new(|_| std::thread::sleep(Duration::from_micros(50))));
        let sender = flood(to, 20_000);
        let opts = LoopOptions {
            duration: Some(Duration::from_millis(300)),
            ..LoopOptions::default()
        };
        let stop = AtomicBool::new(false);
        let report = record(socket, rec, &stop, &opts, |_| {}).unwrap();
        sender.join().unwrap();
        let c = &report.counts;
        assert_eq!(c.receive_overflow, 0, "{c:?}");
        assert_eq!(c.devices[&1].written, c.datagrams, "{c:?}");
    }

    #[test]
    fn a_stop_is_obeyed_promptly_behind_a_backlog() {
        let (socket, _) = bind(([127, 0, 0, 1], 0).into(), 8 << 20).unwrap();
        let to = socket.local_addr().unwrap();
        let w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let mut rec = Recorder::new(w, RecorderOptions::default()).unwrap();
        // A slow consumer: the sender below outruns the recorder and a backlog builds.
        rec.set_tap(Box::new(|_| std::thread::sleep(Duration::from_micros(50))));
        let sender = flood(to, 100_000);
        let stop = Arc::new(AtomicBool::new(false));
        let stopper = {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(1000));
                stop.store(true, Ordering::Relaxed);
                Instant::now()
            })
        };
        let report = record(socket, rec, &stop, &LoopOptions::default(), |_| {}).unwrap();
        let done = Instant::now();
        let stopped = stopper.join().unwrap();
        sender.join().unwrap();
        let took = done - stopped;
        let c = &report.counts;
        // The promise is 1 s (measured: tens of ms, and the hostile-sender test in
        // tests/ingest_e2e.rs measures it again); the bound is looser because the tests share
        // two cores with every other test binary.
        assert!(took < Duration::from_secs(4), "{took:?} {c:?}");
        // What was not written is counted: received = written + left over at the stop.
        assert!(c.receive_overflow > 0, "{c:?}");
        assert_eq!(c.devices[&1].received, c.datagrams);
        assert!(
            c.summary_line().contains(" receive_overflow="),
            "{}",
            c.summary_line()
        );
    }
}
