//! Generated and mutated snapshot bodies through the real router, in process: no panic and no
//! 5xx, whatever arrives. `FLEETRL_FUZZ_CASES` sets how many (CI: 100,000; docs/reliability.md's
//! million: `FLEETRL_FUZZ_CASES=1000000 cargo test --release --test service fuzz`).

use super::{Scratch, config};
use axum::body::Body;
use axum::http::Request;
use fleetrl::service::{App, api};
use rand::seq::IndexedRandom;
use rand::{RngExt, SeedableRng};
use std::sync::Arc;
use tower::ServiceExt;

/// Pieces that make JSON interesting: numbers at the edges, wrong types, deep nesting.
const ATOMS: [&str; 24] = [
    "0",
    "-1",
    "1e309",
    "-1e309",
    "1e-400",
    "NaN",
    "null",
    "true",
    "\"\"",
    "\"free\"",
    "\"occupied\"",
    "\"parked\"",
    "[]",
    "{}",
    "[[[[[[]]]]]]",
    "41.9",
    "-87.6",
    "95",
    "1.7e9",
    "18446744073709551616",
    "\"\\u0000\"",
    "\"\\ud800\"",
    "\"é\"",
    "1.0000000000000002",
];

fn valid(rng: &mut impl rand::Rng, k: usize) -> String {
    let t = 1_765_612_800.0 + 60.0 * k as f64;
    let n = rng.random_range(0..8);
    let vehicles: Vec<String> = (0..n)
        .map(|i| {
            format!(
                r#"{{"id":"v{i}","lat":{},"lon":{},"status":"{}","capacity":{}}}"#,
                41.86 + rng.random::<f64>() * 0.07,
                -87.69 + rng.random::<f64>() * 0.09,
                if rng.random_bool(0.5) {
                    "free"
                } else {
                    "occupied"
                },
                rng.random_range(1..5)
            )
        })
        .collect();
    let m = rng.random_range(0..5);
    let requests: Vec<String> = (0..m)
        .map(|i| {
            format!(
                r#"{{"id":"r{k}-{i}","lat":{},"lon":{},"passengers":{},"requested_at":{},"destination":{{"lat":41.9,"lon":-87.63}}}}"#,
                41.86 + rng.random::<f64>() * 0.07,
                -87.69 + rng.random::<f64>() * 0.09,
                rng.random_range(1..4),
                t - rng.random_range(0.0..600.0)
            )
        })
        .collect();
    format!(
        r#"{{"time":{t},"vehicles":[{}],"requests":[{}]}}"#,
        vehicles.join(","),
        requests.join(",")
    )
}

/// One of: the valid body, a byte flipped, a cut, a span replaced by an atom, a span doubled.
fn mutate(rng: &mut impl rand::Rng, body: String) -> Vec<u8> {
    let mut b = body.into_bytes();
    let len = b.len();
    match rng.random_range(0..6) {
        0 => {}
        1 => {
            for _ in 0..rng.random_range(1..4) {
                let i = rng.random_range(0..len);
                b[i] = rng.random();
            }
        }
        2 => b.truncate(rng.random_range(0..len)),
        3 | 4 => {
            let i = rng.random_range(0..len);
            let j = (i + rng.random_range(0..12)).min(len);
            let atom = ATOMS.choose(rng).expect("atoms");
            b.splice(i..j, atom.bytes());
        }
        _ => {
            let i = rng.random_range(0..len);
            let j = (i + rng.random_range(0..40)).min(len);
            let span = b[i..j].to_vec();
            b.splice(j..j, span);
        }
    }
    b
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn generated_and_mutated_snapshots_never_panic_or_5xx() {
    let dir = Scratch::new();
    let cases: usize = std::env::var("FLEETRL_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let app = Arc::new(App::new(config(&dir, "fuzz.jsonl")).unwrap());
    let router = api::router(Arc::clone(&app));
    let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(11);
    let mut by_status = std::collections::BTreeMap::<u16, usize>::new();
    for k in 0..cases {
        let fresh = valid(&mut rng, k);
        let body = mutate(&mut rng, fresh);
        let path = if k % 3 == 0 {
            "/v1/advice"
        } else {
            "/v1/snapshots"
        };
        let req = Request::post(path)
            .header("content-type", "application/json")
            .header("authorization", format!("Bearer {}", super::TOKEN))
            .body(Body::from(body.clone()))
            .unwrap();
        let resp = router.clone().oneshot(req).await.unwrap();
        let status = resp.status();
        assert!(
            !status.is_server_error(),
            "case {k}: {status} for {:?}",
            String::from_utf8_lossy(&body)
        );
        *by_status.entry(status.as_u16()).or_default() += 1;
    }
    println!("{cases} bodies: {by_status:?}");
    // The mix reached both the accepting and the refusing paths.
    assert!(
        by_status.get(&202).copied().unwrap_or(0) + by_status.get(&200).copied().unwrap_or(0)
            > cases / 20
    );
    assert!(by_status.keys().any(|&s| s == 400) && by_status.keys().any(|&s| s == 422));
}
