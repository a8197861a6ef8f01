//! The paper's grid view: `g` (point -> cell), `G` (entities -> per-cell counts) and `G^-1`
//! (per-cell counts -> that many points uniformly at random inside each cell).
//!
//! Cells are numbered row-major from the south-west corner: `CellId(iy * nx + ix)`, `ix` along
//! x (east), `iy` along y (north). A [`CountGrid`] stores its counts in the same order, so it
//! reads as an image with `ny` rows of `nx` pixels.

use crate::geom::{BBox, Point};
use crate::network::{NodeId, RoadNetwork};
use rand::RngExt;
use rstar::RTree;
use rstar::primitives::GeomWithData;
use serde::{Deserialize, Serialize};

index_id!(
    /// Index of a grid cell: `iy * nx + ix`.
    CellId
);

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Error {
    #[error("grid must have at least 1x1 cells, got {nx}x{ny}")]
    Empty { nx: usize, ny: usize },
    #[error("grid bounding box must be finite with positive width and height, got {0:?}")]
    BadBBox(BBox),
    #[error("count matrix is {got} cells, the grid has {expected}")]
    Shape { expected: usize, got: usize },
}

/// A regular `nx` x `ny` partition of a bounding box.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    nx: usize,
    ny: usize,
    bbox: BBox,
}

impl Grid {
    /// # Errors
    /// [`Error::Empty`] for a zero dimension, [`Error::BadBBox`] for a degenerate box.
    pub fn new(nx: usize, ny: usize, bbox: BBox) -> Result<Self, Error> {
        if nx == 0 || ny == 0 {
            return Err(Error::Empty { nx, ny });
        }
        let finite = bbox.min.is_finite() && bbox.max.is_finite();
        if !finite || bbox.width() <= 0.0 || bbox.height() <= 0.0 {
            return Err(Error::BadBBox(bbox));
        }
        Ok(Self { nx, ny, bbox })
    }

    pub fn nx(&self) -> usize {
        self.nx
    }

    pub fn ny(&self) -> usize {
        self.ny
    }

    pub fn bbox(&self) -> BBox {
        self.bbox
    }

    pub fn cell_count(&self) -> usize {
        self.nx * self.ny
    }

    /// The side of a square of a cell's area, metres: the distance a move of one cell covers.
    pub fn cell_side_m(&self) -> f64 {
        (self.cell_w() * self.cell_h()).sqrt()
    }

    fn cell_w(&self) -> f64 {
        self.bbox.width() / self.nx as f64
    }

    fn cell_h(&self) -> f64 {
        self.bbox.height() / self.ny as f64
    }

    /// `g`: the cell holding `p`, or `None` outside the box. Points on the east or north edge of
    /// the box belong to the last column or row.
    #[inline]
    pub fn cell_of(&self, p: Point) -> Option<CellId> {
        if !self.bbox.contains(p) {
            return None;
        }
        let ix = (((p.x - self.bbox.min.x) / self.cell_w()) as usize).min(self.nx - 1);
        let iy = (((p.y - self.bbox.min.y) / self.cell_h()) as usize).min(self.ny - 1);
        Some(CellId((iy * self.nx + ix) as u32))
    }

    /// `g` for points known to be near the box (the simulator's nodes): clamps to the edge cells.
    #[inline]
    pub fn cell_of_clamped(&self, p: Point) -> CellId {
        let fx = ((p.x - self.bbox.min.x) / self.cell_w()).max(0.0);
        let fy = ((p.y - self.bbox.min.y) / self.cell_h()).max(0.0);
        let ix = (fx as usize).min(self.nx - 1);
        let iy = (fy as usize).min(self.ny - 1);
        CellId((iy * self.nx + ix) as u32)
    }

    /// The `(ix, iy)` of a cell.
    pub fn coords(&self, c: CellId) -> (usize, usize) {
        (c.idx() % self.nx, c.idx() / self.nx)
    }

    /// The rectangle covered by a cell.
    pub fn cell_bounds(&self, c: CellId) -> BBox {
        let (ix, iy) = self.coords(c);
        let (w, h) = (self.cell_w(), self.cell_h());
        let min = Point::new(
            self.bbox.min.x + ix as f64 * w,
            self.bbox.min.y + iy as f64 * h,
        );
        BBox::new(min, Point::new(min.x + w, min.y + h))
    }

