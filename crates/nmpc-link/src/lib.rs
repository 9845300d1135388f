//! A UDP carrier for iceoryx2's link tunnel (`iceoryx2-link-tunnel` 0.10): two tunnels, one on
//! each host, each bound to its own address and sending to the other's.
//!
//! iceoryx2's tunnel does the work (it discovers the local services, offers them, mirrors the
//! peer's offers as local services and relays their samples, the same relay as with its zenoh
//! carrier); a carrier only moves two kinds of datagrams:
//!
//! * `O` + peer id (16 bytes) + the JSON list of this tunnel's offered service descriptors:
//!   sent on every change and every [`REANNOUNCE`] (a datagram can be lost, and the peer may
//!   start later); the peer's offers are dropped when none came for [`PEER_TIMEOUT`].
//! * `F` + the service hash's length (1 byte) and text + a frame (user header and payload).
//!
//! Frames are delivered at most once and may be lost (UDP, as the live status may: it is a
//! view, each status carries a seq). No encryption or authentication: for a test network or a
//! trusted link.
//!
//! Memory is bounded whatever the peer sends ([`Inboxes`]): a frame is kept only for a service
//! the tunnel opened a channel for (a service it bridges: one of its own it exports, or one
//! the peer offered and the allow list admits, as iceoryx2's tunnel decides), at most
//! [`MAX_CHANNELS`] of them, each inbox at most [`INBOX_DEPTH`] frames and [`INBOX_BYTES`].
//! A frame of any other service is dropped and counted ([`UdpCarrier::dropped`]). Before,
//! every service hash a datagram named made an inbox that was never freed (issue 29, case 8:
//! 3,000 hashes took the tunnel from 7 to 67 MB).

use std::cell::{Cell, RefCell};
use std::collections::{HashMap, VecDeque};
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2_link_backend::service_description::ServiceDescriptor;
use iceoryx2_link_carrier::{Announcement, Carrier, Channel, Frame, Offer, PeerId};

/// How often the offers are sent again without a change.
pub const REANNOUNCE: Duration = Duration::from_millis(500);
/// The peer's offers are forgotten when none came for this long (its tunnel ended).
pub const PEER_TIMEOUT: Duration = Duration::from_secs(3);
/// Frames kept per service until the tunnel takes them (older ones are dropped).
pub const INBOX_DEPTH: usize = 64;
/// Bytes kept per service until the tunnel takes them (older frames are dropped): 16 of the
/// largest datagrams, about 230 of the 1,104-byte status.
pub const INBOX_BYTES: usize = 1 << 20;
/// Most services with an open channel at once (the default allow list bridges one, the run's
/// status): [`MAX_CHANNELS`] x [`INBOX_BYTES`] bounds what the inboxes can hold.
pub const MAX_CHANNELS: usize = 32;

/// The frames waiting per open channel's service hash, bounded (see the module's doc).
#[derive(Debug, Default)]
pub struct Inboxes {
    open: HashMap<String, Inbox>,
    /// Frames dropped: of a service without an open channel.
    pub unknown: u64,
    /// Frames dropped: an inbox's oldest, pushed out by newer ones.
    pub overflowed: u64,
}

#[derive(Debug, Default)]
struct Inbox {
    /// Channels open on this hash (a relay may open one again before it drops the old one).
    channels: usize,
    frames: VecDeque<Vec<u8>>,
    bytes: usize,
}

impl Inboxes {
    /// A channel on `hash` opens: its frames are kept from now on. Refused beyond
    /// [`MAX_CHANNELS`] services.
    pub fn open(&mut self, hash: &str) -> io::Result<()> {
        if !self.open.contains_key(hash) && self.open.len() >= MAX_CHANNELS {
            return Err(io::Error::other(format!(
                "{MAX_CHANNELS} services are bridged already (nmpc_link::MAX_CHANNELS): not opening a channel for service {hash}"
            )));
        }
        self.open.entry(hash.to_owned()).or_default().channels += 1;
        Ok(())
    }

