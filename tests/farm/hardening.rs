//! Hostile HTTP clients (issue 6): oversized bodies are refused before they
//! are read, slow or half-sent requests time out while others are served,
//! and no malformed or stale result changes an image. Raw TCP where the
//! point is what the client has and has not sent.

use crate::farm_support;

use std::time::{Duration, Instant};

use farm_support::{
    SCENE, Server, http, image_pfm, lease, lenient_failures, local_render, pfm, put_result,
    register, render_unit, small, wait_for_expiries,
};
use portalfarm::farm::protocol::{Job, ResultReply, ResultStatus};
use portalfarm::render::{SettingsOverrides, render_tile};
use portalfarm::scene::Scene;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// How long a test waits for an answer the server should give at once or
/// after a sub-second timeout: far below the defaults it must not be
/// waiting for (10 s headers, 60 s bodies).
const PATIENCE: Duration = Duration::from_secs(5);

/// Reads until the peer closes or `PATIENCE` passes; the bytes and whether
/// the peer closed.
async fn read_all(s: &mut TcpStream) -> (Vec<u8>, bool) {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let end = tokio::time::Instant::now() + PATIENCE;
    loop {
        match tokio::time::timeout_at(end, s.read(&mut buf)).await {
            Err(_) => return (got, false),
            Ok(Ok(0)) | Ok(Err(_)) => return (got, true),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

/// Reads one response head (status line and headers).
async fn read_head(s: &mut TcpStream) -> String {
    let mut got = Vec::new();
    let mut b = [0u8; 1];
    let end = tokio::time::Instant::now() + PATIENCE;
    while !got.ends_with(b"\r\n\r\n") {
        match tokio::time::timeout_at(end, s.read(&mut b)).await {
            Ok(Ok(1)) => got.push(b[0]),
            _ => break,
        }
    }
    String::from_utf8_lossy(&got).into_owned()
}

fn status_of(head: &str) -> Option<u16> {
    head.split(' ').nth(1)?.parse().ok()
}

async fn submit(c: &reqwest::Client, url: &str, o: &SettingsOverrides) -> Job {
    let r = c
        .post(format!("{url}/v1/jobs"))
        .json(&serde_json::json!({"scene": SCENE, "settings": o}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 201);
    r.json().await.expect("job")
}

fn scene() -> Scene {
    let desc = portalfarm::scene::parse::parse_str(SCENE, None).expect("parses");
    Scene::build(&desc).expect("builds")
}

/// Sends `head` and `sent` body bytes of a body declared far larger than
/// the limit, then waits: the 413 must come while the body is still owed.
async fn declared_too_large(addr: std::net::SocketAddr, head: &str, sent: &[u8]) -> (String, bool) {
    let mut s = TcpStream::connect(addr).await.expect("connect");
    s.write_all(head.as_bytes()).await.expect("head");
    s.write_all(sent).await.expect("body start");
    let (got, closed) = read_all(&mut s).await;
    (String::from_utf8_lossy(&got).into_owned(), closed)
}

#[tokio::test]
async fn declared_length_over_the_limit_is_refused_unread() {
    // A long body timeout: a 408 cannot stand in for the 413 here.
    let s = Server::start(|c| c.body_timeout = Duration::from_secs(300)).await;
    let c = http();
    let url = &s.url;

    // A job submission (limit about twice the scene cap) declaring 10 GB.
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ncontent-length: 10000000000\r\n\r\n",
        s.addr
    );
    let t = Instant::now();
    let (resp, closed) = declared_too_large(s.addr, &head, b"{\"scene\": \"").await;
    assert_eq!(status_of(&resp), Some(413), "{resp}");
    assert!(resp.contains("too_large"), "{resp}");
    assert!(closed, "the connection closes instead of draining the body");
    println!(
        "POST /v1/jobs, 10 GB declared, 11 bytes sent: 413 in {:?}",
        t.elapsed()
    );

    // A JSON worker request (1 MiB limit) declaring 1 MiB + 1.
    let head = format!(
        "POST /v1/worker/register HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        s.addr,
        (1 << 20) + 1
    );
    let (resp, _) = declared_too_large(s.addr, &head, b"{").await;
    assert_eq!(status_of(&resp), Some(413), "{resp}");

    // A result whose limit depends on the unit: one byte over it.
    let _job = submit(&c, url, &small()).await;
    let w = register(&c, url).await;
    let l = lease(&c, url, &w.worker_id).await.expect("a unit");
    let n = u64::from(l.samples.end - l.samples.start) * l.rect.area() as u64;
    let listed = n.min(portalfarm::render::film::NON_FINITE_LISTED as u64) as usize;
    let limit = portalfarm::render::TileBuffer::encoded_len(l.rect, listed);
    let head = format!(
        "PUT /v1/worker/leases/{}/result HTTP/1.1\r\nhost: {}\r\ncontent-type: application/octet-stream\r\ncontent-length: {}\r\n\r\n",
        l.lease_id,
        s.addr,
        limit + 1
    );
    let (resp, _) = declared_too_large(s.addr, &head, b"PFT1").await;
    assert_eq!(status_of(&resp), Some(413), "{resp}");
    // And exactly at the limit the body is read (then judged on content).
    let head = head.replace(
        &format!("{}\r\n\r\n", limit + 1),
        &format!("{limit}\r\n\r\n"),
    );
    let l2 = lease(&c, url, &w.worker_id).await.expect("another unit");
    let head = head.replace(&l.lease_id, &l2.lease_id);
    let mut t = TcpStream::connect(s.addr).await.expect("connect");
    t.write_all(head.as_bytes()).await.expect("head");
    t.write_all(&vec![0u8; limit]).await.expect("body");
    let resp = read_head(&mut t).await;
    assert_eq!(
        status_of(&resp),
        Some(422),
        "a full-size garbage body is read and judged: {resp}"
    );
    s.stop().await;
}

#[tokio::test]
async fn chunked_body_stops_being_read_at_the_limit() {
    let s = Server::start(|c| c.body_timeout = Duration::from_secs(300)).await;
    let mut st = TcpStream::connect(s.addr).await.expect("connect");
    let head = format!(
        "POST /v1/worker/register HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ntransfer-encoding: chunked\r\n\r\n",
        s.addr
    );
    st.write_all(head.as_bytes()).await.expect("head");
    let (mut rd, mut wr) = st.into_split();
    // Writes 64 KiB chunks until the server stops taking them (at most
    // 256 MiB); counts what it managed to hand to the socket.
    let writer = tokio::spawn(async move {
        let chunk = vec![b' '; 64 << 10];
        let frame = [
            format!("{:x}\r\n", chunk.len()).into_bytes(),
            chunk,
            b"\r\n".to_vec(),
        ]
        .concat();
        let mut sent = 0usize;
        while sent < 256 << 20 {
            match tokio::time::timeout(PATIENCE, wr.write_all(&frame)).await {
                Ok(Ok(())) => sent += frame.len(),
                _ => break,
            }
        }
        sent
    });
    let mut got = Vec::new();
    let _ = tokio::time::timeout(PATIENCE, rd.read_to_end(&mut got)).await;
    let resp = String::from_utf8_lossy(&got).into_owned();
    assert_eq!(status_of(&resp), Some(413), "{resp}");
    let sent = writer.await.expect("writer");
    println!(
        "chunked body: 413 after the client wrote {} KiB (limit 1024 KiB)",
        sent >> 10
    );
    // The server read about the limit; the rest is socket buffers. Had it
    // read on, the writer would have reached 256 MiB.
    assert!(
        sent < 64 << 20,
        "wrote {sent} bytes: the server kept reading"
    );
    s.stop().await;
}

/// Opens `POST /v1/jobs` with a chunked body and sends `sent` of it as one
/// chunk, leaving the rest owed.
async fn chunked_submission(addr: std::net::SocketAddr, sent: &[u8]) -> TcpStream {
    let mut st = TcpStream::connect(addr).await.expect("connect");
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/json\r\ntransfer-encoding: chunked\r\n\r\n{:x}\r\n",
        sent.len()
    );
    st.write_all(head.as_bytes()).await.expect("head");
    st.write_all(sent).await.expect("chunk");
    st.write_all(b"\r\n").await.expect("chunk end");
    st
}

#[tokio::test]
async fn a_chunked_submission_does_not_shut_out_the_others() {
    let s = Server::start(|c| c.body_timeout = Duration::from_secs(300)).await;
    // Charged its whole limit up front (48 MiB, more than the 32 MiB of the
    // scene budget), this one held every submission off until its body
    // came or its deadline passed.
    let trickling = chunked_submission(s.addr, b"{\"scene\": \"").await;
    // (Its handler is waiting for the rest by now.)
    tokio::time::sleep(Duration::from_millis(300)).await;
    let c = http();
    let o = SettingsOverrides {
        spp: Some(1),
        ..small()
    };
    tokio::time::timeout(PATIENCE, submit(&c, &s.url, &o))
        .await
        .expect("a sized submission waited behind a chunked one");
    drop(trickling);
    s.stop().await;
}

#[tokio::test]
async fn half_header_line_is_disconnected_after_the_header_timeout() {
    let timeout = Duration::from_millis(400);
    let s = Server::start(|c| c.header_timeout = timeout).await;
    let mut st = TcpStream::connect(s.addr).await.expect("connect");
    let t = Instant::now();
    st.write_all(b"GET /healthz HT").await.expect("half a line");
    let (got, closed) = read_all(&mut st).await;
    let waited = t.elapsed();
    assert!(closed, "still open after {waited:?}");
    assert!(waited >= timeout, "closed before the timeout: {waited:?}");
    assert!(
        got.is_empty() || status_of(&String::from_utf8_lossy(&got)) == Some(408),
        "{got:?}"
    );
    println!("half header line: closed after {waited:?} (header timeout {timeout:?})");

    // An idle kept-alive connection is closed the same way.
    let mut st = TcpStream::connect(s.addr).await.expect("connect");
    st.write_all(format!("GET /healthz HTTP/1.1\r\nhost: {}\r\n\r\n", s.addr).as_bytes())
        .await
        .expect("request");
    let head = read_head(&mut st).await;
    assert_eq!(status_of(&head), Some(200), "{head}");
    let t = Instant::now();
    let (_, closed) = read_all(&mut st).await;
    assert!(closed, "idle connection still open after {:?}", t.elapsed());
    s.stop().await;
}

#[tokio::test]
async fn stalled_or_dripping_body_gets_408_while_others_are_served() {
    let timeout = Duration::from_millis(600);
    let s = Server::start(|c| c.body_timeout = timeout).await;
    let head = format!(
        "POST /v1/worker/register HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ncontent-length: 200\r\n\r\n",
        s.addr
    );
    // Half the declared body, then silence.
    let mut stalled = TcpStream::connect(s.addr).await.expect("connect");
    stalled.write_all(head.as_bytes()).await.expect("head");
    stalled.write_all(&[b' '; 100]).await.expect("half body");
    let t = Instant::now();
    // One byte every 50 ms: never idle for long, never done in time.
    let mut drip = TcpStream::connect(s.addr).await.expect("connect");
    drip.write_all(head.as_bytes()).await.expect("head");
    // Until the server hangs up on it, which it must do at the deadline: a
    // deadline reset by every byte (an idle timeout) would let all 150
    // bytes in, and its 408 would still come, 600 ms after the last one.
    let dripper = tokio::spawn(async move {
        let mut sent = 0;
        for _ in 0..150 {
            if drip.write_all(b" ").await.is_err() {
                break;
            }
            sent += 1;
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        (drip, sent)
    });

    // Meanwhile other clients are served, on fresh connections.
    let c = portalfarm::farm::tls::client_builder(None)
        .expect("http client")
        .pool_max_idle_per_host(0)
        .timeout(PATIENCE)
        .build()
        .expect("client");
    let mut served = 0;
    while t.elapsed() < timeout {
        let r = c
            .get(format!("{}/healthz", s.url))
            .send()
            .await
            .expect("healthz");
        assert_eq!(r.status(), 200);
        served += 1;
    }
    assert!(served > 0);

    let resp = read_head(&mut stalled).await;
    let waited = t.elapsed();
    assert_eq!(status_of(&resp), Some(408), "stalled body: {resp}");
    assert!(waited >= timeout, "408 before the timeout: {waited:?}");
    let (mut drip, sent) = dripper.await.expect("dripper");
    let resp = read_head(&mut drip).await;
    assert_eq!(status_of(&resp), Some(408), "dripping body: {resp}");
    // 12 bytes fit in the deadline; 60 (3 s) leave room for a loaded machine.
    assert!(
        sent < 60,
        "the dripping body was read for {sent} bytes, {:?}",
        Duration::from_millis(50) * sent
    );
    println!(
        "half body and dripping body: 408 after {waited:?} (body timeout {timeout:?}); {served} other requests served meanwhile"
    );
    s.stop().await;
}

/// A body is given a second per MiB it declares past the base deadline, so
/// a large upload on a slow link arrives (a result of a big tile; here a
/// scene of 3 MB sent over 0.6 s against a 300 ms deadline, which the
/// size stretches to 3.3 s). It got 408, and a worker's result, sent
/// again, got 408 again.
#[tokio::test]
async fn a_large_body_has_time_for_its_size() {
    let timeout = Duration::from_millis(300);
    let s = Server::start(|c| c.body_timeout = timeout).await;
    let padding = format!("# {}\n", "x".repeat(1021)).repeat(3000);
    let job = serde_json::json!({"scene": format!("{SCENE}{padding}"), "settings": small()});
    let body = job.to_string().into_bytes();
    let mut st = TcpStream::connect(s.addr).await.expect("connect");
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        s.addr,
        body.len()
    );
    st.write_all(head.as_bytes()).await.expect("head");
    let t = Instant::now();
    for piece in body.chunks(body.len().div_ceil(10)) {
        if st.write_all(piece).await.is_err() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(60)).await;
    }
    let took = t.elapsed();
    let resp = read_head(&mut st).await;
    assert!(took > timeout, "sent in {took:?}");
    assert_eq!(
        status_of(&resp),
        Some(201),
        "{} bytes in {took:?}: {resp}",
        body.len()
    );
    println!(
        "{} bytes sent in {took:?} against a {timeout:?} body timeout: accepted",
        body.len()
    );
    s.stop().await;
}

#[tokio::test]
async fn stalled_client_does_not_hold_the_shutdown() {
    // Long body timeout, short header timeout (which is also the grace).
    let grace = Duration::from_millis(500);
    let s = Server::start(|c| {
        c.header_timeout = grace;
        c.body_timeout = Duration::from_secs(300);
    })
    .await;
    let mut st = TcpStream::connect(s.addr).await.expect("connect");
    let head = format!(
        "POST /v1/worker/register HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ncontent-length: 200\r\n\r\n{{",
        s.addr
    );
    st.write_all(head.as_bytes()).await.expect("head");
    tokio::time::sleep(Duration::from_millis(100)).await;
    let t = Instant::now();
    tokio::time::timeout(PATIENCE, s.stop())
        .await
        .expect("shutdown waited for the stalled body");
    println!(
        "shutdown with a stalled body in flight: {:?} (grace {grace:?})",
        t.elapsed()
    );
}

/// A client that asks for a large image and reads none of it held the
/// encoded bytes, and with them the image memory, for as long as it kept
/// the socket open. Now the bytes hold the memory until sent, and the
/// connection is dropped once its output has waited past the body timeout
/// (plus a second per MiB taken meanwhile), so the next fetch of a whole
/// frame waits for that and is then answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unread_image_holds_its_memory_until_the_send_deadline() {
    let grace = Duration::from_millis(1000);
    // Room for one whole frame of images at a time.
    let s = Server::start(|c| {
        c.body_timeout = grace;
        c.limits.max_pixels = 1024 * 1024;
    })
    .await;
    let c = http();
    let o = SettingsOverrides {
        width: Some(1024),
        height: Some(1024),
        spp: Some(1),
        tile: Some(64),
        ..Default::default()
    };
    let j = submit(&c, &s.url, &o).await;
    // 12 MiB of PFM against a receive buffer of a few KiB: it backs up.
    let sock = tokio::net::TcpSocket::new_v4().expect("socket");
    sock.set_recv_buffer_size(4096).expect("buffer size");
    let mut unread = sock.connect(s.addr).await.expect("connect");
    let get = format!(
        "GET /v1/jobs/{}/image?format=pfm HTTP/1.1\r\nhost: {}\r\n\r\n",
        j.id, s.addr
    );
    // Before the request: the stall, and its deadline, begin after it.
    let t = Instant::now();
    unread.write_all(get.as_bytes()).await.expect("request");
    let head = read_head(&mut unread).await;
    assert_eq!(status_of(&head), Some(200), "{head}");

    let r = c
        .get(format!("{}/v1/jobs/{}/image?format=pfm", s.url, j.id))
        .send()
        .await
        .expect("second fetch");
    let waited = t.elapsed();
    assert_eq!(r.status(), 200);
    let whole = r.bytes().await.expect("second image").len();
    assert!(whole > 12 << 20, "{whole} bytes");
    // It waited for the unread response's memory, which the deadline
    // freed, a grace after the stall began at the earliest.
    assert!(waited >= grace, "answered after {waited:?}");
    let (got, closed) = read_all(&mut unread).await;
    assert!(
        closed && got.len() < whole,
        "{} bytes, closed {closed}",
        got.len()
    );
    println!(
        "unread image dropped after {} of {whole} bytes; the next fetch waited {waited:?} (body timeout {grace:?})",
        got.len()
    );
    s.stop().await;
}