    pub fn cell_center(&self, c: CellId) -> Point {
        let b = self.cell_bounds(c);
        b.min.lerp(b.max, 0.5)
    }

    /// An all-zero count matrix of this grid's shape.
    pub fn zeros(&self) -> CountGrid {
        CountGrid::zeros(self.nx, self.ny)
    }

    /// `G`: per-cell counts of `points`. Also returns how many fell outside the box.
    pub fn aggregate(&self, points: impl IntoIterator<Item = Point>) -> (CountGrid, usize) {
        let mut counts = self.zeros();
        let mut outside = 0;
        for p in points {
            match self.cell_of(p) {
                Some(c) => counts.counts[c.idx()] += 1,
                None => outside += 1,
            }
        }
        (counts, outside)
    }

    /// A point drawn uniformly inside cell `c` (and mapped back to `c` by [`cell_of`](Self::cell_of)).
    pub fn sample_in_cell<R: rand::Rng + ?Sized>(&self, c: CellId, rng: &mut R) -> Point {
        let b = self.cell_bounds(c);
        for _ in 0..8 {
            let p = Point::new(
                b.min.x + rng.random::<f64>() * b.width(),
                b.min.y + rng.random::<f64>() * b.height(),
            );
            // Float rounding can put a point drawn at the very edge into the neighbour.
            if self.cell_of(p) == Some(c) {
                return p;
            }
        }
        b.min.lerp(b.max, 0.5)
    }

    /// `G^-1`: for every cell, `counts[cell]` points uniformly at random inside it, in cell order.
    ///
    /// # Errors
    /// [`Error::Shape`] when `counts` is not this grid's shape.
    pub fn disaggregate<R: rand::Rng + ?Sized>(
        &self,
        counts: &CountGrid,
        rng: &mut R,
    ) -> Result<Vec<(CellId, Point)>, Error> {
        if counts.counts.len() != self.cell_count() {
            return Err(Error::Shape {
                expected: self.cell_count(),
                got: counts.counts.len(),
            });
        }
        let mut out = Vec::with_capacity(counts.total() as usize);
        for (i, &k) in counts.counts.iter().enumerate() {
            let c = CellId(i as u32);
            for _ in 0..k {
                out.push((c, self.sample_in_cell(c, rng)));
            }
        }
        Ok(out)
    }
}

/// A per-cell count matrix, row-major (`ny` rows of `nx`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CountGrid {
    nx: usize,
    ny: usize,
    counts: Vec<u32>,
}

impl CountGrid {
    pub fn zeros(nx: usize, ny: usize) -> Self {
        Self {
            nx,
            ny,
            counts: vec![0; nx * ny],
        }
    }

    /// # Errors
    /// [`Error::Shape`] unless `counts.len() == nx * ny`.
    pub fn from_vec(nx: usize, ny: usize, counts: Vec<u32>) -> Result<Self, Error> {
        if counts.len() != nx * ny {
            return Err(Error::Shape {
                expected: nx * ny,
                got: counts.len(),
            });
        }
        Ok(Self { nx, ny, counts })
    }

    pub fn nx(&self) -> usize {
        self.nx
    }

    pub fn ny(&self) -> usize {
        self.ny
    }

    pub fn as_slice(&self) -> &[u32] {
        &self.counts
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().map(|&c| c as u64).sum()
    }

    #[inline]
    pub fn get(&self, c: CellId) -> u32 {
        self.counts[c.idx()]
    }

    #[inline]
    pub fn add(&mut self, c: CellId, k: u32) {
        self.counts[c.idx()] += k;
    }

    pub fn clear(&mut self) {
        self.counts.fill(0);
    }

    /// The matrix times `factor`, rounded so the total is `round(total * factor)` and each cell
    /// gets its floor plus, by largest remainder (ties to the lower cell), one of the leftovers.
    pub fn scaled(&self, factor: f64) -> CountGrid {
        let exact: Vec<f64> = self.counts.iter().map(|&c| c as f64 * factor).collect();
        let target = (self.total() as f64 * factor).round() as u64;
        Self::apportion(self.nx, self.ny, &exact, target)
    }