    /// A channel on `hash` closes; the inbox goes with the last one.
    pub fn close(&mut self, hash: &str) {
        if let Some(inbox) = self.open.get_mut(hash) {
            inbox.channels -= 1;
            if inbox.channels == 0 {
                self.open.remove(hash);
            }
        }
    }

    /// Files a frame of `hash`: kept when a channel is open on it, else dropped and counted.
    pub fn file(&mut self, hash: &str, frame: &[u8]) {
        let Some(inbox) = self.open.get_mut(hash) else {
            self.unknown += 1;
            return;
        };
        while !inbox.frames.is_empty()
            && (inbox.frames.len() >= INBOX_DEPTH || inbox.bytes + frame.len() > INBOX_BYTES)
        {
            let old = inbox.frames.pop_front().map_or(0, |f| f.len());
            inbox.bytes -= old;
            self.overflowed += 1;
        }
        inbox.bytes += frame.len();
        inbox.frames.push_back(frame.to_vec());
    }

    /// The oldest frame waiting for `hash`.
    pub fn take(&mut self, hash: &str) -> Option<Vec<u8>> {
        let inbox = self.open.get_mut(hash)?;
        let f = inbox.frames.pop_front()?;
        inbox.bytes -= f.len();
        Some(f)
    }

    /// Services with an open channel.
    pub fn len(&self) -> usize {
        self.open.len()
    }

    /// True when no channel is open.
    pub fn is_empty(&self) -> bool {
        self.open.is_empty()
    }

    /// Bytes of frames waiting, over every inbox.
    pub fn bytes(&self) -> usize {
        self.open.values().map(|i| i.bytes).sum()
    }
}

const OFFERS: u8 = b'O';
const FRAME: u8 = b'F';

/// What the carrier and its channels share: the socket and the demultiplexed datagrams.
struct Shared {
    socket: UdpSocket,
    peer: SocketAddr,
    inboxes: Inboxes,
    peer_offers: Option<(PeerId, Vec<ServiceDescriptor>, Instant)>,
    buf: Vec<u8>,
    /// Datagrams that did not parse (counted, dropped).
    malformed: u64,
    /// This tunnel's offers.
    offered: Vec<ServiceDescriptor>,
}

impl Shared {
    fn dropped(&self) -> Dropped {
        Dropped {
            malformed: self.malformed,
            unknown_service: self.inboxes.unknown,
            overflowed: self.inboxes.overflowed,
        }
    }

    /// Reads every datagram waiting on the socket and files it.
    fn pump(&mut self) -> io::Result<()> {
        loop {
            match self.socket.recv_from(&mut self.buf) {
                Ok((n, from)) => {
                    if from != self.peer {
                        continue; // Only the configured peer speaks to us.
                    }
                    let d = self.buf[..n].to_vec();
                    self.file(&d);
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                // The peer's port is not open yet (ICMP unreachable from an earlier send).
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(e),
            }
        }
    }

    fn file(&mut self, d: &[u8]) {
        match d.first() {
            Some(&OFFERS) if d.len() > PeerId::LENGTH => {
                let mut id = [0u8; PeerId::LENGTH];
                id.copy_from_slice(&d[1..=PeerId::LENGTH]);
                match serde_json::from_slice::<Vec<ServiceDescriptor>>(&d[1 + PeerId::LENGTH..]) {
                    Ok(list) => self.peer_offers = Some((PeerId::new(id), list, Instant::now())),
                    Err(_) => self.malformed += 1,
                }
            }
            Some(&FRAME) if d.len() >= 2 => {
                let len = usize::from(d[1]);
                let Some(hash) = d.get(2..2 + len).and_then(|h| std::str::from_utf8(h).ok()) else {
                    self.malformed += 1;
                    return;
                };
                self.inboxes.file(hash, &d[2 + len..]);
            }
            _ => self.malformed += 1,
        }
    }
}

/// What a carrier dropped (see [`UdpCarrier::dropped`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Dropped {
    /// Datagrams that did not parse.
    pub malformed: u64,
    /// Frames of a service the tunnel has no channel for.
    pub unknown_service: u64,
    /// Frames pushed out of a full inbox by newer ones.
    pub overflowed: u64,
}

impl Dropped {
    /// Everything dropped.
    pub fn total(&self) -> u64 {
        self.malformed + self.unknown_service + self.overflowed
    }
}

