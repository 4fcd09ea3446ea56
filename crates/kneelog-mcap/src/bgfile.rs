//! A file whose writes happen on a thread of their own, bypassing the page cache where the
//! system allows it.
//!
//! Why: on the machines kneelog is measured on, the kernel's copy of written bytes into the
//! page cache costs ~2 s of system time per GB once a file grows past a few hundred MB (a
//! fused day is 5 GB: 8-13 s), plus the writeback threads' time; `dd` of 2 GB took 4.8 s
//! of system time buffered and 0.3 s with `O_DIRECT` (1.2 s wall, 1.8 GB/s). So
//! [`BackgroundFile::create`] opens the file with `O_DIRECT` on Linux and writes it in
//! aligned 512 KiB blocks; where the file system refuses that (tmpfs, some network file
//! systems) it writes through the page cache as before. Either way the caller only copies
//! into a buffer, full buffers go to the writing thread in order, and the file's bytes are
//! exactly those written.

use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

/// Bytes per hand-over to the writing thread (a multiple of [`ALIGN`]).
const BUF_BYTES: usize = 512 * 1024;
/// Alignment of direct writes: buffer address, length and file offset (4 KiB covers every
/// common logical block size).
const ALIGN: usize = 4096;
/// Buffers queued for the thread (the caller blocks beyond this). With the one being
/// written, the one filling and at most two kept for reuse: under 4 MB in all.
const IN_FLIGHT: usize = 3;

/// A buffer whose bytes start at an [`ALIGN`]ed address (found with `align_offset`, so no
/// unsafe code): `v[off..off + len]` are the bytes.
struct Block {
    v: Vec<u8>,
    off: usize,
    len: usize,
}

impl Block {
    fn new() -> Self {
        let v = vec![0u8; BUF_BYTES + ALIGN];
        let off = v.as_ptr().align_offset(ALIGN).min(ALIGN);
        Self { v, off, len: 0 }
    }

    fn bytes(&self) -> &[u8] {
        &self.v[self.off..self.off + self.len]
    }

    /// Appends as much of `b` as fits; how much that was.
    fn fill(&mut self, b: &[u8]) -> usize {
        let n = b.len().min(BUF_BYTES - self.len);
        let at = self.off + self.len;
        self.v[at..at + n].copy_from_slice(&b[..n]);
        self.len += n;
        n
    }
}

/// Where the writing thread puts the blocks.
enum Sink {
    /// A file opened with `O_DIRECT`: whole aligned blocks; the last one is padded to
    /// [`ALIGN`] and the file cut back to its length. `path` reopens it through the page
    /// cache if a direct write is refused after all.
    Direct { file: File, path: PathBuf, pos: u64 },
    /// Any writer (a file opened normally, or a test's sink).
    Plain(Box<dyn Write + Send>),
}

impl Sink {
    fn write_block(&mut self, b: &mut Block, last: bool) -> io::Result<()> {
        match self {
            Sink::Plain(w) => w.write_all(b.bytes()),
            Sink::Direct { file, path, pos } => {
                let len = b.len;
                // Only the last block may be short: pad it (zeros) to the alignment.
                let padded = len.div_ceil(ALIGN) * ALIGN;
                b.v[b.off + len..b.off + padded].fill(0);
                let r = file.write_all(&b.v[b.off..b.off + padded]);
                match r {
                    Ok(()) => {
                        *pos += len as u64;
                        if padded != len {
                            debug_assert!(last, "only the last block is short");
                            file.set_len(*pos)?;
                        }
                        Ok(())
                    }
                    Err(e) if e.kind() == io::ErrorKind::InvalidInput => {
                        // The file system took the open but not the write: go on through
                        // the page cache from where the direct writes stopped.
                        let mut f = std::fs::OpenOptions::new().write(true).open(&*path)?;
                        f.set_len(*pos)?;
                        io::Seek::seek(&mut f, io::SeekFrom::Start(*pos))?;
                        f.write_all(b.bytes())?;
                        *self = Sink::Plain(Box::new(f));
                        Ok(())
                    }
                    Err(e) => Err(e),
                }
            }
        }
    }

    fn finish(&mut self) -> io::Result<()> {
        match self {
            Sink::Plain(w) => w.flush(),
            Sink::Direct { .. } => Ok(()),
        }
    }
}

/// A file written on a background thread; see the module docs.
///
/// `flush` does not hand a partly filled buffer over (the MCAP writer flushes after every
/// chunk, and each hand-over wakes the writing thread: ~1500 wake-ups per fused hour,
/// most of them for a few kB); bytes go in full buffers, and a crash can lose what is
/// buffered or in flight (about 2.5 MB): use it where a crash means redoing the job anyway
/// (a fuse), not for recordings. Call [`finish`](Self::finish) to wait for every byte and
/// to see a write error; dropping the file without it still waits but can only discard an
/// error.
pub struct BackgroundFile {
    buf: Block,
    tx: Option<SyncSender<(Block, bool)>>,
    recycled: Receiver<Block>,
    handle: Option<JoinHandle<io::Result<()>>>,
    direct: bool,
}