    /// Integer counts close to `exact` (non-negative reals per cell, row-major) summing to
    /// `total`, by largest remainder: each cell gets the floor of its share of `total`, and the
    /// cells with the largest remainders one more (ties to the lower cell index).
    ///
    /// # Panics
    /// When `exact` does not have `nx * ny` entries.
    pub fn apportion(nx: usize, ny: usize, exact: &[f64], total: u64) -> CountGrid {
        assert_eq!(exact.len(), nx * ny, "one entry per cell");
        let sum: f64 = exact.iter().map(|x| x.max(0.0)).sum();
        let scale = if sum > 0.0 { total as f64 / sum } else { 0.0 };
        let want: Vec<f64> = exact.iter().map(|x| x.max(0.0) * scale).collect();
        let mut counts: Vec<u32> = want.iter().map(|x| x.floor() as u32).collect();
        let have: u64 = counts.iter().map(|&c| c as u64).sum();
        let target = if sum > 0.0 { total } else { 0 };
        let mut order: Vec<usize> = (0..counts.len()).collect();
        order.sort_by(|&a, &b| {
            let (ra, rb) = (want[a] - want[a].floor(), want[b] - want[b].floor());
            rb.total_cmp(&ra).then(a.cmp(&b))
        });
        for &i in order.iter().take(target.saturating_sub(have) as usize) {
            counts[i] += 1;
        }
        CountGrid { nx, ny, counts }
    }
}

/// Snaps points to network nodes, preferring a node inside the point's own cell: the nearest
/// node of the cell when it has any, else the nearest node anywhere.
#[derive(Clone)]
pub struct Snapper {
    grid: Grid,
    cell_nodes: Vec<Vec<NodeId>>,
    points: Vec<Point>,
    tree: RTree<GeomWithData<[f64; 2], u32>>,
}

impl Snapper {
    /// O(n log n) in network nodes.
    pub fn new(grid: Grid, network: &RoadNetwork) -> Self {
        Self::from_points(grid, network.points().to_vec())
    }

    /// Over node positions in the grid's plane (node `i` at `points[i]`; the service projects
    /// an operator's network into its own area's plane). O(n log n).
    ///
    /// # Panics
    /// Without points.
    pub fn from_points(grid: Grid, points: Vec<Point>) -> Self {
        assert!(!points.is_empty(), "a snapper needs at least one node");
        let mut cell_nodes = vec![Vec::new(); grid.cell_count()];
        for (i, &p) in points.iter().enumerate() {
            if let Some(c) = grid.cell_of(p) {
                cell_nodes[c.idx()].push(NodeId(i as u32));
            }
        }
        let tree = RTree::bulk_load(
            points
                .iter()
                .enumerate()
                .map(|(i, p)| GeomWithData::new([p.x, p.y], i as u32))
                .collect(),
        );
        Self {
            grid,
            cell_nodes,
            points,
            tree,
        }
    }

    /// Nodes lying inside cell `c`.
    pub fn nodes_in(&self, c: CellId) -> &[NodeId] {
        &self.cell_nodes[c.idx()]
    }

