//! Live view: the recorder's channels served to the Foxglove app over its
//! WebSocket protocol (`foxglove.websocket.v1`: serverInfo, advertise,
//! subscribe/unsubscribe, binary message data frames). It runs on the
//! writer thread, never on the loop's: a slow client loses messages (its
//! send buffer is bounded), each channel is sent at a bounded rate, and a
//! client that misbehaves is dropped.

use std::collections::BTreeMap;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

use serde_json::json;
use tungstenite::handshake::server::{Request, Response};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Most messages per second sent on one channel; images fewer.
const MAX_HZ: f64 = 50.0;
const MAX_IMAGE_HZ: f64 = 10.0;
/// A client's unsent bytes before its messages are dropped.
const MAX_BUFFER: usize = 8 << 20;

struct Client {
    ws: WebSocket<TcpStream>,
    /// channel id -> subscription id
    subs: BTreeMap<u16, u32>,
}

/// The server, owned by the writer thread.
pub(crate) struct Live {
    listener: TcpListener,
    clients: Vec<Client>,
    /// (topic, channel id, schema name, schema) as advertised.
    channels: Vec<(&'static str, u16, &'static str, &'static str)>,
    last_sent: BTreeMap<u16, Instant>,
    pub dropped: u64,
}

impl Live {
    pub fn bind(
        addr: SocketAddr,
        channels: Vec<(&'static str, u16, &'static str, &'static str)>,
    ) -> Result<Self, String> {
        let listener = TcpListener::bind(addr).map_err(|e| format!("live view on {addr}: {e}"))?;
        listener.set_nonblocking(true).map_err(|e| format!("live view on {addr}: {e}"))?;
        Ok(Self { listener, clients: Vec::new(), channels, last_sent: BTreeMap::new(), dropped: 0 })
    }

    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.listener.local_addr().ok()
    }

    /// Accepts new clients and reads what the connected ones asked for.
    pub fn poll(&mut self) {
        while let Ok((stream, _)) = self.listener.accept() {
            if let Some(c) = self.handshake(stream) {
                self.clients.push(c);
            }
        }
        self.clients.retain_mut(|c| loop {
            match c.ws.read() {
                Ok(Message::Text(t)) => handle(c, t.as_str()),
                Ok(Message::Close(_)) => break false,
                Ok(_) => {}
                Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => break true,
                Err(_) => break false,
            }
        });
    }

    fn handshake(&self, stream: TcpStream) -> Option<Client> {
        // Blocking (with a timeout) for the handshake only.
        stream.set_nonblocking(false).ok()?;
        stream.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
        let cfg = WebSocketConfig::default().max_write_buffer_size(MAX_BUFFER);
        let cb = |req: &Request, mut resp: Response| {
            let offered = req
                .headers()
                .get_all("Sec-WebSocket-Protocol")
                .iter()
                .filter_map(|v| v.to_str().ok())
                .any(|v| v.split(',').any(|p| p.trim() == SUBPROTOCOL));
            if offered {
                if let Ok(v) = SUBPROTOCOL.parse() {
                    resp.headers_mut().insert("Sec-WebSocket-Protocol", v);
                }
            }
            Ok(resp)
        };
        let mut ws = tungstenite::accept_hdr_with_config(stream, cb, Some(cfg)).ok()?;
        ws.get_mut().set_nonblocking(true).ok()?;
        let info = json!({
            "op": "serverInfo",
            "name": "flowvel",
            "capabilities": [],
            "supportedEncodings": [],
            "metadata": {},
            "sessionId": format!("{:?}", Instant::now()),
        });
        let channels: Vec<_> = self
            .channels
            .iter()
            .map(|(topic, id, name, schema)| {
                json!({ "id": id, "topic": topic, "encoding": "json", "schemaName": name,
                        "schema": schema, "schemaEncoding": "jsonschema" })
            })
            .collect();
        let adv = json!({ "op": "advertise", "channels": channels });
        ws.send(Message::text(info.to_string())).ok()?;
        ws.send(Message::text(adv.to_string())).ok()?;
        Some(Client { ws, subs: BTreeMap::new() })
    }

    /// One message to every client subscribed to its channel, at a bounded rate.
    pub fn publish(&mut self, channel: u16, image: bool, log_time_ns: u64, data: &[u8]) {
        if !self.clients.iter().any(|c| c.subs.contains_key(&channel)) {
            return;
        }
        let now = Instant::now();
        let min = Duration::from_secs_f64(1.0 / if image { MAX_IMAGE_HZ } else { MAX_HZ });
        if self.last_sent.get(&channel).is_some_and(|t| now.duration_since(*t) < min) {
            return;
        }
        self.last_sent.insert(channel, now);
        let mut dropped = 0;
        self.clients.retain_mut(|c| {
            let Some(&sub) = c.subs.get(&channel) else { return true };
            let mut frame = Vec::with_capacity(13 + data.len());
            frame.push(0x01);
            frame.extend_from_slice(&sub.to_le_bytes());
            frame.extend_from_slice(&log_time_ns.to_le_bytes());
            frame.extend_from_slice(data);
            match c.ws.send(Message::binary(frame)) {
                Ok(()) => true,
                Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => true,
                Err(tungstenite::Error::WriteBufferFull(_)) => {
                    dropped += 1;
                    true
                }
                Err(_) => false,
            }
        });
        self.dropped += dropped;
    }
}

/// A client's request: subscribe or unsubscribe.
fn handle(c: &mut Client, text: &str) {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else { return };
    match v.get("op").and_then(|o| o.as_str()) {
        Some("subscribe") => {
            for s in v.get("subscriptions").and_then(|s| s.as_array()).into_iter().flatten() {
                let id = s.get("id").and_then(|x| x.as_u64());
                let ch = s.get("channelId").and_then(|x| x.as_u64());
                if let (Some(id), Some(ch)) = (id, ch) {
                    c.subs.insert(ch as u16, id as u32);
                }
            }
        }
        Some("unsubscribe") => {
            let ids: Vec<u64> = v
                .get("subscriptionIds")
                .and_then(|s| s.as_array())
                .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
                .unwrap_or_default();
            c.subs.retain(|_, sub| !ids.contains(&u64::from(*sub)));
        }
        _ => {}
    }
}
