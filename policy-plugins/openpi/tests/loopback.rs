//! Client against server over loopback: protocol, errors, deadlines, reconnection, the
//! connection cap (TLS and API keys: `tls.rs`).

mod common;

use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use common::{Knobs, TestPolicy, client, observation, serve};
use openpi_wire::codec::{self, Limits};
use openpi_wire::{ClientError, OpenpiClient, PolicyServer, ServeConfig, transport};
use policy_api::{Image, Policy, PolicyError, RotationConvention};
use tungstenite::Message;
use tungstenite::protocol::frame::coding::CloseCode;

#[test]
fn a_round_trip_returns_50_by_6_with_timings_and_metadata() {
    let (server, _) = serve("hold-test", false, ServeConfig::default());
    let mut c = OpenpiClient::connect(client(&server.url())).unwrap();
    assert_eq!(c.server_metadata().name.as_deref(), Some("hold-test"));
    assert_eq!(c.server_metadata().chunk_length, Some(50));
    c.health().unwrap();
    let chunk = c.infer(&observation()).unwrap();
    assert_eq!(chunk.observation_tick, 17);
    assert_eq!(chunk.actions.len(), 50);
    for row in &chunk.actions {
        assert_eq!(row.len(), 6);
        for (a, b) in row.iter().zip(&observation().state) {
            assert!((a - b).abs() < 1e-6, "f4 reply {a} vs {b}");
        }
    }
    let timing = c.last_timing();
    assert!(timing.policy_infer_ms.is_some() && timing.server_infer_ms.is_some());
    c.infer(&observation()).unwrap();
    assert!(c.last_timing().prev_total_ms.is_some());
    assert_eq!(server.requests(), 2);
    assert_eq!(c.info().name, "hold-test");
}

#[test]
fn policy_errors_arrive_as_a_traceback_then_close_1011() {
    let (server, _) = serve("failing", true, ServeConfig::default());
    let mut c = OpenpiClient::connect(client(&server.url())).unwrap();
    let err = c.infer_reply(&observation()).unwrap_err();
    assert!(
        matches!(&err, ClientError::Server(m) if m.contains("always fails")),
        "{err}"
    );
    assert!(c.last_server_error().unwrap().starts_with("Traceback"));
    assert!(!c.is_connected());

    // The same on the raw socket: text frame, then close code 1011.
    let (mut ws, _) = tungstenite::connect(server.url()).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
    ws.send(Message::Binary(
        openpi_wire::messages::encode_observation(&observation(), &Default::default())
            .unwrap()
            .into(),
    ))
    .unwrap();
    let Message::Text(text) = ws.read().unwrap() else {
        panic!("expected the traceback text frame")
    };
    assert!(text.as_str().contains("PolicyError"));
    match ws.read().unwrap() {
        Message::Close(Some(frame)) => assert_eq!(frame.code, CloseCode::Error),
        other => panic!("expected close 1011, got {other:?}"),
    }
}

fn raw_exchange(url: &str, message: Message) -> (String, CloseCode) {
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
    ws.send(message).unwrap();
    let Message::Text(text) = ws.read().unwrap() else {
        panic!("expected a traceback")
    };
    let Message::Close(Some(frame)) = ws.read().unwrap() else {
        panic!("expected a close frame")
    };
    (text.to_string(), frame.code)
}

#[test]
fn malformed_requests_get_a_traceback_and_1011() {
    let config = ServeConfig {
        limits: Limits {
            max_message_bytes: 2 << 20,
            ..Limits::default()
        },
        ..ServeConfig::default()
    };
    let (server, _) = serve("strict", false, config);
    let full =
        openpi_wire::messages::encode_observation(&observation(), &Default::default()).unwrap();
    let mut small = observation();
    small.ultrasound = None;
    small.side_camera = None;
    small.wrist_camera = None;
    let small = openpi_wire::messages::encode_observation(&small, &Default::default()).unwrap();
    let cases: Vec<(Message, &str)> = vec![
        (Message::Text("hello".into()), "text frame"),
        (
            Message::Binary(small[..small.len() - 3].to_vec().into()),
            "truncated",
        ),
        (Message::Binary(vec![0xc1].into()), "invalid msgpack marker"),
        (
            Message::Binary(codec::pack(&rmpv::Value::from(3)).into()),
            "expected a map",
        ),
        (
            Message::Binary(codec::pack(&rmpv::Value::Map(vec![])).into()),
            "missing field `state`",
        ),
    ];
    for (message, needle) in cases {
        let (text, code) = raw_exchange(&server.url(), message);
        assert!(text.contains(needle), "{needle}: {text}");
        assert_eq!(code, CloseCode::Error);
    }
    // Oversized: a full observation fits the 2 MiB limit, one with a 960x1280 frame does not.
    let mut big = observation();
    big.ultrasound = Some(Image::new(960, 1280, 3, vec![0; 960 * 1280 * 3]).unwrap());
    let big = openpi_wire::messages::encode_observation(&big, &Default::default()).unwrap();
    assert!(full.len() < 2 << 20 && big.len() > 2 << 20);
    let (mut ws, _) = tungstenite::connect(server.url()).unwrap();
    ws.read().unwrap();
    // The server refuses the frame from its header and closes; it may reset the connection
    // before the client has even finished sending.
    let sent = ws.send(Message::Binary(big.into()));
    let mut refused = sent.is_err();
    while let Ok(m) = ws.read() {
        if let Message::Close(Some(frame)) = m {
            assert!(
                frame.code == CloseCode::Error || frame.code == CloseCode::Size,
                "{frame:?}"
            );
            refused = true;
        }
    }
    assert!(refused || ws.read().is_err());
    // The server is still there for well-behaved clients.
    let mut c = OpenpiClient::connect(client(&server.url())).unwrap();
    assert_eq!(c.infer(&observation()).unwrap().actions.len(), 50);
}

