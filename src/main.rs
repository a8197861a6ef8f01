//! The `fleetrl` command line: parses arguments, builds, runs, reports. Everything else lives in
//! the library.

use anyhow::{Context, Result, bail};

/// mimalloc: a snapshot of 10,000 vehicles makes ~11,000 small allocations (ids, vectors);
/// glibc's allocator cost a third of decoding it.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use clap::{Args, Parser, Subcommand};
use fleetrl::demand::synthetic::NetworkParams;
use fleetrl::demand::{chicago, zones};
use fleetrl::eval::{self, EvalSpec, RebalancerKind, ScenarioSource, SyntheticSource};
use fleetrl::metrics::Objective;
use fleetrl::policy::OnnxPolicy;
use fleetrl::scenario;
use fleetrl::sim::Config;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::Arc;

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
    Eval(Box<EvalArgs>),
    /// Serve the learned rebalancer over HTTP: snapshots in, advice to the operator's
    /// dispatcher out, Prometheus metrics (see openapi.yaml and deploy/fleetrl.toml).
    Serve(ServeArgs),
    /// Build road networks for the simulator.
    Network {
        #[command(subcommand)]
        command: NetworkCommand,
    },
    /// The demand the service recorded (its `record_log`): list the days, or write one as a
    /// request CSV to evaluate or train on (`eval --scenario files --trips FILE`,
    /// `scripts/train --scenario files --trips-file FILE`).
    Record {
        #[command(subcommand)]
        command: RecordCommand,
    },
}

#[derive(Subcommand)]
enum RecordCommand {
    /// Every recorded day: requests, how many can be trips (those with a destination), fleet.
    Days(RecordLogArgs),
    /// One recorded day as a HIVE-style request CSV (request_id,o_lat,o_lon,d_lat,d_lon,
    /// departure_time,passengers; local time), the file `fleetrl eval --scenario files` and
    /// `scripts/train --scenario files` read. Requests without a destination are left out.
    Export(RecordExportArgs),
}

#[derive(Args)]
struct RecordLogArgs {
    /// The service's config file: its `record_log` and `utc_offset_min` (FLEETRL_* variables
    /// apply as for `serve`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The record log (JSONL); overrides the config's.
    #[arg(long)]
    record_log: Option<PathBuf>,
    /// Local time = UTC + this many minutes (days are local); overrides the config's.
    #[arg(long, allow_negative_numbers = true)]
    utc_offset_min: Option<i32>,
}

#[derive(Args)]
struct RecordExportArgs {
    #[command(flatten)]
    log: RecordLogArgs,
    /// The local day, YYYY-MM-DD (default: the latest day that is over).
    #[arg(long)]
    day: Option<String>,
    /// Output CSV file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct ServeArgs {
    /// TOML config file (every key: deploy/fleetrl.toml). FLEETRL_* environment variables
    /// override it; FLEETRL_TOKEN is the way to pass the bearer token.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Who consumes the advice: an http(s):// URL (the operator's dispatcher), sim:<scenario>
    /// (shadow mode: the bundled simulator plays the operator; the default), or none.
    /// Overrides the config file and FLEETRL_DISPATCHER.
    #[arg(long)]
    dispatcher: Option<String>,
    /// Log as JSON lines instead of text (level: RUST_LOG, default info).
    #[arg(long)]
    log_json: bool,
}

#[derive(Subcommand)]
enum NetworkCommand {
    /// A zone-centroid network from polygons (e.g. census tracts): a node at each zone's
    /// centroid, links both ways between zones sharing a boundary; written as OSMnx node-link
    /// JSON that `eval --scenario files --network` loads.
    Build(BuildArgs),
}

#[derive(Args)]
struct BuildArgs {
    /// GeoJSON FeatureCollection of Polygon / MultiPolygon zones.
    #[arg(long)]
    zones: PathBuf,
    /// Feature property holding the zone id.
    #[arg(long, default_value = "geoid10")]
    id_property: String,
    /// Keep zones whose centroid lies in MIN_LAT,MIN_LON,MAX_LAT,MAX_LON (degrees; the same
    /// order as the service's bbox; default: all).
    #[arg(long, value_parser = parse_bbox)]
    bbox: Option<fleetrl::geom::LatLonBox>,
    /// Zones must share at least this much boundary (metres) to be linked; corner-only
    /// touches share none.
    #[arg(long, default_value_t = 10.0)]
    min_shared_m: f64,
    /// Link length = centroid distance x this detour factor.
    #[arg(long, default_value_t = 1.3)]
    detour: f64,
    /// Link travel time = length / this speed (km/h).
    #[arg(long, default_value_t = 20.0)]
    speed_kmh: f64,
    /// Output file (OSMnx node-link JSON).
    #[arg(long)]
    out: PathBuf,
}

