//! Byte streams to the autopilot: the connection addresses of the `mavlink`
//! crate (`serial:PATH:BAUD`, `tcpout:HOST:PORT`, `tcpin:`, `udpin:`,
//! `udpout:`), all non-blocking, with reconnection and back-off; and an
//! in-memory pipe for the HIL and tests.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::net::{TcpListener, TcpStream, UdpSocket};
use std::rc::Rc;
use std::time::{Duration, Instant};

/// A non-blocking byte stream.
pub trait Transport {
    /// Bytes waiting now, without blocking; `Ok(0)` when there are none.
    fn read_nb(&mut self, buf: &mut [u8]) -> io::Result<usize>;
    /// Sends one whole frame. A frame that cannot go out now is an error
    /// (the caller counts it); a partial frame is never left behind on
    /// datagram links, and on streams the rest is retried briefly.
    fn write_frame(&mut self, frame: &[u8]) -> io::Result<()>;
    /// False while disconnected (waiting to reconnect).
    fn is_connected(&self) -> bool {
        true
    }
}

/// A parsed connection address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Address {
    Serial { path: String, baud: u32 },
    TcpOut(String),
    TcpIn(String),
    UdpIn(String),
    UdpOut(String),
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AddressError {
    #[error("connection address `{0}`: expected serial:PATH:BAUD, tcpout:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT or udpout:HOST:PORT")]
    Syntax(String),
    #[error("serial baud rate `{0}` is not one of 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000")]
    Baud(String),
}

impl Address {
    pub fn parse(s: &str) -> Result<Self, AddressError> {
        let bad = || AddressError::Syntax(s.to_string());
        let (kind, rest) = s.split_once(':').ok_or_else(bad)?;
        match kind {
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(bad)?;
                let baud: u32 = baud.parse().map_err(|_| AddressError::Baud(baud.to_string()))?;
                if path.is_empty() {
                    return Err(bad());
                }
                if !SUPPORTED_BAUDS.contains(&baud) {
                    return Err(AddressError::Baud(baud.to_string()));
                }
                Ok(Self::Serial { path: path.to_string(), baud })
            }
            "tcpout" | "tcpin" | "udpin" | "udpout" => {
                let (host, port) = rest.rsplit_once(':').ok_or_else(bad)?;
                if host.is_empty() || port.parse::<u16>().is_err() {
                    return Err(bad());
                }
                let r = rest.to_string();
                Ok(match kind {
                    "tcpout" => Self::TcpOut(r),
                    "tcpin" => Self::TcpIn(r),
                    "udpin" => Self::UdpIn(r),
                    _ => Self::UdpOut(r),
                })
            }
            _ => Err(bad()),
        }
    }
}

pub const SUPPORTED_BAUDS: [u32; 11] =
    [9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000];

enum Inner {
    #[cfg(target_os = "linux")]
    Serial(std::fs::File),
    Tcp(TcpStream),
    TcpServer(TcpListener, Option<TcpStream>),
    Udp(UdpSocket, Option<std::net::SocketAddr>),
}

/// A real connection that reopens itself after errors, with exponential
/// back-off from 0.25 s to 8 s so a missing autopilot costs the loop nothing.
pub struct Connection {
    addr: Address,
    inner: Option<Inner>,
    retry_at: Instant,
    backoff: Duration,
    /// Successful (re)connections.
    pub connects: u64,
    /// Errors that closed the connection.
    pub drops: u64,
    /// Last error, for the doctor and logs.
    pub last_error: Option<String>,
}

impl std::fmt::Debug for Connection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Connection")
            .field("addr", &self.addr)
            .field("connected", &self.inner.is_some())
            .field("connects", &self.connects)
            .field("drops", &self.drops)
            .finish()
    }
}

const BACKOFF_MIN: Duration = Duration::from_millis(250);
const BACKOFF_MAX: Duration = Duration::from_secs(8);

impl Connection {
    /// Parses the address and tries to connect once; failure is not an
    /// error here (the link keeps retrying), only a bad address is.
    pub fn open(addr: &str) -> Result<Self, AddressError> {
        let addr = Address::parse(addr)?;
        let mut c = Self {
            addr,
            inner: None,
            retry_at: Instant::now(),
            backoff: BACKOFF_MIN,
            connects: 0,
            drops: 0,
            last_error: None,
        };
        c.try_connect();
        Ok(c)
    }

    pub fn address(&self) -> &Address {
        &self.addr
    }

    fn try_connect(&mut self) {
        if self.inner.is_some() || Instant::now() < self.retry_at {
            return;
        }
        match connect(&self.addr) {
            Ok(i) => {
                self.inner = Some(i);
                self.connects += 1;
                self.backoff = BACKOFF_MIN;
            }
            Err(e) => self.fail(e),
        }
    }

    fn fail(&mut self, e: io::Error) {
        if self.inner.take().is_some() {
            self.drops += 1;
        }
        self.last_error = Some(e.to_string());
        self.retry_at = Instant::now() + self.backoff;
        self.backoff = (self.backoff * 2).min(BACKOFF_MAX);
    }
}

