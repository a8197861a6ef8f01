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

/// A WGS84 box, degrees, always in one order: `min_lat, min_lon, max_lat, max_lon` (south,
/// west, north, east). The CLI's `--bbox`, the service's `bbox` and `FLEETRL_BBOX`, the
/// model's `fleetrl.bbox_latlon` and the API's JSON all take and give it in this order, as the
/// array `[min_lat, min_lon, max_lat, max_lon]`. Construction validates it: finite, latitudes
/// in [-90, 90], longitudes in [-180, 180], min < max on both axes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "[f64; 4]", into = "[f64; 4]")]
pub struct LatLonBox {
    min: LatLon,
    max: LatLon,
}

/// Why four numbers are not a [`LatLonBox`].
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error(
    "{0}: a box is min_lat,min_lon,max_lat,max_lon in degrees, latitudes in [-90, 90], \
     longitudes in [-180, 180], min < max"
)]
pub struct LatLonBoxError(String);

impl LatLonBox {
    /// # Errors
    /// When the box is not finite, out of range or empty (see the type's docs).
    pub fn new(
        min_lat: f64,
        min_lon: f64,
        max_lat: f64,
        max_lon: f64,
    ) -> Result<Self, LatLonBoxError> {
        let v = [min_lat, min_lon, max_lat, max_lon];
        let why = if !v.iter().all(|x| x.is_finite()) {
            Some("not finite")
        } else if !(-90.0..=90.0).contains(&min_lat) || !(-90.0..=90.0).contains(&max_lat) {
            Some("latitude out of range")
        } else if !(-180.0..=180.0).contains(&min_lon) || !(-180.0..=180.0).contains(&max_lon) {
            Some("longitude out of range")
        } else if min_lat >= max_lat || min_lon >= max_lon {
            Some("min is not below max")
        } else {
            None
        };
        match why {
            Some(w) => Err(LatLonBoxError(format!("{w} in {v:?}"))),
            None => Ok(Self {
                min: LatLon {
                    lat: min_lat,
                    lon: min_lon,
                },
                max: LatLon {
                    lat: max_lat,
                    lon: max_lon,
                },
            }),
        }
    }

    /// Parses `min_lat,min_lon,max_lat,max_lon`; spaces and enclosing brackets are allowed
    /// (`[41.86, -87.69, 41.93, -87.60]`).
    ///
    /// # Errors
    /// When `s` is not four numbers, or they are not a box.
    pub fn parse(s: &str) -> Result<Self, LatLonBoxError> {
        let v: Vec<f64> = s
            .trim()
            .trim_start_matches('[')
            .trim_end_matches(']')
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| LatLonBoxError(format!("not four numbers: {s:?}")))?;
        let [a, b, c, d] = v[..] else {
            return Err(LatLonBoxError(format!("not four numbers: {s:?}")));
        };
        Self::new(a, b, c, d)
    }

    /// South-west corner.
    pub const fn min(&self) -> LatLon {
        self.min
    }

    /// North-east corner.
    pub const fn max(&self) -> LatLon {
        self.max
    }

    pub fn center(&self) -> LatLon {
        LatLon {
            lat: (self.min.lat + self.max.lat) / 2.0,
            lon: (self.min.lon + self.max.lon) / 2.0,
        }
    }

    /// `[min_lat, min_lon, max_lat, max_lon]`.
    pub const fn to_array(self) -> [f64; 4] {
        [self.min.lat, self.min.lon, self.max.lat, self.max.lon]
    }

    pub fn contains(&self, p: LatLon) -> bool {
        (self.min.lat..=self.max.lat).contains(&p.lat)
            && (self.min.lon..=self.max.lon).contains(&p.lon)
    }

    /// Whether this box holds all of `other`, to within `tol_deg` on every side.
    pub fn covers(&self, other: &LatLonBox, tol_deg: f64) -> bool {
        self.min.lat <= other.min.lat + tol_deg
            && self.min.lon <= other.min.lon + tol_deg
            && self.max.lat + tol_deg >= other.max.lat
            && self.max.lon + tol_deg >= other.max.lon
    }

    /// Whether `other` is this box to within `tol_deg` on every side.
    pub fn approx_eq(&self, other: &LatLonBox, tol_deg: f64) -> bool {
        self.to_array()
            .iter()
            .zip(other.to_array())
            .all(|(a, b)| (a - b).abs() <= tol_deg)
    }
}

impl TryFrom<[f64; 4]> for LatLonBox {
    type Error = LatLonBoxError;

    fn try_from([a, b, c, d]: [f64; 4]) -> Result<Self, Self::Error> {
        Self::new(a, b, c, d)
    }
}

impl From<LatLonBox> for [f64; 4] {
    fn from(b: LatLonBox) -> Self {
        b.to_array()
    }
}

impl std::fmt::Display for LatLonBox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [a, b, c, d] = self.to_array();
        write!(f, "[{a}, {b}, {c}, {d}]")
    }
}

impl std::str::FromStr for LatLonBox {
    type Err = LatLonBoxError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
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

    #[test]
    fn a_latlon_box_has_one_order_and_is_validated() {
        let b = LatLonBox::parse("[41.86, -87.69, 41.93, -87.60]").unwrap();
        assert_eq!(b, LatLonBox::parse("41.86,-87.69,41.93,-87.60").unwrap());
        assert_eq!(b.to_array(), [41.86, -87.69, 41.93, -87.60]);
        assert_eq!(
            b.min(),
            LatLon {
                lat: 41.86,
                lon: -87.69
            }
        );
        assert!(b.contains(LatLon {
            lat: 41.9,
            lon: -87.65
        }));
        assert!(!b.contains(LatLon {
            lat: 41.9,
            lon: -87.5
        }));
        let inner = LatLonBox::new(41.87, -87.68, 41.93, -87.60).unwrap();
        assert!(b.covers(&inner, 1e-9) && !inner.covers(&b, 1e-9));
        // The other order (lat0,lat1,lon0,lon1) is refused: its "min_lon" is above its "max_lat".
        let e = LatLonBox::parse("41.86,41.93,-87.69,-87.60").unwrap_err();
        assert!(
            e.to_string().contains("min_lat,min_lon,max_lat,max_lon"),
            "{e}"
        );
        for bad in [
            "1,2,3",
            "a,b,c,d",
            "91,0,92,1",
            "0,0,0,1",
            "0,181,1,182",
            "NaN,0,1,1",
        ] {
            assert!(LatLonBox::parse(bad).is_err(), "{bad}");
        }
        // JSON and TOML see the array.
        assert_eq!(
            serde_json::to_string(&b).unwrap(),
            "[41.86,-87.69,41.93,-87.6]"
        );
        let back: LatLonBox = serde_json::from_str("[41.86,-87.69,41.93,-87.6]").unwrap();
        assert_eq!(back, b);
        assert!(serde_json::from_str::<LatLonBox>("[1,0,0,1]").is_err());
    }
}
