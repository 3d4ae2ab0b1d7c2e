//! Incremental MAVLink framing over a byte stream that may carry garbage,
//! CRC errors, truncated frames and messages outside the dialect.
//!
//! Own framing (instead of the crate's blocking reader) so the loop can feed
//! whatever bytes a non-blocking read returned and every bad outcome is
//! counted. Decoding of a verified payload is the `mavlink` crate's.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const V1_HEADER: usize = 6;
const V2_HEADER: usize = 10;
const SIGNATURE: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;
/// Largest frame: v2 header + 255 payload + CRC + signature.
pub const MAX_FRAME: usize = V2_HEADER + 255 + 2 + SIGNATURE;
const BUF: usize = 2 * MAX_FRAME;

/// What the parser saw, all counts since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ParserStats {
    pub bytes: u64,
    /// Frames with a valid CRC that decoded into a dialect message.
    pub messages: u64,
    /// Bytes skipped while looking for a start marker.
    pub garbage_bytes: u64,
    /// Candidate frames whose CRC did not match (corruption or truncation).
    pub crc_errors: u64,
    /// Frames with an id outside the dialect (their CRC cannot be checked).
    pub unknown_ids: u64,
    /// CRC-valid frames whose payload the dialect refused.
    pub bad_payloads: u64,
    /// Frames carrying a signature (accepted, signature not verified).
    pub signed: u64,
    /// Bytes dropped because the caller pushed more than the buffer holds.
    pub overflow_bytes: u64,
}

impl ParserStats {
    /// Every bad outcome together, for a health line.
    pub fn bad_frames(&self) -> u64 {
        self.crc_errors + self.unknown_ids + self.bad_payloads
    }
}

/// A fixed buffer and a cursor; no allocation after construction.
#[derive(Debug, Clone)]
pub struct Parser {
    buf: [u8; BUF],
    len: usize,
    stats: ParserStats,
}

impl Default for Parser {
    fn default() -> Self {
        Self::new()
    }
}

impl Parser {
    pub fn new() -> Self {
        Self { buf: [0; BUF], len: 0, stats: ParserStats::default() }
    }

    pub fn stats(&self) -> ParserStats {
        self.stats
    }

    /// Room left for [`Parser::push`].
    pub fn free(&self) -> usize {
        BUF - self.len
    }

    /// Appends bytes; what does not fit is dropped and counted (call
    /// [`Parser::next_message`] until `None` between pushes to avoid it).
    pub fn push(&mut self, data: &[u8]) {
        self.stats.bytes += data.len() as u64;
        let n = data.len().min(self.free());
        self.buf[self.len..self.len + n].copy_from_slice(&data[..n]);
        self.len += n;
        self.stats.overflow_bytes += (data.len() - n) as u64;
    }

    fn consume(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    /// The next decoded message, or `None` when more bytes are needed.
    pub fn next_message(&mut self) -> Option<(MavHeader, MavMessage)> {
        loop {
            let start = self.buf[..self.len].iter().position(|&b| b == STX_V1 || b == STX_V2);
            match start {
                None => {
                    self.stats.garbage_bytes += self.len as u64;
                    self.len = 0;
                    return None;
                }
                Some(s) if s > 0 => {
                    self.stats.garbage_bytes += s as u64;
                    self.consume(s);
                }
                Some(_) => {}
            }
            if self.len < 2 {
                return None;
            }
            let v2 = self.buf[0] == STX_V2;
            let plen = self.buf[1] as usize;
            let (hdr, flags) = if v2 {
                if self.len < 3 {
                    return None;
                }
                (V2_HEADER, self.buf[2])
            } else {
                (V1_HEADER, 0)
            };
            if flags & !IFLAG_SIGNED != 0 {
                // Unsupported incompatibility flags: not a frame we can read.
                self.stats.garbage_bytes += 1;
                self.consume(1);
                continue;
            }
            let sig = if flags & IFLAG_SIGNED != 0 { SIGNATURE } else { 0 };
            let total = hdr + plen + 2 + sig;
            if self.len < total {
                return None;
            }
            let (seq, sysid, compid, id) = if v2 {
                let b = &self.buf;
                (b[4], b[5], b[6], u32::from_le_bytes([b[7], b[8], b[9], 0]))
            } else {
                let b = &self.buf;
                (b[2], b[3], b[4], u32::from(b[5]))
            };
            if MavMessage::default_message_from_id(id).is_none() {
                // Unknown id: without its CRC_EXTRA the frame cannot be verified,
                // so resynchronise one byte on (a real frame costs only this count).
                self.stats.unknown_ids += 1;
                self.consume(1);
                continue;
            }
            let crc_rx = u16::from_le_bytes([self.buf[hdr + plen], self.buf[hdr + plen + 1]]);
            let crc = mavlink::calculate_crc(&self.buf[1..hdr + plen], MavMessage::extra_crc(id));
            if crc != crc_rx {
                self.stats.crc_errors += 1;
                self.consume(1);
                continue;
            }
            let version = if v2 { MavlinkVersion::V2 } else { MavlinkVersion::V1 };
            let parsed = MavMessage::parse(version, id, &self.buf[hdr..hdr + plen]);
            if sig > 0 {
                self.stats.signed += 1;
            }
            self.consume(total);
            match parsed {
                Ok(msg) => {
                    self.stats.messages += 1;
                    let header = MavHeader { system_id: u32::from(sysid), component_id: compid, sequence: seq };
                    return Some((header, msg));
                }
                Err(_) => self.stats.bad_payloads += 1,
            }
        }
    }
}

/// Serialises messages as MAVLink 2 frames into a fixed buffer.
#[derive(Debug, Clone)]
pub struct Encoder {
    raw: mavlink::MAVLinkV2MessageRaw,
    seq: u8,
    pub system_id: u8,
    pub component_id: u8,
}

impl Encoder {
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self { raw: mavlink::MAVLinkV2MessageRaw::new(), seq: 0, system_id, component_id }
    }

