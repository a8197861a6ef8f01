//! The service's Prometheus metrics (`/metrics`), one registry per service instance so tests
//! can run several in a process. Names are listed in `deploy/grafana/fleetrl.json`'s queries;
//! a test checks every queried name exists.

use prometheus::{
    Encoder, Gauge, GaugeVec, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec,
    IntGauge, IntGaugeVec, Opts, Registry, TextEncoder,
};

pub struct Metrics {
    pub registry: Registry,
    pub snapshots: IntCounterVec,
    pub snapshot_vehicles: Histogram,
    pub snapshot_requests: Histogram,
    pub outside_area: IntCounter,
    pub future_requests: IntCounter,
    pub recorded: IntCounter,
    pub recorded_evicted: IntCounter,
    pub record_log_skipped: IntCounter,
    pub record_log_errors: IntCounter,
    pub audit_log_write_errors: IntCounter,
    pub audit_log_writable: IntGauge,
    pub log_torn_tails: IntCounterVec,
    pub not_posted: IntCounterVec,
    pub ingest_seconds: Histogram,
    pub inference_seconds: Histogram,
    pub advice: IntCounterVec,
    pub rebalancing_requests: Histogram,
    pub rebalancing_requests_last: IntGauge,
    pub forecast_days: IntGauge,
    pub delivery_seconds: Histogram,
    pub delivery_attempts: IntCounterVec,
    pub delivery_retries: IntCounter,
    pub delivered: IntCounter,
    pub delivered_late: IntCounter,
    pub dropped: IntCounterVec,
    pub outbox_depth: IntGauge,
    pub paused: IntGauge,
    pub model_info: GaugeVec,
    pub rebalancer_info: IntGaugeVec,
    pub auto_choice: IntGaugeVec,
    pub lookahead: IntCounterVec,
    pub model_reloads: IntCounterVec,
    pub http_requests: IntCounterVec,
    pub http_seconds: HistogramVec,
    pub shadow_kpi: GaugeVec,
    pub shadow_mismatches: IntCounter,
    pub connections: IntGauge,
    pub connections_refused: IntCounter,
    pub connections_evicted: IntCounter,
    pub up: Gauge,
}

/// `c`, registered in `r` (each metric is named once, where it is made).
fn registered<C: prometheus::core::Collector + Clone + 'static>(r: &Registry, c: C) -> C {
    r.register(Box::new(c.clone())).expect("unique names");
    c
}

fn secs(name: &str, help: &str, buckets: Vec<f64>) -> Histogram {
    Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets)).expect("valid histogram")
}

