//! Dispatch: the operator's black box that assigns free vehicles to waiting requests.
//!
//! The simulator keeps the free vehicles in a [`FreeVehicles`] spatial index (vehicles stand at
//! *sites*, the network nodes; a bucket grid over the sites counts free vehicles per bucket) and
//! hands it
//! to a [`Dispatcher`] every dispatch step with the waiting requests in arrival order. The
//! dispatcher takes the vehicles it uses out of the index and reports its assignments; it knows
//! nothing of rebalancing (a rebalancing request is a request with 0 passengers).
//!
//! [`GreedyNearest`] is the paper's dispatcher: each request in turn gets the nearest
//! (Euclidean) free vehicle with enough capacity, ties to the lowest vehicle id.
//! [`BruteForceNearest`] does the same by scanning every vehicle; the property tests hold the two
//! to identical assignments.

use crate::geom::BBox;
use crate::geom::Point;

index_id!(
    /// Index of a vehicle in the fleet.
    VehicleId
);
index_id!(
    /// Index of a request in the day (customers first, then rebalancing requests as issued).
    RequestId
);

/// A request as the dispatcher sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PendingRequest {
    pub id: RequestId,
    pub origin: Point,
    /// 0 for a rebalancing request.
    pub passengers: u8,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Assignment {
    pub request: RequestId,
    pub vehicle: VehicleId,
}

const NONE: u32 = u32::MAX;

/// The free vehicles, indexed by position. Vehicles stand at sites (fixed points, e.g. network
/// nodes); each site keeps its free vehicles sorted by id. The sites are bucketed once into a
/// uniform grid of about [`SITES_PER_BUCKET`] sites per bucket, and each bucket counts its free
/// vehicles, so a nearest query searches rings of buckets outward from the query point, skips
/// empty buckets with one load, and stops once the next ring cannot hold anything nearer.
/// Insert and take are O(vehicles at the site); a query is O(buckets searched + sites in the
/// non-empty ones): a few dozen when the fleet is dense, at worst one pass over the buckets.
///
/// (An R-tree of the non-empty sites was measured 4x slower here: most of the dispatch step
/// went into its re-insertions as sites empty and refill.)
#[derive(Clone, Debug)]
pub struct FreeVehicles {
    site_point: Vec<Point>,
    site_vehicles: Vec<Vec<u32>>,
    vehicle_site: Vec<u32>,
    capacity: Vec<u8>,
    buckets: Buckets,
    /// Sites with at least one free vehicle, unordered, and each site's slot in it.
    occupied: Vec<u32>,
    occupied_slot: Vec<u32>,
    count: usize,
}

/// Target number of sites per bucket.
pub const SITES_PER_BUCKET: f64 = 4.0;

/// With at most this many occupied sites a query scans them directly instead of searching
/// rings of mostly empty buckets (a busy fleet at the peak).
pub const SCAN_BELOW_SITES: usize = 48;

/// A uniform grid over the sites' bounding box; static membership, dynamic free counts.
#[derive(Clone, Debug)]
struct Buckets {
    bbox: BBox,
    size: f64,
    nx: usize,
    ny: usize,
    /// Sites of bucket `b`: `sites[start[b]..start[b + 1]]`.
    start: Vec<u32>,
    sites: Vec<u32>,
    site_bucket: Vec<u32>,
    free: Vec<u32>,
}

impl Buckets {
    fn new(points: &[Point]) -> Self {
        let bbox = BBox::around(points.iter().copied())
            .unwrap_or(BBox::new(Point::default(), Point::default()));
        let area = (bbox.width() * bbox.height()).max(1.0);
        let size = (area * SITES_PER_BUCKET / points.len().max(1) as f64)
            .sqrt()
            .max(bbox.width().max(bbox.height()) / 1024.0)
            .max(1e-6);
        let nx = (bbox.width() / size) as usize + 1;
        let ny = (bbox.height() / size) as usize + 1;
        let mut b = Self {
            bbox,
            size,
            nx,
            ny,
            start: vec![0; nx * ny + 1],
            sites: vec![0; points.len()],
            site_bucket: Vec::with_capacity(points.len()),
            free: vec![0; nx * ny],
        };
        for &p in points {
            let (ix, iy) = b.coords(p);
            let k = iy * nx + ix;
            b.site_bucket.push(k as u32);
            b.start[k + 1] += 1;
        }
        for k in 0..nx * ny {
            b.start[k + 1] += b.start[k];
        }
        let mut fill = b.start.clone();
        for (site, &k) in b.site_bucket.iter().enumerate() {
            b.sites[fill[k as usize] as usize] = site as u32;
            fill[k as usize] += 1;
        }
        b
    }

