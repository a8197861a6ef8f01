//! The binary snapshot format (proto/fleetrl.proto) through the real service: the same answers
//! as JSON, protobuf answers when asked, clear refusals, and no panic or 5xx whatever bytes come.

use super::{Client, Scratch, T0, TOKEN, config, snapshot, spawn_app};
use axum::body::Body;
use axum::http::Request;
use fleetrl::service::proto::{self, pb};
use fleetrl::service::state::Snapshot;
use fleetrl::service::{App, api};
use prost::Message;
use rand::{RngExt, SeedableRng};
use serde_json::Value;
use std::sync::Arc;
use tower::ServiceExt;

async fn post_pb(c: &Client, path: &str, body: Vec<u8>, accept_pb: bool) -> (u16, Vec<u8>, String) {
    let mut req = c
        .http
        .post(format!("{}{path}", c.base))
        .header("content-type", "application/x-protobuf")
        .bearer_auth(TOKEN)
        .body(body);
    if accept_pb {
        req = req.header("accept", "application/x-protobuf");
    }
    let resp = req.send().await.unwrap();
    let status = resp.status().as_u16();
    let ct = resp
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (status, resp.bytes().await.unwrap().to_vec(), ct)
}

fn encoded(v: &Value) -> Vec<u8> {
    let s: Snapshot = serde_json::from_value(v.clone()).unwrap();
    proto::from_snapshot(&s).encode_to_vec()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protobuf_snapshots_get_the_same_answers_as_json() {
    let dir = Scratch::new();
    // Two services fed the same snapshots, one in JSON and one in protobuf.
    let (sj, sp) = (
        spawn_app(config(&dir, "pb-json.jsonl"), None).await,
        spawn_app(config(&dir, "pb-proto.jsonl"), None).await,
    );
    let (cj, cp) = (sj.client.clone(), sp.client.clone());
    for (k, t) in [T0 + 10.0, T0 + 70.0, T0 + 3610.0].into_iter().enumerate() {
        let mut snap = snapshot(t, 40, 12);
        snap["requests"][0]["destination"] = serde_json::json!({"lat": 41.9, "lon": -87.62});
        let (st, want) = cj.post("/v1/snapshots", &snap).await;
        assert_eq!(st, 202, "{want}");
        let (st, bytes, ct) = post_pb(&cp, "/v1/snapshots", encoded(&snap), true).await;
        assert_eq!(
            (st, ct.as_str()),
            (202, "application/x-protobuf"),
            "snapshot {k}"
        );
        let got = pb::SnapshotAccepted::decode(bytes.as_slice()).unwrap();
        assert!(got.accepted);
        assert_eq!(got.interval, want["interval"].as_i64().unwrap());
        assert_eq!(got.free_vehicles, want["free_vehicles"].as_u64().unwrap());
        assert_eq!(
            got.interval_requests,
            want["interval_requests"].as_u64().unwrap()
        );
        assert_eq!(got.outside_area, want["outside_area"].as_u64().unwrap());
        assert_eq!(got.advice_id.as_deref(), want["advice_id"].as_str());
    }
    // The third snapshot opened an interval: both issued the same advice for it.
    let (_, latest_j) = cj.get("/v1/advice/latest").await;
    let (_, latest_p) = cp.get("/v1/advice/latest").await;
    let (latest_j, latest_p): (Value, Value) = (
        serde_json::from_str(&latest_j).unwrap(),
        serde_json::from_str(&latest_p).unwrap(),
    );
    assert!(!latest_j["requests"].as_array().unwrap().is_empty());
    assert_eq!(latest_j, latest_p);

    // On-demand advice: protobuf in, protobuf out, the JSON answer's content.
    let snap = snapshot(T0 + 3700.0, 40, 12);
    let (_, want) = cj.post("/v1/advice", &snap).await;
    let (st, bytes, _) = post_pb(&cp, "/v1/advice", encoded(&snap), true).await;
    assert_eq!(st, 200);
    let got = pb::OnDemandAdvice::decode(bytes.as_slice()).unwrap();
    let advice = got.advice.unwrap();
    assert_eq!(got.outside_area, want["outside_area"].as_u64().unwrap());
    assert_eq!(advice.standing, want["standing"].as_bool().unwrap());
    assert_eq!(
        advice.counts,
        serde_json::from_value::<Vec<u32>>(want["counts"].clone()).unwrap()
    );
    assert_eq!(
        advice.requests.len(),
        want["requests"].as_array().unwrap().len()
    );
    for (g, w) in advice
        .requests
        .iter()
        .zip(want["requests"].as_array().unwrap())
    {
        let o = g.origin.unwrap();
        assert_eq!(
            (o.lat, o.lon),
            (
                w["origin"]["lat"].as_f64().unwrap(),
                w["origin"]["lon"].as_f64().unwrap()
            )
        );
        assert_eq!(g.passengers, 0);
    }
    // Without Accept: protobuf in, JSON out.
    let (st, bytes, ct) = post_pb(&cp, "/v1/advice", encoded(&snap), false).await;
    assert_eq!((st, ct.as_str()), (200, "application/json"));
    let v: Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(v["counts"], want["counts"]);
    sj.stop().await;
    sp.stop().await;
}

/// Every vehicle status the simulator knows travels both ways, and only `free` counts in `V_t`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_vehicle_status_is_taken_and_only_free_counts() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "pb-status.jsonl"), None).await;
    let c = app.client.clone();
    let statuses = ["free", "to_pickup", "occupied", "rebalancing"];
    for (k, t) in [T0 + 10.0, T0 + 20.0].into_iter().enumerate() {
        let mut snap = snapshot(t, 8, 1);
        for (i, v) in snap["vehicles"]
            .as_array_mut()
            .unwrap()
            .iter_mut()
            .enumerate()
        {
            v["status"] = serde_json::json!(statuses[i % 4]);
        }
        let parsed: Snapshot = serde_json::from_value(snap.clone()).unwrap();
        let (st, body) = if k == 0 {
            c.post("/v1/snapshots", &snap).await
        } else {
            // The protobuf form keeps each status (prost's decoder and the fast path agree).
            let bytes = encoded(&snap);
            let back = proto::decode_snapshot(&bytes).unwrap();
            let got: Vec<_> = back.vehicles.iter().map(|v| v.status).collect();
            let want: Vec<_> = parsed.vehicles.iter().map(|v| v.status).collect();
            assert_eq!(got, want);
            let (st, bytes, _) = post_pb(&c, "/v1/snapshots", bytes, false).await;
            (st, serde_json::from_slice::<Value>(&bytes).unwrap())
        };
        assert_eq!(st, 202, "{body}");
        assert_eq!(
            body["free_vehicles"], 2,
            "two of the eight are free: {body}"
        );
    }
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_protobuf_is_refused_with_a_json_error() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "pb-bad.jsonl"), None).await;
    let c = app.client.clone();
    let code = |b: &[u8]| {
        let v: Value = serde_json::from_slice(b).unwrap();
        (
            v["error"]["code"].as_str().unwrap().to_string(),
            v["error"]["message"].as_str().unwrap().to_string(),
        )
    };
    let (st, b, _) = post_pb(&c, "/v1/snapshots", vec![0xff, 0xff, 0xff], true).await;
    assert_eq!(st, 400);
    assert_eq!(code(&b).0, "malformed_protobuf");
    let base: Snapshot = serde_json::from_value(snapshot(T0, 3, 1)).unwrap();
    let mut m = proto::from_snapshot(&base);
    m.vehicles[0].status = 0;
    let (st, b, _) = post_pb(&c, "/v1/snapshots", m.encode_to_vec(), true).await;
    assert_eq!(st, 422);
    assert!(code(&b).1.contains("VEHICLE_STATUS_FREE"), "{:?}", code(&b));
    let mut m = proto::from_snapshot(&base);
    m.requests[0].passengers = 300;
    let (st, b, _) = post_pb(&c, "/v1/advice", m.encode_to_vec(), true).await;
    assert_eq!((st, code(&b).0.as_str()), (422, "invalid_field"));
    assert!(code(&b).1.contains("passengers 300 is above 255"));
    // The JSON path's validation applies: an NaN position is invalid_coordinates.
    let mut m = proto::from_snapshot(&base);
    m.vehicles[1].lat = f64::NAN;
    let (st, b, _) = post_pb(&c, "/v1/snapshots", m.encode_to_vec(), true).await;
    assert_eq!((st, code(&b).0.as_str()), (422, "invalid_coordinates"));
    // A body without its time is refused as JSON's is, not taken as 1970; a time of 0 that is
    // there is a time (the snapshot clock's), as in JSON.
    for path in ["/v1/snapshots", "/v1/advice"] {
        let mut m = proto::from_snapshot(&base);
        m.time = None;
        let (st, b, _) = post_pb(&c, path, m.encode_to_vec(), true).await;
        assert_eq!((st, code(&b).0.as_str()), (422, "invalid_field"), "{path}");
        assert!(
            code(&b).1.contains("missing field `time`"),
            "{:?}",
            code(&b)
        );
    }
    // A request stamped +inf is refused, not taken as stamped at the snapshot's time.
    let mut m = proto::from_snapshot(&base);
    m.requests[0].requested_at = f64::INFINITY;
    let (st, b, _) = post_pb(&c, "/v1/snapshots", m.encode_to_vec(), true).await;
    assert_eq!(st, 422, "{}", String::from_utf8_lossy(&b));
    assert!(
        code(&b).1.contains("must be Unix seconds"),
        "{:?}",
        code(&b)
    );
    let mut m = proto::from_snapshot(&base);
    m.time = Some(0.0);
    let (st, b, _) = post_pb(&c, "/v1/advice", m.encode_to_vec(), true).await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&b));
    app.stop().await;
}

