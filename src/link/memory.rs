//! An in-process datagram channel standing in for a UDP socket, so that two
//! [`super::Link`]s in one process (the simulator and the daemon flying
//! together in `simulate` and `evaluate`) exchange real MAVLink frames through
//! the same encode, framing, signing and decode as on the network, with no
//! socket and no kernel in between.
//!
//! [`Link::memory_pair`](super::Link::memory_pair) makes the two ends. Each
//! end has an address of its own (in `127.0.0.0/8`, port 0 would be refused
//! by nothing, so ports 1 and 2) so that the link's rules about who may speak
//! for the autopilot apply unchanged. A datagram is delivered whole and in
//! order; nothing is lost (the simulator's lossy link models loss itself).
//! A peer that has gone is silence, as on UDP: sends succeed, receives wait.
//! Frames to any other address (a configured extra output) go nowhere, as
//! to a ground station that is not there.
//!
//! Time: none. Delivery wakes the receiving task at once, which on a paused
//! tokio clock is what keeps an in-process flight deterministic.

use std::io;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};

use tokio::sync::mpsc::{UnboundedReceiver, UnboundedSender, unbounded_channel};

/// One end of an in-process datagram channel.
#[derive(Debug)]
pub(crate) struct MemorySocket {
    local: SocketAddr,
    remote: SocketAddr,
    tx: UnboundedSender<Vec<u8>>,
    rx: tokio::sync::Mutex<UnboundedReceiver<Vec<u8>>>,
    /// Datagrams sent to an address that is not the other end.
    pub(crate) undeliverable: AtomicU64,
}

impl MemorySocket {
    /// Two connected ends.
    pub(crate) fn pair() -> (MemorySocket, MemorySocket) {
        let a: SocketAddr = ([127, 0, 0, 1], 1).into();
        let b: SocketAddr = ([127, 0, 0, 1], 2).into();
        let (tx_ab, rx_ab) = unbounded_channel();
        let (tx_ba, rx_ba) = unbounded_channel();
        (
            MemorySocket {
                local: a,
                remote: b,
                tx: tx_ab,
                rx: tokio::sync::Mutex::new(rx_ba),
                undeliverable: AtomicU64::new(0),
            },
            MemorySocket {
                local: b,
                remote: a,
                tx: tx_ba,
                rx: tokio::sync::Mutex::new(rx_ab),
                undeliverable: AtomicU64::new(0),
            },
        )
    }

    pub(crate) fn local_addr(&self) -> SocketAddr {
        self.local
    }

    pub(crate) fn remote_addr(&self) -> SocketAddr {
        self.remote
    }

    /// As `UdpSocket::send_to`: a closed other end is a broken pipe.
    pub(crate) fn send_to(&self, bytes: &[u8], to: SocketAddr) -> io::Result<usize> {
        if to != self.remote {
            self.undeliverable.fetch_add(1, Ordering::Relaxed);
            return Ok(bytes.len());
        }
        // As UDP: a datagram to a peer that has gone is lost, not an error.
        let _ = self.tx.send(bytes.to_vec());
        Ok(bytes.len())
    }

    /// As `UdpSocket::recv_from`: the next datagram, cut to `buf`'s size.
    /// Cancel-safe: a datagram is taken from the channel only when returned.
    pub(crate) async fn recv_from(&self, buf: &mut [u8]) -> io::Result<(usize, SocketAddr)> {
        let mut rx = self.rx.lock().await;
        match rx.recv().await {
            Some(datagram) => {
                let n = datagram.len().min(buf.len());
                buf[..n].copy_from_slice(&datagram[..n]);
                Ok((n, self.remote))
            }
            // As a UDP socket whose peer has gone: nothing more arrives, and
            // no error either (an error would spin a receive loop).
            None => std::future::pending().await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn datagrams_cross_whole_and_in_order() {
        let (a, b) = MemorySocket::pair();
        a.send_to(b"one", b.local_addr()).unwrap();
        a.send_to(b"two", b.local_addr()).unwrap();
        let mut buf = [0u8; 8];
        let (n, from) = b.recv_from(&mut buf).await.unwrap();
        assert_eq!((&buf[..n], from), (&b"one"[..], a.local_addr()));
        let (n, _) = b.recv_from(&mut buf).await.unwrap();
        assert_eq!(&buf[..n], b"two");
        a.send_to(b"x", ([10, 0, 0, 1], 9).into()).unwrap();
        assert_eq!(a.undeliverable.load(Ordering::Relaxed), 1);
        drop(a);
        let quiet =
            tokio::time::timeout(std::time::Duration::from_millis(10), b.recv_from(&mut buf));
        assert!(quiet.await.is_err(), "a gone peer is silence, not an error");
        assert_eq!(b.send_to(b"late", b.remote_addr()).unwrap(), 4);
    }
}
