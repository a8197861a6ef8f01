//! Min-cost-flow rebalancing (MATSim DRT's "min-cost flow to demand targets", AMoDeus' LP
//! rebalancer at a fixed interval).
//!
//! At each rebalance step every cell gets a target of idle vehicles: the demand forecast for the
//! next interval. Cells with more free vehicles than their target have a surplus, cells with
//! fewer a deficit; the flow of vehicles from surpluses to deficits that covers as much deficit
//! as the surplus allows, at minimum total travel time between the cells (shortest paths on the
//! road network, between each cell's representative node, at the hour of the step), is solved as
//! a transportation LP (good_lp with the pure-Rust microlp simplex; the constraint matrix is
//! totally unimodular, so the optimum is integral). The flows become rebalancing requests in the
//! destination cells; the operator's dispatcher then sends its nearest free vehicles, which are
//! the surplus ones when the forecast is right.
//!
//! Two forecasts: `mcf-oracle` uses the realized next interval (like SAR*); `mcf` uses SAR*'s
//! matrices recorded on another day, rescaled (like t-SAR).

use super::{Observation, RebalanceAction, Rebalancer, sar_star_matrices};
use crate::demand::Scenario;
use crate::grid::{CellId, CountGrid, Snapper};
use crate::rng::SimRng;
use good_lp::{Expression, ProblemVariables, Solution, SolverModel, Variable, microlp, variable};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Error {
    #[error("transport problem has {got} costs for {cells} cells")]
    Shape { cells: usize, got: usize },
    #[error("the LP solver failed: {0}")]
    Solver(String),
}

/// Solves the transportation problem: move `min(sum surplus, sum deficit)` units from cells
/// with `surplus` to cells with `deficit` at minimum `sum cost[i * n + j] * x_ij`. Returns the
/// flow `x` as `(from, to, units)` with units > 0, in (from, to) order.
///
/// # Errors
/// [`Error::Shape`] when `cost` is not n x n, [`Error::Solver`] if the solver fails.
pub fn transport(
    surplus: &[u32],
    deficit: &[u32],
    cost: &[f64],
) -> Result<Vec<(usize, usize, u32)>, Error> {
    let n = surplus.len();
    if deficit.len() != n || cost.len() != n * n {
        return Err(Error::Shape {
            cells: n,
            got: cost.len(),
        });
    }
    let sources: Vec<usize> = (0..n).filter(|&i| surplus[i] > 0).collect();
    let sinks: Vec<usize> = (0..n).filter(|&j| deficit[j] > 0).collect();
    let total = surplus
        .iter()
        .map(|&s| s as u64)
        .sum::<u64>()
        .min(deficit.iter().map(|&d| d as u64).sum());
    if total == 0 {
        return Ok(Vec::new());
    }
    let mut vars = ProblemVariables::new();
    let mut x: Vec<(usize, usize, Variable)> = Vec::with_capacity(sources.len() * sinks.len());
    for &i in &sources {
        for &j in &sinks {
            x.push((i, j, vars.add(variable().min(0.0))));
        }
    }
    let objective: Expression = x.iter().map(|&(i, j, v)| cost[i * n + j] * v).sum();
    let mut model = vars.minimise(objective).using(microlp);
    for &i in &sources {
        let out: Expression = x.iter().filter(|e| e.0 == i).map(|e| e.2).sum();
        model = model.with(out.leq(surplus[i] as f64));
    }
    for &j in &sinks {
        let inflow: Expression = x.iter().filter(|e| e.1 == j).map(|e| e.2).sum();
        model = model.with(inflow.leq(deficit[j] as f64));
    }
    let all: Expression = x.iter().map(|e| e.2).sum();
    model = model.with(all.eq(total as f64));
    let solution = model.solve().map_err(|e| Error::Solver(e.to_string()))?;
    Ok(x.iter()
        .filter_map(|&(i, j, v)| {
            let units = solution.value(v).round();
            (units >= 1.0).then_some((i, j, units as u32))
        })
        .collect())
}

/// Straight-line distances between every pair of cells' centres, `cost[i * cells + j]`, from
/// `centre(c)`: the transport cost where no road network's travel times are at hand (the
/// service's `mcf`, layout v6's flow).
pub fn centre_distances(cells: usize, centre: impl Fn(usize) -> (f64, f64)) -> Vec<f64> {
    let centres: Vec<(f64, f64)> = (0..cells).map(centre).collect();
    let mut cost = vec![0.0; cells * cells];
    for (i, a) in centres.iter().enumerate() {
        for (j, b) in centres.iter().enumerate() {
            cost[i * cells + j] = (a.0 - b.0).hypot(a.1 - b.1);
        }
    }
    cost
}

/// The min-cost-flow rebalancer.
pub struct MinCostFlow {
    name: &'static str,
    /// Forecast per rebalance step, per cell.
    forecast: Vec<CountGrid>,
    scale: f64,
    interval_min: u32,
    /// Travel seconds between cell representatives, per hour: `cost[hour][i * n + j]`.
    cost: Vec<Vec<f64>>,
}

impl MinCostFlow {
    /// `mcf-oracle`: targets from the realized next interval of `day`.
    pub fn oracle(day: &Scenario, rebalance_interval_min: u32) -> Self {
        let forecast =
            sar_star_matrices(&day.grid, &day.network, day.trips(), rebalance_interval_min);
        Self::new("mcf-oracle", day, forecast, 1.0, rebalance_interval_min)
    }

