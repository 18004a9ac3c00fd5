//! WGS84 geodesy: exact conversions between geodetic coordinates, ECEF and a local East-North-Up frame.
//!
//! The database stores one geodetic origin; every pose and 3D point is expressed in the ENU frame
//! about it, so onboard code gets latitude/longitude/altitude back with this module alone (no GIS library).
//! Heights are treated as heights in the DEM's vertical datum: the conversion is exact for ellipsoidal
//! heights and consistent (round-trips) for any datum.

use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis (m).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A geodetic position: latitude and longitude in degrees, height in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
}

/// Geodetic to Earth-centred Earth-fixed coordinates (m).
pub fn geodetic_to_ecef(g: Geodetic) -> [f64; 3] {
    let (lat, lon) = (g.lat_deg.to_radians(), g.lon_deg.to_radians());
    let (sl, cl) = lat.sin_cos();
    let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
    [
        (n + g.alt_m) * cl * lon.cos(),
        (n + g.alt_m) * cl * lon.sin(),
        (n * (1.0 - WGS84_E2) + g.alt_m) * sl,
    ]
}

/// ECEF to geodetic (iterative, converges to well below a micrometre in a few steps).
pub fn ecef_to_geodetic(p: [f64; 3]) -> Geodetic {
    let [x, y, z] = p;
    let lon = y.atan2(x);
    let r = (x * x + y * y).sqrt();
    let mut lat = z.atan2(r * (1.0 - WGS84_E2));
    for _ in 0..10 {
        let sl = lat.sin();
        let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
        let new_lat = (z + WGS84_E2 * n * sl).atan2(r);
        if (new_lat - lat).abs() < 1e-15 {
            lat = new_lat;
            break;
        }
        lat = new_lat;
    }
    let (sl, cl) = lat.sin_cos();
    // Numerically stable everywhere, poles included.
    let h = r * cl + z * sl - WGS84_A * (1.0 - WGS84_E2 * sl * sl).sqrt();
    Geodetic {
        lat_deg: lat.to_degrees(),
        lon_deg: lon.to_degrees(),
        alt_m: h,
    }
}

/// A local East-North-Up frame about a geodetic origin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnuFrame {
    pub origin: Geodetic,
    #[serde(skip, default)]
    cache: EnuCache,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct EnuCache {
    ready: bool,
    ecef0: [f64; 3],
    /// Rows: east, north, up unit vectors in ECEF.
    rot: [[f64; 3]; 3],
}

impl EnuFrame {
    /// A frame about `origin`.
    pub fn new(origin: Geodetic) -> Self {
        let (lat, lon) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
        let (sl, cl) = lat.sin_cos();
        let (so, co) = lon.sin_cos();
        let cache = EnuCache {
            ready: true,
            ecef0: geodetic_to_ecef(origin),
            rot: [
                [-so, co, 0.0],
                [-sl * co, -sl * so, cl],
                [cl * co, cl * so, sl],
            ],
        };
        Self { origin, cache }
    }

    fn cache(&self) -> EnuCache {
        if self.cache.ready {
            self.cache
        } else {
            Self::new(self.origin).cache
        }
    }

    /// Geodetic position to local ENU metres.
    pub fn to_enu(&self, g: Geodetic) -> [f64; 3] {
        let c = self.cache();
        let p = geodetic_to_ecef(g);
        let d = [p[0] - c.ecef0[0], p[1] - c.ecef0[1], p[2] - c.ecef0[2]];
        let mut out = [0.0; 3];
        for (o, row) in out.iter_mut().zip(c.rot.iter()) {
            *o = row[0] * d[0] + row[1] * d[1] + row[2] * d[2];
        }
        out
    }

    /// Local ENU metres to a geodetic position.
    pub fn to_geodetic(&self, enu: [f64; 3]) -> Geodetic {
        let c = self.cache();
        let mut p = c.ecef0;
        for (k, pk) in p.iter_mut().enumerate() {
            *pk += c.rot[0][k] * enu[0] + c.rot[1][k] * enu[1] + c.rot[2][k] * enu[2];
        }
        ecef_to_geodetic(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ecef_round_trip_is_exact() {
        for &(lat, lon, h) in &[
            (44.05, -123.07, 130.0),
            (-33.9, 151.2, -20.0),
            (89.9, 10.0, 5000.0),
        ] {
            let g = Geodetic {
                lat_deg: lat,
                lon_deg: lon,
                alt_m: h,
            };
            let back = ecef_to_geodetic(geodetic_to_ecef(g));
            assert!((back.lat_deg - lat).abs() < 1e-10, "{back:?}");
            assert!((back.lon_deg - lon).abs() < 1e-10);
            assert!((back.alt_m - h).abs() < 1e-6);
        }
    }

    #[test]
    fn enu_axes_point_east_north_up() {
        let f = EnuFrame::new(Geodetic {
            lat_deg: 44.0,
            lon_deg: -123.0,
            alt_m: 100.0,
        });
        let north = f.to_enu(Geodetic {
            lat_deg: 44.001,
            lon_deg: -123.0,
            alt_m: 100.0,
        });
        // One millidegree of latitude at 44 deg is about 111.1 m.
        assert!(
            north[1] > 110.0 && north[1] < 112.0 && north[0].abs() < 1e-6,
            "{north:?}"
        );
        let east = f.to_enu(Geodetic {
            lat_deg: 44.0,
            lon_deg: -122.999,
            alt_m: 100.0,
        });
        assert!(
            east[0] > 79.0 && east[0] < 81.0 && east[1].abs() < 0.01,
            "{east:?}"
        );
        let up = f.to_enu(Geodetic {
            lat_deg: 44.0,
            lon_deg: -123.0,
            alt_m: 150.0,
        });
        assert!((up[2] - 50.0).abs() < 1e-6);
        let g = f.to_geodetic([123.4, -567.8, 42.0]);
        let e = f.to_enu(g);
        assert!(
            (e[0] - 123.4).abs() < 1e-6
                && (e[1] + 567.8).abs() < 1e-6
                && (e[2] - 42.0).abs() < 1e-6
        );
    }
}
