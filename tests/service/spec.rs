//! openapi.yaml and the code in step: the same endpoints and methods, the same error codes, and
//! the same fields in real responses as in the schemas.

use super::{Scratch, T0, TOKEN, config, snapshot, spawn_app};
use fleetrl::service;
use fleetrl::service::error::ErrorKind;
use serde_json::Value;
use std::collections::BTreeSet;

fn spec() -> Value {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
    serde_yaml_ng::from_str(&text).unwrap()
}

fn schema_fields(spec: &Value, name: &str) -> (BTreeSet<String>, BTreeSet<String>) {
    fn collect(s: &Value, props: &mut BTreeSet<String>, required: &mut BTreeSet<String>) {
        if let Some(p) = s["properties"].as_object() {
            props.extend(p.keys().cloned());
        }
        if let Some(r) = s["required"].as_array() {
            required.extend(r.iter().map(|x| x.as_str().unwrap().to_string()));
        }
    }
    let mut props = BTreeSet::new();
    let mut required = BTreeSet::new();
    let s = &spec["components"]["schemas"][name];
    assert!(!s.is_null(), "schema {name} missing");
    collect(s, &mut props, &mut required);
    for part in s["allOf"].as_array().into_iter().flatten() {
        match part["$ref"].as_str() {
            Some(r) => {
                let (p, q) = schema_fields(spec, r.rsplit('/').next().unwrap());
                props.extend(p);
                required.extend(q);
            }
            None => collect(part, &mut props, &mut required),
        }
    }
    (props, required)
}

fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object().unwrap().keys().cloned().collect()
}

