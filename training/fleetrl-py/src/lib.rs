//! `fleetrl_sim`: the fleetrl simulator for Python, the engine of the Gymnasium env in
//! `training/fleetrl_env.py`. Thin by design: everything it does is a call into the `fleetrl`
//! crate ([`fleetrl::policy::Episode`]), so training and `fleetrl eval` run the same code.

use fleetrl::eval::ScenarioSource;
use fleetrl::metrics::Objective;
use fleetrl::policy::{self, Episode, EpisodeSpec};
use fleetrl::scenario;
use fleetrl::sim::Config;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use rand::SeedableRng;
use std::path::PathBuf;

/// A scenario and the settings of its episodes; `reset(seed)` starts a day, `step(action)`
/// advances one rebalance interval.
#[pyclass(unsendable)]
struct Sim {
    source: Box<dyn ScenarioSource>,
    spec: EpisodeSpec,
    episode: Option<Episode>,
    nx: usize,
    ny: usize,
    bbox: (f64, f64, f64, f64),
    bbox_latlon: Option<(f64, f64, f64, f64)>,
    scenario: String,
    notes: Vec<String>,
}

#[pymethods]
impl Sim {
    /// `scenario`: one of `fleetrl_sim.SCENARIOS`. `trips` / `vehicles`: per day (default: the
    /// scenario's). `cost_lambda`: weight of empty km in the reward.
    #[new]
    #[pyo3(signature = (scenario, trips=None, vehicles=None, cost_lambda=0.0, data_dir=None, rebalance_interval_min=60, max_wait_min=30, objective="pickup", network=None, trips_file=None, no_forecast_share=0.0, skip_quiet=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        scenario: &str,
        trips: Option<usize>,
        vehicles: Option<usize>,
        cost_lambda: f64,
        data_dir: Option<PathBuf>,
        rebalance_interval_min: u32,
        max_wait_min: u32,
        objective: &str,
        network: Option<PathBuf>,
        trips_file: Option<PathBuf>,
        no_forecast_share: f64,
        skip_quiet: bool,
    ) -> PyResult<Self> {
        if !(0.0..=1.0).contains(&no_forecast_share) {
            return Err(PyValueError::new_err(
                "no_forecast_share must be between 0 and 1",
            ));
        }
        let objective: Objective = objective.parse().map_err(PyValueError::new_err)?;
        if !(cost_lambda.is_finite() && cost_lambda >= 0.0) {
            return Err(PyValueError::new_err(
                "cost_lambda must be a non-negative number",
            ));
        }
        let dir = data_dir.unwrap_or_else(scenario::default_data_dir);
        let loaded = match (scenario, &network, &trips_file) {
            ("files", Some(net), Some(day)) => scenario::files(net, day, &[], 5, 5, 1_500),
            ("files", _, _) => {
                return Err(PyValueError::new_err(
                    "scenario \"files\" needs network= (OSMnx node-link JSON) and trips_file= \
                     (a HIVE-style request CSV)",
                ));
            }
            (_, None, None) => scenario::load(scenario, &dir, scenario::Options::default()),
            _ => {
                return Err(PyValueError::new_err(
                    "network= and trips_file= are for scenario \"files\" only",
                ));
            }
        }
        .map_err(|e| PyValueError::new_err(fleetrl::error_chain(&e)))?;
        let trips = trips.unwrap_or(loaded.default_trips);
        let vehicles = vehicles.unwrap_or(loaded.default_vehicles);
        if trips == 0 || vehicles == 0 {
            return Err(PyValueError::new_err(
                "trips and vehicles must be at least 1",
            ));
        }
        if rebalance_interval_min == 0 {
            return Err(PyValueError::new_err(
                "rebalance_interval_min must be at least 1",
            ));
        }
        let probe = loaded.source.day(1, 0);
        let grid = probe.grid;
        let b = grid.bbox();
        let bbox_latlon = probe.network.projection().map(|p| {
            let (lo, hi) = (p.unproject(b.min), p.unproject(b.max));
            (lo.lat, lo.lon, hi.lat, hi.lon)
        });
        let spec = EpisodeSpec {
            trips,
            sim: Config {
                vehicles,
                rebalance_interval_min,
                max_wait_min,
                ..Config::default()
            },
            objective,
            lambda: cost_lambda,
            no_forecast_share,
            skip_quiet,
        };
        Ok(Self {
            source: loaded.source,
            spec,
            episode: None,
            nx: grid.nx(),
            ny: grid.ny(),
            bbox: (b.min.x, b.min.y, b.max.x, b.max.y),
            bbox_latlon,
            scenario: scenario.to_string(),
            notes: loaded.notes,
        })
    }

    /// Starts the day of `seed` (its demand sample and initial fleet); returns the first
    /// observation.
    fn reset(&mut self, seed: u64) -> PyResult<Vec<f32>> {
        let ep = Episode::start(self.source.as_ref(), &self.spec, seed)
            .map_err(|e| PyRuntimeError::new_err(fleetrl::error_chain(&e)))?;
        let obs = ep.obs().to_vec();
        self.episode = Some(ep);
        Ok(obs)
    }

    /// Applies `action` (`action_len` floats) and runs one interval. Returns
    /// `(obs, reward, done, info)` with info keys `wait_cost`, `empty_km`, `issued`.
    fn step(&mut self, action: Vec<f32>) -> PyResult<(Vec<f32>, f64, bool, Info)> {
        self.step_policy(&action).map(outcome)
    }

    /// Runs a baseline rebalancer (`nr`, `plus-one`) for one step instead of the policy.
    fn step_baseline(&mut self, name: &str) -> PyResult<(Vec<f32>, f64, bool, Info)> {
        use fleetrl::rebalance::{NoRebalance, PlusOne, Rebalancer};
        let mut reb: Box<dyn Rebalancer> = match name {
            "nr" => Box::new(NoRebalance),
            "plus-one" => Box::new(PlusOne),
            other => {
                return Err(PyValueError::new_err(format!(
                    "step_baseline knows nr and plus-one, not {other:?}"
                )));
            }
        };
        let ep = self.running()?;
        let mut rng = fleetrl::rng::SimRng::seed_from_u64(0);
        let action = reb.decide(ep.observation(), &mut rng);
        ep.step_with(action)
            .map(outcome)
            .map_err(|e| PyRuntimeError::new_err(fleetrl::error_chain(&e)))
    }

    /// Whether the current day's observations carry a forecast (see `no_forecast_share`).
    #[getter]
    fn has_forecast(&self) -> bool {
        self.episode.as_ref().is_some_and(Episode::has_forecast)
    }

    /// The day's KPIs so far as JSON (`fleetrl eval`'s per-run report).
    fn report_json(&self) -> PyResult<String> {
        let ep = self
            .episode
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("call reset() first"))?;
        serde_json::to_string(&ep.report()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    #[getter]
    fn obs_len(&self) -> usize {
        policy::obs_len(self.nx * self.ny)
    }

    #[getter]
    fn action_len(&self) -> usize {
        policy::action_len(self.nx * self.ny)
    }

    /// What loading the scenario reported (`fleetrl eval` prints the same): for `files`, each
    /// file's rows accepted and rejected by reason, and the first bad rows.
    #[getter]
    fn notes(&self) -> Vec<String> {
        self.notes.clone()
    }

    /// `(nx, ny)`.
    #[getter]
    fn grid_shape(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// The grid's box in the scenario's local plane, metres: `(min_x, min_y, max_x, max_y)`.
    #[getter]
    fn bbox(&self) -> (f64, f64, f64, f64) {
        self.bbox
    }

    /// The grid's box in WGS84: `(min_lat, min_lon, max_lat, max_lon)`, or `None` for a network
    /// made in metres (the synthetic city).
    #[getter]
    fn bbox_latlon(&self) -> Option<(f64, f64, f64, f64)> {
        self.bbox_latlon
    }

    #[getter]
    fn scenario(&self) -> &str {
        &self.scenario
    }

    /// Trips of the current day (`worlds` draws each day's), else of the settings.
    #[getter]
    fn trips(&self) -> usize {
        self.episode
            .as_ref()
            .map_or(self.spec.trips, Episode::trips)
    }

    /// Vehicles of the current day (`worlds` draws each day's), else of the settings.
    #[getter]
    fn vehicles(&self) -> usize {
        self.episode
            .as_ref()
            .map_or(self.spec.sim.vehicles, Episode::fleet)
    }

    /// Steps per day.
    #[getter]
    fn steps_per_day(&self) -> u32 {
        self.spec
            .sim
            .horizon_min
            .div_ceil(self.spec.sim.rebalance_interval_min)
    }
}

impl Sim {
    /// The episode between reset() and its last step.
    /// One interval with the policy's `action` (`step` and `step_many`).
    fn step_policy(&mut self, action: &[f32]) -> PyResult<policy::Step> {
        let expected = self.action_len();
        let ep = self.running()?;
        if action.len() != expected {
            return Err(PyValueError::new_err(format!(
                "action has {} entries; this grid needs {expected}",
                action.len()
            )));
        }
        ep.step(action)
            .map_err(|e| PyRuntimeError::new_err(fleetrl::error_chain(&e)))
    }

    fn running(&mut self) -> PyResult<&mut Episode> {
        let ep = self
            .episode
            .as_mut()
            .ok_or_else(|| PyRuntimeError::new_err("call reset() before step()"))?;
        if ep.is_done() {
            return Err(PyRuntimeError::new_err("the day is over; call reset()"));
        }
        Ok(ep)
    }
}

/// Steps each of `sims` one interval, with its row of `actions` (native-endian f32 bytes,
/// `len(sims)` rows of `action_len`, row-major): the vectorized env's one call a step, so
/// Python touches a step's days once instead of once a day. Returns the next observations as
/// f32 bytes (`len(sims)` rows of `obs_len`), and per sim its reward and whether its day is over.
#[pyfunction]
fn step_many<'py>(
    py: Python<'py>,
    mut sims: Vec<PyRefMut<'_, Sim>>,
    actions: &[u8],
) -> PyResult<(Bound<'py, PyBytes>, Vec<f64>, Vec<bool>)> {
    let Some(first) = sims.first() else {
        return Ok((PyBytes::new(py, &[]), Vec::new(), Vec::new()));
    };
    let (act_len, obs_len) = (first.action_len(), first.obs_len());
    if sims.iter().any(|s| s.action_len() != act_len) {
        return Err(PyValueError::new_err(
            "step_many needs sims of one grid shape",
        ));
    }
    let row_bytes = act_len * size_of::<f32>();
    if actions.len() != sims.len() * row_bytes {
        return Err(PyValueError::new_err(format!(
            "actions have {} bytes; {} sims of {act_len} f32 need {}",
            actions.len(),
            sims.len(),
            sims.len() * row_bytes
        )));
    }
    let mut obs = Vec::with_capacity(sims.len() * obs_len * size_of::<f32>());
    let mut rewards = Vec::with_capacity(sims.len());
    let mut dones = Vec::with_capacity(sims.len());
    let mut action = vec![0.0f32; act_len];
    for (sim, row) in sims.iter_mut().zip(actions.chunks_exact(row_bytes)) {
        for (a, b) in action.iter_mut().zip(row.chunks_exact(size_of::<f32>())) {
            *a = f32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
        }
        let step = sim.step_policy(&action)?;
        obs.extend(step.obs.iter().flat_map(|x| x.to_ne_bytes()));
        rewards.push(step.reward);
        dones.push(step.done);
    }
    Ok((PyBytes::new(py, &obs), rewards, dones))
}

