//! Service configuration: a TOML file, then `FLEETRL_*` environment variables over it, then
//! defaults. `fleetrl serve --config FILE` reads it; every key is documented in
//! `deploy/fleetrl.toml`.

use crate::demand::DAY_S;
use crate::dispatch::DispatcherKind;
use crate::geom::LatLonBox;
use crate::metrics::Objective;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("reading the config file {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("the config file {path} is not valid: {message}")]
    Parse { path: String, message: String },
    #[error("environment variable {var}={value:?}: {message}")]
    Env {
        var: String,
        value: String,
        message: String,
    },
    #[error("config: {0}")]
    Invalid(String),
}

/// When rebalance intervals begin.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// Intervals follow the snapshots' own `time` (replays, simulators, tests).
    Snapshot,
    /// Intervals follow this machine's clock; each decision uses the latest snapshot.
    Wall,
}

/// What decides each interval's advice (`rebalancer`, `FLEETRL_REBALANCER`): the learned
/// policy, or a heuristic to A/B it against or fall back to, with nothing else changed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rebalancer {
    /// The ONNX policy (`model`).
    Rl,
    /// +1: a request in the cell of every request seen waiting in the last interval, scaled
    /// down to the free vehicles.
    PlusOne,
    /// t-SAR: the recorded days' forecast of the interval's requests per cell (no advice until
    /// a day is recorded).
    TSar,
    /// Min-cost flow: free vehicles above the forecast's per-cell target move to the cells below
    /// it at the least straight-line distance between cell centres (no advice until a day is
    /// recorded).
    Mcf,
    /// No rebalancing: each interval's advice is empty (the control arm of an A/B).
    None,
    /// The policy, unless replays of the latest recorded week on the operator's road network
    /// (`network`) show +1, t-SAR, MCF or none serving riders better (`fleetrl eval`'s `auto`,
    /// chosen once a day; [`super::auto`]). Before a recorded day is over, the same choice among
    /// the policy, +1 and none on the day's requests so far, every 3 h from its first. Without a
    /// network, the policy.
    Auto,
    /// The policy, each decision checked where the fleet is busy by running the day on from
    /// the latest snapshot with its requests and with none, on draws of the latest recorded
    /// week (`fleetrl eval`'s `rl-lookahead`; [`super::lookahead`]): needs a road network, a
    /// recorded day, and each busy vehicle's `free_at` in the snapshots; without them, the
    /// policy.
    RlLookahead,
}

impl Rebalancer {
    pub const ALL: [Rebalancer; 7] = [
        Self::Rl,
        Self::PlusOne,
        Self::TSar,
        Self::Mcf,
        Self::None,
        Self::Auto,
        Self::RlLookahead,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Rl => "rl",
            Self::PlusOne => "plus-one",
            Self::TSar => "t-sar",
            Self::Mcf => "mcf",
            Self::None => "none",
            Self::Auto => "auto",
            Self::RlLookahead => "rl-lookahead",
        }
    }
}

impl std::str::FromStr for Rebalancer {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|r| r.name()).collect();
                format!("expected one of {}", names.join(", "))
            })
    }
}

/// How the operator's dispatcher serves riders and rebalancing requests, as the service's
/// simulations of its days model it (`auto`'s replays, shadow days).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DispatchModel {
    pub dispatcher: DispatcherKind,
    pub divert_rebalancing: bool,
}