#[test]
fn every_route_and_error_code_is_in_the_spec_and_nothing_else() {
    let spec = spec();
    let mut documented = BTreeSet::new();
    for (path, ops) in spec["paths"].as_object().unwrap() {
        for method in ops.as_object().unwrap().keys() {
            documented.insert((method.to_uppercase(), path.clone()));
        }
    }
    let served: BTreeSet<(String, String)> = service::api::ROUTES
        .iter()
        .map(|r| (r.method.to_string(), r.path.to_string()))
        .collect();
    assert_eq!(documented, served);

    // The codes with their statuses, `code (status)`, as the Error response lists them.
    let text = spec["components"]["responses"]["Error"]["description"]
        .as_str()
        .unwrap();
    let listed = text
        .split_once("Codes:")
        .expect("the Error response lists its codes")
        .1;
    let in_spec: BTreeSet<String> = listed
        .split(',')
        .map(|entry| entry.trim().trim_end_matches('.').to_string())
        .collect();
    let all: BTreeSet<String> = ErrorKind::ALL
        .iter()
        .map(|k| format!("{} ({})", k.code(), k.status().as_u16()))
        .collect();
    assert_eq!(
        in_spec, all,
        "openapi.yaml's error codes and ErrorKind differ"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_and_responses_have_the_documented_fields() {
    let dir = Scratch::new();
    let spec = spec();
    let app = spawn_app(config(&dir, "spec.jsonl"), None).await;
    let c = app.client.clone();
    for &service::api::Route { method, path, .. } in &service::api::ROUTES {
        let resp = c
            .http
            .request(method.parse().unwrap(), format!("{}{path}", c.base))
            .send()
            .await
            .unwrap();
        let st = resp.status().as_u16();
        let body = resp.text().await.unwrap();
        // The route exists: whatever it answers, it is not the router's 404 or 405.
        assert!(
            !body.contains("\"not_found\"") && !body.contains("\"method_not_allowed\""),
            "{method} {path}: {st} {body}"
        );
    }
    let check = |name: &str, v: &Value| {
        let (props, required) = schema_fields(&spec, name);
        let got = keys(v);
        assert!(
            required.is_subset(&got),
            "{name}: missing {:?}",
            required.difference(&got)
        );
        assert!(
            got.is_subset(&props),
            "{name}: undocumented {:?}",
            got.difference(&props)
        );
    };
    let (_, v) = c.get("/healthz").await;
    check("Status", &serde_json::from_str(&v).unwrap());
    let (_, v) = c.get("/v1/model").await;
    check("Model", &serde_json::from_str(&v).unwrap());
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0, 30, 5)).await;
    assert_eq!(st, 202);
    check("SnapshotAccepted", &v);
    let (_, v) = c.get("/v1/advice/latest").await;
    let advice: Value = serde_json::from_str(&v).unwrap();
    check("Advice", &advice);
    check("RebalancingRequest", &advice["requests"][0]);
    check("Position", &advice["requests"][0]["origin"]);
    let (_, v) = c.post("/v1/advice", &snapshot(T0 + 3700.0, 30, 5)).await;
    check("OnDemandAdvice", &v);
    let (st, v) = c.get("/v1/map").await;
    assert_eq!(st, 200);
    let map: Value = serde_json::from_str(&v).unwrap();
    check("MapState", &map);
    assert_eq!(map["advice"]["advice_id"], advice["advice_id"]);
    assert_eq!(map["free_vehicles"].as_array().unwrap().len(), 25);
    assert_eq!(map["timeline"][0]["advice_id"], advice["advice_id"]);
    assert_eq!(map["points_are"], "origins");
    let (st, page) = c.get("/ui").await;
    assert_eq!(st, 200);
    // Self-contained: it polls the service and loads nothing from elsewhere.
    assert!(page.contains("fetch(\"/v1/map\")"));
    for external in ["src=\"http", "href=\"http", "url(http", "@import"] {
        assert!(!page.contains(external), "{external}");
    }
    // A replay of the recorded day: its requests have no destinations, so it fails, and says
    // why in its recorded summary.
    let (st, v) = c
        .post(
            "/v1/shadow/runs",
            &serde_json::json!({"demand": "recorded"}),
        )
        .await;
    assert_eq!(st, 202, "{v}");
    check("ShadowRun", &v);
    check("ShadowSpec", &v["spec"]);
    let id = v["id"].as_str().unwrap().to_string();
    let run = c.finished_run(&id).await;
    assert_eq!(run["status"], "failed", "{run}");
    assert!(
        run["error"].as_str().unwrap().contains("no_destination"),
        "{run}"
    );
    check("ShadowRun", &run);
    check("RecordedDay", &run["recorded"]);
    let (_, v) = c.post_raw("/v1/pause", vec![], Some(TOKEN)).await;
    check("Paused", &v);
    let (_, v) = c
        .post_raw("/v1/snapshots", b"{".to_vec(), Some(TOKEN))
        .await;
    check("Error", &v);
    app.stop().await;
}

/// Metric names the Grafana dashboard queries.
fn dashboard_metrics() -> BTreeSet<String> {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/grafana/fleetrl.json"
    ))
    .unwrap();
    let dash: Value = serde_json::from_str(&text).unwrap();
    let mut names = BTreeSet::new();
    for panel in dash["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap();
            for (i, _) in expr.match_indices("fleetrl_") {
                let name: String = expr[i..]
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                names.insert(name);
            }
        }
    }
    names
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_metric_the_dashboard_queries_is_exposed() {
    let dir = Scratch::new();
    let names = dashboard_metrics();
    assert!(names.len() >= 15, "{names:?}");
    let app = spawn_app(config(&dir, "dash.jsonl"), None).await;
    let c = app.client.clone();
    c.post("/v1/snapshots", &snapshot(T0, 30, 5)).await;
    c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 30, 5)).await;
    let (_, text) = c.get("/metrics").await;
    let exposed: BTreeSet<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.split(['{', ' ']).next())
        .collect();
    for name in &names {
        assert!(
            exposed.contains(name.as_str()),
            "the dashboard queries {name}, not in /metrics"
        );
    }
    app.stop().await;
}
