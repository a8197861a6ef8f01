//! The `fleetrl` command line: parses arguments, builds, runs, reports. Everything else lives in
//! the library.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use fleetrl::demand::synthetic::NetworkParams;
use fleetrl::eval::{self, EvalSpec, RebalancerKind, SyntheticSource};
use fleetrl::sim::Config;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "fleetrl",
    version,
    about = "Fleet rebalancing with reinforcement learning, around the operator's own dispatcher"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Evaluate rebalancers over several seeds and print the paper's Table I layout.
    Eval(EvalArgs),
}

#[derive(Args)]
struct EvalArgs {
    /// Scenario: `synthetic` (a generated city; needs no files).
    #[arg(long, default_value = "synthetic")]
    scenario: String,
    /// Trip requests in the day.
    #[arg(long, default_value_t = 1500)]
    trips: usize,
    /// Fleet size.
    #[arg(long, default_value_t = 100)]
    vehicles: usize,
    /// Comma-separated rebalancers: nr, rr, sar-star, t-sar.
    #[arg(long, default_value = "nr,rr,sar-star,t-sar", value_delimiter = ',')]
    rebalancers: Vec<RebalancerKind>,
    /// Number of seeds (days of demand and initial fleets), run in parallel.
    #[arg(long, default_value_t = 10)]
    seeds: u32,
    /// First seed; seeds are first-seed, first-seed + 1, ...
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    /// Write per-rebalancer KPIs (and per-seed runs) to this JSON file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw the per-request wait CDFs of every rebalancer to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Aggregation grid, NXxNY.
    #[arg(long, default_value = "5x5", value_parser = parse_grid)]
    grid: (usize, usize),
    /// Synthetic network: nodes per side of the lattice (10 gives 100 nodes).
    #[arg(long, default_value_t = 10)]
    lattice_side: usize,
    /// Synthetic network: side of the square area, metres.
    #[arg(long, default_value_t = 8000.0)]
    extent_m: f64,
    /// Trips of the day t-SAR records its forecast on (the paper's 1% training sample).
    #[arg(long, default_value_t = 1500)]
    tsar_training_trips: usize,
    /// RR's N_rebal: at most this many random requests per step (default: the fleet size).
    #[arg(long)]
    rr_max: Option<u32>,
    /// Seats per vehicle.
    #[arg(long, default_value_t = 4)]
    capacity: u8,
    /// Minutes between dispatches.
    #[arg(long, default_value_t = 1)]
    dispatch_interval_min: u32,
    /// Minutes between rebalancing decisions.
    #[arg(long, default_value_t = 60)]
    rebalance_interval_min: u32,
    /// Minutes a request waits for assignment before it fails.
    #[arg(long, default_value_t = 30)]
    max_wait_min: u32,
    /// Minutes simulated from midnight.
    #[arg(long, default_value_t = 1440)]
    horizon_min: u32,
    /// Dispatch rebalancing requests in one queue with customers, in arrival order, instead of
    /// after the waiting customers.
    #[arg(long)]
    arrival_order: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

fn parse_grid(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected NXxNY such as 5x5, got {s:?}"))?;
    let nx: usize = a
        .trim()
        .parse()
        .map_err(|_| format!("bad grid width {a:?}"))?;
    let ny: usize = b
        .trim()
        .parse()
        .map_err(|_| format!("bad grid height {b:?}"))?;
    if nx == 0 || ny == 0 || nx * ny > 10_000 {
        return Err(format!(
            "grid must be between 1x1 and 10000 cells, got {nx}x{ny}"
        ));
    }
    Ok((nx, ny))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Eval(args) => run_eval(args),
    }
}

fn run_eval(a: EvalArgs) -> Result<()> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    if a.scenario != "synthetic" {
        bail!("unknown scenario {:?}; available: synthetic", a.scenario);
    }
    if a.lattice_side < 2 {
        bail!("--lattice-side must be at least 2");
    }
    if !(a.extent_m.is_finite() && a.extent_m > 0.0) {
        bail!("--extent-m must be a positive number of metres");
    }
    if a.trips == 0 {
        bail!("--trips must be at least 1");
    }
    let net = NetworkParams {
        side: a.lattice_side,
        extent_m: a.extent_m,
        seed: 0,
    };
    eprintln!(
        "building the synthetic network ({} nodes) and its routes...",
        a.lattice_side * a.lattice_side
    );
    let source = SyntheticSource::new(net, a.grid.0, a.grid.1, a.tsar_training_trips);
    let spec = EvalSpec {
        trips: a.trips,
        rebalancers: a.rebalancers.clone(),
        seeds: a.seeds,
        first_seed: a.first_seed,
        sim: Config {
            vehicles: a.vehicles,
            capacity: a.capacity,
            horizon_min: a.horizon_min,
            dispatch_interval_min: a.dispatch_interval_min,
            rebalance_interval_min: a.rebalance_interval_min,
            max_wait_min: a.max_wait_min,
            seed: 0,
            customers_first: !a.arrival_order,
            record_trace: false,
        },
        rr_max_requests: a.rr_max,
    };
    let runs = a.seeds as u64 * a.rebalancers.len() as u64;
    let bar = ProgressBar::new(runs).with_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} runs  eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let report = eval::evaluate(&source, &spec, &|| bar.inc(1))?;
    bar.finish_and_clear();
    print!("{}", report.table());
    println!();
    print!("{}", report.table_one_row());
    if let Some(path) = &a.json {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = &a.plot {
        fleetrl::plot::wait_cdfs(&report, path)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
