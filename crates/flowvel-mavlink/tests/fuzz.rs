#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Random bytes into the decoder: never a panic, every byte accounted for.
//! Bounded for CI by FLOWVEL_FUZZ_SECS (default 10 s); `FLOWVEL_FUZZ_SECS=600`
//! runs the ten-minute soak.

use std::time::{Duration, Instant};

use flowvel_mavlink::mavlink::dialects::ardupilotmega::{MavMessage, ATTITUDE_DATA};
use flowvel_mavlink::{mem_pipe, AutopilotLink, Encoder, LinkConfig, Parser, Transport};
use proptest::prelude::*;

fn xorshift(s: &mut u64) -> u64 {
    *s ^= *s << 13;
    *s ^= *s >> 7;
    *s ^= *s << 17;
    *s
}

#[test]
fn random_bytes_for_a_bounded_time() {
    let secs: u64 = std::env::var("FLOWVEL_FUZZ_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut seed = 0x9E37_79B9_7F4A_7C15u64;
    let mut p = Parser::new();
    let mut enc = Encoder::new(1, 1);
    let mut total = 0u64;
    let mut valid_sent = 0u64;
    let mut decoded = 0u64;
    let mut buf = [0u8; 600];
    while Instant::now() < deadline {
        for _ in 0..1000 {
            let r = xorshift(&mut seed);
            let n = (r % 600) as usize;
            for b in buf[..n].iter_mut() {
                // Bias towards start markers so the frame logic gets exercised.
                let x = xorshift(&mut seed);
                *b = match x % 16 {
                    0 => 0xFD,
                    1 => 0xFE,
                    _ => (x >> 8) as u8,
                };
            }
            let mut rest = &buf[..n];
            while !rest.is_empty() {
                let k = rest.len().min(p.free());
                p.push(&rest[..k]);
                rest = &rest[k..];
                while let Some((_, m)) = p.next_message() {
                    decoded += u64::from(matches!(m, MavMessage::ATTITUDE(ref a) if a.time_boot_ms == 77));
                }
            }
            total += n as u64;
            if r % 7 == 0 {
                // A valid frame in the noise must still come out (at most one
                // is lost to a frame that started in the garbage before it).
                let f = enc.encode(&MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: 77, ..Default::default() }));
                p.push(f);
                total += f.len() as u64;
                valid_sent += 1;
            }
            while let Some((_, m)) = p.next_message() {
                if matches!(m, MavMessage::ATTITUDE(ref a) if a.time_boot_ms == 77) {
                    decoded += 1;
                }
            }
        }
    }
    let s = p.stats();
    assert_eq!(s.bytes, total);
    assert!(s.garbage_bytes > 0 && s.crc_errors > 0);
    // Most valid frames survive the surrounding noise.
    assert!(decoded * 10 >= valid_sent * 8, "decoded {decoded} of {valid_sent}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    #[test]
    fn link_survives_any_bytes(data in proptest::collection::vec(any::<u8>(), 0..2000), chunk in 1usize..300) {
        let (mut ap, ours) = mem_pipe(1 << 16);
        let mut link = AutopilotLink::new(ours, LinkConfig::default());
        for c in data.chunks(chunk) {
            ap.write_frame(c).unwrap();
            link.poll(0, |_| {});
            link.tick(0);
        }
        prop_assert!(link.stats().parser.bytes == data.len() as u64);
    }
}
