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

const OFFERS: u8 = b'O';
const FRAME: u8 = b'F';

/// What the carrier and its channels share: the socket and the demultiplexed datagrams.
struct Shared {
    socket: UdpSocket,
    peer: SocketAddr,
    inboxes: HashMap<String, VecDeque<Vec<u8>>>,
    peer_offers: Option<(PeerId, Vec<ServiceDescriptor>, Instant)>,
    buf: Vec<u8>,
    /// Datagrams that did not parse (counted, dropped).
    malformed: u64,
    /// This tunnel's offers.
    offered: Vec<ServiceDescriptor>,
}

impl Shared {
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
                let inbox = self.inboxes.entry(hash.to_owned()).or_default();
                if inbox.len() == INBOX_DEPTH {
                    inbox.pop_front();
                }
                inbox.push_back(d[2 + len..].to_vec());
            }
            _ => self.malformed += 1,
        }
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
                inboxes: HashMap::new(),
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
        let frame = s.inboxes.get_mut(&self.hash).and_then(VecDeque::pop_front);
        drop(s);
        Ok(frame.map(|f| on_frame(&f)))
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
