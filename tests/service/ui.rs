//! The map page in a real browser: headless Chromium (Debian's package; scripts/setup-chromium
//! installs it, scripts/test passes its path in CHROMIUM) loads `/ui` from a service in shadow
//! mode on Manhattan with its road network, offline (every host but loopback unresolvable, and
//! a proxy that records any request that would leave the machine). The canvas is not in the
//! DOM, so the page says what it drew in `data-*` attributes: the test reads them from the
//! dumped DOM, and checks a screenshot's pixels.

use super::{Scratch, config, spawn_app};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("CHROMIUM") {
        return p.into();
    }
    let found = Command::new("sh")
        .args(["-c", "command -v chromium"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    PathBuf::from(
        found.expect("Chromium not found: run scripts/setup-chromium (scripts/test does)"),
    )
}

/// Hosts headless Chromium asks of its own accord, whatever the page: not the page's requests
/// (Chromium 148 asks `www.google.com` five times on `about:blank`).
const CHROMIUM_OWN_HOSTS: [&str; 8] = [
    "www.google.com",
    "clients2.google.com",
    "update.googleapis.com",
    "accounts.google.com",
    "safebrowsing.googleapis.com",
    "optimizationguide-pa.googleapis.com",
    "redirector.gvt1.com",
    "edgedl.me.gvt1.com",
];

/// What a recording proxy saw: the first line of every request sent to it, and how many of
/// its connections are still open (read to the end before the lines are judged).
#[derive(Default)]
struct Proxied {
    lines: Mutex<Vec<String>>,
    open: std::sync::atomic::AtomicUsize,
}

impl Proxied {
    /// The request lines, once every connection the browser opened has closed (the browsers
    /// have exited by then) or its reader has given up on it.
    async fn lines(&self) -> Vec<String> {
        use std::sync::atomic::Ordering;
        for _ in 0..350 {
            if self.open.load(Ordering::SeqCst) == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        self.lines.lock().unwrap().clone()
    }
}

/// A proxy that answers nothing and records the first line of every request sent to it: the
/// browser sends it whatever is not for loopback. A connection that closes having sent
/// nothing is Chromium's preconnect, not a request: it is not recorded.
async fn recording_proxy() -> (u16, Arc<Proxied>) {
    use std::sync::atomic::Ordering;
    use tokio::io::AsyncReadExt;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let seen = Arc::new(Proxied::default());
    let log = Arc::clone(&seen);
    tokio::spawn(async move {
        while let Ok((mut stream, _)) = listener.accept().await {
            log.open.fetch_add(1, Ordering::SeqCst);
            let log = Arc::clone(&log);
            tokio::spawn(async move {
                let mut sent = Vec::new();
                let mut buf = [0u8; 512];
                // Until the first line is complete, the browser closes, or 30 s pass.
                let read = tokio::time::timeout(Duration::from_secs(30), async {
                    while !sent.contains(&b'\n') {
                        match stream.read(&mut buf).await {
                            Ok(0) | Err(_) => break,
                            Ok(n) => sent.extend_from_slice(&buf[..n]),
                        }
                    }
                });
                let timed_out = read.await.is_err();
                let text = String::from_utf8_lossy(&sent);
                match text.lines().next() {
                    Some(first) if !first.is_empty() => {
                        log.lines.lock().unwrap().push(first.to_string())
                    }
                    _ if timed_out => log
                        .lines
                        .lock()
                        .unwrap()
                        .push("(a connection held open 30 s, nothing sent)".into()),
                    _ => {}
                }
                log.open.fetch_sub(1, Ordering::SeqCst);
            });
        }
    });
    (port, seen)
}

/// Headless Chromium on `url`, scripts given `budget_ms` of virtual time, offline: no host but
/// loopback resolves, and anything else goes to the proxy on `proxy_port`.
fn browse(
    url: &str,
    budget_ms: u32,
    profile: &Path,
    proxy_port: u16,
    args: &[String],
) -> std::process::Output {
    Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--window-size=1280,900",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-default-apps",
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        ])
        .arg(format!("--proxy-server=http://127.0.0.1:{proxy_port}"))
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--virtual-time-budget={budget_ms}"))
        // Its crash reports and dconf cache go to the profile too, not to ~/.config and ~/.cache.
        .env("XDG_CONFIG_HOME", profile)
        .env("XDG_CACHE_HOME", profile)
        .args(args)
        .arg(url)
        .output()
        .expect("running chromium")
}

/// The value of attribute `name` in the first tag that contains `marker`.
fn attr(dom: &str, marker: &str, name: &str) -> Option<String> {
    let at = dom.find(marker)?;
    let start = dom[..=at].rfind('<')?;
    let tag = &dom[start..start + dom[start..].find('>')?];
    let i = tag.find(&format!(" {name}=\""))? + name.len() + 3;
    Some(tag[i..i + tag[i..].find('"')?].to_string())
}