/// Encoded snapshots with bytes flipped, cut, repeated or inserted, through the real router:
/// never a panic or a 5xx (`FLEETRL_FUZZ_CASES`, as the JSON fuzz).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutated_protobuf_never_panics_or_5xx() {
    let dir = Scratch::new();
    let cases: usize = std::env::var("FLEETRL_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000)
        / 5;
    let app = Arc::new(App::new(config(&dir, "pb-fuzz.jsonl")).unwrap());
    let router = api::router(Arc::clone(&app));
    let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(12);
    let mut by_status = std::collections::BTreeMap::<u16, usize>::new();
    let mut decoded = std::collections::BTreeMap::<bool, usize>::new();
    for k in 0..cases {
        let v = snapshot(
            T0 + 60.0 * k as f64,
            rng.random_range(0..6),
            rng.random_range(0..4),
        );
        let mut b = encoded(&v);
        let len = b.len().max(1);
        match rng.random_range(0..5) {
            0 => {}
            1 => {
                for _ in 0..rng.random_range(1..4) {
                    let i = rng.random_range(0..len);
                    if let Some(x) = b.get_mut(i) {
                        *x = rng.random();
                    }
                }
            }
            2 => b.truncate(rng.random_range(0..len)),
            3 => {
                let i = rng.random_range(0..len).min(b.len());
                let junk: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                b.splice(i..i, junk);
            }
            _ => {
                let i = rng.random_range(0..len).min(b.len());
                let j = (i + rng.random_range(0..40)).min(b.len());
                let span = b[i..j].to_vec();
                b.splice(j..j, span);
            }
        }
        // The service's direct decoder agrees with prost's messages then the conversion: the
        // same snapshot, the same refusal, or both malformed.
        let want = match pb::Snapshot::decode(b.as_slice()) {
            Err(_) => Err(None),
            Ok(m) => proto::snapshot(m).map_err(|r| Some(r.message)),
        };
        let got = proto::decode_snapshot(&b).map_err(|e| match e {
            proto::Bad::Malformed(_) => None,
            proto::Bad::Refused(r) => Some(r.message),
        });
        assert_eq!(format!("{got:?}"), format!("{want:?}"), "case {k}: {b:?}");
        *decoded.entry(got.is_ok()).or_default() += 1;
        let path = if k % 3 == 0 {
            "/v1/advice"
        } else {
            "/v1/snapshots"
        };
        let req = Request::post(path)
            .header("content-type", "application/x-protobuf")
            .header("accept", "application/x-protobuf")
            .header("authorization", format!("Bearer {TOKEN}"))
            .body(Body::from(b.clone()))
            .unwrap();
        let status = router.clone().oneshot(req).await.unwrap().status();
        assert!(!status.is_server_error(), "case {k}: {status} for {b:?}");
        *by_status.entry(status.as_u16()).or_default() += 1;
    }
    println!("{cases} protobuf bodies: {by_status:?}; decoded: {decoded:?}");
    assert!(decoded.get(&true) > Some(&(cases / 5)) && decoded.get(&false) > Some(&(cases / 5)));
    // The mix reached the accepting paths too (a mutated time far ahead makes later snapshots
    // stale, 409, so most accepted ones are on-demand advice).
    let accepted =
        by_status.get(&202).copied().unwrap_or(0) + by_status.get(&200).copied().unwrap_or(0);
    assert!(accepted > cases / 20, "{by_status:?}");
    assert!(by_status.keys().any(|&s| s == 400) && by_status.keys().any(|&s| s == 422));
}

