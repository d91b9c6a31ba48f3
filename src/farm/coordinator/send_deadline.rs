//! A deadline on sending, as the body timeout is one on receiving.
//!
//! hyper has no write timeout: a client that opens downloads and never
//! reads them held each encoded image, and its share of the image memory
//! budget, for as long as it kept the socket open. [`SendDeadline`] wraps a
//! connection's stream. Once its output backs up (a write is refused for
//! want of room), the peer must take what is owed within the body timeout
//! plus a second per [`MIN_BODY_RATE`] bytes it takes meanwhile, the rule a
//! request body is held to ([`time_for_body`]); otherwise the stream fails
//! with `TimedOut` and hyper drops the connection with its response.
//!
//! The clock starts at the first refused write and stops when a flush
//! completes: hyper flushes the stream only once its own buffer is empty,
//! so a reader that trickles keeps the clock running, and a quiet event
//! stream, whose every event is taken at once, never starts it.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll, ready};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::time::{Instant, Sleep};

use crate::farm::protocol::{MIN_BODY_RATE, time_for_body};

/// A stream whose writes fail once the peer has not taken its output in
/// time (see the module documentation).
pub struct SendDeadline<IO> {
    io: IO,
    /// The body timeout: the base of every deadline.
    grace: Duration,
    stall: Option<Stall>,
}

/// Output backed up since `since`; `taken` bytes were written since then.
struct Stall {
    since: Instant,
    taken: u64,
    timer: Pin<Box<Sleep>>,
}

impl<IO> SendDeadline<IO> {
    pub fn new(io: IO, grace: Duration) -> Self {
        Self {
            io,
            grace,
            stall: None,
        }
    }

    /// Notes bytes taken while backed up.
    fn taken(&mut self, n: usize) {
        if let Some(s) = &mut self.stall {
            s.taken = s.taken.saturating_add(n as u64);
        }
    }

    /// The inner stream would not take more: starts the clock, or checks
    /// it. Pending while time is left (the timer wakes the task at the
    /// deadline); the error once it has run out.
    fn backed_up(&mut self, cx: &mut Context<'_>) -> Poll<io::Error> {
        let grace = self.grace;
        let s = self.stall.get_or_insert_with(|| {
            let since = Instant::now();
            Stall {
                since,
                taken: 0,
                timer: Box::pin(tokio::time::sleep_until(since + grace)),
            }
        });
        let deadline = s.since + time_for_body(grace, s.taken);
        if s.timer.deadline() != deadline {
            s.timer.as_mut().reset(deadline);
        }
        ready!(s.timer.as_mut().poll(cx));
        Poll::Ready(io::Error::new(
            io::ErrorKind::TimedOut,
            format!(
                "the peer took {} bytes in {:?}, slower than {MIN_BODY_RATE} bytes a second after {:?}",
                s.taken,
                s.since.elapsed(),
                grace
            ),
        ))
    }

    /// A write or flush's outcome, seen by the clock.
    fn watch<T>(&mut self, cx: &mut Context<'_>, r: Poll<io::Result<T>>) -> Poll<io::Result<T>> {
        match r {
            Poll::Pending => self.backed_up(cx).map(Err),
            done => done,
        }
    }
}

impl<IO: AsyncRead + Unpin> AsyncRead for SendDeadline<IO> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for SendDeadline<IO> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.io).poll_write(cx, buf);
        if let Poll::Ready(Ok(n)) = r {
            self.taken(n);
        }
        self.watch(cx, r)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.io).poll_write_vectored(cx, bufs);
        if let Poll::Ready(Ok(n)) = r {
            self.taken(n);
        }
        self.watch(cx, r)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let r = Pin::new(&mut self.io).poll_flush(cx);
        if let Poll::Ready(Ok(())) = r {
            // Everything owed is with the operating system: not backed up.
            self.stall = None;
        }
        self.watch(cx, r)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let r = Pin::new(&mut self.io).poll_shutdown(cx);
        self.watch(cx, r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// Writes `total` bytes in 64 KiB pieces; the error that stopped it.
    async fn send(w: &mut (impl AsyncWrite + Unpin), total: usize) -> io::Result<()> {
        let piece = vec![0u8; 64 << 10];
        let mut left = total;
        while left > 0 {
            let n = left.min(piece.len());
            w.write_all(&piece[..n]).await?;
            left -= n;
        }
        w.flush().await
    }

    #[tokio::test(start_paused = true)]
    async fn a_peer_that_reads_nothing_is_cut_off_after_the_grace() {
        let (a, _b) = tokio::io::duplex(4096);
        let grace = Duration::from_secs(5);
        let mut w = SendDeadline::new(a, grace);
        let t = Instant::now();
        let e = send(&mut w, 1 << 20).await.expect_err("nobody reads");
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        // The duplex took its 4 KiB at once, which buys (almost) no time.
        let took = t.elapsed();
        assert!(
            took >= grace && took < grace + Duration::from_millis(10),
            "{took:?}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_reader_gets_a_second_per_mib_it_takes() {
        // A reader at half the minimum rate, then one at twice it: the
        // first is cut off, the second gets its whole 8 MiB.
        for (rate, finishes) in [(MIN_BODY_RATE / 2, false), (MIN_BODY_RATE * 2, true)] {
            let (a, mut b) = tokio::io::duplex(64 << 10);
            let reader = tokio::spawn(async move {
                let mut buf = vec![0u8; (rate / 10) as usize];
                let mut got = 0usize;
                loop {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    match b.read_exact(&mut buf).await {
                        Ok(_) => got += buf.len(),
                        Err(_) => return got,
                    }
                }
            });
            let mut w = SendDeadline::new(a, Duration::from_secs(1));
            let r = send(&mut w, 8 << 20).await;
            assert_eq!(r.is_ok(), finishes, "rate {rate}: {r:?}");
            drop(w);
            let got = reader.await.expect("reader");
            println!("{rate} bytes/s: {r:?} after {got} bytes read");
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_drained_stream_stops_the_clock() {
        // An event stream: a small write now and then, each read at once,
        // for far longer than the grace. Never backed up for long.
        let (a, mut b) = tokio::io::duplex(16);
        tokio::spawn(async move {
            let mut buf = [0u8; 64];
            while b.read(&mut buf).await.is_ok_and(|n| n > 0) {}
        });
        let mut w = SendDeadline::new(a, Duration::from_secs(1));
        for _ in 0..20 {
            send(&mut w, 100).await.expect("read as sent");
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
    }
}
