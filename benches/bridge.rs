//! The hardware bridge's link on loopback, side by side with its floor.
//!
//! 1. Sustained 1 kHz of small messages: heartbeats sent every millisecond to
//!    the reference bridge (`kubm bridge serve`, in-process, its 20 Hz
//!    simulator loop running), each acknowledged by the bridge on arrival;
//!    round trip per message (p50, p99, max) and how many were lost.
//!    The same over TLS (the test certificates in tests/fixtures/tls).
//! 2. The reference: the same 1 kHz of 24-byte frames echoed over a plain
//!    TCP socket on loopback (no HTTP/2, no protobuf), the floor of any
//!    protocol on this machine.
//! 3. Replan to executing: a new plan segment sent every 100 ms, timed from
//!    sending until the first status that reports it executing (bounded by
//!    the bridge's 50 ms control period).
//!
//! `KUBM_BENCH_SECS` sets the length of 1 and 2 (default 10 s).

use std::time::{Duration, Instant};

use kubm::bridge::client::quantile;
use kubm::bridge::proto::{self, bridge_message, client_message};
use kubm::bridge::server::SimBridgeConfig;
use kubm::sim::tasks::TaskKind;
use kubm::sim::world::JOINT_NAMES;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

const RATE_HZ: f64 = 1000.0;

struct Run {
    sent: usize,
    rtt_secs: Vec<f64>,
}

impl Run {
    fn row(&self, name: &str) {
        let ms = |q| quantile(&self.rtt_secs, q).map_or(f64::NAN, |s| s * 1e3);
        println!(
            "{name:<28} {:>7} {:>7} {:>7} {:>9.3} {:>9.3} {:>9.3}",
            self.sent,
            self.rtt_secs.len(),
            self.sent - self.rtt_secs.len(),
            ms(0.5),
            ms(0.99),
            ms(1.0)
        );
    }
}

fn msg(kind: client_message::Kind) -> proto::ClientMessage {
    proto::ClientMessage { kind: Some(kind) }
}

fn fixture(name: &str) -> Vec<u8> {
    let path = format!("{}/tests/fixtures/tls/{name}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

async fn session(
    endpoint: &str,
) -> (
    mpsc::Sender<proto::ClientMessage>,
    tonic::Streaming<proto::BridgeMessage>,
) {
    let mut ep = tonic::transport::Endpoint::from_shared(endpoint.to_string()).expect("endpoint");
    if endpoint.starts_with("https://") {
        let tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(fixture("ca.pem")))
            .domain_name("localhost");
        ep = ep.tls_config(tls).expect("tls");
    }
    let mut client = proto::bridge_client::BridgeClient::new(ep.connect().await.expect("connect"));
    let (tx, rx) = mpsc::channel(4096);
    tx.send(msg(client_message::Kind::Hello(proto::Hello {
        protocol_version: kubm::bridge::PROTOCOL_VERSION,
        token: "bench".into(),
        joint_names: JOINT_NAMES.iter().map(|s| s.to_string()).collect(),
        plan_rate_hz: 10.0,
        heartbeat_period_secs: 1.0 / RATE_HZ,
        client: "bench".into(),
    })))
    .await
    .expect("hello");
    let mut inbound = client
        .session(ReceiverStream::new(rx))
        .await
        .expect("session")
        .into_inner();
    match inbound.message().await {
        Ok(Some(proto::BridgeMessage {
            kind: Some(bridge_message::Kind::Robot(_)),
        })) => {}
        other => panic!("no robot description: {other:?}"),
    }
    (tx, inbound)
}

/// 1 kHz of heartbeats for `secs`; round trips from the acknowledgements.
async fn heartbeats(endpoint: &str, secs: f64) -> Run {
    let (tx, mut inbound) = session(endpoint).await;
    let origin = Instant::now();
    let n = (secs * RATE_HZ) as u64;
    let sender = tokio::spawn(async move {
        let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / RATE_HZ));
        for seq in 1..=n {
            every.tick().await;
            let hb = msg(client_message::Kind::Heartbeat(proto::Heartbeat {
                sequence: seq,
                client_time_ns: origin.elapsed().as_nanos() as i64,
            }));
            if tx.send(hb).await.is_err() {
                break;
            }
        }
        tx
    });
    let mut rtt_secs = Vec::with_capacity(n as usize);
    let mut last_seq = 0;
    let deadline = Duration::from_secs_f64(secs + 2.0);
    while last_seq < n && origin.elapsed() < deadline {
        let Ok(Ok(Some(m))) =
            tokio::time::timeout(Duration::from_millis(500), inbound.message()).await
        else {
            break;
        };
        if let Some(bridge_message::Kind::HeartbeatAck(a)) = m.kind {
            rtt_secs.push((origin.elapsed().as_nanos() as i64 - a.client_time_ns) as f64 * 1e-9);
            last_seq = a.sequence;
        }
    }
    let _tx = sender.await;
    Run {
        sent: n as usize,
        rtt_secs,
    }
}

