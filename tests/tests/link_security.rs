//! Pairing is enforced both ways, and hostile input changes nothing.

use std::sync::atomic::Ordering;
use std::time::Duration;

use bytes::Bytes;
use ground_station::link::{Server, ServerEvent};
use integration_tests::*;
use protocol::messages::{DriveState, FrameChunk, RoverMessage};
use rand::{Rng, SeedableRng};
use rover_agent::drive::log::LogDrive;
use rover_agent::link::{run_agent, RunSummary};

async fn run_for(cfg: rover_agent::link::AgentConfig, log: &std::path::Path, d: Duration) -> RunSummary {
    let drive = Box::new(LogDrive::open(log).unwrap());
    run_agent(cfg, synthetic(424, 240, 30.0, None), drive, tokio::time::sleep(d)).await.unwrap()
}

/// A rover whose certificate comes from another station's CA: the agent's
/// own config check names it before dialing, and a client that dials anyway
/// is refused in the TLS handshake (no frame, no command).
#[test]
fn rover_from_another_ca_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ours = pair_in(&dir.path().join("ours"), "rover-1");
    let theirs = pair_in(&dir.path().join("theirs"), "rover-1");
    rt().block_on(async {
        let server = Server::start(station_config(&ours), decode_factory(Duration::ZERO)).await.unwrap();
        let mut events = server.subscribe();
        let mut cfg = agent_config(&theirs, "rover-1", server.local_addr());
        // Trust our station (so only the client certificate is wrong).
        cfg.tls.ca_cert = ours.rover.ca_cert.clone();
        let e = cfg.load_identity().unwrap_err().to_string();
        assert!(e.contains("rover.pem") && e.contains("not issued by this CA"), "{e}");
        // Past the check, TLS refuses it.
        let r = paired_connection(server.local_addr(), &cfg.tls).await;
        let refused_at_tls = match r {
            Err(_) => true,
            // The client may finish its side first; the station then closes at once.
            Ok((_ep, conn)) => tokio::time::timeout(Duration::from_secs(2), conn.closed()).await.is_ok(),
        };
        assert!(refused_at_tls, "a rover of another CA got a connection");
        assert_eq!(server.stats().frames_received.load(Ordering::Relaxed), 0);
        assert_eq!(server.stats().connections.load(Ordering::Relaxed), 0);
        let got = wait_for_refusal(&mut events).await;
        assert!(got, "no refusal reported");
        server.shutdown().await;
    });
}

async fn wait_for_refusal(events: &mut tokio::sync::broadcast::Receiver<ServerEvent>) -> bool {
    tokio::time::timeout(Duration::from_secs(3), async {
        loop {
            match events.recv().await {
                Ok(ServerEvent::Refused { .. }) => return true,
                Ok(_) => {}
                Err(_) => return false,
            }
        }
    })
    .await
    .unwrap_or(false)
}

/// A station whose certificate comes from another CA: its own config check
/// refuses to start it, and an impostor that serves it anyway (plain quinn
/// with our rovers' CA) is refused by the rover in the TLS handshake.
#[test]
fn station_from_another_ca_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ours = pair_in(&dir.path().join("ours"), "rover-1");
    let theirs = pair_in(&dir.path().join("theirs"), "rover-1");
    let log = dir.path().join("drive.jsonl");
    rt().block_on(async {
        let mut sc = station_config(&theirs);
        // The impostor trusts our rovers' CA, so only its own certificate is wrong.
        sc.tls.ca_cert = ours.station.ca_cert.clone();
        let e = Server::start(sc.clone(), decode_factory(Duration::ZERO)).await.err().expect("station with another CA's certificate started");
        assert!(e.to_string().contains("not issued by this CA"), "{e}");
        let qcfg = protocol::session::quic::server_config(link_io::pem::read_pem_files(&sc.tls).unwrap(), &Default::default()).unwrap();
        let impostor = quinn::Endpoint::server(qcfg, "127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = impostor.local_addr().unwrap();
        let accepted = tokio::spawn(async move {
            let mut n = 0;
            while let Some(i) = impostor.accept().await {
                n += i.await.is_ok() as u32;
            }
            n
        });
        let s = run_for(agent_config(&ours, "rover-1", addr), &log, Duration::from_millis(1500)).await;
        assert_eq!(s.connections, 0, "{s:?}");
        assert!(s.connect_failures >= 1);
        accepted.abort();
    });
    assert!(log_lines(&log).iter().all(|l| l.linear_mps == 0.0));
}