    /// Bucket column and row of a point, clamped to the grid.
    fn coords(&self, p: Point) -> (usize, usize) {
        let fx = ((p.x - self.bbox.min.x) / self.size).max(0.0);
        let fy = ((p.y - self.bbox.min.y) / self.size).max(0.0);
        (
            (fx as usize).min(self.nx - 1),
            (fy as usize).min(self.ny - 1),
        )
    }

    fn sites_of(&self, k: usize) -> &[u32] {
        &self.sites[self.start[k] as usize..self.start[k + 1] as usize]
    }
}

impl FreeVehicles {
    /// An empty index over `sites`, for vehicles `0..capacities.len()` with those capacities.
    /// O(sites).
    pub fn new(sites: Vec<Point>, capacities: Vec<u8>) -> Self {
        Self {
            site_vehicles: vec![Vec::new(); sites.len()],
            buckets: Buckets::new(&sites),
            occupied: Vec::new(),
            occupied_slot: vec![NONE; sites.len()],
            site_point: sites,
            vehicle_site: vec![NONE; capacities.len()],
            capacity: capacities,
            count: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn is_free(&self, v: VehicleId) -> bool {
        self.vehicle_site[v.idx()] != NONE
    }

    /// The site a free vehicle stands at.
    pub fn site_of(&self, v: VehicleId) -> Option<u32> {
        let s = self.vehicle_site[v.idx()];
        (s != NONE).then_some(s)
    }

    pub fn capacity(&self, v: VehicleId) -> u8 {
        self.capacity[v.idx()]
    }

    pub fn site_point(&self, site: u32) -> Point {
        self.site_point[site as usize]
    }

    /// Marks `v` free at `site`.
    ///
    /// # Panics
    /// If `v` is already free (a vehicle cannot be in two places).
    pub fn insert(&mut self, v: VehicleId, site: u32) {
        assert!(!self.is_free(v), "vehicle {} is already free", v.0);
        let list = &mut self.site_vehicles[site as usize];
        if list.is_empty() {
            self.occupied_slot[site as usize] = self.occupied.len() as u32;
            self.occupied.push(site);
        }
        let at = list.partition_point(|&x| x < v.0);
        list.insert(at, v.0);
        self.buckets.free[self.buckets.site_bucket[site as usize] as usize] += 1;
        self.vehicle_site[v.idx()] = site;
        self.count += 1;
    }

    /// Removes `v` from the free set; false if it was not free.
    pub fn take(&mut self, v: VehicleId) -> bool {
        let site = self.vehicle_site[v.idx()];
        if site == NONE {
            return false;
        }
        let list = &mut self.site_vehicles[site as usize];
        let at = list.binary_search(&v.0).expect("index is consistent");
        list.remove(at);
        if list.is_empty() {
            let slot = self.occupied_slot[site as usize] as usize;
            self.occupied.swap_remove(slot);
            if let Some(&moved) = self.occupied.get(slot) {
                self.occupied_slot[moved as usize] = slot as u32;
            }
            self.occupied_slot[site as usize] = NONE;
        }
        self.buckets.free[self.buckets.site_bucket[site as usize] as usize] -= 1;
        self.vehicle_site[v.idx()] = NONE;
        self.count -= 1;
        true
    }

    /// Every free vehicle with its position and capacity, in id order. O(all vehicles).
    pub fn iter(&self) -> impl Iterator<Item = (VehicleId, Point, u8)> + '_ {
        self.vehicle_site
            .iter()
            .enumerate()
            .filter(|(_, s)| **s != NONE)
            .map(|(v, &s)| {
                (
                    VehicleId(v as u32),
                    self.site_point[s as usize],
                    self.capacity[v],
                )
            })
    }

    /// The free vehicle nearest to `p` with capacity >= `passengers`; ties (equal squared
    /// distance) go to the lowest id.
    pub fn nearest(&self, p: Point, passengers: u8) -> Option<VehicleId> {
        if self.count == 0 {
            return None;
        }
        let mut best: Option<(f64, u32)> = None;
        if self.occupied.len() <= SCAN_BELOW_SITES {
            for &site in &self.occupied {
                self.consider_site(site, p, passengers, &mut best);
            }
            return best.map(|(_, v)| VehicleId(v));
        }
        let b = &self.buckets;
        let (cx, cy) = b.coords(p);
        // Distance from p to the border of its own bucket: every bucket of ring r >= 1 lies at
        // least (r - 1) * size + edge away. Outside the grid no such bound holds: search all.
        let inside = b.bbox.contains(p);
        let x0 = b.bbox.min.x + cx as f64 * b.size;
        let y0 = b.bbox.min.y + cy as f64 * b.size;
        let edge = (p.x - x0)
            .min(x0 + b.size - p.x)
            .min(p.y - y0)
            .min(y0 + b.size - p.y)
            .max(0.0);
        let rings = b.nx.max(b.ny);
        for r in 0..=rings {
            if let Some((bd, _)) = best
                && inside
                && r >= 1
            {
                let lb = (r - 1) as f64 * b.size + edge;
                if lb * lb > bd * (1.0 + 1e-9) + 1e-9 {
                    break;
                }
            }
            let (r, cx, cy) = (r as isize, cx as isize, cy as isize);
            for iy in (cy - r).max(0)..=(cy + r).min(b.ny as isize - 1) {
                // Whole rows on the top and bottom of the ring, two cells elsewhere.
                let edge_row = iy == cy - r || iy == cy + r;
                let step = if edge_row || r == 0 { 1 } else { 2 * r };
                let mut ix = cx - r;
                while ix <= cx + r {
                    if ix >= 0 && (ix as usize) < b.nx {
                        let k = iy as usize * b.nx + ix as usize;
                        if b.free[k] > 0 {
                            self.best_in_bucket(k, p, passengers, &mut best);
                        }
                    }
                    ix += step;
                }
            }
        }
        best.map(|(_, v)| VehicleId(v))
    }

    fn best_in_bucket(&self, k: usize, p: Point, passengers: u8, best: &mut Option<(f64, u32)>) {
        for &site in self.buckets.sites_of(k) {
            self.consider_site(site, p, passengers, best);
        }
    }

    /// Offers the lowest-id vehicle of `site` that seats `passengers` as a candidate.
    #[inline]
    fn consider_site(&self, site: u32, p: Point, passengers: u8, best: &mut Option<(f64, u32)>) {
        let list = &self.site_vehicles[site as usize];
        let Some(&v) = list
            .iter()
            .find(|&&v| self.capacity[v as usize] >= passengers)
        else {
            return;
        };
        let d = self.site_point[site as usize].distance2(p);
        if best.is_none_or(|b| (d, v) < b) {
            *best = Some((d, v));
        }
    }
}

/// The dispatchers a run can pick by name (`fleetrl eval --dispatcher`, the training worlds).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum DispatcherKind {
    /// [`GreedyNearest`]: each request in arrival order takes its nearest free vehicle.
    #[default]
    Greedy,
    /// [`BatchedNearest`]: closest pair first over the minute's batch.
    Batched,
}

