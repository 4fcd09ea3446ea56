//! A file whose writes happen on a thread of their own.
//!
//! Why: on the machines kneelog is measured on, the kernel's copy of written bytes into the
//! page cache costs ~1.6 s per GB once a file grows past a few hundred MB (a fused day is
//! 5 GB: 8-13 s of system time). With a plain `BufWriter<File>` that time is spent on the
//! thread that also fuses; here the caller only copies into a buffer, and full buffers go
//! to the writing thread in order, so the file's bytes are exactly those written.

use std::fs::File;
use std::io::{self, Write};
use std::path::Path;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

/// Bytes per hand-over to the writing thread.
const BUF_BYTES: usize = 512 * 1024;
/// Buffers queued for the thread (the caller blocks beyond this). With the one being
/// written, the one filling and at most two kept for reuse: under 4 MB in all.
const IN_FLIGHT: usize = 3;

/// A file written on a background thread; see the module docs.
///
/// `flush` does not hand a partly filled buffer over (the MCAP writer flushes after every
/// chunk, and each hand-over wakes the writing thread: ~1500 wake-ups per fused hour,
/// most of them for a few kB); bytes go in full buffers, and a crash can lose what is
/// buffered or in flight (about 2.5 MB): use it where a crash means redoing the job anyway
/// (a fuse), not for recordings. Call
/// [`finish`](Self::finish) to wait for every byte and to see a write error; dropping the
/// file without it still waits but can only discard an error.
pub struct BackgroundFile {
    buf: Vec<u8>,
    tx: Option<SyncSender<Vec<u8>>>,
    recycled: Receiver<Vec<u8>>,
    handle: Option<JoinHandle<io::Result<()>>>,
}

impl std::fmt::Debug for BackgroundFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BackgroundFile")
            .field("buffered", &self.buf.len())
            .finish_non_exhaustive()
    }
}

impl BackgroundFile {
    /// Creates (truncates) `path` and starts its writing thread.
    pub fn create(path: &Path) -> io::Result<Self> {
        Self::new(File::create(path)?)
    }

    /// Writes `sink` on a new thread (any `Write + Send`; a file in practice).
    pub fn new<S: Write + Send + 'static>(mut sink: S) -> io::Result<Self> {
        let (tx, rx) = sync_channel::<Vec<u8>>(IN_FLIGHT);
        let (back_tx, recycled) = sync_channel::<Vec<u8>>(2);
        let handle = std::thread::Builder::new()
            .name("kneelog-write".into())
            .spawn(move || -> io::Result<()> {
                for mut b in rx {
                    sink.write_all(&b)?;
                    b.clear();
                    // A full return queue only means the caller has enough buffers.
                    let _ = back_tx.try_send(b);
                }
                sink.flush()
            })?;
        Ok(Self {
            buf: Vec::with_capacity(BUF_BYTES),
            tx: Some(tx),
            recycled,
            handle: Some(handle),
        })
    }

    /// Hands the buffered bytes to the writing thread (blocks only while `IN_FLIGHT`
    /// buffers are queued).
    fn hand_over(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let next = self
            .recycled
            .try_recv()
            .unwrap_or_else(|_| Vec::with_capacity(BUF_BYTES));
        let full = std::mem::replace(&mut self.buf, next);
        self.send(full)
    }

    /// Queues one buffer; when the thread has stopped, its own error says why.
    fn send(&mut self, b: Vec<u8>) -> io::Result<()> {
        match self.tx.as_ref().map(|tx| tx.send(b)) {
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
        self.hand_over()?;
        self.stop()
    }
}

impl Write for BackgroundFile {
    fn write(&mut self, b: &[u8]) -> io::Result<usize> {
        if self.handle.is_none() {
            return Err(io::Error::other(
                "the file was finished or its writer failed",
            ));
        }
        if self.buf.len() + b.len() > BUF_BYTES {
            self.hand_over()?;
        }
        if b.len() >= BUF_BYTES {
            return self.send(b.to_vec()).map(|()| b.len());
        }
        self.buf.extend_from_slice(b);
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
        let _ = self.hand_over();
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

    #[test]
    fn a_file_on_disk_gets_every_byte() {
        let d = std::env::temp_dir().join(format!("kneelog-bgfile-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("dir");
        let p = d.join("out.bin");
        let mut f = BackgroundFile::create(&p).expect("create");
        let b = pattern(3 * BUF_BYTES + 123, 7);
        f.write_all(&b).expect("write");
        f.finish().expect("finish");
        assert_eq!(std::fs::read(&p).expect("read"), b);
        let _ = std::fs::remove_dir_all(&d);
    }
}
