//! `seeq serve` under hostile or unlucky input, each case with the process measured from outside (peak RSS,
//! CPU time): image bombs, overload, bodies that never end, too many streams, idle sockets at the
//! file-descriptor limit, shutdown with idle sockets, and the status codes of requests tonic cannot read.

mod common;

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use common::server::{raw_call, raw_call_on, raw_status, TestServer};
use common::{fixture_checkpoint, score_request, until, Fixture};
use seeq::proto::v1 as pb;
use tonic::Code;

const SCORE: &str = "/seeq.v1.CriticService/ScoreCandidates";

/// A real PNG of `side` x `side` black RGB pixels: ~200 KB on the wire for 8192 x 8192, ~200 MB once decoded.
/// Streamed row by row through the encoder, so the test itself never holds the pixels.
fn png_bomb(side: u32) -> Vec<u8> {
    let mut png = Vec::new();
    let mut encoder = png::Encoder::new(&mut png, side, side);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_compression(png::Compression::High);
    let mut writer = encoder.write_header().unwrap();
    let mut rows = writer.stream_writer().unwrap();
    let row = vec![0u8; side as usize * 3];
    for _ in 0..side {
        rows.write_all(&row).unwrap();
    }
    rows.finish().unwrap();
    writer.finish().unwrap();
    png
}

/// Case 1: five robots each sending three 8192x8192 PNGs. Before any pixel is decoded, each image's header is
/// checked against max_image_pixels; the server's memory stays flat and other robots are served.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn image_bombs_are_refused_from_their_headers_with_bounded_memory() {
    let fx = Fixture::load();
    let server = TestServer::start(&fixture_checkpoint(), &[], &[]).await;
    let bomb = png_bomb(8192);
    assert!(bomb.len() < 1 << 20, "{} bytes", bomb.len());
    let before = server.peak_rss_mib();
    let mut request = score_request(&fx, "a_all_cams_given", "bomber");
    for image in &mut request.observation.as_mut().unwrap().images {
        image.data = Some(pb::image::Data::Encoded(bomb.clone()));
    }
    let client = server.client().await;
    let bombs: Vec<_> = (0..5)
        .map(|_| {
            let (mut c, r) = (client.clone(), request.clone());
            tokio::spawn(async move { c.score_candidates(r).await })
        })
        .collect();
    let mut good = client.clone();
    good.score_candidates(score_request(&fx, "a_all_cams_given", "bystander")).await.expect("other robots are served");
    for b in bombs {
        let status = b.await.unwrap().unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains("max_image_pixels"), "{status:?}");
    }
    let after = server.peak_rss_mib();
    println!("peak RSS {before:.0} MiB before, {after:.0} MiB after 15 bombs");
    // One decoded bomb alone is 192 MiB.
    assert!(after - before < 64.0, "peak RSS grew from {before:.0} to {after:.0} MiB");
}

/// Case 2: 48 robots against a queue of 2. A full queue answers RESOURCE_EXHAUSTED, and the ones refused are
/// refused before any work: only the requests that were admitted were ever preprocessed, and every admitted one
/// is answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn overload_is_refused_before_any_preprocessing() {
    let fx = Fixture::load();
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--max-queue", "2", "--max-batch-size", "1", "--max-batch-delay-ms", "0"],
        &[],
    )
    .await;
    let client = server.client().await;
    let calls: Vec<_> = (0..48)
        .map(|i| {
            let (mut c, r) = (client.clone(), score_request(&fx, "e_long_task_one_token", &format!("robot-{i}")));
            tokio::spawn(async move { c.score_candidates(r).await })
        })
        .collect();
    let (mut ok, mut refused) = (0, 0);
    for call in calls {
        match call.await.unwrap() {
            Ok(_) => ok += 1,
            Err(s) if s.code() == Code::ResourceExhausted => {
                assert!(s.message().contains("queue is full"), "{}", s.message());
                refused += 1
            }
            Err(s) => panic!("unexpected {s:?}"),
        }
    }
    assert!(refused > 0 && ok > 0, "ok {ok}, refused {refused}");
    let preprocessed = server.metric("seeq_preprocess_duration_seconds_count", &[]);
    assert_eq!(preprocessed, ok as f64, "refused requests must not be preprocessed");
    assert_eq!(
        server.metric("seeq_requests_total", &["reason=\"queue_full\"", "code=\"RESOURCE_EXHAUSTED\""]),
        refused as f64
    );
}