impl DispatcherKind {
    pub const ALL: [DispatcherKind; 2] = [DispatcherKind::Greedy, DispatcherKind::Batched];

    pub const fn name(self) -> &'static str {
        match self {
            DispatcherKind::Greedy => "greedy",
            DispatcherKind::Batched => "batched",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    pub fn build(self) -> Box<dyn Dispatcher> {
        match self {
            DispatcherKind::Greedy => Box::new(GreedyNearest),
            DispatcherKind::Batched => Box::new(BatchedNearest::default()),
        }
    }
}

/// The operator's dispatcher, a black box to the rebalancer.
pub trait Dispatcher: Send {
    fn name(&self) -> &'static str;

    /// The same dispatcher in its present state, for a run forked from this one
    /// ([`crate::sim::Simulator::fork`]).
    fn boxed_clone(&self) -> Box<dyn Dispatcher>;

    /// Assigns free vehicles to `requests` (in arrival order). Must `take` every vehicle it
    /// assigns out of `free` and push one [`Assignment`] per served request onto `out`; the
    /// simulator rejects anything else.
    fn dispatch(
        &mut self,
        requests: &[PendingRequest],
        free: &mut FreeVehicles,
        out: &mut Vec<Assignment>,
    );
}

/// The paper's greedy dispatcher over the spatial index.
#[derive(Clone, Copy, Debug, Default)]
pub struct GreedyNearest;

impl Dispatcher for GreedyNearest {
    fn name(&self) -> &'static str {
        "greedy-nearest"
    }