#[test]
fn health_and_plain_http() {
    let (server, _) = serve("h", false, ServeConfig::default());
    let endpoint = transport::Endpoint::parse(&server.url()).unwrap();
    transport::health_check(&endpoint, &Default::default(), Duration::from_secs(2)).unwrap();
    let mut other = endpoint.clone();
    other.port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    assert!(transport::health_check(&other, &Default::default(), Duration::from_secs(1)).is_err());
    use std::io::{Read, Write};
    let mut s = TcpStream::connect(server.addr()).unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut answer = String::new();
    s.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 426"), "{answer}");
    let mut s = TcpStream::connect(server.addr()).unwrap();
    s.write_all(b"\x00\x01garbage\r\n\r\n").unwrap();
    let mut answer = String::new();
    s.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 400"), "{answer}");
}

#[test]
fn a_late_reply_misses_the_deadline_and_the_next_request_reconnects() {
    let (server, knobs) = serve("slow", false, ServeConfig::default());
    let mut config = client(&server.url());
    config.deadline = Duration::from_millis(150);
    let mut c = OpenpiClient::connect(config).unwrap();
    knobs.delay_ms.store(600, Ordering::SeqCst);
    let start = Instant::now();
    let err = c.infer(&observation()).unwrap_err();
    assert_eq!(err, PolicyError::Deadline { deadline_ms: 150 });
    assert!(
        start.elapsed() < Duration::from_millis(500),
        "{:?}",
        start.elapsed()
    );
    assert!(!c.is_connected());
    // Let the server finish the late request, then answer promptly again.
    std::thread::sleep(Duration::from_millis(600));
    knobs.delay_ms.store(0, Ordering::SeqCst);
    let chunk = c.infer(&observation()).unwrap();
    assert_eq!(chunk.actions.len(), 50);
    assert_eq!(c.reconnects(), 1);
}

#[test]
fn a_restarted_server_is_reconnected_and_a_different_one_refused() {
    let (server, _) = serve("same", false, ServeConfig::default());
    let port = server.addr().port();
    let mut config = client(&server.url());
    config.deadline = Duration::from_secs(3);
    let mut c = OpenpiClient::connect(config.clone()).unwrap();
    c.infer(&observation()).unwrap();
    server.stop();
    // Wait until the old connection thread has closed its side.
    std::thread::sleep(Duration::from_millis(400));
    let bind = |name: &'static str| {
        let policy = TestPolicy {
            name,
            knobs: Arc::new(Knobs::default()),
            fail: false,
        };
        PolicyServer::bind(
            ("127.0.0.1", port),
            Box::new(policy),
            ServeConfig::default(),
        )
        .unwrap()
        .spawn()
        .unwrap()
    };
    let again = bind("same");
    c.infer(&observation()).unwrap();
    assert_eq!(c.reconnects(), 1);
    again.stop();
    std::thread::sleep(Duration::from_millis(400));
    let _different = bind("different");
    let err = c.infer_reply(&observation()).unwrap_err();
    assert!(matches!(err, ClientError::MetadataChanged), "{err}");
}

#[test]
fn no_server_is_a_clean_error_within_the_backoff_budget() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut config = client(&format!("ws://127.0.0.1:{port}"));
    config.backoff.attempts = 3;
    let start = Instant::now();
    let err = OpenpiClient::connect(config)
        .err()
        .expect("nothing listens there");
    assert!(matches!(err, ClientError::Connect(_)), "{err}");
    assert!(start.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_server_declaring_another_convention_is_refused() {
    let (server, _) = serve("rpy", false, ServeConfig::default());
    let mut config = client(&server.url());
    config.convention.rotation = RotationConvention::Quaternion;
    let err = OpenpiClient::connect(config)
        .err()
        .expect("convention mismatch");
    assert!(matches!(err, ClientError::Metadata(_)), "{err}");
    let mut config = client(&server.url());
    config.chunk_length = 10;
    assert!(matches!(
        OpenpiClient::connect(config),
        Err(ClientError::Metadata(_))
    ));
}

#[test]
fn connections_beyond_the_cap_get_503() {
    let config = ServeConfig {
        max_connections: 1,
        ..ServeConfig::default()
    };
    let (server, _) = serve("capped", false, config);
    let mut first = OpenpiClient::connect(client(&server.url())).unwrap();
    let mut second = client(&server.url());
    second.backoff.attempts = 1;
    let err = OpenpiClient::connect(second)
        .err()
        .expect("second connection must be refused");
    assert!(err.to_string().contains("503"), "{err}");
    first.infer(&observation()).unwrap();
    drop(first);
    // The slot frees once the first connection's thread notices the close.
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        match OpenpiClient::connect(client(&server.url())) {
            Ok(_) => break,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => panic!("slot never freed: {e}"),
        }
    }
}