impl std::fmt::Debug for BackgroundFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BackgroundFile")
            .field("buffered", &self.buf.len)
            .field("direct", &self.direct)
            .finish_non_exhaustive()
    }
}

impl BackgroundFile {
    /// Creates (truncates) `path` and starts its writing thread; with `O_DIRECT` when
    /// `direct_io` is asked for and the system and file system allow it (see the module
    /// docs), through the page cache otherwise.
    pub fn create(path: &Path, direct_io: bool) -> io::Result<Self> {
        match direct_io.then(|| open_direct(path)).flatten() {
            Some(file) => Self::start(Sink::Direct {
                file,
                path: path.to_path_buf(),
                pos: 0,
            }),
            None => Self::start(Sink::Plain(Box::new(File::create(path)?))),
        }
    }

    /// Writes `sink` on a new thread (any `Write + Send`; a file in practice), through
    /// whatever buffering `sink` has.
    pub fn new<S: Write + Send + 'static>(sink: S) -> io::Result<Self> {
        Self::start(Sink::Plain(Box::new(sink)))
    }

    /// True when the bytes bypass the page cache (`O_DIRECT`).
    pub fn is_direct(&self) -> bool {
        self.direct
    }

    fn start(mut sink: Sink) -> io::Result<Self> {
        let direct = matches!(sink, Sink::Direct { .. });
        let (tx, rx) = sync_channel::<(Block, bool)>(IN_FLIGHT);
        let (back_tx, recycled) = sync_channel::<Block>(2);
        let handle = std::thread::Builder::new()
            .name("kneelog-write".into())
            .spawn(move || -> io::Result<()> {
                for (mut b, last) in rx {
                    sink.write_block(&mut b, last)?;
                    b.len = 0;
                    // A full return queue only means the caller has enough buffers.
                    let _ = back_tx.try_send(b);
                }
                sink.finish()
            })?;
        Ok(Self {
            buf: Block::new(),
            tx: Some(tx),
            recycled,
            handle: Some(handle),
            direct,
        })
    }

    /// Hands the buffered bytes to the writing thread (blocks only while `IN_FLIGHT`
    /// buffers are queued); `last` marks the file's final, possibly short, block.
    fn hand_over(&mut self, last: bool) -> io::Result<()> {
        if self.buf.len == 0 {
            return Ok(());
        }
        let next = self.recycled.try_recv().unwrap_or_else(|_| Block::new());
        let full = std::mem::replace(&mut self.buf, next);
        match self.tx.as_ref().map(|tx| tx.send((full, last))) {
            Some(Ok(())) => Ok(()),
            _ => Err(self.stop().err().unwrap_or_else(|| {
                io::Error::other("the writing thread stopped before the end of the file")
            })),
        }
    }

    /// Closes the queue and waits for the thread; its result.
    fn stop(&mut self) -> io::Result<()> {
        self.tx = None;
        match self.handle.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(io::Error::other("the writing thread panicked"))),
            None => Ok(()),
        }
    }

    /// Writes what is buffered, waits until the thread has written every byte and returns
    /// the first write error, if any.
    pub fn finish(mut self) -> io::Result<()> {
        self.hand_over(true)?;
        self.stop()
    }
}

/// `path` created (truncated) with `O_DIRECT`, or `None` where that is not available.
#[cfg(target_os = "linux")]
fn open_direct(path: &Path) -> Option<File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .custom_flags(libc::O_DIRECT)
        .open(path)
        .ok()
}

/// `O_DIRECT` is used on Linux only.
#[cfg(not(target_os = "linux"))]
fn open_direct(_path: &Path) -> Option<File> {
    None
}

impl Write for BackgroundFile {
    fn write(&mut self, b: &[u8]) -> io::Result<usize> {
        if self.handle.is_none() {
            return Err(io::Error::other(
                "the file was finished or its writer failed",
            ));
        }
        // Every block but the last is exactly BUF_BYTES: direct writes need whole blocks.
        let mut done = 0;
        while done < b.len() {
            done += self.buf.fill(&b[done..]);
            if self.buf.len == BUF_BYTES {
                self.hand_over(false)?;
            }
        }
        Ok(b.len())
    }

