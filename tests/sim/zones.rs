//! Zone networks from tract polygons, checked against the City's published centroids and
//! adjacency (the bundled CSVs computed from the same polygons).

use fleetrl::demand::import;
use fleetrl::demand::zones;
use fleetrl::geom::LatLonBox;
use std::collections::{HashMap, HashSet};
use std::path::Path;

fn repo(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn reference_centroids() -> HashMap<String, (f64, f64)> {
    import::csv_rows(
        &repo("data/chicago/tract_centroids.csv"),
        &["geoid10", "centroid_lat", "centroid_lon"],
    )
    .unwrap()
    .into_iter()
    .map(|r| (r[0].clone(), (r[1].parse().unwrap(), r[2].parse().unwrap())))
    .collect()
}

fn reference_pairs(ids: &HashSet<String>) -> HashSet<(String, String)> {
    import::csv_rows(
        &repo("data/chicago/tract_adjacency.csv"),
        &["geoid_a", "geoid_b", "shared_len_deg"],
    )
    .unwrap()
    .into_iter()
    .filter(|r| r[2].parse::<f64>().unwrap() > 1e-4 && ids.contains(&r[0]) && ids.contains(&r[1]))
    .map(|r| {
        if r[0] < r[1] {
            (r[0].clone(), r[1].clone())
        } else {
            (r[1].clone(), r[0].clone())
        }
    })
    .collect()
}

fn pairs(z: &[zones::Zone], links: &[(usize, usize, f64)]) -> HashSet<(String, String)> {
    links
        .iter()
        .map(|&(a, b, _)| {
            let (x, y) = (z[a].id.clone(), z[b].id.clone());
            if x < y { (x, y) } else { (y, x) }
        })
        .collect()
}

#[test]
fn fixture_tracts_give_the_citys_centroids_and_adjacency() {
    let (z, report) = zones::read_zones(
        &repo("tests/fixtures/tracts_west_loop.geojson"),
        "geoid10",
        None,
    )
    .unwrap();
    assert_eq!((report.rows, report.accepted), (10, 8));
    assert_eq!(
        report.rejected["feature without a Polygon or MultiPolygon"],
        1
    );
    assert_eq!(report.rejected["feature without a \"geoid10\" property"], 1);
    let reference = reference_centroids();
    for zone in &z {
        let (lat, lon) = reference[&zone.id];
        assert!(
            (zone.centroid.lat - lat).abs() < 1e-6 && (zone.centroid.lon - lon).abs() < 1e-6,
            "{}",
            zone.id
        );
    }
    let links = zones::adjacency(&z, 10.0);
    let ids: HashSet<String> = z.iter().map(|t| t.id.clone()).collect();
    assert_eq!(pairs(&z, &links), reference_pairs(&ids));
    assert!(links.iter().all(|l| l.2 >= 10.0));

    // Written as OSMnx JSON, it loads as a routable network.
    let tmp = crate::TestDir::new("fleetrl-zones");
    let out = tmp.join("zones.json");
    zones::write_osmnx(&out, &z, &links, 1.3, 20.0).unwrap();
    let (net, r) = import::osmnx_network(&out).unwrap();
    assert_eq!(r.rejected_total(), 0);
    // The eight West Loop tracts form one connected patch: nothing dropped, two links a pair.
    assert_eq!((net.node_count(), r.dropped_nodes), (8, 0));
    assert_eq!(net.edge_count(), 2 * links.len());
}

#[test]
fn all_chicago_tracts_match_the_published_tables() {
    let path = repo("../shared/data/chicago/census_tracts_2010.geojson");
    if !path.exists() {
        eprintln!(
            "skipped: {} is absent (it is not shipped in the repo)",
            path.display()
        );
        return;
    }
    let loop_box = LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap();
    let (z, _) = zones::read_zones(&path, "geoid10", Some(loop_box)).unwrap();
    assert_eq!(z.len(), 95);
    let reference = reference_centroids();
    let worst = z
        .iter()
        .map(|t| {
            let (lat, lon) = reference[&t.id];
            (t.centroid.lat - lat)
                .abs()
                .max((t.centroid.lon - lon).abs())
        })
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "worst centroid difference {worst} deg");
    let ids: HashSet<String> = z.iter().map(|t| t.id.clone()).collect();
    let ours = pairs(&z, &zones::adjacency(&z, 10.0));
    let theirs = reference_pairs(&ids);
    // Exact shared segments find every pair of the box the published table has.
    assert_eq!(
        ours,
        theirs,
        "missing {:?}, extra {:?}",
        theirs.difference(&ours),
        ours.difference(&theirs)
    );
}

/// Zone ids that are not all integers become node indices for every zone (a mix could give two
/// nodes one id); a repeated id is a rejected feature, not a second node.
#[test]
fn mixed_and_repeated_zone_ids_give_one_node_each() {
    let dir = crate::TestDir::new("zones-ids");
    let square = |id: &str, k: usize| {
        let (x0, x1) = (-87.70 + 0.01 * k as f64, -87.69 + 0.01 * k as f64);
        serde_json::json!({"type": "Feature", "properties": {"zone": id},
            "geometry": {"type": "Polygon", "coordinates": [[
                [x0, 41.90], [x1, 41.90], [x1, 41.91], [x0, 41.91], [x0, 41.90]]]}})
    };
    // Zone "1" is also the index of the second zone; "1" comes twice.
    let fc = serde_json::json!({"type": "FeatureCollection", "features": [
        square("2", 0), square("b", 1), square("1", 2), square("1", 3)]});
    let geojson = dir.join("zones.geojson");
    std::fs::write(&geojson, fc.to_string()).unwrap();
    let (z, report) = zones::read_zones(&geojson, "zone", None).unwrap();
    assert_eq!((report.accepted, report.rejected_total()), (3, 1));
    assert_eq!(report.rejected.get("duplicate \"zone\""), Some(&1));
    let links = zones::adjacency(&z, 10.0);
    assert_eq!(links.len(), 2, "{links:?}");
    let out = dir.join("zones.json");
    zones::write_osmnx(&out, &z, &links, 1.3, 20.0).unwrap();
    let (net, net_report) = fleetrl::demand::import::osmnx_network(&out).unwrap();
    assert_eq!(net_report.rejected_total(), 0, "{net_report}");
    assert_eq!(net.node_count(), 3);
    assert_eq!(net.edge_count(), 4);
    // Integers all, but "1" and "01" are one number: indices again.
    let fc = serde_json::json!({"type": "FeatureCollection", "features": [
        square("1", 0), square("01", 1), square("3", 2)]});
    std::fs::write(&geojson, fc.to_string()).unwrap();
    let (z, _) = zones::read_zones(&geojson, "zone", None).unwrap();
    zones::write_osmnx(&out, &z, &zones::adjacency(&z, 10.0), 1.3, 20.0).unwrap();
    let (net, net_report) = fleetrl::demand::import::osmnx_network(&out).unwrap();
    assert_eq!(
        (net.node_count(), net_report.rejected_total()),
        (3, 0),
        "{net_report}"
    );
}