/// A paired rover cannot claim another rover's id, nor its own in another
/// spelling (DNS names ignore case and a trailing dot: one certificate must
/// not become several rovers).
#[test]
fn hello_must_match_the_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let a = pair_in(dir.path(), "rover-1");
    let _b = pair_in(dir.path(), "rover-b");
    rt().block_on(async {
        let server = Server::start(station_config(&a), decode_factory(Duration::ZERO)).await.unwrap();
        // The agent's own check names the mismatch before dialing.
        let e = agent_config(&a, "rover-b", server.local_addr()).load_identity().unwrap_err().to_string();
        assert!(e.contains("not issued to rover_id \"rover-b\""), "{e}");
        for claim in ["rover-b", "ROVER-1", "Rover-1", "rover-1.", "rover-1"] {
            let (_ep, conn) = paired_connection(server.local_addr(), &a.rover).await.expect("TLS with a paired certificate");
            let (mut send, recv) = conn.open_bi().await.unwrap();
            send.write_all(&hello_record(claim.into())).await.unwrap();
            let mut control = link_io::control::RecordStream::new(recv);
            let rec = tokio::time::timeout(Duration::from_secs(3), control.next_record()).await.expect("a reply").expect("a record");
            let reply = match protocol::wire::decode_station(&rec).unwrap() {
                protocol::messages::StationMessage::HelloReply(r) => r,
                other => panic!("{claim}: {other:?}"),
            };
            let accepted = matches!(reply, protocol::messages::HelloReply::Accepted { .. });
            assert_eq!(accepted, claim == "rover-1", "Hello for {claim:?} with rover-1's certificate: {reply:?}");
            conn.close(0u32.into(), b"done");
        }
        assert_eq!(server.stats().connections.load(Ordering::Relaxed), 1, "only the canonical id is a rover");
        let refused = tokio::time::timeout(Duration::from_secs(3), async {
            while server.stats().refused.load(Ordering::Relaxed) < 4 {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        });
        assert!(refused.await.is_ok(), "refused {}", server.stats().refused.load(Ordering::Relaxed));
        server.shutdown().await;
    });
}

