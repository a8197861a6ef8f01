//! Planar geometry in metres, and the projection from WGS84 to it.
//!
//! Everything inside the simulator works in a local planar frame (x east, y north, metres), so
//! Euclidean distances, grid cells and interpolation along edges are plain arithmetic.

use serde::{Deserialize, Serialize};

/// A point in the local planar frame, in metres.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
}

impl Point {
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }

    /// Squared Euclidean distance. The dispatcher ranks vehicles by this value, so every
    /// implementation must compute it the same way (`dx*dx + dy*dy`) for ties to agree.
    #[inline]
    pub fn distance2(self, other: Point) -> f64 {
        let dx = self.x - other.x;
        let dy = self.y - other.y;
        dx * dx + dy * dy
    }

    #[inline]
    pub fn distance(self, other: Point) -> f64 {
        self.distance2(other).sqrt()
    }

    /// The point a fraction `f` (0..=1) of the way from `self` to `other`.
    #[inline]
    pub fn lerp(self, other: Point, f: f64) -> Point {
        Point::new(
            self.x + (other.x - self.x) * f,
            self.y + (other.y - self.y) * f,
        )
    }

    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

/// An axis-aligned box; `min` is inclusive, `max` inclusive too (a point on the far edge belongs
/// to the last cell of a grid).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    pub min: Point,
    pub max: Point,
}

impl BBox {
    pub fn new(min: Point, max: Point) -> Self {
        Self { min, max }
    }

    /// The smallest box holding every point. `None` for an empty iterator.
    pub fn around(points: impl IntoIterator<Item = Point>) -> Option<Self> {
        let mut it = points.into_iter();
        let first = it.next()?;
        let mut b = BBox::new(first, first);
        for p in it {
            b.min.x = b.min.x.min(p.x);
            b.min.y = b.min.y.min(p.y);
            b.max.x = b.max.x.max(p.x);
            b.max.y = b.max.y.max(p.y);
        }
        Some(b)
    }

    pub fn width(&self) -> f64 {
        self.max.x - self.min.x
    }

    pub fn height(&self) -> f64 {
        self.max.y - self.min.y
    }

    pub fn contains(&self, p: Point) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }

    /// The same box grown by `m` metres on every side.
    pub fn expanded(&self, m: f64) -> Self {
        BBox::new(
            Point::new(self.min.x - m, self.min.y - m),
            Point::new(self.max.x + m, self.max.y + m),
        )
    }
}

/// WGS84 coordinates in degrees.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    pub lat: f64,
    pub lon: f64,
}

/// Local equirectangular projection around a reference point: accurate to well under 0.5% over
/// a city (tens of km), which is all the simulator needs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Projection {
    pub origin: LatLon,
}

const EARTH_RADIUS_M: f64 = 6_371_008.8;

impl Projection {
    pub fn new(origin: LatLon) -> Self {
        Self { origin }
    }

    pub fn project(&self, p: LatLon) -> Point {
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        let coslat = self.origin.lat.to_radians().cos();
        Point::new(
            (p.lon - self.origin.lon) * k * coslat,
            (p.lat - self.origin.lat) * k,
        )
    }

    pub fn unproject(&self, p: Point) -> LatLon {
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        let coslat = self.origin.lat.to_radians().cos();
        LatLon {
            lat: self.origin.lat + p.y / k,
            lon: self.origin.lon + p.x / (k * coslat),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_round_trips_and_has_metre_scale() {
        let proj = Projection::new(LatLon {
            lat: 41.9,
            lon: -87.65,
        });
        let p = LatLon {
            lat: 41.91,
            lon: -87.64,
        };
        let xy = proj.project(p);
        // 0.01 degree of latitude is ~1112 m; of longitude at 41.9N ~828 m.
        assert!((xy.y - 1111.95).abs() < 1.0, "{xy:?}");
        assert!((xy.x - 827.6).abs() < 1.0, "{xy:?}");
        let back = proj.unproject(xy);
        assert!((back.lat - p.lat).abs() < 1e-12 && (back.lon - p.lon).abs() < 1e-12);
    }

    #[test]
    fn bbox_around_points() {
        let b = BBox::around([Point::new(1.0, 5.0), Point::new(-2.0, 3.0)]).unwrap();
        assert_eq!(b.min, Point::new(-2.0, 3.0));
        assert_eq!(b.max, Point::new(1.0, 5.0));
        assert!(b.contains(Point::new(0.0, 4.0)));
        assert!(!b.contains(Point::new(0.0, 6.0)));
        assert!(BBox::around([]).is_none());
    }
}
