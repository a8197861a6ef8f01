//! The learned policy as an ONNX model run by ONNX Runtime (`ort`, loaded at run time from
//! `libonnxruntime.so`), and [`LearnedRebalancer`], the policy as a [`Rebalancer`].
//!
//! The model file carries `fleetrl.*` metadata properties written by `training/train.py`;
//! [`OnnxPolicy::load`] refuses a file whose layout (observation and action encoding) differs
//! from this build's, and [`OnnxPolicy::check_grid`] one made for another grid.

use super::{LAYOUT_VERSION, Layout};
use crate::geom::{BBox, LatLonBox};
use crate::rebalance::Forecast;
use crate::rebalance::{Observation, RebalanceAction, Rebalancer};
use crate::rng::SimRng;
use ort::session::Session;
use ort::value::TensorRef;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

pub use super::runtime::DYLIB_ENV;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("ONNX Runtime was not found: {}", super::runtime::how_to_get())]
    RuntimeNotConfigured,
    #[error("the ONNX Runtime library {path} does not exist")]
    RuntimeMissing { path: String },
    #[error("loading ONNX Runtime from {path}: {message}")]
    RuntimeLoad { path: String, message: String },
    #[error("{path}: not a usable ONNX model: {message}")]
    Model { path: String, message: String },
    #[error("{path}: metadata {key}: {message}")]
    Metadata {
        path: String,
        key: String,
        message: String,
    },
    #[error("{path} does not fit: {message}")]
    Incompatible { path: String, message: String },
    #[error("policy inference failed: {0}")]
    Inference(String),
}

/// What the model's metadata says about it (the `fleetrl.*` properties).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelInfo {
    pub path: String,
    pub layout: String,
    pub nx: usize,
    pub ny: usize,
    /// The training grid's box in its scenario's plane, metres: min x, min y, max x, max y.
    pub bbox_m: [f64; 4],
    /// The same box in WGS84 (min lat, min lon, max lat, max lon), when the scenario had one.
    pub bbox_latlon: Option<LatLonBox>,
    pub scenario: String,
    pub trips: String,
    pub vehicles: String,
    pub seed: String,
    pub code_version: String,
    /// What names this model in advice, metrics and logs: the file's name and the first 12 hex
    /// digits of its SHA-256 (`policy.onnx@3f9a0c1d2e4b`), so two different files never share
    /// a name and a copy keeps it.
    pub model_id: String,
    /// The rebalance interval the policy is meant to run at (`fleetrl.rebalance_interval_min`:
    /// the training interval, or the one `training/set_interval.py` set after evaluating it
    /// there); `None` for models exported before it was recorded (they ran at 60).
    pub rebalance_interval_min: Option<u32>,
    /// The wait it was trained to minimise (`fleetrl.objective`: `pickup` or `assignment`).
    pub objective: Option<String>,
    /// Every `fleetrl.*` property, verbatim.
    pub properties: BTreeMap<String, String>,
}

/// A loaded policy. `act` is safe to call from many threads (one session behind a mutex:
/// inference is ~10 µs, far below any contention that matters here).
pub struct OnnxPolicy {
    session: Mutex<Session>,
    info: ModelInfo,
    layout: Layout,
}

/// The process's ONNX Runtime: the library path and environment, or why loading failed.
impl std::fmt::Debug for OnnxPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxPolicy")
            .field("info", &self.info)
            .finish()
    }
}

static RUNTIME: OnceLock<Result<(PathBuf, ort::environment::Environment), String>> =
    OnceLock::new();

/// Loads ONNX Runtime once per process from `explicit`, else `$ORT_DYLIB_PATH`, else the copy
/// `scripts/setup-ort` keeps under `~/.cache/fleetrl` ([`super::runtime::locate`]).
///
/// # Errors
/// No path configured, a path that does not exist, or a library ort cannot use (too old).
pub fn init_runtime(explicit: Option<&Path>) -> Result<PathBuf, Error> {
    runtime(explicit).map(|(p, _)| p.clone())
}

fn runtime(
    explicit: Option<&Path>,
) -> Result<&'static (PathBuf, ort::environment::Environment), Error> {
    let Some(path) = super::runtime::locate(explicit) else {
        return Err(Error::RuntimeNotConfigured);
    };
    if !path.exists() {
        return Err(Error::RuntimeMissing {
            path: path.display().to_string(),
        });
    }
    let loaded = RUNTIME.get_or_init(|| {
        let builder = ort::init_from(&path).map_err(|e| e.to_string())?;
        let env = builder
            .with_name("fleetrl")
            .build()
            .map_err(|e| e.to_string())?;
        Ok((path.clone(), env))
    });
    match loaded {
        Ok(rt) => Ok(rt),
        Err(message) => Err(Error::RuntimeLoad {
            path: path.display().to_string(),
            message: message.clone(),
        }),
    }
}