impl std::fmt::Display for Dropped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} frame(s) of services not bridged, {} malformed datagram(s), {} frame(s) pushed out of a full inbox",
            self.unknown_service, self.malformed, self.overflowed
        )
    }
}

/// The counters of a carrier that moved into its tunnel (see [`UdpCarrier::counters`]).
pub struct Counters(Rc<RefCell<Shared>>);

impl Counters {
    /// What was dropped so far.
    pub fn dropped(&self) -> Dropped {
        self.0.borrow().dropped()
    }

    /// Services with an open channel, and the bytes waiting in their inboxes.
    pub fn inboxes(&self) -> (usize, usize) {
        let s = self.0.borrow();
        (s.inboxes.len(), s.inboxes.bytes())
    }
}

/// The carrier of one tunnel: this host's socket and the one peer it talks to.
pub struct UdpCarrier {
    shared: Rc<RefCell<Shared>>,
    id: PeerId,
    last_sent: Cell<Option<Instant>>,
}

impl UdpCarrier {
    /// Binds `bind` and talks to `peer`.
    pub fn create(bind: SocketAddr, peer: SocketAddr) -> io::Result<Self> {
        let socket = UdpSocket::bind(bind)?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            shared: Rc::new(RefCell::new(Shared {
                socket,
                peer,
                inboxes: Inboxes::default(),
                peer_offers: None,
                buf: vec![0u8; 65_536],
                malformed: 0,
                offered: Vec::new(),
            })),
            id: PeerId::new(random_id()),
            last_sent: Cell::new(None),
        })
    }

    /// The address bound (the port chosen when `bind` asked for 0).
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.shared.borrow().socket.local_addr()
    }

    /// Datagrams dropped because they did not parse.
    pub fn malformed(&self) -> u64 {
        self.shared.borrow().malformed
    }

    /// What was dropped so far: (datagrams that did not parse, frames of a service without an
    /// open channel, frames pushed out of a full inbox).
    pub fn dropped(&self) -> Dropped {
        self.shared.borrow().dropped()
    }

    /// A handle on the carrier's counters that stays usable after the carrier moved into the
    /// tunnel.
    pub fn counters(&self) -> Counters {
        Counters(Rc::clone(&self.shared))
    }

    fn send_offers(&self) -> io::Result<()> {
        let s = self.shared.borrow();
        let mut d = vec![OFFERS];
        d.extend_from_slice(self.id.as_bytes());
        d.extend(serde_json::to_vec(&s.offered).map_err(io::Error::other)?);
        match s.socket.send_to(&d, s.peer) {
            Ok(_) => {}
            // Nobody listens there yet: the next round sends again.
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {}
            Err(e) => return Err(e),
        }
        self.last_sent.set(Some(Instant::now()));
        Ok(())
    }
}

impl Carrier for UdpCarrier {
    type AnnouncementError = io::Error;
    type ListError = io::Error;
    type ChannelError = io::Error;
    type Channel = UdpChannel;

    fn announce(&mut self, announcement: Announcement) -> Result<(), io::Error> {
        {
            let offered = &mut self.shared.borrow_mut().offered;
            match announcement {
                Announcement::Offered { descriptor } => {
                    offered.retain(|d| d.hash != descriptor.hash);
                    offered.push(descriptor);
                }
                Announcement::Withdrawn { hash } => offered.retain(|d| d.hash != hash),
            }
        }
        self.send_offers()
    }

    fn offers(&self, callback: &mut dyn FnMut(Offer)) -> Result<(), io::Error> {
        let mut s = self.shared.borrow_mut();
        s.pump()?;
        if let Some((peer, list, at)) = &s.peer_offers {
            if at.elapsed() < PEER_TIMEOUT {
                for d in list {
                    callback(Offer {
                        peer: *peer,
                        descriptor: d.clone(),
                    });
                }
            }
        }
        drop(s);
        // `offers` is called every round: the time to announce again without a change.
        if self
            .last_sent
            .get()
            .is_none_or(|t| t.elapsed() >= REANNOUNCE)
        {
            self.send_offers()?;
        }
        Ok(())
    }