/// Who may call the write endpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Auth {
    /// A bearer token (`token`, `FLEETRL_TOKEN`); without one the service listens on loopback
    /// only, with a warning.
    Bearer,
    /// No authentication, on purpose: any address, no token.
    None,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Bearer token every write endpoint requires. Prefer `FLEETRL_TOKEN` to the file.
    pub token: Option<String>,
    /// `bearer` (the default: a token, or loopback only) or `none` (open, on purpose).
    pub auth: Auth,
    /// The ONNX policy.
    pub model: PathBuf,
    /// The folder `POST /v1/model/reload {"file": NAME}` loads from (by file name only); default:
    /// the folder of `model`.
    pub models_dir: Option<PathBuf>,
    /// `libonnxruntime.so`; default `$ORT_DYLIB_PATH`.
    pub onnxruntime: Option<PathBuf>,
    /// Service area `[min_lat, min_lon, max_lat, max_lon]`; default: the model's training box.
    pub bbox: Option<LatLonBox>,
    /// The operator's road network, OSMnx node-link JSON (the importer of `fleetrl eval
    /// --network`): advice points snap to its nodes. Unset: they go where recent requests were.
    pub network: Option<PathBuf>,
    /// No longer needed: a model trained on another box of the same grid shape is always served
    /// (transfer, the paper's point), with a notice in the log. Kept so older files parse.
    pub allow_transfer: bool,
    /// `rebalance_interval_s`, whole seconds between rebalancing decisions; default: the
    /// model's interval (`fleetrl.rebalance_interval_min`, 60 min for older models). Setting one
    /// that differs from the model's is logged as a warning: the policy was trained for its own.
    #[serde(rename = "rebalance_interval_s", deserialize_with = "whole_seconds")]
    pub rebalance_interval: Option<Duration>,
    /// The wait the shadow KPIs lead with: `pickup` (request to pick-up, the rider's) or
    /// `assignment` (the paper's). Both are reported either way.
    pub objective: Objective,
    pub clock: Clock,
    /// Local time = UTC + this many minutes (the policy sees the local time of day). An offset
    /// that may be negative, so minutes, not a [`Duration`].
    pub utc_offset_min: i32,
    /// Cap on rebalancing requests per interval, as a fraction of the free vehicles (where the
    /// requests may stand, under `divert_rebalancing` or for the policy where the recorded
    /// days' trips run one way, of the decision's expected requests where they are more:
    /// [`crate::policy::request_ceiling`], [`crate::policy::standing_requests`]).
    pub max_fraction: f64,
    /// Who consumes the advice: `http(s)://...` (the operator's dispatcher: advice is POSTed
    /// there), `sim:<scenario>` (shadow mode: the bundled simulator plays the operator), or
    /// `none` (advice is computed, logged and served at `/v1/advice/latest` only).
    pub dispatcher: String,
    /// Shadow mode: simulated minutes per wall-clock minute (0: as fast as possible).
    pub shadow_speed: f64,
    /// Shadow mode: trips and vehicles per simulated day (default: the model's training size).
    pub shadow_trips: Option<usize>,
    pub shadow_vehicles: Option<usize>,
    /// `delivery_timeout_s`: how long one delivery attempt may take.
    #[serde(rename = "delivery_timeout_s", deserialize_with = "seconds")]
    pub delivery_timeout: Duration,
    /// `late_grace_s`: how long a timed-out attempt's request stays open, so that a late
    /// acceptance by the dispatcher is seen and recorded (`delivered_late`).
    #[serde(rename = "late_grace_s", deserialize_with = "seconds")]
    pub late_grace: Duration,
    /// `retry_initial_s`: the first retry delay (at most `retry_max_s`), doubled after each
    /// failure up to `retry_max_s`.
    #[serde(rename = "retry_initial_s", deserialize_with = "seconds")]
    pub retry_initial: Duration,
    #[serde(rename = "retry_max_s", deserialize_with = "seconds")]
    pub retry_max: Duration,
    /// Advice waiting for delivery at most; a new one beyond it drops the oldest.
    pub outbox_capacity: usize,
    /// JSONL audit log of every advice and its fate.
    pub audit_log: Option<PathBuf>,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Largest snapshot: vehicles, waiting requests.
    pub max_vehicles: usize,
    pub max_requests: usize,
    /// `request_timeout_s`: how long a request may wait (for its body, or for the service)
    /// before the service answers 503; work under way (ingest, inference, a model load) is not
    /// cut off mid-way.
    #[serde(rename = "request_timeout_s", deserialize_with = "seconds")]
    pub request_timeout: Duration,
    /// `header_timeout_s`: how long a connection has to send a request's whole header, from its
    /// start and after each response (keep-alive idle): slow and idle clients are closed.
    #[serde(rename = "header_timeout_s", deserialize_with = "seconds")]
    pub header_timeout: Duration,
    /// Connections served at once. A new one beyond it closes the connection idle the longest
    /// (`fleetrl_http_connections_evicted_total`), so probes get in while idle keep-alive
    /// sockets hold every slot; when none is idle it is closed at accept
    /// (`fleetrl_http_connections_refused_total`).
    pub max_connections: usize,
    /// `drain_s`: on SIGTERM, how long `/readyz` answers 503 while the service keeps serving,
    /// before the listener closes and requests in flight finish (a load balancer's time to stop
    /// sending).
    #[serde(rename = "drain_s", deserialize_with = "seconds")]
    pub drain: Duration,
    /// Seed of the disaggregation (G^-1) positions; each interval mixes in its index.
    pub seed: u64,
    /// Waiting requests kept from ingested snapshots for `demand: recorded` shadow runs (the
    /// oldest go first beyond it; 0 records nothing). About 150 bytes each.
    pub record_capacity: usize,
    /// JSONL file the recorded demand is appended to and read back from at start (none: memory
    /// only, lost on restart).
    pub record_log: Option<PathBuf>,
    /// Show a layout-v3 policy the recorded days' forecast of each interval; false: it reads
    /// the day's last requests in the forecast's place, as before any day is recorded (for a
    /// week unlike the ones to come).
    pub forecast: bool,
    /// `dispatch_model`: how the operator's dispatcher serves riders and rebalancing requests,
    /// as the service's simulations of its days model it (`auto`'s replays, shadow days): `greedy` (each request in arrival
    /// order takes its nearest free vehicle; the default) or `batched` (every minute, the
    /// waiting customers, then the rebalancing requests, closest pair first).
    #[serde(deserialize_with = "dispatcher_kind")]
    pub dispatch_model: DispatcherKind,
    /// Whether the operator's dispatcher may send a vehicle on its way to a rebalancing request
    /// to a waiting rider instead (NREL HIVE's and SUMO's do), as the same simulations model it;
    /// the advice then asks for up to the interval's expected requests where they are more than
    /// the free vehicles (`Observation::diverting`).
    pub divert_rebalancing: bool,
    /// What decides the advice: `rl` (the policy, the default), `plus-one`, `t-sar`, `mcf` or
    /// `none` ([`Rebalancer`]). The model is loaded either way (it fixes the grid).
    pub rebalancer: Rebalancer,
    /// The map page's raster tiles under the streets: an `http(s)://` URL template with `{z}`,
    /// `{x}` and `{y}` (a tile server of your own). None (the default): the page draws the
    /// road network only and loads nothing from elsewhere.
    pub map_tile_url: Option<String>,
    /// `speed_kmh`: how fast vehicles drive in the area, for a layout-v5, v6 or v7 policy's minutes to
    /// drive a cell, where no `network` is configured (with one, its hourly speeds count).
    pub speed_kmh: f64,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".parse().expect("valid address"),
            token: None,
            auth: Auth::Bearer,
            model: PathBuf::from("models/policy.onnx"),
            models_dir: None,
            onnxruntime: None,
            bbox: None,
            network: None,
            allow_transfer: false,
            rebalance_interval: None,
            objective: Objective::Pickup,
            clock: Clock::Wall,
            utc_offset_min: 0,
            max_fraction: 1.0,
            dispatcher: "sim:chicago-loop".into(),
            shadow_speed: 60.0,
            shadow_trips: None,
            shadow_vehicles: None,
            delivery_timeout: Duration::from_secs(5),
            late_grace: Duration::from_secs(30),
            retry_initial: Duration::from_secs(1),
            retry_max: Duration::from_secs(60),
            outbox_capacity: 16,
            audit_log: None,
            max_body_bytes: 8 << 20,
            max_vehicles: 50_000,
            max_requests: 50_000,
            request_timeout: Duration::from_secs(10),
            drain: Duration::from_secs(2),
            header_timeout: Duration::from_secs(10),
            max_connections: 1024,
            seed: 0,
            record_capacity: 500_000,
            forecast: true,
            dispatch_model: DispatcherKind::default(),
            divert_rebalancing: false,
            record_log: None,
            rebalancer: Rebalancer::Rl,
            map_tile_url: None,
            speed_kmh: DEFAULT_SPEED_KMH,
        }
    }
}