/// Case 3: bodies that never end are cut at request_timeout_s, and the streams of one connection are capped.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bodies_that_never_end_are_cut_and_streams_per_connection_are_capped() {
    // Long enough that the probe below ends before the server may cut any stream, even on a loaded machine.
    let request_timeout = Duration::from_secs(4);
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--request-timeout-s", &request_timeout.as_secs().to_string(), "--max-concurrent-streams", "8"],
        &[],
    )
    .await;
    let before = server.peak_rss_mib();
    // No stream's deadline can pass before `started + request_timeout`: the server starts each clock after this.
    let started = Instant::now();
    let connection = common::server::raw_connection(server.grpc_port).await;
    // Until the server's SETTINGS arrive, h2 lets a client open any number of streams: wait for the advertised cap.
    until("the server's SETTINGS to cap the connection at 8 streams", Duration::from_secs(10), || {
        connection.current_max_send_streams() == 8
    })
    .await;
    let mut calls = Vec::new();
    for _ in 0..8 {
        let mut call = raw_call_on(&mut connection.clone(), server.grpc_port, SCORE, &[]).await;
        // A message of 4 MiB announced, 1 MiB sent, the rest never.
        let mut frame = vec![0u8];
        frame.extend_from_slice(&(4u32 << 20).to_be_bytes());
        frame.extend(vec![7u8; 1 << 20]);
        call.body.reserve_capacity(frame.len());
        call.body.send_data(frame.into(), false).unwrap();
        calls.push(call);
    }
    // The connection's 8 streams are taken: a 9th call on it, complete and answerable at once, waits unopened
    // until one of them ends. The probe ends before the first deadline, so no stream may end on time within it.
    let probe_window = Duration::from_secs(1);
    let probe_from = started.elapsed();
    assert!(
        probe_from + probe_window < request_timeout,
        "opening 8 streams took {probe_from:?}: too slow to probe the cap before request_timeout_s cuts one"
    );
    let mut ninth = raw_call_on(&mut connection.clone(), server.grpc_port, SCORE, &[]).await;
    ninth.body.send_data(vec![0u8; 5].into(), true).unwrap();
    let mut ninth_answer = Box::pin(raw_status(ninth.response));
    let early = tokio::time::timeout(probe_window, &mut ninth_answer).await;
    assert!(early.is_err(), "a 9th concurrent stream was opened on one connection and answered: {early:?}");
    for call in calls {
        let (code, message) = tokio::time::timeout(Duration::from_secs(20), raw_status(call.response))
            .await
            .expect("the server answers a body that never ends");
        assert_eq!(code, Code::DeadlineExceeded as i32, "{message}");
        assert!(message.contains("request_timeout_s"), "{message}");
        drop(call.body);
    }
    let (code, message) = tokio::time::timeout(Duration::from_secs(20), ninth_answer)
        .await
        .expect("the 9th call is opened once a stream ends, and answered");
    assert_eq!(code, Code::InvalidArgument as i32, "{message}");
    let elapsed = started.elapsed();
    assert!(elapsed >= request_timeout, "cut at the timeout, not before: {elapsed:?}");
    let after = server.peak_rss_mib();
    println!("8 never-ending 4 MiB bodies: answered after {elapsed:?}, peak RSS {before:.0} -> {after:.0} MiB");
    assert!(after - before < 64.0, "peak RSS grew from {before:.0} to {after:.0} MiB");
}

/// Case 4: at the file-descriptor limit, with idle sockets filling the connection cap, the accept loop does not
/// spin and new clients fail fast instead of hanging; idle connections are closed after idle_timeout_s, after
/// which clients are served again.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn idle_sockets_at_the_descriptor_limit_neither_spin_nor_hang_and_are_closed() {
    let fx = Fixture::load();
    const NOFILE: u64 = 160;
    const IDLE: u64 = 150;
    // The idle timeout leaves room for a loaded machine: the probe of the cap below must come before it.
    let server = TestServer::start_with_nofile(&fixture_checkpoint(), &["--idle-timeout-s", "6"], NOFILE as u32).await;
    let connections = |server: &TestServer| {
        let metric = |name| server.metric(name, &[]);
        (metric("seeq_connections_open"), metric("seeq_connections_shed_total"))
    };
    // The cap (the limit minus the server's reserve) is below the number of idle sockets: the rest are shed at once.
    let cap = NOFILE - seeq::server::transport::RESERVED_FDS;
    let idle: Vec<std::net::TcpStream> =
        (0..IDLE).map(|_| std::net::TcpStream::connect(("127.0.0.1", server.grpc_port)).unwrap()).collect();
    until("every idle socket to hold a slot or be shed", Duration::from_secs(3), || {
        connections(&server) == (cap as f64, (IDLE - cap) as f64)
    })
    .await;
    let cpu0 = server.cpu_seconds();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let busy = server.cpu_seconds() - cpu0;
    println!("{IDLE} idle sockets at an open-files limit of {NOFILE}: {busy:.2} CPU-s in 1.5 s");
    assert!(busy < 0.5, "the server burned {busy:.2} CPU-s in 1.5 s with idle sockets open");
    // A new client is refused quickly (shed), not left hanging until its deadline.
    let started = Instant::now();
    let mut request = tonic::Request::new(score_request(&fx, "a_all_cams_given", "late"));
    request.set_timeout(Duration::from_secs(10));
    let shed = match tonic::transport::Channel::from_shared(server.url()).unwrap().connect().await {
        Ok(channel) => {
            pb::critic_service_client::CriticServiceClient::new(channel).score_candidates(request).await.is_err()
        }
        Err(_) => true,
    };
    assert!(
        shed && started.elapsed() < Duration::from_secs(5),
        "shed after {:?}; (open, shed) connections now {:?}",
        started.elapsed(),
        connections(&server)
    );
    println!("a new client at the connection cap is shed after {:?}", started.elapsed());
    // Idle connections end, and the server takes clients again.
    for mut socket in idle {
        socket.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        let mut buf = [0u8; 64];
        loop {
            match socket.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => continue, // the server's HTTP/2 preface, then EOF
            }
        }
    }
    let mut client = server.client().await;
    client.score_candidates(score_request(&fx, "a_all_cams_given", "back")).await.expect("served again");
    assert!(server.metric("seeq_connections_idle_closed_total", &[]) > 0.0);
    assert!(server.metric("seeq_connections_shed_total", &[]) > 0.0);
}

