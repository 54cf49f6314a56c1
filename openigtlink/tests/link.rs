//! The receiver and the frame server over loopback sockets: upgrade to header v2, keep-alives,
//! reconnection without stale frames, slow consumers, hostile peers and requests.

use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::time::{Duration, Instant};

use openigtlink::receiver::{Receiver, ReceiverConfig};
use openigtlink::server::{FrameServer, RequestHandler};
use openigtlink::{Content, Coordinates, Image, Message, MetadataEntry, QueryKind, ScalarType};

fn no_requests() -> RequestHandler {
    Arc::new(|_| Vec::new())
}

fn frame(device: &str, n: u8, side: u16) -> Message {
    let pixels = vec![n; side as usize * side as usize];
    Message {
        version: 2,
        message_id: n as u32,
        metadata: vec![MetadataEntry::text("FrameNumber", &n.to_string())],
        ..Message::new(
            device,
            Content::Image(Image::frame_2d(
                side,
                side,
                1,
                ScalarType::U8,
                Coordinates::Lps,
                pixels,
            )),
        )
    }
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A receiver whose hello has been answered, so the server now sends it header v2.
fn connected(address: &str) -> Receiver {
    let receiver = Receiver::start(ReceiverConfig::new(address)).unwrap();
    assert!(
        receiver
            .wait_newer("STATUS", "usvla", 0, Duration::from_secs(10))
            .is_some(),
        "the server answers GET_STATUS with a STATUS of the same device"
    );
    receiver
}

#[test]
fn frames_arrive_in_order_in_header_v2_after_the_hello() {
    let server = FrameServer::bind("127.0.0.1:0", no_requests()).unwrap();
    let receiver = connected(&server.local_addr().to_string());
    let mut last = 0;
    for n in 1..=30u8 {
        server.broadcast(frame("US", n, 8));
        let f = receiver
            .wait_newer("IMAGE", "US", last, Duration::from_secs(5))
            .expect("frame");
        last = f.sequence;
        assert_eq!(f.message.version, 2);
        assert_eq!(
            f.message.metadata_text("FrameNumber"),
            Some(n.to_string().as_str())
        );
        assert_eq!(f.connection, 1);
    }
    let stats = receiver.stats();
    let us = stats.streams[&("IMAGE".to_string(), "US".to_string())];
    assert_eq!((us.received, us.dropped), (30, 0));
    assert_eq!(stats.bad_messages, 0);
}

#[test]
fn an_idle_server_sends_keep_alives_and_an_unread_stream_counts_drops() {
    let server = FrameServer::bind("127.0.0.1:0", no_requests()).unwrap();
    let receiver = connected(&server.local_addr().to_string());
    // 1 s without frames: the server's 0.25 s keep-alive arrives about 4 times.
    std::thread::sleep(Duration::from_secs(1));
    let keep_alives = receiver.stats().statuses - 1;
    assert!(keep_alives >= 2, "{keep_alives} keep-alives in 1 s");
    for n in 1..=3 {
        server.broadcast(frame("US", n, 4));
        std::thread::sleep(Duration::from_millis(30));
    }
    wait_until("3 frames", || {
        receiver
            .stats()
            .streams
            .get(&("IMAGE".into(), "US".into()))
            .map(|c| c.received)
            == Some(3)
    });
    let us = receiver.stats().streams[&("IMAGE".to_string(), "US".to_string())];
    assert_eq!(us.dropped, 2, "the first two were replaced unread");
}

#[test]
fn after_a_reconnect_no_frame_of_the_old_connection_is_handed_out() {
    let server = FrameServer::bind("127.0.0.1:0", no_requests()).unwrap();
    let address = server.local_addr();
    let receiver = connected(&address.to_string());
    server.broadcast(frame("US", 1, 4));
    let old = receiver
        .wait_newer("IMAGE", "US", 0, Duration::from_secs(5))
        .unwrap();
    drop(server);
    wait_until("the disconnect", || !receiver.stats().connected);
    assert!(
        receiver.latest("IMAGE", "US").is_none(),
        "slots are emptied"
    );
    let server = FrameServer::bind(address, no_requests()).unwrap();
    wait_until("the reconnect", || receiver.stats().connections == 2);
    std::thread::sleep(Duration::from_millis(100));
    server.broadcast(frame("US", 2, 4));
    let new = receiver
        .wait_newer("IMAGE", "US", old.sequence, Duration::from_secs(5))
        .unwrap();
    assert_eq!((new.connection, new.message.message_id), (2, 2));
}

#[test]
fn a_client_that_never_reads_loses_frames_and_never_blocks_the_broadcaster() {
    let server = FrameServer::bind("127.0.0.1:0", no_requests()).unwrap();
    let _stalled = TcpStream::connect(server.local_addr()).unwrap();
    wait_until("the stalled client", || server.stats().clients == 1);
    let big = frame("US", 0, 1024); // 1 MiB: the socket buffers fill within a few frames
    for _ in 0..200 {
        server.broadcast(big.clone());
    }
    let stats = server.stats();
    assert!(stats.dropped > 100, "{stats:?}");
}

/// A peer that writes `bytes` to every client it accepts within 3 s and keeps the sockets open.
fn hostile_peer(bytes: Vec<u8>) -> (String, std::thread::JoinHandle<usize>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    let thread = std::thread::spawn(move || {
        let mut accepted = 0;
        listener.set_nonblocking(true).unwrap();
        let deadline = Instant::now() + Duration::from_secs(3);
        let mut keep = Vec::new();
        while Instant::now() < deadline {
            if let Ok((mut s, _)) = listener.accept() {
                accepted += 1;
                let _ = s.write_all(&bytes);
                keep.push(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        accepted
    });
    (address, thread)
}

#[test]
fn a_header_announcing_a_huge_body_drops_the_connection_without_allocating() {
    let mut bytes = frame("US", 1, 4).encode().unwrap();
    bytes[42..50].copy_from_slice(&(1u64 << 62).to_be_bytes());
    let (address, peer) = hostile_peer(bytes);
    let receiver = Receiver::start(ReceiverConfig::new(&address)).unwrap();
    wait_until("two connections", || receiver.stats().connections >= 2);
    let stats = receiver.stats();
    assert!(
        stats
            .last_error
            .as_deref()
            .unwrap_or("")
            .contains("exceeds"),
        "{stats:?}"
    );
    assert!(receiver.latest("IMAGE", "US").is_none());
    drop(receiver);
    assert!(peer.join().unwrap() >= 2);
}

#[test]
fn a_message_with_a_bad_crc_is_refused_and_the_next_one_is_read() {
    let mut bad = frame("US", 1, 4).encode().unwrap();
    let last = bad.len() - 1;
    bad[last] ^= 0xff;
    let mut bytes = bad;
    bytes.extend(frame("US", 2, 4).encode().unwrap());
    let (address, _peer) = hostile_peer(bytes);
    let receiver = Receiver::start(ReceiverConfig::new(&address)).unwrap();
    let f = receiver
        .wait_newer("IMAGE", "US", 0, Duration::from_secs(5))
        .unwrap();
    assert_eq!(f.message.message_id, 2);
    let stats = receiver.stats();
    assert_eq!((stats.bad_messages, stats.connections), (1, 1), "{stats:?}");
}

#[test]
fn requests_reach_the_handler_and_its_answer_comes_back() {
    let handler: RequestHandler = Arc::new(|m: &Message| match &m.content {
        Content::Query {
            kind: QueryKind::Get,
            of,
            ..
        } if of == "IMAGE" && m.device_name == "Depth" => vec![frame("Depth", 9, 3)],
        _ => Vec::new(),
    });
    let server = FrameServer::bind("127.0.0.1:0", handler).unwrap();
    let receiver = connected(&server.local_addr().to_string());
    let before = receiver.sequence();
    receiver
        .send(&Message::new(
            "Depth",
            Content::Query {
                kind: QueryKind::Get,
                of: "IMAGE".into(),
                body: Vec::new(),
            },
        ))
        .unwrap();
    let f = receiver
        .wait_newer("IMAGE", "Depth", before, Duration::from_secs(5))
        .unwrap();
    assert_eq!(f.message.message_id, 9);
}

#[test]
fn a_raw_client_reads_the_servers_v1_frames() {
    // A client that never sends gets header v1 and no metadata, as from PlusServer.
    let server = FrameServer::bind("127.0.0.1:0", no_requests()).unwrap();
    let mut client = TcpStream::connect(server.local_addr()).unwrap();
    wait_until("the client", || server.stats().clients == 1);
    server.broadcast(frame("US", 5, 2));
    client
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    loop {
        let m = match openigtlink::read_message(&mut client, Default::default()).unwrap() {
            openigtlink::Received::Message(m) => m,
            openigtlink::Received::Skipped(h) => panic!("{h:?}"),
        };
        if let Content::Image(_) = m.content {
            assert_eq!((m.version, m.metadata.len()), (1, 0));
            break;
        }
    }
}

/// Each whole message of a byte stream as (type name, offset just past its body), from the
/// 58-byte header's layout alone: version (2), type (12), device (20), time stamp (8), body
/// size (8, big-endian), CRC (8).
fn message_ends(bytes: &[u8]) -> Vec<([u8; 12], usize)> {
    let mut ends = Vec::new();
    let mut at = 0;
    while at + 58 <= bytes.len() {
        let kind: [u8; 12] = bytes[at + 2..at + 14].try_into().unwrap();
        let body = u64::from_be_bytes(bytes[at + 42..at + 50].try_into().unwrap()) as usize;
        at += 58 + body;
        if at > bytes.len() {
            break;
        }
        ends.push((kind, at));
    }
    ends
}

#[test]
fn a_recorded_byte_stream_replays_through_the_same_parser() {
    // Record what a server sends (as tshark on the port or our own log would), then replay it.
    let server = FrameServer::bind("127.0.0.1:0", no_requests()).unwrap();
    let mut client = TcpStream::connect(server.local_addr()).unwrap();
    wait_until("the client", || server.stats().clients == 1);
    // One frame at a time: five at once could overflow the client's queue of four.
    for n in 1..=5 {
        let sent = server.stats().sent;
        server.broadcast(frame("US", n, 16));
        wait_until("the frame's write", || server.stats().sent > sent);
    }
    assert_eq!(server.stats().dropped, 0, "every frame was written");
    client
        .set_read_timeout(Some(Duration::from_millis(400)))
        .unwrap();
    let mut recorded = Vec::new();
    let mut buf = [0u8; 4096];
    // Keep-alives arrive every 0.25 s, so the socket never goes quiet: record for 1 s.
    let until = Instant::now() + Duration::from_secs(1);
    while Instant::now() < until {
        match std::io::Read::read(&mut client, &mut buf) {
            Ok(0) => break,
            Ok(n) => recorded.extend_from_slice(&buf[..n]),
            Err(_) if !recorded.is_empty() => break,
            Err(_) => {}
        }
    }
    // Cut the recording inside the fifth image, as a capture stopped at any moment would be
    // (keep-alives may follow it in the recording, so its end is found from the headers).
    let fifth_image_end = message_ends(&recorded)
        .into_iter()
        .filter(|(kind, _)| kind == b"IMAGE\0\0\0\0\0\0\0")
        .nth(4)
        .map(|(_, end)| end)
        .expect("five images recorded");
    recorded.truncate(fifth_image_end - 7);
    let out = openigtlink::replay(&recorded, Default::default());
    let frames: Vec<u8> = out
        .iter()
        .filter_map(|r| match r {
            Ok(openigtlink::Received::Message(m)) => match &m.content {
                Content::Image(i) => Some(i.pixels[0]),
                _ => None,
            },
            _ => None,
        })
        .collect();
    assert_eq!(frames, [1, 2, 3, 4], "frames 1-4 complete, in order");
    assert!(
        matches!(out.last(), Some(Err(openigtlink::ReadError::Io(_)))),
        "the cut fifth frame ends the replay with a transport error"
    );
}