/// `speed_kmh` unless configured: a city's mean driving speed, lights and turns included.
pub const DEFAULT_SPEED_KMH: f64 = 25.0;

/// The environment variables [`Config::load`] reads, each over its key.
pub const ENV_VARS: [&str; 20] = [
    "FLEETRL_LISTEN",
    "FLEETRL_TOKEN",
    "FLEETRL_MODEL",
    "FLEETRL_ONNXRUNTIME",
    "FLEETRL_DISPATCHER",
    "FLEETRL_CLOCK",
    "FLEETRL_REBALANCE_INTERVAL_S",
    "FLEETRL_UTC_OFFSET_MIN",
    "FLEETRL_MAX_FRACTION",
    "FLEETRL_AUDIT_LOG",
    "FLEETRL_SEED",
    "FLEETRL_ALLOW_TRANSFER",
    "FLEETRL_FORECAST",
    "FLEETRL_OBJECTIVE",
    "FLEETRL_BBOX",
    "FLEETRL_AUTH",
    "FLEETRL_NETWORK",
    "FLEETRL_REBALANCER",
    "FLEETRL_DISPATCH_MODEL",
    "FLEETRL_DIVERT_REBALANCING",
];

/// The keys that name files: relative paths in a config file are relative to its folder.
const PATH_KEYS: [&str; 6] = [
    "model",
    "models_dir",
    "onnxruntime",
    "audit_log",
    "record_log",
    "network",
];

