//! A real HTTP dispatcher on loopback for the service tests: a raw TCP server that parses
//! HTTP/1.1 requests, records what it gets (by `Idempotency-Key`), and can be told to fail:
//! answer 500, answer slowly, reset the connection, redirect elsewhere, break off mid-headers,
//! or not listen at all.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    Ok,
    Fail500,
    /// Answer 200 after this long.
    Slow(Duration),
    /// Close the connection with a TCP reset after reading the request.
    Reset,
    /// Answer `301 Moved Permanently` to this address (the same path).
    Redirect(SocketAddr),
    /// Write half of a response's headers, then close the connection.
    TornHeaders,
}

#[derive(Default)]
pub struct Record {
    /// Bodies answered 200, by idempotency key, in arrival order.
    pub accepted: BTreeMap<String, Vec<serde_json::Value>>,
    /// Every request seen (key, mode it met, when it arrived).
    pub seen: Vec<(String, String, std::time::Instant)>,
}

#[derive(Clone)]
pub struct Dispatcher {
    pub addr: SocketAddr,
    mode: Arc<Mutex<Mode>>,
    pub record: Arc<Mutex<Record>>,
}

impl Dispatcher {
    /// Listens on `addr` (port 0 for any).
    pub async fn start(addr: SocketAddr) -> Self {
        let listener = TcpListener::bind(addr).await.unwrap();
        let d = Dispatcher {
            addr: listener.local_addr().unwrap(),
            mode: Arc::new(Mutex::new(Mode::Ok)),
            record: Arc::new(Mutex::new(Record::default())),
        };
        let d2 = d.clone();
        tokio::spawn(async move {
            loop {
                let Ok((stream, _)) = listener.accept().await else {
                    return;
                };
                let d = d2.clone();
                tokio::spawn(async move { d.serve(stream).await });
            }
        });
        d
    }

    pub fn url(&self) -> String {
        format!("http://{}/rebalancing", self.addr)
    }

    pub fn set(&self, mode: Mode) {
        *self.mode.lock().unwrap() = mode;
    }

    /// Distinct keys answered 200.
    pub fn delivered_keys(&self) -> Vec<String> {
        self.record
            .lock()
            .unwrap()
            .accepted
            .keys()
            .cloned()
            .collect()
    }

    pub fn seen(&self) -> usize {
        self.record.lock().unwrap().seen.len()
    }

    /// When each request with idempotency key `key` arrived, in order.
    pub fn arrivals(&self, key: &str) -> Vec<std::time::Instant> {
        self.record
            .lock()
            .unwrap()
            .seen
            .iter()
            .filter(|(k, _, _)| k == key)
            .map(|&(_, _, at)| at)
            .collect()
    }

    async fn serve(&self, mut stream: TcpStream) {
        loop {
            let Some((key, body)) = read_request(&mut stream).await else {
                return;
            };
            let mode = *self.mode.lock().unwrap();
            self.record.lock().unwrap().seen.push((
                key.clone(),
                format!("{mode:?}"),
                std::time::Instant::now(),
            ));
            match mode {
                Mode::Reset => {
                    let std = stream.into_std().unwrap();
                    socket2::SockRef::from(&std)
                        .set_linger(Some(Duration::ZERO))
                        .unwrap();
                    drop(std);
                    return;
                }
                Mode::Redirect(to) => {
                    let msg = format!(
                        "HTTP/1.1 301 Moved Permanently\r\nlocation: http://{to}/rebalancing\r\ncontent-length: 0\r\n\r\n"
                    );
                    let _ = stream.write_all(msg.as_bytes()).await;
                }
                Mode::TornHeaders => {
                    let _ = stream.write_all(b"HTTP/1.1 200 OK\r\ncontent-le").await;
                    return;
                }
                Mode::Fail500 => {
                    let _ = respond(&mut stream, "500 Internal Server Error").await;
                }
                Mode::Slow(d) => {
                    tokio::time::sleep(d).await;
                    self.accept(key, body);
                    let _ = respond(&mut stream, "200 OK").await;
                }
                Mode::Ok => {
                    self.accept(key, body);
                    if respond(&mut stream, "200 OK").await.is_err() {
                        return;
                    }
                }
            }
        }
    }

    fn accept(&self, key: String, body: Vec<u8>) {
        let v: serde_json::Value = serde_json::from_slice(&body).expect("the advice is JSON");
        self.record
            .lock()
            .unwrap()
            .accepted
            .entry(key)
            .or_default()
            .push(v);
    }
}

async fn respond(stream: &mut TcpStream, status: &str) -> std::io::Result<()> {
    let msg = format!(
        "HTTP/1.1 {status}\r\ncontent-length: 2\r\ncontent-type: application/json\r\n\r\n{{}}"
    );
    stream.write_all(msg.as_bytes()).await
}

/// One request: its idempotency key and body, or `None` at end of stream.
async fn read_request(stream: &mut TcpStream) -> Option<(String, Vec<u8>)> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        let n = stream.read(&mut chunk).await.ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_string();
    let header = |name: &str| {
        head.lines().find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.trim()
                .eq_ignore_ascii_case(name)
                .then(|| v.trim().to_string())
        })
    };
    let len: usize = header("content-length")?.parse().ok()?;
    let key = header("idempotency-key").unwrap_or_default();
    while buf.len() < head_end + len {
        let n = stream.read(&mut chunk).await.ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    Some((key, buf[head_end..head_end + len].to_vec()))
}