    /// The frame bytes of `msg`, valid until the next call.
    pub fn encode(&mut self, msg: &MavMessage) -> &[u8] {
        let header =
            MavHeader { system_id: u32::from(self.system_id), component_id: self.component_id, sequence: self.seq };
        self.seq = self.seq.wrapping_add(1);
        self.raw = mavlink::MAVLinkV2MessageRaw::new();
        self.raw.serialize_message(header, msg);
        self.raw.raw_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, HEARTBEAT_DATA};

    fn attitude(t: u32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: t, roll: 0.1, pitch: -0.2, yaw: 3.0, ..Default::default() })
    }

    #[test]
    fn round_trip_with_garbage_and_corruption() {
        let mut enc = Encoder::new(1, 1);
        let mut stream = vec![0x00, 0xFD, 0x42, 0xFE, 0x13];
        stream.extend_from_slice(enc.encode(&attitude(1)));
        let mut bad = enc.encode(&attitude(2)).to_vec();
        let last = bad.len() - 5;
        bad[last] ^= 0x55; // corrupt the payload: CRC error
        stream.extend_from_slice(&bad);
        let cut = enc.encode(&attitude(3)).to_vec();
        stream.extend_from_slice(&cut[..cut.len() / 2]); // truncated
        stream.extend_from_slice(enc.encode(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())));
        stream.extend_from_slice(enc.encode(&attitude(4)));

        let mut p = Parser::new();
        let mut got = Vec::new();
        // Feed in awkward chunk sizes.
        for chunk in stream.chunks(7) {
            p.push(chunk);
            while let Some((_, m)) = p.next_message() {
                got.push(m);
            }
        }
        let times: Vec<u32> = got
            .iter()
            .filter_map(|m| if let MavMessage::ATTITUDE(a) = m { Some(a.time_boot_ms) } else { None })
            .collect();
        assert_eq!(times, vec![1, 4]);
        assert!(got.iter().any(|m| matches!(m, MavMessage::HEARTBEAT(_))));
        let s = p.stats();
        assert!(s.crc_errors >= 2, "{s:?}");
        assert!(s.garbage_bytes > 0);
        assert_eq!(s.messages, 3);
    }

    #[test]
    fn header_fields_are_reported() {
        let mut enc = Encoder::new(7, 191);
        let mut p = Parser::new();
        p.push(enc.encode(&attitude(9)));
        p.push(enc.encode(&attitude(10)));
        let (h0, _) = p.next_message().unwrap();
        let (h1, _) = p.next_message().unwrap();
        assert_eq!((h0.system_id, h0.component_id, h0.sequence), (7, 191, 0));
        assert_eq!(h1.sequence, 1);
        assert!(p.next_message().is_none());
    }

    #[test]
    fn overflow_is_counted_not_fatal() {
        let mut p = Parser::new();
        p.push(&[0u8; BUF + 10]);
        assert_eq!(p.stats().overflow_bytes, 10);
        assert!(p.next_message().is_none());
        assert_eq!(p.free(), BUF);
    }
}