impl OnnxPolicy {
    /// Loads `model` with the runtime from [`init_runtime`]`(runtime)` and checks its metadata.
    ///
    /// # Errors
    /// The runtime errors of [`init_runtime`]; a file that is not an ONNX model with one `obs`
    /// input and one `action` output; missing or malformed `fleetrl.*` metadata; a layout other
    /// than [`LAYOUT_VERSION`]; a model whose output does not fit its grid.
    pub fn load(model: &Path, runtime: Option<&Path>) -> Result<Self, Error> {
        let (_, env) = self::runtime(runtime)?;
        let path = model.display().to_string();
        if !model.is_file() {
            return Err(Error::Model {
                path,
                message: "no such file".into(),
            });
        }
        let model_err = |e: ort::Error| Error::Model {
            path: path.clone(),
            message: e.to_string(),
        };
        // Read once: the session is built from these bytes, and the model id is their hash.
        let bytes = std::fs::read(model).map_err(|e| Error::Model {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let builder = Session::builder(env).map_err(model_err)?;
        let session = builder
            .with_intra_threads(1)
            .map_err(|e| model_err(e.into()))?
            .commit_from_memory(&bytes)
            .map_err(model_err)?;
        let io = (
            session
                .inputs()
                .iter()
                .map(|i| i.name().to_string())
                .collect::<Vec<_>>(),
            session
                .outputs()
                .iter()
                .map(|o| o.name().to_string())
                .collect::<Vec<_>>(),
        );
        if io.0 != ["obs"] || io.1 != ["action"] {
            return Err(Error::Model {
                path,
                message: format!(
                    "expected one input `obs` and one output `action`, found inputs {:?} and outputs {:?}",
                    io.0, io.1
                ),
            });
        }
        let properties = {
            let meta = session.metadata().map_err(model_err)?;
            let keys = meta.custom_keys().map_err(model_err)?;
            keys.into_iter()
                .filter(|k| k.starts_with("fleetrl."))
                .filter_map(|k| meta.custom(&k).map(|v| (k, v)))
                .collect::<BTreeMap<_, _>>()
        };
        let (mut info, layout) = parse_info(&path, properties)?;
        info.model_id = model_id(model, &bytes);
        let policy = Self {
            session: Mutex::new(session),
            info,
            layout,
        };
        // One inference on zeros proves the input and output fit the grid and the layout.
        let cells = policy.info.nx * policy.info.ny;
        let out =
            policy
                .act(&vec![0.0; layout.obs_len(cells)])
                .map_err(|e| Error::Incompatible {
                    path: policy.info.path.clone(),
                    message: format!(
                        "it does not take the {} floats of layout {} on a {}x{} grid: {e}",
                        layout.obs_len(cells),
                        layout.name(),
                        policy.info.nx,
                        policy.info.ny
                    ),
                })?;
        if out.len() != layout.action_len(cells) {
            return Err(Error::Incompatible {
                path: policy.info.path.clone(),
                message: format!(
                    "its action has {} entries; a {}x{} grid needs {}",
                    out.len(),
                    policy.info.nx,
                    policy.info.ny,
                    layout.action_len(cells)
                ),
            });
        }
        Ok(policy)
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The observation and action layout the model was built for.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// Checks the model against a grid of `nx x ny` cells (a model trained on another box of
    /// the same shape is served: transfer; [`trained_on_latlon`](Self::trained_on_latlon) says
    /// whether it is that).
    ///
    /// # Errors
    /// [`Error::Incompatible`] naming what differs.
    pub fn check_grid(&self, nx: usize, ny: usize) -> Result<(), Error> {
        if (nx, ny) != (self.info.nx, self.info.ny) {
            return Err(Error::Incompatible {
                path: self.info.path.clone(),
                message: format!(
                    "the model was trained on a {}x{} grid, this grid is {nx}x{ny}",
                    self.info.nx, self.info.ny
                ),
            });
        }
        Ok(())
    }

    /// Whether the model's training box is `bbox` (to
    /// 1e-4 degrees, ~10 m); `false` for a model without a WGS84 box.
    pub fn trained_on_latlon(&self, bbox: LatLonBox) -> bool {
        self.info
            .bbox_latlon
            .is_some_and(|b| b.approx_eq(&bbox, 1e-4))
    }

    /// Whether the model's training box is `bbox` (metres, to within a metre).
    pub fn trained_on_box(&self, bbox: BBox) -> bool {
        let b = [bbox.min.x, bbox.min.y, bbox.max.x, bbox.max.y];
        b.iter()
            .zip(self.info.bbox_m)
            .all(|(a, m)| (a - m).abs() < 1.0)
    }

    /// The deterministic action for one observation vector ([`Layout::encode`]).
    ///
    /// # Errors
    /// [`Error::Inference`] when ONNX Runtime fails or returns a non-finite action.
    pub fn act(&self, obs: &[f32]) -> Result<Vec<f32>, Error> {
        let inf = |e: ort::Error| Error::Inference(e.to_string());
        let input = TensorRef::from_array_view(([1usize, obs.len()], obs)).map_err(inf)?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session.run(ort::inputs!["obs" => input]).map_err(inf)?;
        let (_, action) = outputs["action"].try_extract_tensor::<f32>().map_err(inf)?;
        if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
            return Err(Error::Inference(format!("the model returned {bad}")));
        }
        Ok(action.to_vec())
    }

    /// The rebalancing decision for an observation in the model's layout: [`Layout::encode`],
    /// [`act`](Self::act), [`Layout::decode`].
    ///
    /// # Errors
    /// As [`act`](Self::act).
    pub fn decide(&self, obs: &Observation) -> Result<crate::grid::CountGrid, Error> {
        let action = self.act(&self.layout.encode(obs))?;
        Ok(self.layout.decode(&action, obs))
    }
}

fn parse_info(path: &str, props: BTreeMap<String, String>) -> Result<(ModelInfo, Layout), Error> {
    let get = |key: &str| -> Result<String, Error> {
        props.get(key).cloned().ok_or_else(|| Error::Metadata {
            path: path.to_string(),
            key: key.to_string(),
            message: "missing (was the file exported by training/train.py?)".into(),
        })
    };
    let bad = |key: &str, message: String| Error::Metadata {
        path: path.to_string(),
        key: key.to_string(),
        message,
    };
    let layout = get("fleetrl.layout")?;
    let Some(kind) = Layout::parse(&layout) else {
        let known: Vec<_> = Layout::ALL
            .iter()
            .map(|l| format!("{:?}", l.name()))
            .collect();
        return Err(bad(
            "fleetrl.layout",
            format!(
                "{layout:?}; this build reads {} (the observation or action's meaning changed: \
                 export the model again with this version's training/train.py (layout \
                 {LAYOUT_VERSION:?}), or use the models/policy.onnx shipped with it)",
                known.join(" and ")
            ),
        ));
    };
    for (key, want) in [
        ("fleetrl.obs_clip", super::OBS_CLIP),
        ("fleetrl.action_temperature", super::ACTION_TEMPERATURE),
    ] {
        let v: f32 = get(key)?
            .parse()
            .map_err(|_| bad(key, "not a number".into()))?;
        if v != want {
            return Err(bad(key, format!("{v}; this build uses {want}")));
        }
    }
    // The decoder's prior constants, where the file names them (older exports do not) and its
    // layout reads them.
    for (key, want, read) in [
        ("fleetrl.forecast_weight", super::FORECAST_WEIGHT, true),
        ("fleetrl.count_range", super::COUNT_RANGE, true),
        (
            "fleetrl.prior_evidence",
            super::PRIOR_EVIDENCE,
            kind >= Layout::V7,
        ),
    ] {
        if let (true, Some(v)) = (read, props.get(key)) {
            let v: f64 = v.parse().map_err(|_| bad(key, "not a number".into()))?;
            if v != want {
                return Err(bad(key, format!("{v}; this build decodes with {want}")));
            }
        }
    }
    let grid = get("fleetrl.grid")?;
    let (nx, ny) = grid
        .split_once('x')
        .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
        .filter(|&(a, b): &(usize, usize)| a > 0 && b > 0)
        .ok_or_else(|| bad("fleetrl.grid", format!("{grid:?} is not NXxNY")))?;
    let four = |key: &str, s: &str| -> Result<[f64; 4], Error> {
        let v: Vec<f64> = s
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad(key, format!("{s:?} is not four numbers")))?;
        <[f64; 4]>::try_from(v).map_err(|_| bad(key, format!("{s:?} is not four numbers")))
    };
    let bbox_m = four("fleetrl.bbox_m", &get("fleetrl.bbox_m")?)?;
    let bbox_latlon = match props.get("fleetrl.bbox_latlon").map(String::as_str) {
        None | Some("") => None,
        Some(s) => {
            Some(LatLonBox::parse(s).map_err(|e| bad("fleetrl.bbox_latlon", e.to_string()))?)
        }
    };
    let opt = |key: &str| props.get(key).cloned().unwrap_or_default();
    let rebalance_interval_min = match props.get("fleetrl.rebalance_interval_min") {
        None => None,
        Some(s) => Some(
            s.parse::<u32>()
                .ok()
                .filter(|&m| m > 0 && 1440 % m == 0)
                .ok_or_else(|| {
                    bad(
                        "fleetrl.rebalance_interval_min",
                        format!("{s:?} is not a number of minutes that divides a day"),
                    )
                })?,
        ),
    };
    let info = ModelInfo {
        path: path.to_string(),
        layout,
        nx,
        ny,
        bbox_m,
        bbox_latlon,
        scenario: get("fleetrl.scenario")?,
        trips: opt("fleetrl.trips"),
        vehicles: opt("fleetrl.vehicles"),
        seed: opt("fleetrl.seed"),
        code_version: opt("fleetrl.code_version"),
        model_id: String::new(),
        rebalance_interval_min,
        objective: props.get("fleetrl.objective").cloned(),
        properties: props,
    };
    Ok((info, kind))
}

/// `NAME@HASH`: the file's name and the first 12 hex digits of the SHA-256 of its bytes.
pub fn model_id(path: &Path, bytes: &[u8]) -> String {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(bytes);
    let hex: String = digest[..6].iter().map(|b| format!("{b:02x}")).collect();
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!("{name}@{hex}")
}

/// RL: the ONNX policy as a rebalancer. An inference failure (which [`OnnxPolicy::load`]'s
/// check makes unlikely) issues no requests for that step and is counted in
/// [`failures`](Self::failures).
#[derive(Clone)]
pub struct LearnedRebalancer {
    policy: Arc<OnnxPolicy>,
    forecast: Option<Forecast>,
    /// The day's last requests, the forecast where there is no recording.
    recent: crate::rebalance::RecentRequests,
    failures: u64,
    last_error: Option<String>,
}

impl LearnedRebalancer {
    pub fn new(policy: Arc<OnnxPolicy>) -> Self {
        Self {
            policy,
            forecast: None,
            recent: Default::default(),
            failures: 0,
            last_error: None,
        }
    }