    fn boxed_clone(&self) -> Box<dyn Dispatcher> {
        Box::new(*self)
    }

    fn dispatch(
        &mut self,
        requests: &[PendingRequest],
        free: &mut FreeVehicles,
        out: &mut Vec<Assignment>,
    ) {
        for r in requests {
            if free.is_empty() {
                break;
            }
            if let Some(v) = free.nearest(r.origin, r.passengers) {
                free.take(v);
                out.push(Assignment {
                    request: r.id,
                    vehicle: v,
                });
            }
        }
    }
}

/// A batched assignment every dispatch: the waiting customers as one batch, then the waiting
/// rebalancing requests as another, each matched closest pair first (the request whose nearest
/// free vehicle is nearest of all gets it, then the next), rather than in arrival order. The
/// global greedy heuristic of batch-matching dispatchers (DiDi's and Uber's batched matching
/// solve the same pairing as an assignment problem). A heap of each request's nearest free
/// vehicle; a request whose vehicle went to another looks again: O((requests + conflicts) x a
/// nearest query).
#[derive(Clone, Debug, Default)]
pub struct BatchedNearest {
    heap: std::collections::BinaryHeap<std::cmp::Reverse<(OrdF64, usize, u32)>>,
}

/// A total order on distances for the heap (they are finite).
#[derive(Clone, Copy, Debug, PartialEq)]
struct OrdF64(f64);

impl Eq for OrdF64 {}

impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for OrdF64 {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

impl BatchedNearest {
    fn batch(
        &mut self,
        requests: &[PendingRequest],
        free: &mut FreeVehicles,
        out: &mut Vec<Assignment>,
    ) {
        use std::cmp::Reverse;
        self.heap.clear();
        let push = |heap: &mut std::collections::BinaryHeap<_>, free: &FreeVehicles, i: usize| {
            let r: &PendingRequest = &requests[i];
            if let Some(v) = free.nearest(r.origin, r.passengers) {
                let site = free.site_of(v).expect("a nearest vehicle is free");
                let d = free.site_point(site).distance2(r.origin);
                heap.push(Reverse((OrdF64(d), i, v.0)));
            }
        };
        for i in 0..requests.len() {
            push(&mut self.heap, free, i);
        }
        while let Some(Reverse((_, i, v))) = self.heap.pop() {
            let v = VehicleId(v);
            if free.take(v) {
                out.push(Assignment {
                    request: requests[i].id,
                    vehicle: v,
                });
            } else if !free.is_empty() {
                push(&mut self.heap, free, i);
            }
        }
    }
}

impl Dispatcher for BatchedNearest {
    fn name(&self) -> &'static str {
        "batched-nearest"
    }

    fn boxed_clone(&self) -> Box<dyn Dispatcher> {
        Box::new(self.clone())
    }

    fn dispatch(
        &mut self,
        requests: &[PendingRequest],
        free: &mut FreeVehicles,
        out: &mut Vec<Assignment>,
    ) {
        let (customers, rebalancing): (Vec<PendingRequest>, Vec<PendingRequest>) =
            requests.iter().partition(|r| r.passengers > 0);
        self.batch(&customers, free, out);
        self.batch(&rebalancing, free, out);
    }
}

/// The same rule by scanning every free vehicle: O(requests x vehicles). The reference the
/// property tests compare [`GreedyNearest`] against.
#[derive(Clone, Copy, Debug, Default)]
pub struct BruteForceNearest;