/// Who consumes the advice, from [`Config::dispatcher`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target<'a> {
    Http(&'a str),
    Sim(&'a str),
    None,
    Invalid,
}

/// `dispatch_model` (also `FLEETRL_DISPATCH_MODEL`) by name.
fn dispatcher_named(name: &str) -> Result<DispatcherKind, String> {
    DispatcherKind::parse(name).ok_or_else(|| format!("expected greedy or batched, got {name:?}"))
}

fn dispatcher_kind<'de, D: serde::Deserializer<'de>>(d: D) -> Result<DispatcherKind, D::Error> {
    dispatcher_named(&String::deserialize(d)?).map_err(serde::de::Error::custom)
}

/// A duration written as seconds, a number (`drain_s = 1.5`): not negative, finite.
fn seconds<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
    let s = f64::deserialize(d)?;
    Duration::try_from_secs_f64(s).map_err(|_| {
        serde::de::Error::custom(format!(
            "{s} is not a duration in seconds (a non-negative number)"
        ))
    })
}

/// An optional duration written as whole seconds (`rebalance_interval_s = 1800`).
fn whole_seconds<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Duration>, D::Error> {
    Ok(Option::<u64>::deserialize(d)?.map(Duration::from_secs))
}

impl Config {
    /// The operator's dispatcher as the service's simulations model it (`dispatch_model`,
    /// `divert_rebalancing`).
    pub fn dispatch_model(&self) -> DispatchModel {
        DispatchModel {
            dispatcher: self.dispatch_model,
            divert_rebalancing: self.divert_rebalancing,
        }
    }