/// While a good rover drives, a paired-but-hostile client floods malformed
/// datagrams, streams and control records, and a raw UDP socket sprays
/// garbage at the port. The good rover's commands never stop; the hostile
/// client gets no command and is disconnected.
#[test]
fn hostile_peers_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let good = pair_in(dir.path(), "rover-1");
    let evil = pair_in(dir.path(), "evil");
    let log = dir.path().join("drive.jsonl");
    rt().block_on(async {
        let server = Server::start(station_config(&good), decode_factory(Duration::ZERO)).await.unwrap();
        let addr = server.local_addr();
        let cfg = agent_config(&good, "rover-1", addr);
        let drive = Box::new(LogDrive::open(&log).unwrap());
        let agent = tokio::spawn(run_agent(cfg, synthetic(424, 240, 30.0, None), drive, tokio::time::sleep(Duration::from_secs(5))));
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let t_flood = unix_us();
        let mut events = server.subscribe();
        let processed_before = server.stats().frames_processed.load(Ordering::Relaxed);

        // Raw UDP garbage.
        let spray = tokio::spawn(async move {
            let sock = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            for i in 0..3000 {
                let len = rng.gen_range(1..1400);
                let mut b: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
                if i % 3 == 0 {
                    b[0] = 0xC0; // QUIC long-header bit pattern, to reach deeper parsing
                }
                let _ = sock.send_to(&b, addr).await;
                if i % 100 == 0 {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            }
        });

        // Paired hostile clients: one whose first record is garbage, one that says a
        // valid Hello and then floods.
        let bad_hello = hostile_client(addr, &evil.rover, false, 2).await;
        assert!(!bad_hello, "hostile client (garbage hello) received a command");
        let flooder = hostile_client(addr, &evil.rover, true, 3).await;
        assert!(!flooder, "hostile client (flood) received a command");
        spray.await.unwrap();
        // Judge the good rover over at least 1.5 s from the flood's start, however
        // fast the flood itself went, so the command count below means a rate.
        let judged = Duration::from_millis(1500).saturating_sub(Duration::from_micros(unix_us() - t_flood));
        tokio::time::sleep(judged).await;
        let t_end = unix_us();
        let summary = agent.await.unwrap().unwrap();
        assert_eq!(summary.connections, 1, "good rover was disconnected: {summary:?}");
        assert!(server.stats().malformed.load(Ordering::Relaxed) > 50, "flood not seen");
        // The frame-chunk flood reached the assembler: rebuilt garbage and lying headers were both refused.
        let mut details = vec![];
        while let Ok(e) = events.try_recv() {
            if let ServerEvent::Malformed { detail, .. } = e {
                details.push(detail);
            }
        }
        assert!(details.iter().any(|d| d.starts_with("datagram frame:")), "no rebuilt garbage frame refused: {details:?}");
        assert!(details.iter().any(|d| d.contains("chunk 0 of frame 10")), "no lying chunk refused: {details:?}");
        assert!(server.stats().refused.load(Ordering::Relaxed) >= 1, "garbage hello not refused");
        assert!(server.stats().frames_processed.load(Ordering::Relaxed) > processed_before + 30);
        // The good rover drove through the whole flood: no stop lines in it, and fresh commands throughout.
        let lines = log_lines(&log);
        let during: Vec<_> = lines.iter().filter(|l| l.unix_us >= t_flood && l.unix_us <= t_end).collect();
        assert!(during.len() > 20, "only {} commands applied in {} ms of flood", during.len(), (t_end - t_flood) / 1000);
        assert!(during.iter().all(|l| l.state == Some(DriveState::Driving)), "rover stopped during the flood");
        server.shutdown().await;
    });
}

