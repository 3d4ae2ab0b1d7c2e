#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The live view speaks Foxglove's WebSocket protocol: a client offering
//! `foxglove.websocket.v1` gets it back, then serverInfo and the channels
//! advertised with their schemas; after subscribing it receives binary
//! message frames (opcode 1, its subscription id, the log time, the JSON).

use std::time::{Duration, Instant};

use flowvel_record::{RecordOptions, Recorder, TruthSample};
use tungstenite::client::IntoClientRequest;
use tungstenite::Message;

#[test]
fn a_foxglove_client_subscribes_and_receives_messages() {
    let rec = Recorder::start(&RecordOptions::live("127.0.0.1:0".parse().unwrap()), &[]).unwrap();
    let addr = rec.live_addr().unwrap();
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
    // The server accepts on the writer thread when records flow: feed it.
    let feeder = |rec: &Recorder, k: u64| {
        rec.set_now(k * 1000);
        rec.truth(TruthSample {
            t_us: k * 1000,
            v_ned: [1.0, 2.0, 3.0],
            p_ned: [0.0; 3],
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
    };
    let stream = std::net::TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let start = Instant::now();
    let mut k = 0;
    let mut hs = tungstenite::client(req, stream);
    let (mut ws, resp) = loop {
        match hs {
            Ok(x) => break x,
            Err(tungstenite::HandshakeError::Interrupted(m)) => {
                k += 1;
                feeder(&rec, k);
                std::thread::sleep(Duration::from_millis(5));
                assert!(start.elapsed() < Duration::from_secs(10), "no handshake");
                hs = m.handshake();
            }
            Err(e) => panic!("handshake: {e}"),
        }
    };
    assert_eq!(resp.headers().get("Sec-WebSocket-Protocol").unwrap(), "foxglove.websocket.v1");
    let mut text = Vec::new();
    let mut truth_channel = None;
    let mut got = None;
    while start.elapsed() < Duration::from_secs(10) && got.is_none() {
        k += 1;
        feeder(&rec, k);
        match ws.read() {
            Ok(Message::Text(t)) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "advertise" {
                    let ch = v["channels"].as_array().unwrap();
                    assert!(ch.iter().any(|c| c["topic"] == "/camera/image" && c["schemaName"] == "foxglove.RawImage"));
                    let t = ch.iter().find(|c| c["topic"] == "/truth").unwrap();
                    assert_eq!(t["encoding"], "json");
                    let id = t["id"].as_u64().unwrap();
                    truth_channel = Some(id);
                    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": id}]});
                    ws.send(Message::text(sub.to_string())).unwrap();
                }
                text.push(v["op"].as_str().unwrap_or("").to_string());
            }
            Ok(Message::Binary(b)) => got = Some(b),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(e) => panic!("read: {e}"),
        }
    }
    assert_eq!(text.first().map(String::as_str), Some("serverInfo"), "{text:?}");
    assert!(truth_channel.is_some());
    let b = got.expect("a message frame after subscribing");
    assert_eq!(b[0], 0x01, "message data opcode");
    assert_eq!(u32::from_le_bytes([b[1], b[2], b[3], b[4]]), 7, "our subscription id");
    let v: serde_json::Value = serde_json::from_slice(&b[13..]).unwrap();
    assert_eq!(v["v_ned"]["y"], 2.0);
    drop(ws);
    let report = rec.finish();
    assert_eq!(report.stopped, None);
}