/// The decoder reads what well-formed encoders write through a fast path and everything else
/// through prost's field loop; at the edges between the two (one-byte values, 127- and 128-byte
/// ids, lengths of one and two bytes, fields out of order, unknown fields, a destination twice)
/// it gives what prost's messages then the conversion give.
#[test]
fn the_fast_path_and_prosts_field_loop_agree_at_their_edges() {
    let decode = |b: &[u8]| {
        proto::decode_snapshot(b).map_err(|e| match e {
            proto::Bad::Malformed(_) => None,
            proto::Bad::Refused(r) => Some(r.message),
        })
    };
    let reference = |b: &[u8]| match pb::Snapshot::decode(b) {
        Err(_) => Err(None),
        Ok(m) => proto::snapshot(m).map_err(|r| Some(r.message)),
    };
    // An occupied vehicle says where and when it frees up (the decoder's slow path).
    let vehicle = |id: String, status: i32, capacity: u32| pb::Vehicle {
        id,
        lat: 41.9,
        lon: -87.63,
        status,
        capacity,
        free_at: (status == 2).then_some(pb::Position {
            lat: 41.91,
            lon: -87.62,
        }),
        free_at_time: (status == 2).then_some(T0 + 240.0),
    };
    let request = |id: String, passengers: u32, destination: bool| pb::WaitingRequest {
        id,
        lat: 41.88,
        lon: -87.64,
        passengers,
        requested_at: T0,
        destination: destination.then_some(pb::Position {
            lat: 41.9,
            lon: -87.62,
        }),
    };
    let mut bodies = Vec::new();
    for (id_len, status, capacity, passengers) in [
        (8, 1, 4, 1),
        (127, 2, 127, 127),
        (128, 1, 128, 128),
        (300, 2, 4, 2),
        (8, 0, 4, 1),
        (8, 3, 255, 255),
        (8, 1, 256, 1),
        (8, 1, 0, 0),
    ] {
        for destination in [false, true] {
            let m = pb::Snapshot {
                time: Some(T0),
                vehicles: vec![
                    vehicle("v".repeat(id_len), status, capacity),
                    vehicle("é-1".into(), 1, 4),
                ],
                requests: vec![request("r".repeat(id_len), passengers, destination)],
            };
            bodies.push(m.encode_to_vec());
        }
    }
    // Hand-written entries: fields out of order, an unknown field, a destination twice (it
    // merges), a two-byte length of an entry in the fast path.
    let v = vehicle("v1".into(), 1, 4).encode_to_vec();
    let mut reordered = v[v.len() - 4..].to_vec();
    reordered.extend_from_slice(&v[..v.len() - 4]);
    let mut unknown = v.clone();
    unknown.extend_from_slice(&[0x48, 0x07]);
    let r = request("r1".into(), 1, true).encode_to_vec();
    let mut twice = r.clone();
    twice.extend_from_slice(&[0x32, 0x09, 0x09]);
    twice.extend_from_slice(&1.5f64.to_le_bytes());
    let long = vehicle("w".repeat(200), 2, 4).encode_to_vec();
    for (key, body) in [
        (0x12, reordered),
        (0x12, unknown),
        (0x1A, twice),
        (0x12, long),
    ] {
        // The snapshot's time first (field 1, fixed64), so the entry itself is what is compared.
        let mut b = vec![0x09];
        b.extend_from_slice(&T0.to_le_bytes());
        b.push(key);
        prost::encoding::encode_varint(body.len() as u64, &mut b);
        b.extend_from_slice(&body);
        // Each decodes whole, the same both ways (below).
        assert!(decode(&b).is_ok(), "{b:?}");
        bodies.push(b);
    }
    for b in &bodies {
        let got = decode(b);
        assert_eq!(format!("{got:?}"), format!("{:?}", reference(b)), "{b:?}");
    }
    // Both kinds of answer came up: snapshots and refusals.
    let results: Vec<_> = bodies.iter().map(|b| decode(b)).collect();
    assert!(results.iter().any(Result::is_ok));
    assert!(results.iter().any(|r| matches!(r, Err(Some(_)))));
}
