//! Where a drone is. The agent stamps this on its telemetry and on every frame it sends, so an
//! operator sees the fleet on a map and each answer where its frame was taken. Two sources:
//! a synthetic survey ([`Survey`]: a lawnmower pattern over one cell of the scene area, for
//! the built-in fleet) or a real autopilot's MAVLink stream ([`autopilot::Autopilot`]).

pub mod autopilot;
mod survey;

use avery_protocol::GeoPoint;

pub use survey::{Survey, SurveyArea};

/// One reading of where the drone is and how much battery it has; a field the source does not
/// know is `None`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Pose {
    /// Position.
    pub position: Option<GeoPoint>,
    /// Heading, degrees clockwise from true north, in `[0, 360)`.
    pub heading_deg: Option<f32>,
    /// Battery left, percent.
    pub battery_percent: Option<f32>,
    /// Battery voltage, volts.
    pub battery_v: Option<f32>,
}

/// Why a pose source could not start.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A setting out of range.
    #[error("{0}")]
    Config(String),
    /// The MAVLink connection could not be made.
    #[error("MAVLink {url}: {message}")]
    Mavlink {
        /// The connection string.
        url: String,
        /// Why.
        message: String,
    },
}

/// Where an agent's poses will come from (its settings; [`FlightPlan::start`] makes the
/// running source).
#[derive(Debug, Clone)]
pub enum FlightPlan {
    /// No position.
    Unknown,
    /// A synthetic survey.
    Survey(Survey),
    /// A real autopilot at a MAVLink connection string.
    Mavlink {
        /// E.g. `udpin:127.0.0.1:14550`.
        url: String,
        /// Where a `*in:` connection may listen.
        listen: autopilot::Listen,
    },
}

impl FlightPlan {
    /// Starts the source (connects to the autopilot).
    pub fn start(&self) -> Result<Flight, Error> {
        Ok(match self {
            FlightPlan::Unknown => Flight::Unknown,
            FlightPlan::Survey(s) => Flight::Survey(s.clone()),
            FlightPlan::Mavlink { url, listen } => {
                Flight::Autopilot(autopilot::Autopilot::connect(url, *listen)?)
            }
        })
    }
}

/// Where an agent's poses come from, running.
pub enum Flight {
    /// No position: telemetry and packets carry none.
    Unknown,
    /// A synthetic survey, read at the agent's elapsed seconds.
    Survey(Survey),
    /// A real autopilot.
    Autopilot(autopilot::Autopilot),
}

impl Flight {
    /// The pose `elapsed_s` seconds after the agent started.
    pub fn pose(&self, elapsed_s: f64) -> Pose {
        match self {
            Flight::Unknown => Pose::default(),
            Flight::Survey(s) => s.pose(elapsed_s),
            Flight::Autopilot(a) => a.pose(),
        }
    }
}

impl std::fmt::Debug for Flight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Flight::Unknown => f.write_str("Unknown"),
            Flight::Survey(s) => f.debug_tuple("Survey").field(s).finish(),
            Flight::Autopilot(a) => f.debug_tuple("Autopilot").field(&a.url()).finish(),
        }
    }
}

/// Metres per degree of latitude (a sphere of the WGS 84 mean radius: a survey cell is a few
/// hundred metres, where the sphere is off by well under a metre).
const METRES_PER_DEGREE: f64 = 6_371_008.8 * std::f64::consts::PI / 180.0;

/// The point `east_m`, `north_m` from `origin` (a local tangent plane).
pub fn offset(origin: GeoPoint, east_m: f64, north_m: f64, alt_m: f32) -> GeoPoint {
    let lat = origin.lat_deg + north_m / METRES_PER_DEGREE;
    let lon = origin.lon_deg + east_m / (METRES_PER_DEGREE * origin.lat_deg.to_radians().cos());
    GeoPoint {
        lat_deg: lat.clamp(-90.0, 90.0),
        lon_deg: (lon + 540.0).rem_euclid(360.0) - 180.0,
        alt_m,
    }
}

/// `(east_m, north_m)` of `p` from `origin` (the inverse of [`offset`]).
pub fn local(origin: GeoPoint, p: GeoPoint) -> (f64, f64) {
    let north = (p.lat_deg - origin.lat_deg) * METRES_PER_DEGREE;
    let dlon = (p.lon_deg - origin.lon_deg + 540.0).rem_euclid(360.0) - 180.0;
    let east = dlon * METRES_PER_DEGREE * origin.lat_deg.to_radians().cos();
    (east, north)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_and_local_are_inverse_and_metric() {
        let o = GeoPoint {
            lat_deg: 29.76,
            lon_deg: -95.37,
            alt_m: 0.0,
        };
        let p = offset(o, 300.0, -450.0, 60.0);
        let (e, n) = local(o, p);
        assert!(
            (e - 300.0).abs() < 1e-6 && (n + 450.0).abs() < 1e-6,
            "{e} {n}"
        );
        // A degree of latitude is about 111.2 km.
        let q = offset(o, 0.0, 111_195.0, 0.0);
        assert!((q.lat_deg - 30.76).abs() < 1e-3, "{}", q.lat_deg);
        // Across the antimeridian, longitude wraps.
        let w = offset(
            GeoPoint {
                lat_deg: 0.0,
                lon_deg: 179.999,
                alt_m: 0.0,
            },
            500.0,
            0.0,
            0.0,
        );
        assert!(w.lon_deg < -179.99, "{}", w.lon_deg);
    }
}