/// Case 6: an idle connection does not hold SIGTERM for the whole drain timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_with_an_idle_connection_exits_at_once() {
    let mut server = TestServer::start(&fixture_checkpoint(), &["--drain-timeout-s", "30"], &[]).await;
    let _idle = server.channel().await; // connected, no call
    let started = Instant::now();
    server.terminate();
    let status = tokio::task::spawn_blocking(move || server.child.wait().unwrap()).await.unwrap();
    assert!(status.success(), "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(5), "exited after {:?}", started.elapsed());
}

/// Case 7: requests tonic cannot read get the documented status, and a zero timeout is DEADLINE_EXCEEDED (never
/// a generic CANCELLED).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unreadable_requests_and_zero_deadlines_get_the_documented_codes() {
    let server = TestServer::start(&fixture_checkpoint(), &["--max-request-bytes", "100000"], &[]).await;
    // Not a protobuf message.
    let mut call = raw_call(server.grpc_port, SCORE, &[]).await;
    let garbage = [0xffu8; 16];
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(garbage.len() as u32).to_be_bytes());
    frame.extend_from_slice(&garbage);
    call.body.send_data(frame.into(), true).unwrap();
    let (code, message) = raw_status(call.response).await;
    assert_eq!(code, Code::InvalidArgument as i32, "{message}");
    assert!(message.contains("not a valid protobuf message"), "{message}");
    // Far over the size limit (more than twice it): refused from the length prefix.
    let mut call = raw_call(server.grpc_port, SCORE, &[]).await;
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(1u32 << 30).to_be_bytes());
    call.body.send_data(frame.into(), false).unwrap();
    let (code, message) = raw_status(call.response).await;
    assert_eq!(code, Code::InvalidArgument as i32, "{message}");
    assert!(message.contains("1073741824 bytes, the limit is 100000 bytes"), "{message}");
    for _ in 0..30 {
        let mut call = raw_call(server.grpc_port, SCORE, &[("grpc-timeout", "0n")]).await;
        let _ = call.body.send_data(vec![0u8, 0, 0, 0, 0].into(), true);
        let (code, message) = raw_status(call.response).await;
        assert_eq!(code, Code::DeadlineExceeded as i32, "{message}");
    }
    assert!(server.metric("seeq_requests_total", &["code=\"INVALID_ARGUMENT\""]) >= 2.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_connection_is_closed_after_the_idle_timeout() {
    let server = TestServer::start(&fixture_checkpoint(), &["--idle-timeout-s", "1"], &[]).await;
    let mut socket = std::net::TcpStream::connect(("127.0.0.1", server.grpc_port)).unwrap();
    socket.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let started = Instant::now();
    let mut buf = [0u8; 64];
    let closed = loop {
        match socket.read(&mut buf) {
            Ok(0) => break true,
            Ok(_) => continue,
            Err(_) => break false,
        }
    };
    assert!(closed, "the server never closed the idle connection");
    let after = started.elapsed();
    assert!(after >= Duration::from_millis(900) && after < Duration::from_secs(5), "closed after {after:?}");
    until("the close to be counted", Duration::from_secs(5), || {
        server.metric("seeq_connections_idle_closed_total", &[]) >= 1.0
    })
    .await;
}