/// A paired peer whose Hello carries a huge, quote-filled rover id (its quoted
/// form no longer fits a control message) is refused cleanly, and its
/// connection slot is freed: after more such peers than `max_rovers`, a good
/// rover still connects and drives.
#[test]
fn oversized_rover_id_is_refused_and_frees_its_slot() {
    let dir = tempfile::tempdir().unwrap();
    let good = pair_in(dir.path(), "rover-1");
    let evil = pair_in(dir.path(), "evil");
    let log = dir.path().join("drive.jsonl");
    rt().block_on(async {
        let mut sc = station_config(&good);
        sc.max_rovers = 2;
        let server = Server::start(sc, decode_factory(Duration::ZERO)).await.unwrap();
        let addr = server.local_addr();
        for round in 0..4u64 {
            let (_ep, conn) = paired_connection(addr, &evil.rover)
                .await
                .unwrap_or_else(|e| panic!("round {round}: a paired client was refused ({e}): a slot leaked"));
            let (mut send, recv) = conn.open_bi().await.unwrap();
            send.write_all(&hello_record("\"".repeat(40_000))).await.unwrap();
            // The station refuses it (and must free the slot: a panicking connection
            // task used to leak it, and after max_rovers of them every rover was refused).
            let refused = |n| server.stats().refused.load(Ordering::Relaxed) > n;
            let t0 = std::time::Instant::now();
            while !refused(round) && t0.elapsed() < Duration::from_secs(3) {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            drop(recv);
            conn.close(0u32.into(), b"done");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let s = run_for(agent_config(&good, "rover-1", addr), &log, Duration::from_millis(1500)).await;
        assert_eq!(s.connections, 1, "good rover refused after oversized hellos: {s:?}");
        assert!(server.stats().refused.load(Ordering::Relaxed) >= 4, "oversized hellos not refused");
        server.shutdown().await;
    });
    assert!(log_lines(&log).iter().any(|l| l.state == Some(DriveState::Driving)), "good rover never drove");
}

/// A QUIC connection to the station with a paired identity (the TLS handshake
/// succeeds; what the peer then says is up to the test).
async fn paired_connection(addr: std::net::SocketAddr, files: &protocol::session::quic::TlsFiles) -> Result<(quinn::Endpoint, quinn::Connection), quinn::ConnectionError> {
    let ccfg = protocol::session::quic::client_config(link_io::pem::read_pem_files(files).unwrap(), &Default::default()).unwrap();
    let ep = quinn::Endpoint::client("127.0.0.1:0".parse().unwrap()).unwrap();
    let conn = ep.connect_with(ccfg, addr, "station").unwrap().await?;
    Ok((ep, conn))
}

/// A length-prefixed Hello record claiming `rover_id`.
fn hello_record(rover_id: String) -> Vec<u8> {
    let hello = protocol::messages::Hello {
        protocol_version: protocol::messages::PROTOCOL_VERSION,
        rover_id,
        camera_model: "x".into(),
        intrinsics: protocol::camera::Intrinsics::from_fov(424, 240, 1.5, 1.0),
        extrinsics: Default::default(),
        depth_unit_m: 0.001,
        codecs: vec![protocol::messages::CodecId::Raw16],
    };
    protocol::wire::length_prefixed(&protocol::wire::encode_rover(&RoverMessage::Hello(hello)).unwrap())
}

/// Connects with a paired identity, floods malformed input; true if any command came back.
async fn hostile_client(addr: std::net::SocketAddr, files: &protocol::session::quic::TlsFiles, valid_hello: bool, seed: u64) -> bool {
    let (_ep, conn) = paired_connection(addr, files).await.expect("paired client connects");
    let (mut send, mut recv) = conn.open_bi().await.unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    if valid_hello {
        send.write_all(&hello_record("evil".into())).await.unwrap();
    }
    // First (the station closes the connection after 50 malformed messages a second):
    // well-formed frame chunks, shard sets that rebuild into garbage, and headers that lie.
    let chunk = |c: FrameChunk| Bytes::from(protocol::wire::encode_rover(&RoverMessage::FrameChunk(c)).unwrap());
    for i in 0..40u64 {
        let garbage: Vec<u8> = (0..600).map(|_| rng.gen()).collect();
        for c in protocol::frame_fec::shard_frame(i, &garbage, 256, 1).unwrap() {
            let _ = conn.send_datagram(chunk(c));
        }
        let lie = FrameChunk { frame_sequence: 1000 + i, frame_bytes: u32::MAX, originals: 3, recoveries: 1, index: 0, shard: vec![0; 256] };
        let _ = conn.send_datagram(chunk(lie));
    }
    // Let the station take them before the rest fills its datagram buffer (which drops the oldest).
    tokio::time::sleep(Duration::from_millis(150)).await;
    // Well-framed garbage records, then a well-formed message of the wrong kind.
    for _ in 0..20 {
        let rec: Vec<u8> = (0..rng.gen_range(1..200)).map(|_| rng.gen()).collect();
        let _ = send.write_all(&protocol::wire::length_prefixed(&rec)).await;
    }
    let ping = protocol::wire::encode_rover(&RoverMessage::Ping(protocol::messages::Ping { nonce: 1, sent_us: 1 })).unwrap();
    let _ = send.write_all(&protocol::wire::length_prefixed(&ping)).await;
    for _ in 0..500 {
        let d: Vec<u8> = (0..rng.gen_range(1..1000)).map(|_| rng.gen()).collect();
        let _ = conn.send_datagram(Bytes::from(d));
    }
    for _ in 0..8 {
        if let Ok(mut s) = conn.open_uni().await {
            let d: Vec<u8> = (0..rng.gen_range(1..100_000)).map(|_| rng.gen()).collect();
            let _ = s.write_all(&d).await;
            let _ = s.finish();
        }
    }
    let got = tokio::time::timeout(Duration::from_millis(1000), async {
        let mut buf = vec![0u8; 4096];
        let mut rd = protocol::wire::FrameReader::new();
        let is_steer = |b: &[u8]| matches!(protocol::wire::decode_station(b), Ok(protocol::messages::StationMessage::Steer(_)));
        loop {
            tokio::select! {
                d = conn.read_datagram() => match d {
                    Ok(d) => if is_steer(&d) { return true },
                    Err(_) => return false,
                },
                r = recv.read(&mut buf) => match r {
                    Ok(Some(n)) => {
                        rd.push(&buf[..n]);
                        while let Ok(Some(rec)) = rd.next_record() {
                            if is_steer(&rec) { return true }
                        }
                    }
                    _ => std::future::pending::<()>().await,
                },
            }
        }
    })
    .await;
    got == Ok(true)
}

/// Sends real QUIC Initial packets (a fresh connection each, from quinn-proto's
/// sans-IO client) at `rate` per second from one UDP socket, and never
/// answers anything: silent half-open handshakes. Returns how many it sent.
fn half_open_flood(target: std::net::SocketAddr, files: &protocol::session::quic::TlsFiles, rate: u32, until: std::time::Instant) -> u64 {
    let ccfg = protocol::session::quic::client_config(link_io::pem::read_pem_files(files).unwrap(), &Default::default()).unwrap();
    let mut ep = quinn_proto::Endpoint::new(Default::default(), None, false, None);
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let local = sock.local_addr().unwrap();
    let mut sent = 0u64;
    let mut buf = Vec::new();
    let t0 = std::time::Instant::now();
    while std::time::Instant::now() < until {
        let now = std::time::Instant::now();
        let (_h, mut conn) = ep.connect(now, ccfg.clone(), target, "station").unwrap();
        buf.clear();
        if let Some(t) = conn.poll_transmit(now, 1, &mut buf) {
            let _ = sock.send_to(&buf[..t.size], t.destination);
            sent += 1;
        }
        let _ = local;
        // Pace to `rate`; the connection state is dropped: nothing will ever answer the station.
        let due = t0 + Duration::from_secs_f64(sent as f64 / rate as f64);
        if let Some(w) = due.checked_duration_since(std::time::Instant::now()) {
            std::thread::sleep(w);
        }
    }
    sent
}

/// Silent half-open handshakes at 150 per second (above the ~36–144/s that
/// kept a paired rover off the station for the whole flood) do not keep a
/// paired rover out: it connects within 3 s and drives, because handshakes
/// no longer hold `max_rovers` slots and, past a few unfinished ones, the
/// station asks for a stateless Retry that a silent flooder never answers.
#[test]
fn half_open_handshake_flood_does_not_keep_a_paired_rover_off() {
    let dir = tempfile::tempdir().unwrap();
    let good = pair_in(dir.path(), "rover-1");
    let evil = pair_in(dir.path(), "evil");
    let log = dir.path().join("drive.jsonl");
    let rt = rt();
    let mut cfg = station_config(&good);
    cfg.max_rovers = 4;
    let server = rt.block_on(Server::start(cfg, decode_factory(Duration::ZERO))).unwrap();
    let addr = server.local_addr();
    let flood_for = Duration::from_secs(6);
    let until = std::time::Instant::now() + flood_for;
    let flood = std::thread::spawn({
        let files = evil.rover.clone();
        move || half_open_flood(addr, &files, 150, until)
    });
    // Let the flood build up (at 150/s, 2 s of handshake timeout is ~300 half-open).
    std::thread::sleep(Duration::from_millis(1500));
    let mut events = server.subscribe();
    let t = std::time::Instant::now();
    let agent = rt.spawn({
        let (cfg, log) = (agent_config(&good, "rover-1", addr), log.clone());
        async move { run_for(cfg, &log, Duration::from_secs(4)).await }
    });
    let connected = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(3), async {
            loop {
                match events.recv().await {
                    Ok(ServerEvent::RoverConnected { rover_id, .. }) if rover_id == "rover-1" => return,
                    Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                    Err(_) => std::future::pending::<()>().await,
                }
            }
        })
        .await
        .is_ok()
    });
    let took = t.elapsed();
    let still_flooding = std::time::Instant::now() < until;
    let summary = rt.block_on(agent).unwrap();
    let sent = flood.join().unwrap();
    println!("flood: {sent} Initials in {flood_for:?}; paired rover connected after {took:?}; {summary:?}");
    assert!(sent as f64 >= 100.0 * flood_for.as_secs_f64(), "the flood itself was too slow ({sent} packets) to mean anything");
    assert!(connected, "paired rover not connected within 3 s during the flood");
    assert!(still_flooding, "the flood had ended before the rover connected: inconclusive");
    assert!(log_lines(&log).iter().any(|l| l.state == Some(DriveState::Driving)), "connected but never drove");
    rt.block_on(server.shutdown());
}