impl Dispatcher for BruteForceNearest {
    fn name(&self) -> &'static str {
        "brute-force-nearest"
    }

    fn boxed_clone(&self) -> Box<dyn Dispatcher> {
        Box::new(*self)
    }

    fn dispatch(
        &mut self,
        requests: &[PendingRequest],
        free: &mut FreeVehicles,
        out: &mut Vec<Assignment>,
    ) {
        for r in requests {
            let best = free
                .iter()
                .filter(|(_, _, cap)| *cap >= r.passengers)
                .map(|(v, p, _)| (p.distance2(r.origin), v))
                .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            if let Some((_, v)) = best {
                free.take(v);
                out.push(Assignment {
                    request: r.id,
                    vehicle: v,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn run(
        d: &mut dyn Dispatcher,
        free: &mut FreeVehicles,
        reqs: &[PendingRequest],
    ) -> Vec<Assignment> {
        let mut out = Vec::new();
        d.dispatch(reqs, free, &mut out);
        out
    }

    #[test]
    fn nearest_respects_capacity_and_breaks_ties_by_id() {
        let sites = vec![
            Point::new(0.0, 0.0),
            Point::new(10.0, 0.0),
            Point::new(-10.0, 0.0),
        ];
        let mut free = FreeVehicles::new(sites, vec![4, 2, 4, 4]);
        free.insert(VehicleId(3), 1);
        free.insert(VehicleId(1), 0);
        free.insert(VehicleId(2), 2);
        // Vehicle 1 is closest but seats 2; 3 and 2 are equally far: 2 wins on id.
        assert_eq!(free.nearest(Point::new(0.0, 0.0), 3), Some(VehicleId(2)));
        assert_eq!(free.nearest(Point::new(0.0, 0.0), 1), Some(VehicleId(1)));
        assert_eq!(free.nearest(Point::new(0.0, 0.0), 5), None);
        assert!(free.take(VehicleId(2)));
        assert!(!free.take(VehicleId(2)));
        assert_eq!(free.nearest(Point::new(0.0, 0.0), 3), Some(VehicleId(3)));
        assert_eq!(free.len(), 2);
    }

    #[test]
    #[should_panic(expected = "already free")]
    fn a_vehicle_cannot_be_free_twice() {
        let mut free = FreeVehicles::new(vec![Point::new(0.0, 0.0)], vec![4]);
        free.insert(VehicleId(0), 0);
        free.insert(VehicleId(0), 0);
    }

    #[test]
    fn greedy_serves_in_arrival_order() {
        let sites = vec![Point::new(0.0, 0.0), Point::new(100.0, 0.0)];
        let mut free = FreeVehicles::new(sites, vec![4]);
        free.insert(VehicleId(0), 0);
        let reqs = [
            PendingRequest {
                id: RequestId(7),
                origin: Point::new(100.0, 0.0),
                passengers: 1,
            },
            PendingRequest {
                id: RequestId(8),
                origin: Point::new(0.0, 0.0),
                passengers: 1,
            },
        ];
        let out = run(&mut GreedyNearest, &mut free, &reqs);
        assert_eq!(
            out,
            vec![Assignment {
                request: RequestId(7),
                vehicle: VehicleId(0)
            }]
        );
        assert!(free.is_empty());
    }

    #[test]
    fn batched_matches_the_closest_pair_first_and_customers_before_rebalancing() {
        let at = |x: f64| Point::new(x, 0.0);
        let sites = vec![at(9.0), at(30.0), at(100.0)];
        let mut free = FreeVehicles::new(sites, vec![4, 4, 4]);
        free.insert(VehicleId(0), 0);
        free.insert(VehicleId(1), 1);
        free.insert(VehicleId(2), 2);
        let req = |id, x, passengers| PendingRequest {
            id: RequestId(id),
            origin: at(x),
            passengers,
        };
        // A rebalancing request right at vehicle 2, then two customers: 1 at x = 0 came first,
        // 2 at x = 10 is nearest to vehicle 0 of every pair.
        let reqs = [req(5, 100.0, 0), req(1, 0.0, 1), req(2, 10.0, 1)];
        let mut greedy = free.clone();
        let by_arrival = run(&mut GreedyNearest, &mut greedy, &reqs[1..]);
        assert_eq!(
            by_arrival[0].vehicle,
            VehicleId(0),
            "arrival order: 1 takes 9"
        );
        let out = run(&mut BatchedNearest::default(), &mut free, &reqs);
        let got: Vec<(u32, u32)> = out.iter().map(|a| (a.request.0, a.vehicle.0)).collect();
        assert_eq!(got, vec![(2, 0), (1, 1), (5, 2)]);
        assert!(free.is_empty());
    }

    proptest! {
        #[test]
        fn batched_is_a_maximal_matching_of_seats(
            sites in proptest::collection::vec((0i32..16, 0i32..16), 1..100),
            vehicles in proptest::collection::vec((0usize..100, 1u8..5), 0..120),
            requests in proptest::collection::vec((-4i32..36, -4i32..36, 0u8..5), 0..60),
        ) {
            let pts: Vec<Point> = sites.iter().map(|&(x, y)| Point::new(x as f64 * 50.0, y as f64 * 50.0)).collect();
            let caps: Vec<u8> = vehicles.iter().map(|v| v.1).collect();
            let mut free = FreeVehicles::new(pts.clone(), caps);
            for (i, &(s, _)) in vehicles.iter().enumerate() {
                free.insert(VehicleId(i as u32), (s % pts.len()) as u32);
            }
            let reqs: Vec<PendingRequest> = requests.iter().enumerate().map(|(i, &(x, y, p))| PendingRequest {
                id: RequestId(i as u32),
                origin: Point::new(x as f64 * 25.0, y as f64 * 25.0),
                passengers: p,
            }).collect();
            let mut batched_free = free.clone();
            let batched = run(&mut BatchedNearest::default(), &mut batched_free, &reqs);
            let mut seen_v = std::collections::HashSet::new();
            let mut seen_r = std::collections::HashSet::new();
            for a in &batched {
                prop_assert!(seen_v.insert(a.vehicle) && seen_r.insert(a.request));
                prop_assert!(free.capacity(a.vehicle) >= reqs[a.request.idx()].passengers);
                prop_assert!(!batched_free.is_free(a.vehicle));
            }
            // Every vehicle that could seat a request left unserved is taken.
            for r in reqs.iter().filter(|r| !seen_r.contains(&r.id)) {
                prop_assert!(batched_free.nearest(r.origin, r.passengers).is_none());
            }
            prop_assert_eq!(batched_free.len(), free.len() - batched.len());
        }
    }

    proptest! {
        #[test]
        fn spatial_index_dispatch_equals_brute_force(
            // Few distinct coordinates, so exact ties are common.
            // Up to 300 sites on a 16x16 lattice (duplicates included) so queries take both
            // the direct scan (few occupied sites) and the bucket-ring search.
            sites in proptest::collection::vec((0i32..16, 0i32..16), 1..300),
            vehicles in proptest::collection::vec((0usize..300, 1u8..5, any::<bool>()), 0..400),
            // Requests on a half-step lattice (many sit exactly between two sites), some
            // outside the sites' bounding box.
            requests in proptest::collection::vec((-4i32..36, -4i32..36, 0u8..5), 0..60),
        ) {
            let pts: Vec<Point> = sites.iter().map(|&(x, y)| Point::new(x as f64 * 50.0, y as f64 * 50.0)).collect();
            let caps: Vec<u8> = vehicles.iter().map(|v| v.1).collect();
            let mut a = FreeVehicles::new(pts.clone(), caps.clone());
            for (i, &(s, _, is_free)) in vehicles.iter().enumerate() {
                if is_free {
                    a.insert(VehicleId(i as u32), (s % pts.len()) as u32);
                }
            }
            let mut b = a.clone();
            let reqs: Vec<PendingRequest> = requests.iter().enumerate().map(|(i, &(x, y, n))| PendingRequest {
                id: RequestId(i as u32),
                origin: Point::new(x as f64 * 25.0, y as f64 * 25.0),
                passengers: n,
            }).collect();
            let fast = run(&mut GreedyNearest, &mut a, &reqs);
            let slow = run(&mut BruteForceNearest, &mut b, &reqs);
            prop_assert_eq!(&fast, &slow);
            prop_assert_eq!(a.len(), b.len());
        }
    }
}