    fn open_channel(&mut self, descriptor: &ServiceDescriptor) -> Result<UdpChannel, io::Error> {
        let hash = descriptor.hash.as_str().to_owned();
        if hash.len() > usize::from(u8::MAX) {
            return Err(io::Error::other(format!(
                "a service hash of {} bytes",
                hash.len()
            )));
        }
        self.shared.borrow_mut().inboxes.open(&hash)?;
        Ok(UdpChannel {
            shared: Rc::clone(&self.shared),
            hash,
        })
    }
}

/// The frames of one service to and from the peer.
pub struct UdpChannel {
    shared: Rc<RefCell<Shared>>,
    hash: String,
}

impl Channel for UdpChannel {
    type Error = io::Error;

    fn send(&mut self, frame: Frame<'_>) -> Result<(), io::Error> {
        let mut d =
            Vec::with_capacity(2 + self.hash.len() + frame.header.len() + frame.payload.len());
        d.push(FRAME);
        d.push(self.hash.len() as u8);
        d.extend_from_slice(self.hash.as_bytes());
        d.extend_from_slice(frame.header);
        d.extend_from_slice(frame.payload);
        let s = self.shared.borrow();
        match s.socket.send_to(&d, s.peer) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(()),
            Err(e) => Err(e),
        }
    }

    fn receive<R>(&mut self, on_frame: impl FnOnce(&[u8]) -> R) -> Result<Option<R>, io::Error> {
        let mut s = self.shared.borrow_mut();
        s.pump()?;
        let frame = s.inboxes.take(&self.hash);
        drop(s);
        Ok(frame.map(|f| on_frame(&f)))
    }
}

impl Drop for UdpChannel {
    fn drop(&mut self) {
        self.shared.borrow_mut().inboxes.close(&self.hash);
    }
}

/// 16 bytes from the kernel's random source (a peer id), or from the time and pid if it
/// cannot be read.
fn random_id() -> [u8; PeerId::LENGTH] {
    let mut id = [0u8; PeerId::LENGTH];
    let ok = std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut id))
        .is_ok();
    if !ok {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        id[..8].copy_from_slice(&t.to_le_bytes());
        id[8..12].copy_from_slice(&std::process::id().to_le_bytes());
    }
    id
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_of_services_without_a_channel_are_dropped_and_counted_not_kept() {
        let mut b = Inboxes::default();
        for i in 0..3000 {
            b.file(&format!("{i:040x}"), &[0u8; 8192]);
        }
        assert_eq!((b.len(), b.bytes(), b.unknown), (0, 0, 3000));
    }

    #[test]
    fn an_open_channels_frames_are_kept_in_order_within_their_bounds_and_freed_on_close() {
        let mut b = Inboxes::default();
        b.open("a").unwrap();
        b.file("a", b"1");
        b.file("a", b"2");
        assert_eq!(b.take("a").as_deref(), Some(&b"1"[..]));
        for _ in 0..(INBOX_DEPTH + 10) {
            b.file("a", b"x");
        }
        assert_eq!(b.overflowed, 11);
        // Bytes: big frames push the old ones out.
        for _ in 0..40 {
            b.file("a", &vec![0u8; 60_000]);
        }
        assert!(b.bytes() <= INBOX_BYTES, "{}", b.bytes());
        // Two channels on one hash: the inbox stays until the last closes.
        b.open("a").unwrap();
        b.close("a");
        assert_eq!(b.len(), 1);
        b.close("a");
        assert_eq!((b.len(), b.bytes()), (0, 0));
        b.file("a", b"late");
        assert_eq!(b.unknown, 1);
    }

    #[test]
    fn no_more_than_max_channels_services_are_opened() {
        let mut b = Inboxes::default();
        for i in 0..MAX_CHANNELS {
            b.open(&i.to_string()).unwrap();
        }
        let e = b.open("one too many").unwrap_err();
        assert!(e.to_string().contains("MAX_CHANNELS"), "{e}");
        // One already open may be opened again.
        b.open("0").unwrap();
        assert_eq!(b.len(), MAX_CHANNELS);
    }
}