impl Metrics {
    pub fn new() -> Self {
        let fast = prometheus::exponential_buckets(1e-5, 4.0, 10).expect("valid buckets");
        let sizes = prometheus::exponential_buckets(1.0, 4.0, 10).expect("valid buckets");
        let counts = |name: &str, help: &str| {
            Histogram::with_opts(HistogramOpts::new(name, help).buckets(sizes.clone()))
                .expect("valid histogram")
        };
        let registry = Registry::new();
        let m = Self {
            registry: registry.clone(),
            snapshots: registered(&registry, IntCounterVec::new(
                Opts::new("fleetrl_snapshots_total", "Snapshots received, by result"),
                &["result"],
            )
            .expect("valid")),
            snapshot_vehicles: registered(&registry, counts("fleetrl_snapshot_vehicles", "Vehicles per accepted snapshot")),
            snapshot_requests: registered(&registry, counts(
                "fleetrl_snapshot_requests",
                "Waiting requests per accepted snapshot",
            )),
            outside_area: registered(&registry, IntCounter::new(
                "fleetrl_points_outside_area_total",
                "Vehicles and requests outside the service area (not counted)",
            )
            .expect("valid")),
            future_requests: registered(&registry, IntCounter::new(
                "fleetrl_requests_from_the_future_total",
                "Waiting requests stamped later than their snapshot's time (clock skew between the \
                 operator's systems), taken as requested at the snapshot's time",
            )
            .expect("valid")),
            recorded: registered(&registry, IntCounter::new(
                "fleetrl_recorded_requests_total",
                "Distinct waiting requests recorded from snapshots for recorded-demand replays",
            )
            .expect("valid")),
            recorded_evicted: registered(&registry, IntCounter::new(
                "fleetrl_recorded_requests_evicted_total",
                "Recorded requests dropped, oldest first, to stay within record_capacity",
            )
            .expect("valid")),
            record_log_skipped: registered(&registry, IntCounter::new(
                "fleetrl_record_log_skipped_lines_total",
                "Lines of the record log that did not parse when it was read back (skipped)",
            )
            .expect("valid")),
            record_log_errors: registered(&registry, IntCounter::new(
                "fleetrl_record_log_write_errors_total",
                "Failed appends to the record log (the requests stay recorded in memory)",
            )
            .expect("valid")),
            audit_log_write_errors: registered(&registry, IntCounter::new(
                "fleetrl_audit_log_write_errors_total",
                "Failed writes to the audit log (a full disk): no advice is issued while it fails",
            )
            .expect("valid")),
            audit_log_writable: registered(&registry, IntGauge::new(
                "fleetrl_audit_log_writable",
                "1 while the audit log takes writes (0: /readyz answers 503, no advice is issued)",
            )
            .expect("valid")),
            log_torn_tails: registered(&registry, IntCounterVec::new(
                Opts::new(
                    "fleetrl_log_torn_tails_total",
                    "JSONL logs found at start with an unterminated last line (ended and skipped), by log (audit, record)",
                ),
                &["log"],
            )
            .expect("valid")),
            not_posted: registered(&registry, IntCounterVec::new(
                Opts::new(
                    "fleetrl_advice_not_posted_total",
                    "Advice no dispatcher was posted (outcome: not_posted with dispatcher = none, served in shadow mode)",
                ),
                &["outcome"],
            )
            .expect("valid")),
            ingest_seconds: registered(&registry, secs(
                "fleetrl_ingest_seconds",
                "Time to validate and aggregate one snapshot",
                fast.clone(),
            )),
            inference_seconds: registered(&registry, secs(
                "fleetrl_inference_seconds",
                "Time of one policy decision (encode, ONNX inference, decode, G^-1)",
                fast,
            )),
            advice: registered(&registry, IntCounterVec::new(
                Opts::new("fleetrl_advice_total", "Advice computed, by source (loop, on_demand)"),
                &["source"],
            )
            .expect("valid")),
            rebalancing_requests: registered(&registry, counts(
                "fleetrl_rebalancing_requests",
                "Rebalancing requests per interval's advice",
            )),
            rebalancing_requests_last: registered(&registry, IntGauge::new(
                "fleetrl_rebalancing_requests_last",
                "Rebalancing requests in the latest interval's advice",
            )
            .expect("valid")),
            forecast_days: registered(&registry, IntGauge::new(
                "fleetrl_forecast_history",
                "Recorded days the latest interval's demand forecast averages (0: none, the policy reads the last interval's requests instead)",
            )
            .expect("valid")),
            delivery_seconds: registered(&registry, secs(
                "fleetrl_delivery_seconds",
                "Duration of one delivery attempt to the dispatcher",
                prometheus::exponential_buckets(1e-3, 3.0, 10).expect("valid buckets"),
            )),
            delivery_attempts: registered(&registry, IntCounterVec::new(
                Opts::new(
                    "fleetrl_delivery_attempts_total",
                    "Delivery attempts, by outcome (ok, http_error, timeout, connect_error, torn_response)",
                ),
                &["outcome"],
            )
            .expect("valid")),
            delivery_retries: registered(&registry, IntCounter::new(
                "fleetrl_delivery_retries_total",
                "Delivery attempts after the first, per advice",
            )
            .expect("valid")),
            delivered_late: registered(&registry, IntCounter::new(
                "fleetrl_advice_delivered_late_total",
                "Advice whose fate is delivered_late: the dispatcher accepted an attempt after its timeout (not counted as dropped)",
            )
            .expect("valid")),
            delivered: registered(&registry, IntCounter::new(
                "fleetrl_advice_delivered_total",
                "Advice the dispatcher acknowledged",
            )
            .expect("valid")),
            dropped: registered(&registry, IntCounterVec::new(
                Opts::new(
                    "fleetrl_advice_dropped_total",
                    "Advice never delivered, by reason (stale, rejected, outbox_full, shutdown, crash: found without an outcome in the audit log at start; audit_unwritable: not issued, its issued record could not be written)",
                ),
                &["reason"],
            )
            .expect("valid")),
            outbox_depth: registered(&registry, IntGauge::new(
                "fleetrl_outbox_depth",
                "Advice waiting for delivery",
            )
            .expect("valid")),
            paused: registered(&registry, IntGauge::new("fleetrl_paused", "1 while the kill switch is on").expect("valid")),
            model_info: registered(&registry, GaugeVec::new(
                Opts::new("fleetrl_model_info", "The model being served (value 1)"),
                &["path", "model_id", "scenario", "code_version", "layout"],
            )
            .expect("valid")),
            rebalancer_info: registered(&registry, IntGaugeVec::new(
                Opts::new(
                    "fleetrl_rebalancer_info",
                    "What decides the advice (value 1): rl, plus-one, t-sar, mcf, none, auto or rl-lookahead",
                ),
                &["rebalancer"],
            )
            .expect("valid")),
            auto_choice: registered(&registry, IntGaugeVec::new(
                Opts::new(
                    "fleetrl_auto_choice",
                    "What rebalancer = auto serves (value 1), chosen on the latest recorded week: \
                     rl, plus-one, t-sar, mcf or none",
                ),
                &["rebalancer"],
            )
            .expect("valid")),
            lookahead: registered(&registry, IntCounterVec::new(
                Opts::new(
                    "fleetrl_lookahead_decisions_total",
                    "rebalancer = rl-lookahead's decisions, by outcome: kept, held (no requests \
                     waited riders less), or not checked (nothing_asked, fleet_free, no_network, \
                     no_history, no_free_at, failed)",
                ),
                &["outcome"],
            )
            .expect("valid")),
            model_reloads: registered(&registry, IntCounterVec::new(
                Opts::new("fleetrl_model_reloads_total", "Model reloads, by result"),
                &["result"],
            )
            .expect("valid")),
            http_requests: registered(&registry, IntCounterVec::new(
                Opts::new("fleetrl_http_requests_total", "HTTP requests, by route and status"),
                &["route", "status"],
            )
            .expect("valid")),
            http_seconds: registered(&registry, HistogramVec::new(
                // Fine around 1 ms, the p99 of a 10,000-vehicle protobuf advice.
                HistogramOpts::new("fleetrl_http_request_seconds", "HTTP request duration")
                    .buckets(vec![
                        1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3, 1.25e-3, 1.5e-3, 2e-3, 2.5e-3, 3e-3, 4e-3,
                        5e-3, 7.5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
                    ]),
                &["route"],
            )
            .expect("valid")),
            shadow_kpi: registered(&registry, GaugeVec::new(
                Opts::new(
                    "fleetrl_shadow_kpi",
                    "KPIs of the latest finished live shadow day, for the policy and the no-rebalancing counterfactual",
                ),
                &["run", "kpi"],
            )
            .expect("valid")),
            shadow_mismatches: registered(&registry, IntCounter::new(
                "fleetrl_shadow_observation_mismatches_total",
                "Shadow-mode intervals where the service's (V_t, R_t, t) differed from the simulator's",
            )
            .expect("valid")),
            connections: registered(&registry, IntGauge::new("fleetrl_http_connections", "HTTP connections open now")
                .expect("valid")),
            connections_refused: registered(&registry, IntCounter::new(
                "fleetrl_http_connections_refused_total",
                "Connections closed at accept because max_connections were open, none of them idle",
            )
            .expect("valid")),
            connections_evicted: registered(&registry, IntCounter::new(
                "fleetrl_http_connections_evicted_total",
                "Idle connections closed to admit a new one while max_connections were open",
            )
            .expect("valid")),
            up: registered(&registry, Gauge::new("fleetrl_up", "1 while the service runs").expect("valid")),
        };
        // Labelled series exist from the start, so dashboards and alerts see zeros, not gaps.
        for result in ["accepted", "rejected"] {
            m.snapshots.with_label_values(&[result]);
        }
        for source in ["loop", "on_demand"] {
            m.advice.with_label_values(&[source]);
        }
        for outcome in [
            "ok",
            "http_error",
            "timeout",
            "connect_error",
            "torn_response",
        ] {
            m.delivery_attempts.with_label_values(&[outcome]);
        }
        for reason in [
            "stale",
            "rejected",
            "outbox_full",
            "shutdown",
            "crash",
            "audit_unwritable",
        ] {
            m.dropped.with_label_values(&[reason]);
        }
        for result in ["ok", "refused"] {
            m.model_reloads.with_label_values(&[result]);
        }
        for run in ["policy", "counterfactual"] {
            for kpi in [
                "wait_min",
                "mean_wait_min",
                "pickup_wait_min",
                "p95_wait_min",
                "failed_rate",
                "empty_km_share",
            ] {
                m.shadow_kpi.with_label_values(&[run, kpi]);
            }
        }
        m.up.set(1.0);
        m.audit_log_writable.set(1);
        for log in ["audit", "record"] {
            m.log_torn_tails.with_label_values(&[log]);
        }
        for outcome in ["not_posted", "served"] {
            m.not_posted.with_label_values(&[outcome]);
        }
        m
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("encoding to memory");
        String::from_utf8(buf).expect("the text format is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