/// The same rate of 24-byte frames echoed over plain TCP.
async fn tcp_echo(secs: f64) -> Run {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    tokio::spawn(async move {
        let (mut sock, _) = listener.accept().await.expect("accept");
        sock.set_nodelay(true).expect("nodelay");
        let mut buf = [0u8; 24];
        while sock.read_exact(&mut buf).await.is_ok() {
            if sock.write_all(&buf).await.is_err() {
                return;
            }
        }
    });
    let sock = tokio::net::TcpStream::connect(addr).await.expect("connect");
    sock.set_nodelay(true).expect("nodelay");
    let (mut rd, mut wr) = sock.into_split();
    let origin = Instant::now();
    let n = (secs * RATE_HZ) as u64;
    let sender = tokio::spawn(async move {
        let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / RATE_HZ));
        for seq in 1..=n {
            every.tick().await;
            let mut frame = [0u8; 24];
            frame[..8].copy_from_slice(&seq.to_le_bytes());
            frame[8..16].copy_from_slice(&(origin.elapsed().as_nanos() as u64).to_le_bytes());
            if wr.write_all(&frame).await.is_err() {
                break;
            }
        }
        wr
    });
    let mut rtt_secs = Vec::with_capacity(n as usize);
    let mut frame = [0u8; 24];
    for _ in 0..n {
        let Ok(Ok(_)) =
            tokio::time::timeout(Duration::from_millis(500), rd.read_exact(&mut frame)).await
        else {
            break;
        };
        let sent_ns = u64::from_le_bytes(frame[8..16].try_into().expect("8 bytes"));
        rtt_secs.push((origin.elapsed().as_nanos() as u64 - sent_ns) as f64 * 1e-9);
    }
    let _wr = sender.await;
    Run {
        sent: n as usize,
        rtt_secs,
    }
}

/// A new plan every 100 ms; seconds from sending each until it executes.
async fn replan_latency(endpoint: &str, plans: u64) -> Vec<f64> {
    let (tx, mut inbound) = session(endpoint).await;
    let mut q: Vec<f64> = Vec::new();
    while q.is_empty() {
        if let Ok(Some(proto::BridgeMessage {
            kind: Some(bridge_message::Kind::Status(s)),
        })) = inbound.message().await
        {
            q = s.position;
        }
    }
    let mut out = Vec::new();
    for id in 1..=plans {
        let steps = 40;
        let sent = Instant::now();
        tx.send(msg(client_message::Kind::Plan(proto::PlanSegment {
            plan_id: id,
            sequence: id,
            start: Some(proto::plan_segment::Start::StartOnReceipt(true)),
            dt_secs: 0.05,
            steps,
            positions: (0..steps).flat_map(|_| q.iter().copied()).collect(),
            velocities: Vec::new(),
            valid_until_ns: 0,
            splice_index: 0,
        })))
        .await
        .expect("plan");
        loop {
            match inbound.message().await {
                Ok(Some(proto::BridgeMessage {
                    kind: Some(bridge_message::Kind::Status(s)),
                })) => {
                    let running = s.mode == proto::Mode::Executing as i32
                        || s.mode == proto::Mode::Ramping as i32;
                    if running && s.executing_plan_id == id {
                        out.push(sent.elapsed().as_secs_f64());
                        q = s.position;
                        break;
                    }
                }
                Ok(Some(proto::BridgeMessage {
                    kind: Some(bridge_message::Kind::Refusal(r)),
                })) => panic!("plan {id} refused: {r:?}"),
                Ok(Some(_)) => {}
                other => panic!("the session ended: {other:?}"),
            }
        }
        let _ = tx
            .send(msg(client_message::Kind::Heartbeat(proto::Heartbeat {
                sequence: id,
                client_time_ns: 0,
            })))
            .await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    out
}

/// The reference bridge in-process (over TLS with `tls`); its endpoint.
async fn start_bridge(tls: Option<kubm::bridge::server::ServerTls>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let mut cfg = SimBridgeConfig::new(TaskKind::Open, "bench");
    // Long enough that the simulated episode outlasts the runs.
    cfg.steps = 100_000;
    let scheme = if tls.is_some() { "https" } else { "http" };
    tokio::spawn(async move {
        kubm::bridge::server::serve(listener, cfg, tls.as_ref(), std::future::pending()).await
    });
    format!("{scheme}://{addr}")
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` does not, and
    // then a short run checks that the bench works.
    let benching = std::env::args().any(|a| a == "--bench");
    let secs: f64 = std::env::var("KUBM_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if benching { 10.0 } else { 0.5 });
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let endpoint = start_bridge(None).await;
        let tls_endpoint = start_bridge(Some(kubm::bridge::server::ServerTls {
            cert_pem: fixture("bridge.pem"),
            key_pem: fixture("bridge.key"),
        }))
        .await;
        println!(
            "{:.0} Hz for {secs} s on loopback; round trip in ms",
            RATE_HZ
        );
        println!(
            "{:<28} {:>7} {:>7} {:>7} {:>9} {:>9} {:>9}",
            "link", "sent", "echoed", "lost", "p50", "p99", "max"
        );
        let grpc = heartbeats(&endpoint, secs).await;
        grpc.row("bridge gRPC heartbeat/ack");
        tokio::time::sleep(Duration::from_millis(400)).await;
        let tls = heartbeats(&tls_endpoint, secs).await;
        tls.row("the same over TLS");
        tokio::time::sleep(Duration::from_millis(400)).await;
        let tcp = tcp_echo(secs).await;
        tcp.row("plain TCP echo (reference)");
        let p99 = |r: &Run| quantile(&r.rtt_secs, 0.99).unwrap_or(f64::NAN);
        println!(
            "p99 ratio gRPC / TCP: {:.2}; TLS / TCP: {:.2}",
            p99(&grpc) / p99(&tcp),
            p99(&tls) / p99(&tcp)
        );
        tokio::time::sleep(Duration::from_millis(400)).await;
        let plans = if benching { 50 } else { 3 };
        let lat = replan_latency(&endpoint, plans).await;
        let ms = |q| quantile(&lat, q).map_or(f64::NAN, |s| s * 1e3);
        println!(
            "replan to executing ({} plans, 50 ms control period): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            lat.len(),
            ms(0.5),
            ms(0.99),
            ms(1.0)
        );
        assert_eq!(grpc.sent, grpc.rtt_secs.len(), "heartbeats were lost");
        assert_eq!(tls.sent, tls.rtt_secs.len(), "heartbeats were lost over TLS");
    });
}