#[tokio::test]
async fn malformed_or_stale_results_change_no_image() {
    // Leases of 1 s: one must lapse below, and none before it (a lease of
    // 300 ms could, on a loaded machine, before its result was sent).
    let s = Server::start(|c| {
        c.sched.lease = Duration::from_millis(1000);
        c.poll_wait = Duration::from_millis(50);
        lenient_failures(c);
    })
    .await;
    let c = http();
    let url = &s.url;
    let o = small();
    let j = submit(&c, url, &o).await;
    let sc = scene();
    // One worker at first, so that it is given back the unit it failed
    // (with another at hand, it would get the next one).
    let w1 = register(&c, url).await;
    let empty = pfm(&portalfarm::render::Film::new(24, 16));

    // Wrong length, both ways, on the live lease: 422, image unchanged.
    let l = lease(&c, url, &w1.worker_id).await.expect("unit");
    let good = render_unit(&sc, &l);
    let longer = [good.clone(), vec![0]].concat();
    let r = put_result(&c, url, &l.lease_id, longer).await;
    assert_eq!(r.status(), 422, "one byte too many");
    let l = lease(&c, url, &w1.worker_id).await.expect("requeued");
    let r = put_result(&c, url, &l.lease_id, good[..good.len() - 1].to_vec()).await;
    assert_eq!(r.status(), 422, "one byte short");
    assert_eq!(
        image_pfm(&c, url, &j.id).await,
        empty,
        "malformed results changed the image"
    );

    // A lease that expired and was re-leased: a malformed result from the
    // old holder is refused and leaves the image alone.
    let expired = "portalfarm_units_total{event=\"expired\"}";
    let before = farm_support::metric(&c, url, expired).await.unwrap_or(0);
    let old = lease(&c, url, &w1.worker_id).await.expect("requeued");
    wait_for_expiries(&c, url, before + 1).await;
    let w2 = register(&c, url).await;
    let new = lease(&c, url, &w2.worker_id)
        .await
        .expect("expired unit re-leased");
    assert_eq!(new.unit, old.unit);
    let r = put_result(&c, url, &old.lease_id, good[..good.len() / 2].to_vec()).await;
    assert_eq!(r.status(), 422, "stale lease, truncated body");
    assert_eq!(image_pfm(&c, url, &j.id).await, empty);
    // The new holder completes the unit.
    let r: ResultReply = put_result(&c, url, &new.lease_id, render_unit(&sc, &new))
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Accepted);
    let after_unit = image_pfm(&c, url, &j.id).await;
    assert_ne!(after_unit, empty);
    // Now the stale lease sends a well-formed but different result (other
    // samples, same counts): a duplicate, merged nowhere.
    let n = old.samples.end - old.samples.start;
    let other = render_tile(&sc, &old.settings, old.rect, 100..100 + n).encode();
    assert_ne!(other, good);
    let r: ResultReply = put_result(&c, url, &old.lease_id, other)
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Duplicate);
    assert_eq!(
        image_pfm(&c, url, &j.id).await,
        after_unit,
        "a stale result changed the image"
    );

    // Finish the job; the image is exactly the local render.
    let mut stale = vec![old.lease_id.clone()];
    while let Some(l) = lease(&c, url, &w2.worker_id).await {
        let r: ResultReply = put_result(&c, url, &l.lease_id, render_unit(&sc, &l))
            .await
            .json()
            .await
            .expect("reply");
        assert_eq!(r.status, ResultStatus::Accepted);
        stale.push(l.lease_id);
    }
    let (_, film) = local_render(SCENE, &o);
    let done = image_pfm(&c, url, &j.id).await;
    assert_eq!(done, pfm(&film), "farm image == local render");
    // Every lease of the finished job, sent garbage: nothing changes.
    for id in &stale {
        let r = put_result(&c, url, id, vec![0xAB; 64]).await;
        assert_eq!(r.status(), 200, "finished job: a duplicate");
    }
    assert_eq!(image_pfm(&c, url, &j.id).await, done);
    s.stop().await;
}