fn connect(addr: &Address) -> io::Result<Inner> {
    match addr {
        #[cfg(target_os = "linux")]
        Address::Serial { path, baud } => serial::open(path, *baud).map(Inner::Serial),
        #[cfg(not(target_os = "linux"))]
        Address::Serial { .. } => Err(io::Error::new(io::ErrorKind::Unsupported, "serial ports need Linux")),
        Address::TcpOut(a) => {
            let sa = std::net::ToSocketAddrs::to_socket_addrs(a)?
                .next()
                .ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, "no address"))?;
            // Short timeout: the loop must not stall on an absent peer.
            let s = TcpStream::connect_timeout(&sa, Duration::from_millis(20))?;
            s.set_nonblocking(true)?;
            s.set_nodelay(true)?;
            Ok(Inner::Tcp(s))
        }
        Address::TcpIn(a) => {
            let l = TcpListener::bind(a)?;
            l.set_nonblocking(true)?;
            Ok(Inner::TcpServer(l, None))
        }
        Address::UdpIn(a) => {
            let s = UdpSocket::bind(a)?;
            s.set_nonblocking(true)?;
            Ok(Inner::Udp(s, None))
        }
        Address::UdpOut(a) => {
            let s = UdpSocket::bind("0.0.0.0:0")?;
            s.connect(a)?;
            s.set_nonblocking(true)?;
            let peer = s.peer_addr().ok();
            Ok(Inner::Udp(s, peer))
        }
    }
}

fn nb<T>(r: io::Result<T>, none: T) -> io::Result<T> {
    match r {
        Err(e) if e.kind() == io::ErrorKind::WouldBlock || e.kind() == io::ErrorKind::Interrupted => Ok(none),
        other => other,
    }
}