    /// The node for a point drawn in cell `c`. O(nodes in the cell), or O(log n) when it has none.
    pub fn snap(&self, c: CellId, p: Point) -> NodeId {
        let mut best: Option<(f64, NodeId)> = None;
        for &n in &self.cell_nodes[c.idx()] {
            let d = self.points[n.idx()].distance2(p);
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, n));
            }
        }
        if let Some((_, n)) = best {
            return n;
        }
        self.nearest(p)
    }

    /// The nearest node to `p` anywhere (ties to the lower id).
    pub fn nearest(&self, p: Point) -> NodeId {
        let mut best: Option<(f64, u32)> = None;
        for (item, d_tree) in self.tree.nearest_neighbor_iter_with_distance_2([p.x, p.y]) {
            if let Some((bd, _)) = best
                && d_tree > bd * (1.0 + 1e-9) + 1e-9
            {
                break;
            }
            let d = self.points[item.data as usize].distance2(p);
            if best.is_none_or(|(bd, bn)| (d, item.data) < (bd, bn)) {
                best = Some((d, item.data));
            }
        }
        NodeId(best.expect("network has nodes").1)
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand::rngs::Xoshiro256PlusPlus;

    fn grid5() -> Grid {
        Grid::new(
            5,
            5,
            BBox::new(Point::new(0.0, 0.0), Point::new(5000.0, 5000.0)),
        )
        .unwrap()
    }

    #[test]
    fn g_maps_points_to_row_major_cells() {
        let g = grid5();
        assert_eq!(g.cell_of(Point::new(0.0, 0.0)), Some(CellId(0)));
        assert_eq!(g.cell_of(Point::new(1500.0, 0.0)), Some(CellId(1)));
        assert_eq!(g.cell_of(Point::new(0.0, 1500.0)), Some(CellId(5)));
        assert_eq!(g.cell_of(Point::new(5000.0, 5000.0)), Some(CellId(24)));
        assert_eq!(g.cell_of(Point::new(5000.1, 10.0)), None);
        assert_eq!(g.cell_of(Point::new(f64::NAN, 10.0)), None);
        assert_eq!(g.cell_of_clamped(Point::new(-3.0, 99999.0)), CellId(20));
    }

    #[test]
    fn paper_example_1x2() {
        // The paper's simple example: a 1x2 grid of unit cells, one request at (0.2, 0.8).
        let g = Grid::new(1, 2, BBox::new(Point::new(0.0, 0.0), Point::new(1.0, 2.0))).unwrap();
        let (m, outside) = g.aggregate([Point::new(0.2, 0.8)]);
        assert_eq!((m.as_slice(), outside), (&[1, 0][..], 0));
    }

    #[test]
    fn bad_grids_are_refused() {
        let b = BBox::new(Point::new(0.0, 0.0), Point::new(0.0, 1.0));
        assert!(matches!(Grid::new(5, 5, b), Err(Error::BadBBox(_))));
        let b = BBox::new(Point::new(0.0, 0.0), Point::new(1.0, 1.0));
        assert_eq!(Grid::new(0, 5, b), Err(Error::Empty { nx: 0, ny: 5 }));
        let wrong = CountGrid::zeros(2, 2);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(0);
        assert_eq!(
            grid5().disaggregate(&wrong, &mut rng),
            Err(Error::Shape {
                expected: 25,
                got: 4
            })
        );
    }

    #[test]
    fn scaled_keeps_the_rounded_total() {
        let m = CountGrid::from_vec(3, 1, vec![1, 1, 1]).unwrap();
        let s = m.scaled(0.5);
        assert_eq!(s.total(), 2); // round(1.5) = 2
        assert_eq!(s.as_slice(), &[1, 1, 0]);
        let m = CountGrid::from_vec(2, 1, vec![3, 7]).unwrap();
        assert_eq!(m.scaled(10.0).as_slice(), &[30, 70]);
    }

    #[test]
    fn apportion_splits_a_total_by_largest_remainder() {
        let c = CountGrid::apportion(3, 1, &[0.5, 0.3, 0.2], 7);
        assert_eq!(c.as_slice(), &[4, 2, 1]); // 3.5, 2.1, 1.4: floors 3+2+1, the 0.5 gets one
        assert_eq!(CountGrid::apportion(2, 1, &[0.0, 0.0], 5).total(), 0);
        assert_eq!(
            CountGrid::apportion(2, 1, &[2.0, 6.0], 4).as_slice(),
            &[1, 3]
        );
    }

    proptest! {
        #[test]
        fn g_of_g_inverse_is_identity(
            nx in 1usize..8, ny in 1usize..8,
            w in 1.0f64..1e5, h in 1.0f64..1e5, x0 in -1e6f64..1e6, y0 in -1e6f64..1e6,
            seed in any::<u64>(),
            raw in proptest::collection::vec(0u32..20, 64),
        ) {
            let g = Grid::new(nx, ny, BBox::new(Point::new(x0, y0), Point::new(x0 + w, y0 + h))).unwrap();
            let m = CountGrid::from_vec(nx, ny, raw[..nx * ny].to_vec()).unwrap();
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
            let pts = g.disaggregate(&m, &mut rng).unwrap();
            for (c, p) in &pts {
                prop_assert_eq!(g.cell_of(*p), Some(*c));
            }
            let (back, outside) = g.aggregate(pts.into_iter().map(|(_, p)| p));
            prop_assert_eq!(outside, 0);
            prop_assert_eq!(back, m);
        }
    }
}