fn number(dom: &str, marker: &str, name: &str) -> u64 {
    attr(dom, marker, name)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {name} on {marker}"))
}

fn decode_png(path: &Path) -> (u32, u32, Vec<[u8; 3]>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    let pixels = buf[..info.buffer_size()]
        .chunks(channels)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    (info.width, info.height, pixels)
}

/// Moves of an advice between two different cells (what the page draws as arrows).
fn arrows_of(advice: &serde_json::Value) -> usize {
    advice["moves"]
        .as_array()
        .map_or(0, |m| m.iter().filter(|v| v["from"] != v["to"]).count())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_page_draws_manhattan_its_fleet_and_the_advice_in_a_real_browser() {
    let scratch = Scratch::new();
    let profile = scratch.path("chromium");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut cfg = config(&scratch, "audit.jsonl");
    cfg.dispatcher = "sim:manhattan".into();
    cfg.network = Some(root.join("data/manhattan/manhattan_network.json"));
    // Ten simulated minutes a second: a new advice every six seconds.
    cfg.shadow_speed = 600.0;
    cfg.shadow_trips = Some(19_979);
    cfg.shadow_vehicles = Some(10_000);
    (cfg.max_vehicles, cfg.max_requests) = (20_000, 20_000);
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let url = format!("{}/ui", c.base);
    let (proxy_port, proxied) = recording_proxy().await;
    // The proxy records what is sent to it: a probe's request, which it never answers.
    let probe = reqwest::Client::builder()
        .proxy(reqwest::Proxy::http(format!("http://127.0.0.1:{proxy_port}")).unwrap())
        .timeout(Duration::from_millis(500))
        .build()
        .unwrap();
    assert!(probe.get("http://probe.invalid/x").send().await.is_err());
    assert_eq!(
        proxied.lines().await,
        ["GET http://probe.invalid/x HTTP/1.1"]
    );

    // The streets: every link once, sent once (a second ask with the ETag gets 304).
    let resp = c
        .http
        .get(format!("{}/v1/map/network", c.base))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let etag = resp.headers()["etag"].to_str().unwrap().to_string();
    let network: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(network["nodes"].as_array().unwrap().len(), 2 * 4_197);
    let links = network["links"].as_array().unwrap().len() / 2;
    assert!(links > 4_197, "{links} links");
    let again = c
        .http
        .get(format!("{}/v1/map/network", c.base))
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 304);

    // Until the service has advised an interval whose moves cross cells.
    let mut advised = false;
    for _ in 0..600 {
        let (_, v) = c.get("/v1/map").await;
        let v: serde_json::Value = serde_json::from_str(&v).unwrap();
        if arrows_of(&v["advice"]) > 0 {
            assert_eq!(v["network"]["links"], links);
            advised = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(advised, "no advice moving vehicles between cells in 60 s");

    // The page: self-contained, and allowed to load nothing from elsewhere.
    let page = c.http.get(&url).send().await.unwrap();
    let csp = page.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(
        csp.contains("default-src 'self'") && !csp.contains("http"),
        "{csp}"
    );
    let page = page.text().await.unwrap();
    for external in [
        "http://",
        "https://",
        "<link",
        "<script src",
        "@import",
        "@font-face",
        "url(",
    ] {
        assert!(!page.contains(external), "the page names {external}");
    }

    let dump = |budget| {
        let out = browse(
            &url,
            budget,
            &profile,
            proxy_port,
            &["--dump-dom".to_string()],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let canvas = "id=\"map\"";
    let first = dump(4_000);
    // The streets drawn: every link of the network.
    assert_eq!(number(&first, canvas, "data-links-drawn"), links as u64);
    // The fleet drawn: free and occupied vehicles, as points.
    let drawn = number(&first, canvas, "data-vehicles-drawn");
    assert!((9_000..=10_000).contains(&drawn), "{drawn} vehicles drawn");
    assert!(number(&first, canvas, "data-free-drawn") > 0);
    // The advice drawn as its arrows: as many as its moves between cells.
    let id1 = attr(&first, canvas, "data-advice-id").unwrap();
    assert!(!id1.is_empty(), "no advice id in the page");
    let arrows = number(&first, canvas, "data-arrows");
    assert!(arrows > 0, "no arrows drawn");
    let (_, v) = c.get("/v1/map").await;
    let v: serde_json::Value = serde_json::from_str(&v).unwrap();
    let history = v["history"].as_array().unwrap();
    let same = history.iter().find(|a| a["advice_id"] == id1.as_str());
    let same = same.expect("the page's advice is in the day's history");
    assert_eq!(arrows as usize, arrows_of(same), "{same}");
    // And each vehicle's move, up to the first MAX_SEGMENTS the frame carries.
    let moved = same["moved"].as_u64().unwrap();
    assert_eq!(
        same["segments"].as_array().unwrap().len() as u64,
        4 * moved.min(fleetrl::service::map::MAX_SEGMENTS as u64)
    );
    assert_eq!(
        number(&first, canvas, "data-segments"),
        moved.min(fleetrl::service::map::MAX_SEGMENTS as u64)
    );
    assert!(same["empty_km"].as_f64().unwrap() > 0.0, "{same}");
    // Offline: the page asked nothing of anyone but the service, and the streets once.
    assert_eq!(number(&first, "<body", "data-external-requests"), 0);
    assert_eq!(number(&first, "<body", "data-network-fetches"), 1);

    // The vehicles move between two polls, and a later advice is drawn.
    let hash1 = attr(&first, canvas, "data-vehicles-hash").unwrap();
    let mut later = first.clone();
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(500)).await;
        later = dump(1_500);
        if attr(&later, canvas, "data-advice-id").as_deref() != Some(id1.as_str()) {
            break;
        }
    }
    assert_ne!(
        attr(&later, canvas, "data-vehicles-hash").unwrap(),
        hash1,
        "the vehicles did not move"
    );
    let id2 = attr(&later, canvas, "data-advice-id").unwrap();
    assert_ne!(id2, id1, "the advice never changed");
    // The later advice drawn as its own moves between cells (none, some nights).
    let (_, v) = c.get("/v1/map").await;
    let v: serde_json::Value = serde_json::from_str(&v).unwrap();
    let later_advice = v["history"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["advice_id"] == id2.as_str())
        .expect("the page's later advice is in the day's history");
    assert_eq!(
        number(&later, canvas, "data-arrows") as usize,
        arrows_of(later_advice),
        "{later_advice}"
    );

    // For the docs' screenshot, the morning rush (08:00 simulated, 48 s on): more vehicles busy.
    if std::env::var_os("FLEETRL_UI_SCREENSHOT").is_some() {
        for _ in 0..900 {
            let (_, v) = c.get("/v1/map").await;
            let v: serde_json::Value = serde_json::from_str(&v).unwrap();
            if v["time"].as_f64().unwrap_or(0.0).rem_euclid(86_400.0) >= 8.0 * 3600.0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    // The screenshot: not blank, the streets in their casing's colour and not one flat colour,
    // the free vehicles' blue and the accepted advice's green arrows on it.
    let png_path = scratch.path("map.png");
    let out = browse(
        &url,
        4_000,
        &profile,
        proxy_port,
        &[format!("--screenshot={}", png_path.display())],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (w, h, pixels) = decode_png(&png_path);
    assert_eq!((w, h), (1280, 900));
    let non_white = pixels.iter().filter(|p| p.iter().any(|&c| c < 240)).count();
    assert!(
        non_white > pixels.len() / 10,
        "a blank page: {non_white} non-white pixels"
    );
    let near = |p: &[u8; 3], q: [u8; 3]| p.iter().zip(q).all(|(&a, b)| a.abs_diff(b) <= 14);
    let casing = pixels
        .iter()
        .filter(|p| near(p, [0xb9, 0xb3, 0xa8]))
        .count();
    assert!(
        casing > 5_000,
        "streets: {casing} pixels of the casing's colour"
    );
    // Antialiased streets over the paper: many shades between casing, fill and background.
    let mut shades: Vec<[u8; 3]> = pixels
        .iter()
        .filter(|p| p[0] > 150 && p[0].abs_diff(p[2]) < 30 && p[1].abs_diff(p[2]) < 30)
        .copied()
        .collect();
    shades.sort_unstable();
    shades.dedup();
    assert!(shades.len() > 30, "the streets are {} shades", shades.len());
    let blue = pixels
        .iter()
        .filter(|p| p[2] > p[0] + 80 && p[2] > p[1] + 30)
        .count();
    assert!(blue > 300, "free vehicles: {blue} blue pixels");
    let green = pixels
        .iter()
        .filter(|p| p[1] > p[0] + 50 && p[1] > p[2] + 50)
        .count();
    assert!(green > 300, "advice arrows: {green} green pixels");
    if let Some(keep) = std::env::var_os("FLEETRL_UI_SCREENSHOT") {
        std::fs::copy(&png_path, keep).unwrap();
    }

    // Whatever the page asked for elsewhere: every request the proxy saw, but Chromium's own
    // (component updates, its clock and account checks, which it makes whatever the page).
    let leaked: Vec<String> = proxied
        .lines()
        .await
        .iter()
        .filter(|line| {
            let target = line.split(' ').nth(1).unwrap_or("");
            let host = target
                .trim_start_matches("http://")
                .trim_start_matches("https://")
                .split([':', '/'])
                .next()
                .unwrap_or("");
            host != "probe.invalid" && !CHROMIUM_OWN_HOSTS.contains(&host)
        })
        .cloned()
        .collect();
    assert!(
        leaked.is_empty(),
        "the page's requests that would leave the machine: {leaked:?}"
    );
    app.stop().await;
}