    /// `mcf`: targets from SAR*'s matrices on `training`, scaled to `day`'s trip count.
    pub fn forecast_from(training: &Scenario, day: &Scenario, rebalance_interval_min: u32) -> Self {
        let forecast = sar_star_matrices(
            &training.grid,
            &training.network,
            training.trips(),
            rebalance_interval_min,
        );
        let scale = day.trips().len() as f64 / training.trips().len().max(1) as f64;
        Self::new("mcf", day, forecast, scale, rebalance_interval_min)
    }

    fn new(
        name: &'static str,
        day: &Scenario,
        forecast: Vec<CountGrid>,
        scale: f64,
        interval_min: u32,
    ) -> Self {
        let grid = day.grid;
        let snapper = Snapper::new(grid, &day.network);
        let cells = grid.cell_count();
        let reps: Vec<_> = (0..cells)
            .map(|c| {
                let c = CellId(c as u32);
                snapper.snap(c, grid.cell_center(c))
            })
            .collect();
        let cost = (0..24)
            .map(|h| {
                let t = h as f64 * 3600.0;
                let mut m = vec![0.0; cells * cells];
                for i in 0..cells {
                    for j in 0..cells {
                        m[i * cells + j] = day.network.travel_time_s(reps[i], reps[j], t);
                    }
                }
                m
            })
            .collect();
        Self {
            name,
            forecast,
            scale,
            interval_min,
            cost,
        }
    }

    /// The per-cell rebalancing requests for an observation and a target matrix.
    ///
    /// # Errors
    /// When the LP solver fails.
    pub fn plan(&self, obs: &Observation, target: &CountGrid) -> Result<CountGrid, Error> {
        let hour = ((obs.minute / 60) % 24) as usize;
        flow_to_target(&obs.free_vehicles, target, &self.cost[hour])
    }
}

/// Free vehicles above `target` in their cell move to the cells below it at the least total
/// `cost` (`cost[i * cells + j]`, [`transport`]); returns the vehicles each cell receives.
///
/// # Errors
/// When the LP solver fails or the shapes disagree.
pub fn flow_to_target(
    free: &CountGrid,
    target: &CountGrid,
    cost: &[f64],
) -> Result<CountGrid, Error> {
    let (have, want) = (free.as_slice(), target.as_slice());
    let surplus: Vec<u32> = have
        .iter()
        .zip(want)
        .map(|(&f, &w)| f.saturating_sub(w))
        .collect();
    let deficit: Vec<u32> = have
        .iter()
        .zip(want)
        .map(|(&f, &w)| w.saturating_sub(f))
        .collect();
    let flows = transport(&surplus, &deficit, cost)?;
    let mut counts = CountGrid::zeros(free.nx(), free.ny());
    for (_, j, units) in flows {
        counts.add(CellId(j as u32), units);
    }
    Ok(counts)
}

impl Rebalancer for MinCostFlow {
    fn name(&self) -> &str {
        self.name
    }

    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        let k = (obs.minute / self.interval_min) as usize;
        let Some(m) = self.forecast.get(k) else {
            return RebalanceAction::None;
        };
        let target = m.scaled(self.scale);
        match self.plan(obs, &target) {
            Ok(counts) if counts.total() > 0 => RebalanceAction::Cells(counts),
            // A solver failure leaves the fleet as it is for this interval rather than stopping
            // the operator's day.
            _ => RebalanceAction::None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_source_fills_both_sinks() {
        // Cells 0, 1, 2 on a line; 2 spare vehicles at 0, one missing at 1 and at 2.
        let cost = [0.0, 1.0, 2.0, 1.0, 0.0, 1.0, 2.0, 1.0, 0.0];
        let f = transport(&[2, 0, 0], &[0, 1, 1], &cost).unwrap();
        assert_eq!(f, vec![(0, 1, 1), (0, 2, 1)]);
    }

    #[test]
    fn two_by_two_takes_the_cheaper_assignment() {
        // Sources 0 and 1, sinks 2 and 3. 0->2 + 1->3 costs 1 + 1; 0->3 + 1->2 costs 5 + 5.
        let mut cost = vec![100.0; 16];
        cost[2] = 1.0; // 0 -> 2
        cost[3] = 5.0; // 0 -> 3
        cost[4 + 2] = 5.0; // 1 -> 2
        cost[4 + 3] = 1.0; // 1 -> 3
        let f = transport(&[1, 1, 0, 0], &[0, 0, 1, 1], &cost).unwrap();
        assert_eq!(f, vec![(0, 2, 1), (1, 3, 1)]);
    }

    #[test]
    fn short_supply_serves_the_nearest_deficits() {
        // One spare vehicle, two deficits: it goes to the nearer one.
        let cost = [0.0, 3.0, 7.0, 3.0, 0.0, 1.0, 7.0, 1.0, 0.0];
        assert_eq!(
            transport(&[1, 0, 0], &[0, 2, 2], &cost).unwrap(),
            vec![(0, 1, 1)]
        );
        // Surplus beyond the deficits stays put.
        assert_eq!(
            transport(&[5, 0, 0], &[0, 1, 0], &cost).unwrap(),
            vec![(0, 1, 1)]
        );
        assert!(transport(&[0, 0, 0], &[0, 1, 0], &cost).unwrap().is_empty());
        assert!(matches!(
            transport(&[1, 0], &[0, 1], &cost),
            Err(Error::Shape { .. })
        ));
    }
}