    /// Does nothing: bytes go to the thread in full buffers and at `finish` (see the type's
    /// docs); a write error of the thread still surfaces at the next hand-over.
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl Drop for BackgroundFile {
    fn drop(&mut self) {
        // Without `finish` an error has nowhere to go; the bytes are still written.
        let _ = self.hand_over(true);
        let _ = self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// A sink that records what reaches it and fails after `fail_after` bytes.
    #[derive(Clone)]
    struct Sink {
        got: Arc<Mutex<Vec<u8>>>,
        fail_after: usize,
    }

    impl Write for Sink {
        fn write(&mut self, b: &[u8]) -> io::Result<usize> {
            let mut g = self.got.lock().expect("lock");
            if g.len() + b.len() > self.fail_after {
                return Err(io::Error::other("disk full"));
            }
            g.extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn pattern(n: usize, seed: u8) -> Vec<u8> {
        (0..n)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect()
    }

    #[test]
    fn bytes_arrive_in_order_whatever_the_write_sizes() {
        let got = Arc::new(Mutex::new(Vec::new()));
        let sink = Sink {
            got: got.clone(),
            fail_after: usize::MAX,
        };
        let mut f = BackgroundFile::new(sink).expect("start");
        let mut want = Vec::new();
        // Small, buffer-straddling, exactly-buffer-sized and larger-than-buffer writes.
        for (k, n) in [
            3,
            1000,
            BUF_BYTES - 500,
            700,
            BUF_BYTES,
            2 * BUF_BYTES + 17,
            1,
            0,
            9,
        ]
        .into_iter()
        .enumerate()
        {
            let b = pattern(n, k as u8);
            f.write_all(&b).expect("write");
            want.extend_from_slice(&b);
            if k % 3 == 0 {
                f.flush().expect("flush");
            }
        }
        f.finish().expect("finish");
        assert_eq!(*got.lock().expect("lock"), want);
    }

    #[test]
    fn a_write_error_is_reported_not_lost() {
        let sink = Sink {
            got: Arc::new(Mutex::new(Vec::new())),
            fail_after: BUF_BYTES + 10,
        };
        let mut f = BackgroundFile::new(sink).expect("start");
        let b = pattern(BUF_BYTES / 4, 1);
        // The failure happens on the thread; it surfaces at a later write or at finish.
        let mut failed = false;
        for _ in 0..40 {
            if f.write_all(&b).is_err() {
                failed = true;
                break;
            }
        }
        let finished = f.finish();
        assert!(
            failed || finished.is_err(),
            "a failed write must surface at a later write or at finish"
        );
        if let Err(e) = finished {
            assert!(e.to_string().contains("disk full"), "{e}");
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_refused_direct_write_goes_on_through_the_page_cache() {
        // A misaligned block makes a direct write fail with EINVAL (as a file system that
        // takes the open but not the write would); the sink reopens the file and goes on
        // from where the direct writes stopped. Skipped where O_DIRECT cannot be opened.
        let d = std::env::temp_dir().join(format!("kneelog-bgfile-einval-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("dir");
        let p = d.join("out.bin");
        let Some(file) = open_direct(&p) else {
            let _ = std::fs::remove_dir_all(&d);
            return;
        };
        let mut sink = super::Sink::Direct {
            file,
            path: p.clone(),
            pos: 0,
        };
        let first = pattern(BUF_BYTES, 1);
        let mut b = Block::new();
        b.fill(&first);
        sink.write_block(&mut b, false)
            .expect("aligned direct write");
        assert!(matches!(sink, super::Sink::Direct { .. }));
        let second = pattern(1000, 2);
        let mut b = Block::new();
        b.off += 1;
        b.fill(&second);
        sink.write_block(&mut b, true)
            .expect("write after the fallback");
        if matches!(sink, super::Sink::Direct { .. }) {
            // A file system that does not check alignment: nothing to fall back from.
            eprintln!("misaligned direct write accepted here: the fallback is not exercised");
        }
        sink.finish().expect("finish");
        let mut want = first;
        want.extend_from_slice(&second);
        assert_eq!(std::fs::read(&p).expect("read"), want);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_file_on_disk_gets_every_byte() {
        // Direct I/O where the temporary directory's file system allows it (then the last
        // block is padded and cut back), through the page cache otherwise: same bytes.
        let d = std::env::temp_dir().join(format!("kneelog-bgfile-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("dir");
        for (k, n) in [
            0,
            1,
            ALIGN - 1,
            ALIGN,
            BUF_BYTES,
            BUF_BYTES + 1,
            3 * BUF_BYTES + 123,
        ]
        .into_iter()
        .enumerate()
        {
            let p = d.join(format!("out{k}.bin"));
            let mut f = BackgroundFile::create(&p, true).expect("create");
            let b = pattern(n, k as u8);
            // Odd write sizes, so blocks fill across writes.
            for part in b.chunks(7777) {
                f.write_all(part).expect("write");
            }
            f.finish().expect("finish");
            assert_eq!(std::fs::read(&p).expect("read"), b, "{n} bytes");
            // An existing file is truncated, not overwritten in place.
            let mut f = BackgroundFile::create(&p, true).expect("create again");
            f.write_all(&b[..n / 2]).expect("write");
            f.finish().expect("finish");
            assert_eq!(
                std::fs::read(&p).expect("read"),
                &b[..n / 2],
                "{n} bytes, again"
            );
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}