fn outcome(s: policy::Step) -> (Vec<f32>, f64, bool, Info) {
    let info = Info {
        wait_cost: s.wait_cost,
        empty_km: s.empty_km,
        issued: s.issued,
    };
    (s.obs, s.reward, s.done, info)
}

#[derive(IntoPyObject)]
struct Info {
    wait_cost: f64,
    empty_km: f64,
    issued: usize,
}

#[pymodule]
fn fleetrl_sim(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_function(wrap_pyfunction!(step_many, m)?)?;
    let mut names = scenario::NAMES.to_vec();
    names.push("files");
    m.add("SCENARIOS", names)?;
    m.add("LAYOUT_VERSION", policy::LAYOUT_VERSION)?;
    m.add("LAYOUT_GRIDS", policy::Layout::CURRENT.grids())?;
    m.add("LAYOUT_SCALARS", policy::Layout::CURRENT.scalars())?;
    m.add("LAYOUT_HEADS", policy::Layout::CURRENT.heads())?;
    m.add("OBS_CLIP", policy::OBS_CLIP)?;
    m.add("ACTION_TEMPERATURE", policy::ACTION_TEMPERATURE)?;
    m.add("FORECAST_WEIGHT", policy::FORECAST_WEIGHT)?;
    m.add("PRIOR_EVIDENCE", policy::PRIOR_EVIDENCE)?;
    m.add("COUNT_RANGE", policy::COUNT_RANGE)?;
    Ok(())
}