    /// Shows the policy `forecast` for each step whose observation has none (eval: the same
    /// forecast t-SAR replays).
    pub fn with_forecast(mut self, forecast: Forecast) -> Self {
        self.forecast = Some(forecast);
        self
    }

    pub fn failures(&self) -> u64 {
        self.failures
    }

    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }
}

impl Rebalancer for LearnedRebalancer {
    fn name(&self) -> &str {
        "rl"
    }

    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        let filled = self.recent.fill_after(self.forecast.as_ref(), obs.clone());
        match self.policy.decide(&filled) {
            Ok(counts) => RebalanceAction::Cells(counts),
            Err(e) => {
                self.failures += 1;
                self.last_error = Some(e.to_string());
                RebalanceAction::None
            }
        }
    }

    fn failure(&self) -> Option<String> {
        (self.failures > 0).then(|| {
            format!(
                "{} of its decisions failed, each asking for nothing; the last: {}",
                self.failures,
                self.last_error.as_deref().unwrap_or("")
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn props(layout: &str, extra: &[(&str, &str)]) -> BTreeMap<String, String> {
        let mut p: BTreeMap<String, String> = [
            ("fleetrl.layout", layout),
            ("fleetrl.obs_clip", "10"),
            ("fleetrl.action_temperature", "3"),
            ("fleetrl.grid", "5x5"),
            ("fleetrl.bbox_m", "0,0,1000,1000"),
            ("fleetrl.scenario", "chicago-loop"),
        ]
        .into_iter()
        .chain(extra.iter().copied())
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        p.retain(|_, v| !v.is_empty());
        p
    }

    #[test]
    fn a_file_decoded_with_other_prior_constants_is_refused() {
        let v7 = Layout::V7.name();
        assert!(
            parse_info("m.onnx", props(v7, &[])).is_ok(),
            "older exports name neither"
        );
        let same = [
            ("fleetrl.prior_evidence", "30.0"),
            ("fleetrl.forecast_weight", "0.3"),
            ("fleetrl.count_range", "4"),
        ];
        assert!(parse_info("m.onnx", props(v7, &same)).is_ok());
        let err = parse_info("m.onnx", props(v7, &[("fleetrl.prior_evidence", "10")]))
            .expect_err("another evidence constant");
        assert!(err.to_string().contains("fleetrl.prior_evidence"), "{err}");
        // A v6 file's prior does not read it.
        let v6 = Layout::V6.name();
        assert!(parse_info("m.onnx", props(v6, &[("fleetrl.prior_evidence", "10")])).is_ok());
        let err = parse_info("m.onnx", props(v6, &[("fleetrl.forecast_weight", "0.5")]))
            .expect_err("another forecast weight");
        assert!(err.to_string().contains("fleetrl.forecast_weight"), "{err}");
        // The count's range is every layout's.
        let err = parse_info("m.onnx", props(v6, &[("fleetrl.count_range", "8")]))
            .expect_err("another count range");
        assert!(err.to_string().contains("fleetrl.count_range"), "{err}");
    }
}
