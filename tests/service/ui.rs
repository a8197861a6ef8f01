//! The map page in a real browser: headless Chromium (Debian's package; scripts/setup-chromium
//! installs it, scripts/test passes its path in CHROMIUM) loads `/ui` from a service in shadow
//! mode, and the page shows the advice: the DOM after the page's scripts ran, and screenshots.

use super::{Client, Scratch, config, spawn_app};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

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

/// Headless Chromium on `url` with its profile in `profile`, scripts given `budget_ms` of
/// virtual time; `args` add the output.
fn browse(profile: &Path, url: &str, budget_ms: u32, args: &[String]) -> std::process::Output {
    Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--window-size=1280,900",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--virtual-time-budget={budget_ms}"))
        .args(args)
        .arg(url)
        .output()
        .expect("running chromium")
}

/// The advice panel's cells as the page drew them: (count, fill) per cell, and its advice id.
fn advice_cells(dom: &str) -> (String, Vec<(u32, String)>) {
    let start = dom.find("id=\"advice\"").expect("the advice panel");
    let panel = &dom[start..dom[start..].find("</svg>").map_or(dom.len(), |e| start + e)];
    let attr = |tag: &str, name: &str| -> Option<String> {
        let i = tag.find(&format!("{name}=\""))? + name.len() + 2;
        Some(tag[i..i + tag[i..].find('"')?].to_string())
    };
    let id = attr(panel, "data-advice-id").unwrap_or_default();
    let cells = panel
        .split("<polygon")
        .skip(1)
        .map(|tag| {
            (
                attr(tag, "data-count")
                    .and_then(|c| c.parse().ok())
                    .unwrap_or(0),
                attr(tag, "fill").unwrap_or_default(),
            )
        })
        .collect();
    (id, cells)
}

/// The id of the latest advice the service shows on its map once it differs from `seen` (30 s
/// at most).
async fn newer_advice(c: &Client, seen: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let (_, v) = c.get("/v1/map").await;
        let v: serde_json::Value = serde_json::from_str(&v).unwrap();
        if let Some(id) = v["advice"]["advice_id"].as_str()
            && id != seen
        {
            return id.to_string();
        }
        assert!(
            Instant::now() < deadline,
            "no advice after {seen:?} in 30 s"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn decode_png(path: &std::path::Path) -> (u32, u32, Vec<[u8; 3]>) {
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_page_shows_the_advice_in_a_real_browser() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "ui.jsonl");
    cfg.dispatcher = "sim:chicago-loop".into();
    cfg.shadow_speed = 600.0; // ten simulated minutes a second: a new advice every few seconds
    cfg.shadow_trips = Some(15_000);
    cfg.shadow_vehicles = Some(1_000);
    (cfg.max_vehicles, cfg.max_requests) = (5_000, 5_000);
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let url = format!("{}/ui", c.base);
    let profile = dir.path("chromium");

    // Until the service has advised an interval with requests in it.
    let mut advised = false;
    for _ in 0..300 {
        let (_, v) = c.get("/v1/map").await;
        let v: serde_json::Value = serde_json::from_str(&v).unwrap();
        if v["advice"]["requests"].as_u64().unwrap_or(0) > 0 {
            advised = true;
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    assert!(advised, "no advice with rebalancing requests in 30 s");

    // The page's DOM after its scripts fetched /v1/area and /v1/map and drew the panels.
    let dump = |budget| {
        let out = browse(&profile, &url, budget, &["--dump-dom".to_string()]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let first = dump(3_000);
    let (id1, cells1) = advice_cells(&first);
    assert_eq!(cells1.len(), 25, "a 5 x 5 grid");
    assert!(!id1.is_empty(), "no advice id in the page");
    assert!(
        cells1.iter().map(|c| c.0).sum::<u32>() > 0,
        "an empty advice drawn"
    );
    // Cells with more requests are drawn darker than empty ones.
    let white = "rgb(255,255,255)";
    assert!(cells1.iter().any(|c| c.0 > 0 && c.1 != white));
    assert!(cells1.iter().filter(|c| c.0 == 0).all(|c| c.1 == white));

    // A later advice: another id, and the cells' colours follow its counts.
    let mut later = (id1.clone(), cells1.clone());
    for _ in 0..40 {
        newer_advice(&c, &later.0).await;
        later = advice_cells(&dump(1_000));
        if later.0 != id1 && later.1 != cells1 {
            break;
        }
    }
    assert_ne!(later.0, id1, "the advice never changed");
    let fills = |cells: &[(u32, String)]| cells.iter().map(|c| c.1.clone()).collect::<Vec<_>>();
    assert_ne!(
        fills(&later.1),
        fills(&cells1),
        "the colours did not change with the advice"
    );

    // Screenshots: not blank, the advice's green on them, and its cells' colours change when
    // the advice does.
    let png_path = dir.path("ui.png");
    let shot = || {
        let out = browse(
            &profile,
            &url,
            3_000,
            &[format!("--screenshot={}", png_path.display())],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let (w, h, pixels) = decode_png(&png_path);
        assert_eq!((w, h), (1280, 900));
        pixels
    };
    let is_green = |p: &[u8; 3]| p[1] > p[0] + 30 && p[1] > p[2] + 30;
    // The box of the advice's green cells (the only green on the page).
    let green_box = |pixels: &[[u8; 3]]| {
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        for (i, p) in pixels.iter().enumerate() {
            if is_green(p) {
                let (x, y) = (i % 1280, i / 1280);
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
        (x0, y0, x1, y1)
    };
    let mut shown = newer_advice(&c, "").await;
    let a = shot();
    let non_white = a.iter().filter(|p| p.iter().any(|&c| c < 240)).count();
    assert!(
        non_white > a.len() / 50,
        "a blank page: {non_white} non-white pixels"
    );
    let green = a.iter().filter(|p| is_green(p)).count();
    assert!(
        green > 500,
        "no advice colour on the screenshot ({green} green pixels)"
    );
    if let Some(keep) = std::env::var_os("FLEETRL_UI_SCREENSHOT") {
        std::fs::copy(&png_path, keep).unwrap();
    }
    let mut changed = (0, 0);
    for _ in 0..30 {
        shown = newer_advice(&c, &shown).await;
        let b = shot();
        let (ax0, ay0, ax1, ay1) = green_box(&a);
        let (bx0, by0, bx1, by1) = green_box(&b);
        let (x0, y0, x1, y1) = (ax0.min(bx0), ay0.min(by0), ax1.max(bx1), ay1.max(by1));
        let region = (x1.saturating_sub(x0) + 1) * (y1.saturating_sub(y0) + 1);
        let differ = (y0..=y1)
            .flat_map(|y| (x0..=x1).map(move |x| y * 1280 + x))
            .filter(|&i| a[i] != b[i])
            .count();
        changed = (differ, region);
        // A twentieth of the advice panel's pixels: its cells, not a dot or a digit.
        if differ > region / 20 {
            break;
        }
    }
    assert!(
        changed.0 > changed.1 / 20,
        "the advice cells' colours did not change on the screenshots ({} of {} pixels)",
        changed.0,
        changed.1
    );
    app.stop().await;
}
