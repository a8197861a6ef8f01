//! Importers on fixtures cut from the real Manhattan files (with broken rows added), and on the
//! bundled full files.

use fleetrl::demand::import::{self, Error};
use fleetrl::demand::manhattan;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

#[test]
fn osmnx_network_counts_every_bad_node_and_link() {
    let (net, report) = import::osmnx_network(&fixture("osmnx_midtown.json")).unwrap();
    let r = &report.rejected;
    assert_eq!(r["node without numeric x/y"], 1);
    assert_eq!(r["node position is not a valid, non-zero lat/lon"], 1);
    assert_eq!(r["link to an unknown or rejected node"], 1);
    assert_eq!(r["travel_time missing, NaN or not positive"], 2);
    assert_eq!(r["length missing, NaN or negative"], 1);
    assert_eq!(r["self-loop link"], 1);
    assert_eq!(report.rejected_total(), 7);
    assert_eq!(report.rows, 82 + 131);
    assert_eq!(report.accepted, report.rows - 7);
    // What survives is strongly connected and routable.
    assert_eq!(net.node_count() + report.dropped_nodes, 80);
    assert!(net.node_count() > 40, "{}", net.node_count());
    let far = fleetrl::network::NodeId(net.node_count() as u32 - 1);
    assert!(net.travel_time_s(fleetrl::network::NodeId(0), far, 0.0) > 0.0);
    assert!(net.projection().is_some());
}

#[test]
fn hive_requests_reject_broken_rows_with_line_and_reason() {
    let (net, _) = import::osmnx_network(&fixture("osmnx_midtown.json")).unwrap();
    let grid = import::grid_over(&net, 5, 5);
    let (trips, report) =
        import::hive_requests(&fixture("hive_midtown.csv"), &net, &grid, 500.0).unwrap();
    assert_eq!((report.rows, report.accepted, trips.len()), (50, 41, 41));
    let r = &report.rejected;
    assert_eq!(r["missing coordinate"], 2, "{report}"); // empty o_lat, short row
    assert_eq!(r["NaN or infinite coordinate"], 1);
    assert_eq!(r["coordinate is not a number"], 1);
    assert_eq!(r["origin is 0,0 or not a valid lat/lon"], 1);
    assert_eq!(r["origin outside the network's area"], 1);
    assert_eq!(r["timestamp is not YYYY-MM-DD HH:MM:SS"], 1);
    assert_eq!(r["on another day than 2014-12-21"], 1);
    assert_eq!(r["zero passengers"], 1);
    assert_eq!(report.out_of_order, 1);
    let first = &report.examples[0];
    assert_eq!((first.line, first.column.as_str()), (42, "o_lat"));
    // Times are seconds from midnight; nodes exist; the out-of-order row kept its 2 passengers.
    assert!(trips.iter().all(|t| (0.0..86_400.0).contains(&t.time_s)));
    assert!(trips.iter().all(|t| t.origin.idx() < net.node_count()));
    let late = trips.iter().find(|t| t.time_s == 30.0 * 60.0).unwrap();
    assert_eq!(late.passengers, 2);
}

#[test]
fn files_without_usable_rows_or_columns_are_clear_errors() {
    let (net, _) = import::osmnx_network(&fixture("osmnx_midtown.json")).unwrap();
    let grid = import::grid_over(&net, 5, 5);
    let dir = crate::TestDir::new("fleetrl-import");
    let bad = dir.join("bad.csv");
    std::fs::write(
        &bad,
        "request_id,o_lat,o_lon,d_lat,d_lon,departure_time,passengers\n1,0,0,0,0,x,1\n",
    )
    .unwrap();
    let err = import::hive_requests(&bad, &net, &grid, 500.0).unwrap_err();
    assert!(matches!(err, Error::NoUsableRows { .. }), "{err}");
    assert!(err.to_string().contains("1 rejected"), "{err}");
    std::fs::write(&bad, "id,lat,lon\n1,40.7,-73.9\n").unwrap();
    let err = import::hive_requests(&bad, &net, &grid, 500.0).unwrap_err();
    assert!(err.to_string().contains("no column \"o_lat\""), "{err}");
    let missing = dir.join("missing.json");
    let err = import::osmnx_network(&missing).unwrap_err();
    assert!(err.to_string().contains("missing.json"), "{err}");
    std::fs::write(&missing, "{\"nodes\": []}").unwrap();
    assert!(
        import::osmnx_network(&missing)
            .unwrap_err()
            .to_string()
            .contains("links")
    );
}

#[test]
fn the_bundled_manhattan_day_loads_whole() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("data");
    let (source, net_report, trip_report) = manhattan::load(&data).unwrap();
    assert_eq!(net_report.rejected_total(), 0);
    assert!(
        source.network.node_count() > 4000,
        "{}",
        source.network.node_count()
    );
    assert_eq!(trip_report.rows, 19_979);
    // Trips leaving Manhattan (to Brooklyn, Queens, the airports) are outside its network.
    assert_eq!(
        trip_report.rejected_total(),
        trip_report.rows - trip_report.accepted
    );
    assert!(trip_report.accepted > 18_000, "{trip_report}");
    assert_eq!((source.grid.nx(), source.grid.ny()), manhattan::GRID);
}