fn write_stream(w: &mut impl Write, mut frame: &[u8]) -> io::Result<()> {
    // A stream may take part of a frame; finish it within a few tries so the
    // byte stream never carries half a frame followed by the next one.
    let mut spins = 0;
    while !frame.is_empty() {
        match w.write(frame) {
            Ok(0) => return Err(io::Error::new(io::ErrorKind::WriteZero, "peer closed")),
            Ok(n) => frame = &frame[n..],
            Err(e) if e.kind() == io::ErrorKind::WouldBlock && spins < 1000 => {
                spins += 1;
                std::thread::yield_now();
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

impl Transport for Connection {
    fn read_nb(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.try_connect();
        let r = match &mut self.inner {
            None => return Ok(0),
            #[cfg(target_os = "linux")]
            Some(Inner::Serial(f)) => nb(f.read(buf), 0),
            Some(Inner::Tcp(s)) => match s.read(buf) {
                Ok(0) => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "autopilot closed the connection")),
                r => nb(r, 0),
            },
            Some(Inner::TcpServer(l, client)) => {
                if client.is_none() {
                    if let Ok((s, _)) = l.accept() {
                        s.set_nonblocking(true)?;
                        *client = Some(s);
                    }
                }
                match client {
                    None => Ok(0),
                    Some(s) => match s.read(buf) {
                        Ok(0) => {
                            *client = None;
                            Ok(0)
                        }
                        r => nb(r, 0),
                    },
                }
            }
            Some(Inner::Udp(s, peer)) => match nb(s.recv_from(buf).map(Some), None) {
                Ok(Some((n, from))) => {
                    *peer = Some(from);
                    Ok(n)
                }
                Ok(None) => Ok(0),
                Err(e) => Err(e),
            },
        };
        match r {
            Err(e) => {
                self.fail(e);
                Ok(0)
            }
            ok => ok,
        }
    }

    fn write_frame(&mut self, frame: &[u8]) -> io::Result<()> {
        self.try_connect();
        let r = match &mut self.inner {
            None => return Err(io::Error::new(io::ErrorKind::NotConnected, "autopilot link down")),
            #[cfg(target_os = "linux")]
            Some(Inner::Serial(f)) => write_stream(f, frame),
            Some(Inner::Tcp(s)) => write_stream(s, frame),
            Some(Inner::TcpServer(_, Some(s))) => write_stream(s, frame),
            Some(Inner::TcpServer(_, None)) => return Err(io::Error::new(io::ErrorKind::NotConnected, "no client")),
            Some(Inner::Udp(s, Some(peer))) => s.send_to(frame, *peer).map(|_| ()),
            Some(Inner::Udp(_, None)) => return Err(io::Error::new(io::ErrorKind::NotConnected, "no peer yet")),
        };
        if let Err(e) = &r {
            if e.kind() != io::ErrorKind::WouldBlock {
                self.fail(io::Error::new(e.kind(), e.to_string()));
            }
        }
        r
    }

    fn is_connected(&self) -> bool {
        self.inner.is_some()
    }
}

#[cfg(target_os = "linux")]
mod serial {
    use nix::fcntl::OFlag;
    use nix::sys::termios::{self, BaudRate, SetArg};
    use std::fs::{File, OpenOptions};
    use std::io;
    use std::os::unix::fs::OpenOptionsExt;

    fn baud(b: u32) -> io::Result<BaudRate> {
        Ok(match b {
            9600 => BaudRate::B9600,
            19200 => BaudRate::B19200,
            38400 => BaudRate::B38400,
            57600 => BaudRate::B57600,
            115200 => BaudRate::B115200,
            230400 => BaudRate::B230400,
            460800 => BaudRate::B460800,
            500000 => BaudRate::B500000,
            921600 => BaudRate::B921600,
            1000000 => BaudRate::B1000000,
            1500000 => BaudRate::B1500000,
            _ => return Err(io::Error::new(io::ErrorKind::InvalidInput, "unsupported baud rate")),
        })
    }

    /// Opens a UART (or a pty) raw, 8N1, non-blocking, no modem control.
    pub fn open(path: &str, rate: u32) -> io::Result<File> {
        let f = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags((OFlag::O_NOCTTY | OFlag::O_NONBLOCK).bits())
            .open(path)?;
        let mut t = termios::tcgetattr(&f).map_err(io::Error::from)?;
        termios::cfmakeraw(&mut t);
        t.control_flags |= termios::ControlFlags::CLOCAL | termios::ControlFlags::CREAD;
        t.control_flags &= !termios::ControlFlags::CRTSCTS;
        termios::cfsetspeed(&mut t, baud(rate)?).map_err(io::Error::from)?;
        termios::tcsetattr(&f, SetArg::TCSANOW, &t).map_err(io::Error::from)?;
        Ok(f)
    }
}

/// One end of an in-memory duplex pipe (single-threaded, for the HIL).
#[derive(Debug, Clone)]
pub struct MemEnd {
    rx: Rc<RefCell<VecDeque<u8>>>,
    tx: Rc<RefCell<VecDeque<u8>>>,
    /// Bytes this end may hold unread before writes fail (a UART buffer).
    pub capacity: usize,
}

/// A connected pair of in-memory ends with `capacity` bytes of buffer each way.
pub fn mem_pipe(capacity: usize) -> (MemEnd, MemEnd) {
    let a = Rc::new(RefCell::new(VecDeque::with_capacity(capacity)));
    let b = Rc::new(RefCell::new(VecDeque::with_capacity(capacity)));
    (MemEnd { rx: a.clone(), tx: b.clone(), capacity }, MemEnd { rx: b, tx: a, capacity })
}

impl MemEnd {
    /// Bytes waiting to be read at this end.
    pub fn pending(&self) -> usize {
        self.rx.borrow().len()
    }
}

impl Transport for MemEnd {
    fn read_nb(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let mut rx = self.rx.borrow_mut();
        let n = buf.len().min(rx.len());
        for (d, s) in buf.iter_mut().zip(rx.drain(..n)) {
            *d = s;
        }
        Ok(n)
    }

    fn write_frame(&mut self, frame: &[u8]) -> io::Result<()> {
        let mut tx = self.tx.borrow_mut();
        if tx.len() + frame.len() > self.capacity {
            return Err(io::Error::new(io::ErrorKind::WouldBlock, "pipe full"));
        }
        tx.extend(frame.iter().copied());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses() {
        assert_eq!(
            Address::parse("serial:/dev/serial0:921600"),
            Ok(Address::Serial { path: "/dev/serial0".into(), baud: 921600 })
        );
        assert_eq!(Address::parse("tcpout:127.0.0.1:5760"), Ok(Address::TcpOut("127.0.0.1:5760".into())));
        assert_eq!(Address::parse("udpin:0.0.0.0:14550"), Ok(Address::UdpIn("0.0.0.0:14550".into())));
        assert!(matches!(Address::parse("serial:/dev/ttyS0:12345"), Err(AddressError::Baud(_))));
        assert!(matches!(Address::parse("tcp:1.2.3.4:5"), Err(AddressError::Syntax(_))));
        assert!(matches!(Address::parse("tcpout:host:notaport"), Err(AddressError::Syntax(_))));
        assert!(matches!(Address::parse("/dev/ttyAMA0"), Err(AddressError::Syntax(_))));
    }

    #[test]
    fn absent_peer_is_not_an_error_and_retries() {
        // Port 9 on localhost: nothing listens (connection refused).
        let mut c = Connection::open("tcpout:127.0.0.1:9").unwrap();
        assert!(!c.is_connected());
        let mut buf = [0u8; 16];
        assert_eq!(c.read_nb(&mut buf).unwrap(), 0);
        assert!(c.write_frame(&[1, 2, 3]).is_err());
        assert!(c.last_error.is_some());
    }

    #[test]
    fn mem_pipe_is_duplex_and_bounded() {
        let (mut a, mut b) = mem_pipe(8);
        a.write_frame(&[1, 2, 3]).unwrap();
        assert!(a.write_frame(&[0; 6]).is_err());
        let mut buf = [0u8; 8];
        assert_eq!(b.read_nb(&mut buf).unwrap(), 3);
        assert_eq!(&buf[..3], &[1, 2, 3]);
        b.write_frame(&[9]).unwrap();
        assert_eq!(a.read_nb(&mut buf).unwrap(), 1);
        assert_eq!(b.read_nb(&mut buf).unwrap(), 0);
    }
}