fn parse_bbox(s: &str) -> Result<fleetrl::geom::LatLonBox, String> {
    fleetrl::geom::LatLonBox::parse(s).map_err(|e| e.to_string())
}

fn run_network_build(a: BuildArgs) -> Result<()> {
    let speed_ok = a.speed_kmh.is_finite() && a.speed_kmh > 0.0;
    let detour_ok = a.detour.is_finite() && a.detour >= 1.0;
    if !speed_ok || !detour_ok {
        bail!("--speed-kmh must be positive and --detour at least 1");
    }
    let (zs, report) = zones::read_zones(&a.zones, &a.id_property, a.bbox)?;
    eprintln!("zones {}: {report}", a.zones.display());
    for line in report.bad_rows("feature") {
        eprintln!("{line}");
    }
    let links = zones::adjacency(&zs, a.min_shared_m);
    zones::write_osmnx(&a.out, &zs, &links, a.detour, a.speed_kmh)?;
    println!(
        "{} zones, {} adjacent pairs ({} directed links) -> {}",
        zs.len(),
        links.len(),
        2 * links.len(),
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
struct EvalArgs {
    /// Scenario: `synthetic` (a generated city; needs no files), `worlds` (the randomized
    /// training worlds: each seed its own city, demand, window and fleet), `worlds-tracts` (the
    /// same days in boxes of Chicago's tract network), `chicago-loop` (the paper's
    /// box on Chicago's tract network, demand from real distributions; also
    /// `chicago-loop-saturday`, `chicago-loop-tuesday`), `manhattan` (the bundled real day,
    /// 2014-12-21), or `files` (your own: --network FILE --trips FILE).
    #[arg(long, default_value = "synthetic")]
    scenario: String,
    /// Trip requests: a number (generated for synthetic, sampled uniformly from the day for
    /// chicago-loop and manhattan; default 1500, 1500, the whole day) or, with --scenario files,
    /// a HIVE-style request CSV (request_id,o_lat,o_lon,d_lat,d_lon,departure_time,passengers).
    #[arg(long)]
    trips: Option<String>,
    /// Road network of a file scenario: OSMnx node-link JSON (links with length, travel_time).
    #[arg(long)]
    network: Option<PathBuf>,
    /// Other days of a file scenario, the forecast's history (request CSVs like --trips, or
    /// `fleetrl record export` output; comma-separated or repeated): t-SAR, MCF and the policy's
    /// forecast come from their mean day, never from the scored day; auto replays it. Without
    /// it, t-SAR and MCF are left out, rl and rl-prior run without a forecast and auto
    /// chooses on the scored day's requests so far (auto-today).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    history: Vec<PathBuf>,
    /// The forecast's history of a `worlds` or `worlds-tracts` day as an operator's recorded
    /// days: this many other days of the seed's world, each of the day's size, for t-SAR, MCF,
    /// the policy's forecast and auto's replays. Default: one day of 1,500 trips (the paper's
    /// 1% sample, whatever the day's size).
    #[arg(long)]
    history_days: Option<usize>,
    /// Trips of the whole chicago-loop day that --trips samples from (the paper's 2019-09-13).
    #[arg(long, default_value_t = chicago::PAPER_DAY_TRIPS)]
    day_trips: usize,
    /// Trips to sample uniformly from a --trips FILE day (default: all of them).
    #[arg(long)]
    sample: Option<usize>,
    /// Directory of the bundled data (default: $FLEETRL_DATA, else the repository's data/).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Fleet size (default: 100; 1300 for manhattan).
    #[arg(long)]
    vehicles: Option<usize>,
    /// Comma-separated rebalancers: nr, rr, sar-star, t-sar, plus-one, mcf, mcf-oracle, rl
    /// (the learned policy of --model, shown t-SAR's forecast pooled over the 2 h around
    /// each interval, shrunk toward the last interval's requests by the trips it rests on and
    /// the free vehicles that can cover it), rl-no-forecast (the same policy without a
    /// recorded forecast: it reads the day's requests of the last 2 h, pooled the same way at
    /// the last interval's total and shrunk the same way, as the service serves it before it
    /// has recorded a day),
    /// rl-prior (the policy's decoder at a = 0: what training starts from),
    /// rl-prior-no-forecast (the same without a forecast), auto (the
    /// policy, unless replays of the history show plus-one, t-sar, mcf or nr better beyond
    /// their noise; the eval says what it ran), auto-today (the policy without a forecast,
    /// unless replays of the day's requests so far, every 3 h from its first, show plus-one or
    /// nr better: auto where there are no other days) and rl-lookahead (the policy, each of
    /// its decisions where the fleet is at least 60 % busy checked by running the day on for
    /// 2 h from now on 8 draws of the forecast, with its requests and without: none where none
    /// waits riders less by more than a standard error of the draws; eval only, not served;
    /// needs a history). A file scenario without --history
    /// runs rl, rl-prior and auto as rl-no-forecast, rl-prior-no-forecast and auto-today.
    /// Default:
    /// nr,rr,sar-star,t-sar,plus-one,mcf,mcf-oracle,rl,auto; when ONNX Runtime is neither
    /// found nor fetched (--onnxruntime), the default list runs without rl and auto and says
    /// why.
    #[arg(long, value_delimiter = ',')]
    rebalancers: Option<Vec<RebalancerKind>>,
    /// The learned policy `rl` runs: an ONNX file exported by training/train.py. Default:
    /// models/policy.onnx in the working directory, else the repository's models/policy.onnx.
    #[arg(long)]
    model: Option<PathBuf>,
    /// ONNX Runtime library (libonnxruntime.so >= 1.31) for `rl`. Default: $ORT_DYLIB_PATH,
    /// else the copy scripts/setup-ort keeps in ~/.cache/fleetrl; when there is none, eval
    /// fetches it there once (pip download of PyPI's onnxruntime wheel, ~30 MB).
    #[arg(long)]
    onnxruntime: Option<PathBuf>,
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
    /// Aggregation grid, NXxNY (synthetic and files; chicago-loop and manhattan are 5x5).
    #[arg(long, default_value = "5x5", value_parser = parse_grid)]
    grid: (usize, usize),
    /// Synthetic network: nodes per side of the lattice (10 gives 100 nodes).
    #[arg(long, default_value_t = 10)]
    lattice_side: usize,
    /// Synthetic network: side of the square area, metres.
    #[arg(long, default_value_t = 8000.0)]
    extent_m: f64,
    /// Trips of the day (or sample of the day) t-SAR records its forecast on (the paper's 1%
    /// training sample).
    #[arg(long, default_value_t = 1500)]
    tsar_training_trips: usize,
    /// RR's N_rebal: at most this many random requests per step (default: the fleet size).
    #[arg(long)]
    rr_max: Option<u32>,
    /// The wait the tables lead with and compare against NR: `pickup` (request to pick-up, the
    /// rider's wait) or `assignment` (minutes waiting for assignment, the paper's). The JSON
    /// always carries both (`pickup_wait_min`, `mean_wait_min`).
    #[arg(long, default_value = "pickup")]
    objective: Objective,
    /// Weight of empty vehicle-km in the reported objective (wait passenger-min + LAMBDA x
    /// empty km); 0: the wait alone.
    #[arg(long, default_value_t = 0.0)]
    lambda: f64,
    /// Draw mean wait against empty-km share, one point per rebalancer, to this PNG.
    #[arg(long)]
    tradeoff_plot: Option<PathBuf>,
    /// Draw the paper's spatial figures to this PNG: for the first seed and one rebalancer
    /// (--heatmap-rebalancer), free vehicles V_t, requests R_t and the rebalancing requests per
    /// cell at the decisions nearest --heatmap-hours.
    #[arg(long)]
    heatmap: Option<PathBuf>,
    /// The rebalancer the heatmap shows (default: rl when evaluated, else the last of
    /// --rebalancers).
    #[arg(long)]
    heatmap_rebalancer: Option<RebalancerKind>,
    /// Hours of the day the heatmap shows, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "3,8,12,17,21")]
    heatmap_hours: Vec<u32>,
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
    /// Minutes simulated from midnight; requests after it are left out of the run.
    #[arg(long, default_value_t = 1440)]
    horizon_min: u32,
    /// Dispatch rebalancing requests in one queue with customers, in arrival order, instead of
    /// after the waiting customers.
    #[arg(long)]
    arrival_order: bool,
    /// The dispatcher serving riders and rebalancing requests: `greedy` (each request in
    /// arrival order takes its nearest free vehicle, the paper's) or `batched` (every minute,
    /// the waiting customers then the rebalancing requests matched closest pair first).
    /// `worlds` draws its own per day
    #[arg(long, default_value = "greedy", value_parser = parse_dispatcher)]
    dispatcher: fleetrl::dispatch::DispatcherKind,
    /// Let the dispatcher send a vehicle on its way to a rebalancing request to a waiting rider
    /// instead (from the end of the road it is on), as NREL HIVE's and SUMO's dispatchers do;
    /// rl then asks for up to the interval's expected requests, more than the free vehicles.
    /// Without it (the paper's) a rebalancing vehicle is out of service until it arrives
    #[arg(long, conflicts_with = "arrival_order")]
    divert_rebalancing: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Memory for routes (next-hop columns, one byte per node per target), MiB. A network
    /// whose columns do not all fit (over ~8,000 nodes at the default) keeps none: each drive
    /// searches its own route (A* with landmarks, 384 bytes a node), a dispatch's pick-ups and
    /// a minute's drop-offs in parallel: the same run, faster on large networks, in a fraction
    /// of the memory.
    #[arg(long, default_value_t = fleetrl::network::DEFAULT_ROUTING_MEMORY >> 20)]
    routing_memory_mb: usize,
    /// How routes are found, the same routes either way: `auto` keeps columns where they fit
    /// --routing-memory-mb and the run drives at least 28 trips a node (trips x seeds x
    /// rebalancers; a column is one Dijkstra, repaid by the drives to its target), else
    /// searches each drive; `columns` keeps them wherever they fit; `search` always searches.
    #[arg(long, default_value = "auto")]
    routing: eval::Routing,
}

/// `--trips`: a count or a request file.
enum TripsArg {
    Count(usize),
    File(PathBuf),
}

impl TripsArg {
    fn parse(s: &str) -> Result<Self> {
        if let Ok(n) = s.trim().replace(',', "").parse::<usize>() {
            return Ok(TripsArg::Count(n));
        }
        let p = PathBuf::from(s);
        if !p.exists() {
            bail!("--trips {s:?} is neither a number nor an existing file");
        }
        Ok(TripsArg::File(p))
    }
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

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Eval(args) => run_eval(*args),
        Command::Serve(args) => run_serve(args),
        Command::Network {
            command: NetworkCommand::Build(args),
        } => run_network_build(args),
        Command::Record {
            command: RecordCommand::Days(args),
        } => run_record_days(&args),
        Command::Record {
            command: RecordCommand::Export(args),
        } => run_record_export(&args),
    };
    // The error chain, one line, without a backtrace: these are the user's mistakes (a file
    // missing, a bad row count), not ours.
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn open_record_log(a: &RecordLogArgs) -> Result<fleetrl::service::recorded::Recorder> {
    let cfg = match &a.config {
        Some(path) => {
            // Only its record log and clock: a service's checks (a token for a public address)
            // are not this command's.
            fleetrl::service::config::Config::read(Some(path), |k| std::env::var(k).ok())?
        }
        None => fleetrl::service::config::Config::default(),
    };
    let Some(path) = a.record_log.clone().or(cfg.record_log) else {
        bail!("no record log: pass --record-log FILE, or --config with record_log set");
    };
    let offset = a.utc_offset_min.unwrap_or(cfg.utc_offset_min);
    let (rec, report) = fleetrl::service::recorded::Recorder::from_log(offset, &path)
        .with_context(|| format!("reading the record log {}", path.display()))?;
    eprintln!(
        "{}: {} lines, {} requests{}",
        path.display(),
        report.lines,
        rec.len(),
        if report.skipped > 0 {
            format!(
                ", {} lines skipped (not a record; first at lines {:?})",
                report.skipped, report.skipped_lines
            )
        } else {
            String::new()
        }
    );
    Ok(rec)
}

fn day_line(s: &fleetrl::service::recorded::RecordedDay) -> String {
    let mut line = format!(
        "{}  {:>8} requests  {:>8} with a destination  fleet {:>6}",
        s.day, s.requests, s.replayed, s.fleet
    );
    if s.in_progress {
        line.push_str("  (not over yet)");
    }
    if s.evicted > 0 {
        line.push_str(&format!("  ({} dropped by record_capacity)", s.evicted));
    }
    line
}

fn run_record_days(a: &RecordLogArgs) -> Result<()> {
    let rec = open_record_log(a)?;
    for day in rec.days() {
        let summary = rec.day(day).write_hive_csv(&mut std::io::sink())?;
        println!("{}", day_line(&summary));
    }
    Ok(())
}

fn run_record_export(a: &RecordExportArgs) -> Result<()> {
    use fleetrl::service::recorded;
    let rec = open_record_log(&a.log)?;
    let day = match &a.day {
        Some(d) => recorded::parse_date(d)
            .with_context(|| format!("--day {d:?}: expected a date, YYYY-MM-DD"))?,
        None => *rec
            .days()
            .iter()
            .rev()
            .find(|&&d| !rec.day(d).in_progress)
            .context("no recorded day is over yet; pass --day YYYY-MM-DD to export one anyway")?,
    };
    let day = rec.day(day);
    if day.requests.is_empty() {
        bail!(
            "no requests recorded on {}; `fleetrl record days` lists the days",
            recorded::date_of(day.day)
        );
    }
    let file =
        std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut out = std::io::BufWriter::new(file);
    let summary = day.write_hive_csv(&mut out)?;
    std::io::Write::flush(&mut out).with_context(|| format!("writing {}", a.out.display()))?;
    if summary.replayed == 0 {
        let _ = std::fs::remove_file(&a.out);
        bail!(
            "{}: none of its {} requests has a destination, so none can be a trip",
            summary.day,
            summary.requests
        );
    }
    eprintln!("{}", day_line(&summary));
    println!("{} trips -> {}", summary.replayed, a.out.display());
    Ok(())
}

fn run_serve(a: ServeArgs) -> Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let log = tracing_subscriber::fmt().with_env_filter(filter);
    if a.log_json {
        log.json().init();
    } else {
        log.init();
    }
    let mut cfg =
        fleetrl::service::config::Config::load(a.config.as_deref(), |k| std::env::var(k).ok())?;
    if let Some(d) = a.dispatcher {
        cfg.dispatcher = d;
        cfg.validate().context("--dispatcher")?;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async {
        let running = fleetrl::service::start(cfg, true).await?;
        eprintln!("fleetrl serving on http://{}", running.addr);
        running.wait().await
    })?;
    Ok(())
}

/// The rebalancers to evaluate, and ONNX Runtime for the learned ones: `--rebalancers`, or
/// [`RebalancerKind::DEFAULT`]. When a learned rebalancer runs and no library is configured
/// or cached, the pinned one is fetched once into `~/.cache/fleetrl`
/// ([`fleetrl::policy::runtime::fetch`]) and `a.onnxruntime` names it. If that fails, the
/// default list runs without the learned rebalancers (one line says why and how to get the
/// library); an explicit list is an error.
fn eval_rebalancers(a: &mut EvalArgs) -> Result<Vec<RebalancerKind>> {
    use fleetrl::policy::runtime;
    let explicit = a.rebalancers.is_some();
    let mut kinds = a
        .rebalancers
        .clone()
        .unwrap_or_else(|| RebalancerKind::DEFAULT.to_vec());
    if !kinds.iter().any(|k| k.needs_policy())
        || runtime::locate(a.onnxruntime.as_deref()).is_some()
    {
        return Ok(kinds);
    }
    let fetched = runtime::fetch(&|msg| eprintln!("rl: ONNX Runtime not found; {msg}"));
    match fetched {
        Ok(path) => {
            a.onnxruntime = Some(path);
            Ok(kinds)
        }
        Err(e) if !explicit => {
            kinds.retain(|k| !k.needs_policy());
            eprintln!(
                "rl and auto left out: ONNX Runtime was not found and could not be fetched \
                 ({e}); to show the learned policy, {}",
                runtime::how_to_get()
            );
            Ok(kinds)
        }
        Err(e) => Err(anyhow::anyhow!(
            "the learned rebalancers need ONNX Runtime, which was not found and could not be \
             fetched ({e}); {}",
            runtime::how_to_get()
        )),
    }
}

/// The rebalancers that read a forecast of other days but can run without one, what runs in
/// their place where there are none, and how the eval line says so.
const WITHOUT_HISTORY: [(RebalancerKind, RebalancerKind, &str); 3] = [
    (
        RebalancerKind::Auto,
        RebalancerKind::AutoToday,
        "auto chooses on the day's requests so far (auto-today)",
    ),
    (
        RebalancerKind::Rl,
        RebalancerKind::RlNoForecast,
        "rl runs without a forecast (rl-no-forecast)",
    ),
    (
        RebalancerKind::RlPrior,
        RebalancerKind::RlPriorNoForecast,
        "rl-prior runs without a forecast (rl-prior-no-forecast)",
    ),
];

/// A file scenario without `--history`: the forecast would come from the scored day itself, so
/// the forecast-based rebalancers are left out (an error when asked for by name), `rl` and
/// `rl-prior` run without a forecast and `auto` chooses on the day so far (`auto-today`); one
/// line says so.
fn without_history(kinds: &mut Vec<RebalancerKind>, explicit: bool) -> Result<()> {
    use RebalancerKind::Auto;
    // `auto` by name is fine: it becomes `auto-today`.
    if explicit && let Some(k) = kinds.iter().find(|k| k.needs_history() && **k != Auto) {
        bail!(
            "{} needs other days: give them with --history FILE (request CSVs or `fleetrl \
             record export` output); the scored day itself would be a perfect forecast",
            k.name()
        );
    }
    let mut changed = Vec::new();
    // Each forecast-reading kind becomes its kind without one, unless that is listed already.
    for (with, without, what) in WITHOUT_HISTORY {
        if !kinds.contains(&with) {
            continue;
        }
        changed.push(what);
        if kinds.contains(&without) {
            kinds.retain(|k| *k != with);
        } else {
            for k in kinds.iter_mut().filter(|k| **k == with) {
                *k = without;
            }
        }
    }
    kinds.retain(|k| !k.needs_history());
    let also = if changed.is_empty() {
        String::new()
    } else {
        format!(", {}", changed.join(", "))
    };
    eprintln!(
        "files: no --history, so no forecast from other days: t-SAR and MCF are left out{also}"
    );
    Ok(())
}

/// `models/policy.onnx` in the working directory when there is one, else the repository's: a
/// plain `fleetrl eval` finds the shipped policy from any directory, as it finds `data/`.
fn default_model() -> PathBuf {
    let here = PathBuf::from("models/policy.onnx");
    if here.exists() {
        here
    } else {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx")
    }
}

fn run_eval(mut a: EvalArgs) -> Result<()> {
    let mut kinds = eval_rebalancers(&mut a)?;
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    let data_dir = a
        .data_dir
        .clone()
        .unwrap_or_else(scenario::default_data_dir);
    let trips_arg = a.trips.as_deref().map(TripsArg::parse).transpose()?;
    if a.tsar_training_trips == 0 {
        bail!("--tsar-training-trips must be at least 1 (the forecast's day needs trips)");
    }
    if let Some(days) = a.history_days {
        if !matches!(a.scenario.as_str(), "worlds" | "worlds-tracts") {
            bail!(
                "--history-days is for worlds and worlds-tracts, which draw their own days; \
                 a files scenario takes its other days with --history FILE"
            );
        }
        if days == 0 {
            bail!("--history-days must be at least 1");
        }
    }
    let (source, trips, vehicles): (Box<dyn ScenarioSource>, usize, usize) = match a
        .scenario
        .as_str()
    {
        "synthetic" => {
            let trips = match trips_arg {
                None => 1500,
                Some(TripsArg::Count(n)) => n,
                Some(TripsArg::File(_)) => bail!(
                    "--trips FILE needs --scenario files (with --network FILE); synthetic takes a number"
                ),
            };
            if a.lattice_side < 2 {
                bail!("--lattice-side must be at least 2");
            }
            if !(a.extent_m.is_finite() && a.extent_m > 0.0) {
                bail!("--extent-m must be a positive number of metres");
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
            (Box::new(source), trips, a.vehicles.unwrap_or(100))
        }
        name @ ("worlds" | "worlds-tracts") => {
            if a.trips.is_some() || a.vehicles.is_some() {
                bail!("{name} draws each day's trips and fleet; leave out --trips and --vehicles");
            }
            let opts = scenario::Options {
                history_days: a.history_days,
                ..scenario::Options::default()
            };
            let loaded = scenario::load(name, &data_dir, opts)?;
            for note in &loaded.notes {
                eprintln!("{note}");
            }
            (loaded.source, loaded.default_trips, loaded.default_vehicles)
        }
        name
        @ ("chicago-loop" | "chicago-loop-saturday" | "chicago-loop-tuesday" | "manhattan") => {
            if name == "manhattan" {
                eprintln!("loading the Manhattan day from {}...", data_dir.display());
            } else {
                eprintln!(
                    "building {name}: tract network, calibration, a day of {} trips...",
                    eval::thousands(a.day_trips)
                );
            }
            let opts = scenario::Options {
                chicago_day_trips: a.day_trips,
                training_trips: a.tsar_training_trips,
                history_days: None,
            };
            let loaded = scenario::load(name, &data_dir, opts)?;
            for note in &loaded.notes {
                eprintln!("{note}");
            }
            let trips = match trips_arg {
                None => loaded.default_trips,
                Some(TripsArg::Count(n)) => n,
                Some(TripsArg::File(_)) => {
                    bail!("{name} brings its own trips; use --scenario files for yours")
                }
            };
            let vehicles = a.vehicles.unwrap_or(loaded.default_vehicles);
            (loaded.source, trips, vehicles)
        }
        "files" => {
            let Some(TripsArg::File(trips_path)) = trips_arg else {
                bail!("--scenario files needs --trips FILE (a HIVE-style request CSV)");
            };
            let Some(net_path) = &a.network else {
                bail!("--scenario files needs --network FILE (OSMnx node-link JSON)");
            };
            let loaded = scenario::files(
                net_path,
                &trips_path,
                &a.history,
                a.grid.0,
                a.grid.1,
                a.tsar_training_trips,
            )?;
            for note in &loaded.notes {
                eprintln!("{note}");
            }
            if a.history.is_empty() {
                without_history(&mut kinds, a.rebalancers.is_some())?;
                // As in the list: auto is auto-today here.
                if a.heatmap_rebalancer == Some(RebalancerKind::Auto) {
                    a.heatmap_rebalancer = Some(RebalancerKind::AutoToday);
                }
                if let Some(k) = a.heatmap_rebalancer
                    && (k.needs_history() || WITHOUT_HISTORY.iter().any(|w| w.0 == k))
                {
                    bail!(
                        "--heatmap-rebalancer {} reads a forecast from other days: give them \
                         with --history FILE, or draw rl-no-forecast, rl-prior-no-forecast, \
                         auto-today or a rebalancer that needs no forecast",
                        k.name()
                    );
                }
            }
            let n = a.sample.unwrap_or(loaded.default_trips);
            (
                loaded.source,
                n,
                a.vehicles.unwrap_or(loaded.default_vehicles),
            )
        }
        other => bail!(
            "unknown scenario {other:?}; available: synthetic, worlds, worlds-tracts, chicago-loop, chicago-loop-saturday, chicago-loop-tuesday, manhattan, files"
        ),
    };
    if trips == 0 {
        bail!("--trips must be at least 1");
    }
    let Some(routing_memory) = a.routing_memory_mb.checked_mul(1 << 20).filter(|&b| b > 0) else {
        bail!(
            "--routing-memory-mb must be at least 1 (and a number of MiB this machine can address)"
        );
    };
    let mut source = source;
    let planned_trips = trips
        .saturating_mul(a.seeds as usize)
        .saturating_mul(kinds.len());
    source.set_routing(a.routing, routing_memory, planned_trips);
    if !(a.lambda.is_finite() && a.lambda >= 0.0) {
        bail!("--lambda must be a non-negative number");
    }
    if a.heatmap.is_some()
        && (a.heatmap_hours.is_empty() || a.heatmap_hours.iter().any(|&h| h > 23))
    {
        bail!("--heatmap-hours must be hours of the day, 0 to 23 (e.g. 3,8,12,17,21)");
    }
    if let Some(k) = a.heatmap_rebalancer
        && k.needs_policy()
        && !kinds.iter().any(|r| r.needs_policy())
    {
        bail!(
            "--heatmap-rebalancer {} needs rl or rl-no-forecast among --rebalancers (it loads --model)",
            k.name()
        );
    }
    let policy = if kinds.iter().any(|k| k.needs_policy()) {
        let model = a.model.clone().unwrap_or_else(default_model);
        let policy = OnnxPolicy::load(&model, a.onnxruntime.as_deref())
            .with_context(|| format!("loading the rl policy {}", model.display()))?;
        let probe = source.day(1, 0);
        policy.check_grid(probe.grid.nx(), probe.grid.ny())?;
        let info = policy.info();
        eprintln!(
            "rl: {} (trained on {} {} trips / {} vehicles, seed {}, code {})",
            info.model_id, info.scenario, info.trips, info.vehicles, info.seed, info.code_version
        );
        if let Some(m) = info.rebalance_interval_min
            && m != a.rebalance_interval_min
        {
            eprintln!(
                "rl: the model is meant to run every {m} min; this run rebalances every {} min \
                 (--rebalance-interval-min)",
                a.rebalance_interval_min
            );
        }
        if !policy.trained_on_box(probe.grid.bbox()) {
            eprintln!(
                "rl: this grid is not the training box; the policy is applied unchanged (transfer)"
            );
        }
        Some(Arc::new(policy))
    } else {
        None
    };
    let spec = EvalSpec {
        trips,
        rebalancers: kinds.clone(),
        seeds: a.seeds,
        first_seed: a.first_seed,
        sim: Config {
            vehicles,
            capacity: a.capacity,
            horizon_min: a.horizon_min,
            dispatch_interval_min: a.dispatch_interval_min,
            rebalance_interval_min: a.rebalance_interval_min,
            max_wait_min: a.max_wait_min,
            seed: 0,
            customers_first: !a.arrival_order,
            divert_rebalancing: a.divert_rebalancing,
            record_trace: false,
        },
        rr_max_requests: a.rr_max,
        objective: a.objective,
        lambda: a.lambda,
        policy,
        dispatcher: a.dispatcher,
    };
    let runs = a.seeds as u64 * kinds.len() as u64;
    let bar = ProgressBar::new(runs).with_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} runs  eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let report = eval::evaluate(source.as_ref(), &spec, &|| bar.inc(1))?;
    // A request with more riders than a vehicle has seats waits until it fails: say so.
    let (too_many, of) = report.unseatable;
    if too_many > 0 {
        eprintln!(
            "note: {too_many} of the first seed's {of} requests carry more passengers than \
             --capacity {}: no vehicle can serve them, so they fail after --max-wait-min",
            a.capacity
        );
    }
    let net = source.network();
    if !net.keeps_every_column() {
        let why = if a.routing == eval::Routing::Search {
            "--routing search".to_string()
        } else if !net.columns_fit(routing_memory) {
            format!(
                "the network's {} nodes' columns did not fit --routing-memory-mb {}",
                eval::thousands(net.node_count()),
                a.routing_memory_mb
            )
        } else {
            format!(
                "the run's {} trips are fewer than {} a node, {} (--routing columns keeps them)",
                eval::thousands(planned_trips),
                fleetrl::network::COLUMN_TRIPS_PER_NODE,
                eval::thousands(net.columns_pay_from())
            )
        };
        eprintln!(
            "routing: {why}: each drive searched its own route (A* over {} MB of landmarks): {} searches, {} nodes settled a search",
            net.landmark_bytes().div_ceil(1 << 20),
            eval::thousands(net.searches()),
            eval::thousands(net.nodes_settled() / net.searches().max(1)),
        );
    }
    bar.finish_and_clear();
    print!("{}", report.table());
    println!();
    print!("{}", report.table_one_row());
    println!();
    print!("{}", report.objective_table());
    if let Some(path) = &a.json {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = &a.tradeoff_plot {
        fleetrl::plot::tradeoff(&report, path)?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = &a.plot {
        fleetrl::plot::wait_cdfs(&report, path)?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = &a.heatmap {
        let kind = a.heatmap_rebalancer.unwrap_or_else(|| {
            if kinds.contains(&RebalancerKind::Rl) {
                RebalancerKind::Rl
            } else {
                *kinds.last().expect("evaluate refused an empty list")
            }
        });
        let frames = eval::record_day(source.as_ref(), &spec, kind, a.first_seed)?;
        let shown = fleetrl::plot::frames_at(&frames, &a.heatmap_hours);
        let title = format!(
            "{}: {} trips / {} vehicles, {}, seed {}, every {} min",
            report.scenario,
            eval::thousands(report.trips),
            eval::thousands(report.vehicles),
            kind.name(),
            a.first_seed,
            a.rebalance_interval_min
        );
        fleetrl::plot::heatmap(&shown, &title, path)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

fn parse_dispatcher(s: &str) -> Result<fleetrl::dispatch::DispatcherKind, String> {
    fleetrl::dispatch::DispatcherKind::parse(s).ok_or_else(|| {
        let names: Vec<&str> = fleetrl::dispatch::DispatcherKind::ALL
            .iter()
            .map(|k| k.name())
            .collect();
        format!("{s:?} is not a dispatcher; known: {}", names.join(", "))
    })
}