    /// Makes the relative file paths that `in_file` says came from the config file relative to
    /// its folder `dir` (paths from defaults and `FLEETRL_*` stay relative to the working
    /// directory, as on a command line).
    fn resolve_paths(&mut self, dir: &Path, in_file: impl Fn(&str) -> bool) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        };
        for key in PATH_KEYS {
            if !in_file(key) {
                continue;
            }
            match key {
                "model" => fix(&mut self.model),
                "onnxruntime" => self.onnxruntime.iter_mut().for_each(fix),
                "audit_log" => self.audit_log.iter_mut().for_each(fix),
                "record_log" => self.record_log.iter_mut().for_each(fix),
                "network" => self.network.iter_mut().for_each(fix),
                "models_dir" => self.models_dir.iter_mut().for_each(fix),
                _ => unreachable!("every path key is handled"),
            }
        }
    }

    /// The rebalance interval in effect: the configured one, else an hour (the service resolves
    /// an unset interval to the model's at start, [`crate::service::App::new`]).
    pub fn interval(&self) -> Duration {
        self.rebalance_interval.unwrap_or(Duration::from_secs(3600))
    }

    /// [`Config::interval`] in whole seconds, the unit of the aggregates and the API.
    pub fn interval_s(&self) -> u64 {
        self.interval().as_secs()
    }

    /// The clock intervals follow: the simulated one in shadow mode, else `clock`.
    pub fn effective_clock(&self) -> Clock {
        match self.target() {
            Target::Sim(_) => Clock::Snapshot,
            _ => self.clock,
        }
    }

    pub fn target(&self) -> Target<'_> {
        let d = self.dispatcher.as_str();
        if d.starts_with("http://") || d.starts_with("https://") {
            Target::Http(d)
        } else if let Some(name) = d.strip_prefix("sim:") {
            Target::Sim(name)
        } else if d == "none" {
            Target::None
        } else {
            Target::Invalid
        }
    }

    /// Reads `file` (when given), applies the `FLEETRL_*` variables of `env`, and validates.
    ///
    /// # Errors
    /// An unreadable or invalid file, an unparsable variable, or values out of range.
    pub fn load(file: Option<&Path>, env: impl Fn(&str) -> Option<String>) -> Result<Self, Error> {
        let cfg = Self::read(file, env)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// [`Config::load`] without [`Config::validate`]'s checks of a service about to start (a
    /// token for a public address, ranges): for the tools that read only the file's paths and
    /// clock, such as `fleetrl record`.
    ///
    /// # Errors
    /// An unreadable or invalid file, or an unparsable variable.
    pub fn read(file: Option<&Path>, env: impl Fn(&str) -> Option<String>) -> Result<Self, Error> {
        let mut cfg = match file {
            None => Config::default(),
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
                    path: path.display().to_string(),
                    source,
                })?;
                let parse_err = |e: toml::de::Error| Error::Parse {
                    path: path.display().to_string(),
                    message: e.to_string(),
                };
                let mut cfg: Config = toml::from_str(&text).map_err(parse_err)?;
                let table: toml::Table = toml::from_str(&text).map_err(parse_err)?;
                let dir = path.parent().unwrap_or(Path::new(""));
                cfg.resolve_paths(dir, |key| table.contains_key(key));
                cfg
            }
        };
        for var in ENV_VARS {
            let Some(value) = env(var) else { continue };
            let bad = |message: String| Error::Env {
                var: var.to_string(),
                value: if var == "FLEETRL_TOKEN" {
                    "<redacted>".into()
                } else {
                    value.clone()
                },
                message,
            };
            let num = |v: &str| v.parse::<f64>().map_err(|e| bad(e.to_string()));
            let flag = |v: &str| match v {
                "1" | "true" => Ok(true),
                "0" | "false" => Ok(false),
                _ => Err(bad("expected true or false".into())),
            };
            match var {
                "FLEETRL_LISTEN" => cfg.listen = value.parse().map_err(|e| bad(format!("{e}")))?,
                "FLEETRL_TOKEN" => cfg.token = Some(value.clone()),
                "FLEETRL_MODEL" => cfg.model = PathBuf::from(&value),
                "FLEETRL_ONNXRUNTIME" => cfg.onnxruntime = Some(PathBuf::from(&value)),
                "FLEETRL_DISPATCHER" => cfg.dispatcher = value.clone(),
                "FLEETRL_CLOCK" => {
                    cfg.clock = match value.as_str() {
                        "wall" => Clock::Wall,
                        "snapshot" => Clock::Snapshot,
                        _ => return Err(bad("expected wall or snapshot".into())),
                    }
                }
                "FLEETRL_REBALANCE_INTERVAL_S" => {
                    let s = value.parse().map_err(|e| bad(format!("{e}")))?;
                    cfg.rebalance_interval = Some(Duration::from_secs(s));
                }
                "FLEETRL_UTC_OFFSET_MIN" => {
                    cfg.utc_offset_min = value.parse().map_err(|e| bad(format!("{e}")))?
                }
                "FLEETRL_MAX_FRACTION" => cfg.max_fraction = num(&value)?,
                "FLEETRL_AUDIT_LOG" => cfg.audit_log = Some(PathBuf::from(&value)),
                "FLEETRL_SEED" => cfg.seed = value.parse().map_err(|e| bad(format!("{e}")))?,
                "FLEETRL_ALLOW_TRANSFER" => cfg.allow_transfer = flag(&value)?,
                "FLEETRL_FORECAST" => cfg.forecast = flag(&value)?,
                "FLEETRL_OBJECTIVE" => cfg.objective = value.parse().map_err(bad)?,
                "FLEETRL_BBOX" => {
                    cfg.bbox = Some(LatLonBox::parse(&value).map_err(|e| bad(e.to_string()))?)
                }
                "FLEETRL_NETWORK" => cfg.network = Some(PathBuf::from(&value)),
                "FLEETRL_REBALANCER" => cfg.rebalancer = value.parse().map_err(bad)?,
                "FLEETRL_DISPATCH_MODEL" => {
                    cfg.dispatch_model = dispatcher_named(&value).map_err(bad)?
                }
                "FLEETRL_DIVERT_REBALANCING" => cfg.divert_rebalancing = flag(&value)?,
                "FLEETRL_AUTH" => {
                    cfg.auth = match value.as_str() {
                        "bearer" => Auth::Bearer,
                        "none" => Auth::None,
                        _ => return Err(bad("expected bearer or none".into())),
                    }
                }
                _ => unreachable!("every listed variable is handled"),
            }
        }
        Ok(cfg)
    }

    /// Checks every value (what [`Config::load`] does last).
    ///
    /// # Errors
    /// The first value out of range.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |m: &str| Err(Error::Invalid(m.to_string()));
        if let Some(i) = self.rebalance_interval
            && (i.is_zero() || i.subsec_nanos() != 0 || !(DAY_S as u64).is_multiple_of(i.as_secs()))
        {
            return bad("rebalance_interval_s must divide a day (e.g. 900, 1800, 3600)");
        }
        if !(self.max_fraction.is_finite() && (0.0..=1.0).contains(&self.max_fraction)) {
            return bad("max_fraction must be within 0..=1");
        }
        if !(self.speed_kmh.is_finite() && self.speed_kmh > 0.0) {
            return bad("speed_kmh must be a positive number of km/h");
        }
        for (name, v) in [
            ("delivery_timeout_s", self.delivery_timeout),
            ("late_grace_s", self.late_grace),
            ("retry_initial_s", self.retry_initial),
            ("retry_max_s", self.retry_max),
            ("request_timeout_s", self.request_timeout),
        ] {
            if v.is_zero() {
                return Err(Error::Invalid(format!("{name} must be a positive number")));
            }
        }
        if self.retry_initial > self.retry_max {
            return bad("retry_initial_s must not exceed retry_max_s");
        }
        if self.drain > Duration::from_secs(300) {
            return bad("drain_s must be within 0..=300 seconds");
        }
        if self.header_timeout.is_zero() {
            return bad("header_timeout_s must be a positive number");
        }
        if self.max_connections == 0 {
            return bad("max_connections must be at least 1");
        }
        if self.outbox_capacity == 0 {
            return bad("outbox_capacity must be at least 1");
        }
        if let Target::Sim(name) = self.target()
            && !crate::scenario::ON_A_MAP.contains(&name)
        {
            return Err(Error::Invalid(format!(
                "dispatcher = \"sim:{name}\": shadow mode needs a scenario on a map; available: {}",
                crate::scenario::ON_A_MAP.join(", ")
            )));
        }
        if self.target() == Target::Invalid {
            return bad("dispatcher must be an http:// or https:// URL, sim:<scenario>, or none");
        }
        if let Some(u) = &self.map_tile_url
            && !((u.starts_with("https://") || u.starts_with("http://"))
                && ["{z}", "{x}", "{y}"].iter().all(|k| u.contains(k)))
        {
            return bad("map_tile_url must be an http(s):// URL with {z}, {x} and {y}");
        }
        if !(self.shadow_speed.is_finite() && self.shadow_speed >= 0.0) {
            return bad("shadow_speed must be a non-negative number (0: as fast as possible)");
        }
        if self.token.as_deref() == Some("") {
            return bad("token must not be empty (set auth = \"none\" for an open service)");
        }
        match (self.auth, &self.token) {
            (Auth::None, Some(_)) => {
                return bad("auth = \"none\" and a token are both set: drop one of them");
            }
            (Auth::Bearer, None) if !self.listen.ip().is_loopback() => {
                return Err(Error::Invalid(format!(
                    "no token and listen = {} is not a loopback address: set token \
                     (FLEETRL_TOKEN), listen on 127.0.0.1, or set auth = \"none\" \
                     (FLEETRL_AUTH=none) to serve without authentication on purpose",
                    self.listen
                )));
            }
            _ => {}
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn environment_overrides_the_file_and_bad_values_are_named() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let file = dir.join("c.toml");
        std::fs::write(
            &file,
            "clock = \"snapshot\"\nmax_fraction = 0.5\nseed = 3\n",
        )
        .unwrap();
        let env = |k: &str| (k == "FLEETRL_SEED").then(|| "9".to_string());
        let cfg = Config::load(Some(&file), env).unwrap();
        assert_eq!(
            (cfg.clock, cfg.max_fraction, cfg.seed),
            (Clock::Snapshot, 0.5, 9)
        );

        let env = |k: &str| (k == "FLEETRL_TOKEN").then(|| "s3cret".to_string());
        assert_eq!(
            Config::load(None, env).unwrap().token.as_deref(),
            Some("s3cret")
        );
        let env = |k: &str| (k == "FLEETRL_MAX_FRACTION").then(|| "2".to_string());
        let err = Config::load(None, env).unwrap_err().to_string();
        assert!(err.contains("max_fraction"), "{err}");
        for speed in ["0", "-3", "nan"] {
            std::fs::write(&file, format!("speed_kmh = {speed}\n")).unwrap();
            let err = Config::load(Some(&file), |_| None).unwrap_err().to_string();
            assert!(err.contains("speed_kmh"), "{speed}: {err}");
        }
        std::fs::write(&file, "speed_kmh = 18\n").unwrap();
        assert_eq!(Config::load(Some(&file), |_| None).unwrap().speed_kmh, 18.0);

        // The operator's dispatcher, as auto's replays model it: by name, and a bad name says
        // what it takes.
        std::fs::write(
            &file,
            "dispatch_model = \"batched\"\ndivert_rebalancing = true\n",
        )
        .unwrap();
        let cfg = Config::load(Some(&file), |_| None).unwrap();
        assert_eq!(
            (cfg.dispatch_model, cfg.divert_rebalancing),
            (DispatcherKind::Batched, true)
        );
        std::fs::write(&file, "dispatch_model = \"nearest\"\n").unwrap();
        let err = Config::load(Some(&file), |_| None).unwrap_err().to_string();
        assert!(err.contains("greedy or batched"), "{err}");
        let env = |k: &str| (k == "FLEETRL_DIVERT_REBALANCING").then(|| "yes".to_string());
        let err = Config::load(None, env).unwrap_err().to_string();
        assert!(err.contains("FLEETRL_DIVERT_REBALANCING"), "{err}");
        let env = |k: &str| (k == "FLEETRL_DISPATCH_MODEL").then(|| "batched".to_string());
        assert_eq!(
            Config::load(None, env).unwrap().dispatch_model,
            DispatcherKind::Batched
        );

        // The documented example file is the defaults, key for key.
        let example = concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/fleetrl.toml");
        let shipped = Config::load(Some(Path::new(example)), |_| None).unwrap();
        assert_eq!(format!("{shipped:?}"), format!("{:?}", Config::default()));

        // Paths in the file are relative to its folder; defaults and variables are not.
        std::fs::write(
            &file,
            "model = \"m/p.onnx\"\naudit_log = \"/abs/a.jsonl\"\n",
        )
        .unwrap();
        let cfg = Config::load(Some(&file), |_| None).unwrap();
        assert_eq!(cfg.model, dir.join("m/p.onnx"));
        assert_eq!(cfg.audit_log.as_deref(), Some(Path::new("/abs/a.jsonl")));
        let env = |k: &str| (k == "FLEETRL_MODEL").then(|| "x.onnx".to_string());
        assert_eq!(
            Config::load(Some(&file), env).unwrap().model,
            Path::new("x.onnx")
        );

        // FLEETRL_BBOX sets the area; a bad one names the variable.
        let env = |k: &str| (k == "FLEETRL_BBOX").then(|| "40.70, -74.02, 40.88,-73.91".into());
        assert_eq!(
            Config::load(None, env).unwrap().bbox,
            Some(LatLonBox::new(40.70, -74.02, 40.88, -73.91).unwrap())
        );
        let env = |k: &str| (k == "FLEETRL_BBOX").then(|| "40.7,-74".to_string());
        let err = Config::load(None, env).unwrap_err().to_string();
        assert!(
            err.contains("FLEETRL_BBOX") && err.contains("four numbers"),
            "{err}"
        );

        std::fs::write(&file, "colck = \"wall\"\n").unwrap();
        let err = Config::load(Some(&file), |_| None).unwrap_err().to_string();
        assert!(err.contains("unknown field `colck`"), "{err}");
    }

    #[test]
    fn durations_are_read_in_the_keys_units() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(
            &file,
            "drain_s = 1.5\nrebalance_interval_s = 900\nretry_max_s = 2\nheader_timeout_s = 0.25\n",
        )
        .unwrap();
        let cfg = Config::load(Some(&file), |_| None).unwrap();
        assert_eq!(cfg.drain, Duration::from_millis(1500));
        assert_eq!(cfg.rebalance_interval, Some(Duration::from_secs(900)));
        assert_eq!(cfg.interval_s(), 900);
        assert_eq!(cfg.retry_max, Duration::from_secs(2));
        assert_eq!(cfg.header_timeout, Duration::from_millis(250));
        let env = |k: &str| (k == "FLEETRL_REBALANCE_INTERVAL_S").then(|| "1800".to_string());
        assert_eq!(
            Config::load(None, env).unwrap().interval(),
            Duration::from_secs(1800)
        );
        for (text, says) in [
            ("delivery_timeout_s = -1\n", "not a duration"),
            (
                "request_timeout_s = 0\n",
                "request_timeout_s must be a positive number",
            ),
            ("drain_s = 301\n", "drain_s must be within"),
            (
                "retry_initial_s = 90\n",
                "retry_initial_s must not exceed retry_max_s",
            ),
            ("rebalance_interval_s = 7\n", "must divide a day"),
        ] {
            std::fs::write(&file, text).unwrap();
            let err = Config::load(Some(&file), |_| None).unwrap_err().to_string();
            assert!(err.contains(says), "{text}: {err}");
        }
    }

    #[test]
    fn no_service_is_open_by_accident() {
        let open = |listen: &str, token: Option<&str>, auth: Auth| Config {
            listen: listen.parse().unwrap(),
            token: token.map(String::from),
            auth,
            ..Config::default()
        };
        // No token: loopback only (the service warns at start), unless auth = "none".
        assert!(
            open("127.0.0.1:8080", None, Auth::Bearer)
                .validate()
                .is_ok()
        );
        assert!(open("[::1]:8080", None, Auth::Bearer).validate().is_ok());
        let err = open("0.0.0.0:8080", None, Auth::Bearer)
            .validate()
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("FLEETRL_TOKEN") && err.contains("auth = \"none\""),
            "{err}"
        );
        assert!(
            open("0.0.0.0:8080", Some("t"), Auth::Bearer)
                .validate()
                .is_ok()
        );
        assert!(open("0.0.0.0:8080", None, Auth::None).validate().is_ok());
        let err = open("0.0.0.0:8080", Some("t"), Auth::None)
            .validate()
            .unwrap_err()
            .to_string();
        assert!(err.contains("both set"), "{err}");
    }
}
