//! Synthetic survey flights: the scene area split into a grid of cells, one per drone, each
//! flown as a lawnmower pattern (north-south legs a few tens of metres apart), back and forth,
//! at a steady speed and altitude, on a battery that drains and is swapped at 20 %.

use avery_protocol::GeoPoint;

use crate::{offset, Error, Pose};

/// The area a fleet surveys: a rectangle around a centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurveyArea {
    /// Its centre (the altitude is ignored).
    pub centre: GeoPoint,
    /// West to east, metres.
    pub width_m: f64,
    /// South to north, metres.
    pub height_m: f64,
}

impl SurveyArea {
    /// A 2 km square around a point of the Houston flood plain (any place will do: the scenes
    /// are synthetic; `--survey-centre` moves it).
    pub const DEFAULT: SurveyArea = SurveyArea {
        centre: GeoPoint {
            lat_deg: 29.7604,
            lon_deg: -95.3698,
            alt_m: 0.0,
        },
        width_m: 2000.0,
        height_m: 2000.0,
    };

    /// A square of side `side_m` around `lat,lon` (the `--survey-centre` form).
    pub fn parse(centre: &str, side_m: f64) -> Result<Self, Error> {
        let (lat, lon) = centre
            .split_once(',')
            .ok_or_else(|| Error::Config(format!("survey centre {centre:?} is not LAT,LON")))?;
        let number = |s: &str, what: &str| {
            s.trim()
                .parse::<f64>()
                .map_err(|_| Error::Config(format!("survey centre: {what} {s:?} is not a number")))
        };
        let (lat, lon) = (number(lat, "latitude")?, number(lon, "longitude")?);
        if !(lat.is_finite() && (-85.0..=85.0).contains(&lat)) {
            return Err(Error::Config(format!(
                "survey centre latitude {lat} must be in [-85, 85]"
            )));
        }
        if !(lon.is_finite() && (-180.0..=180.0).contains(&lon)) {
            return Err(Error::Config(format!(
                "survey centre longitude {lon} must be in [-180, 180]"
            )));
        }
        if !(side_m.is_finite() && (50.0..=100_000.0).contains(&side_m)) {
            return Err(Error::Config(format!(
                "survey side {side_m} m must be in [50, 100000]"
            )));
        }
        Ok(SurveyArea {
            centre: GeoPoint {
                lat_deg: lat,
                lon_deg: lon,
                alt_m: 0.0,
            },
            width_m: side_m,
            height_m: side_m,
        })
    }
}

/// Ground speed, m/s (a small multirotor surveying).
const SPEED_MPS: f64 = 10.0;
/// Widest gap between two legs, metres (a camera footprint at survey altitude).
const LEG_SPACING_M: f64 = 60.0;
/// Battery drained per second of flight, percent (about 20 minutes from full to the swap).
const DRAIN_PER_S: f64 = 80.0 / 1200.0;
/// Battery level at which the drone is swapped for a charged one, percent.
const SWAP_AT: f64 = 20.0;

/// One drone's survey of its cell.
#[derive(Debug, Clone)]
pub struct Survey {
    area: SurveyArea,
    /// The lawnmower's corners, metres east and north of the area's centre.
    path: Vec<(f64, f64)>,
    /// Cumulative distance at each corner.
    at: Vec<f64>,
    alt_m: f32,
    /// Where on the path the flight starts, metres, so that cells are not all in step.
    phase_m: f64,
    /// Percent already used at the start.
    used_at_start: f64,
}

impl Survey {
    /// Drone `cell` of a fleet of `cells` drones over `area`.
    pub fn new(area: SurveyArea, cell: usize, cells: usize) -> Result<Self, Error> {
        if cells == 0 || cell >= cells {
            return Err(Error::Config(format!(
                "survey cell {cell} of {cells}: the cell must be below the count"
            )));
        }
        let cols = (cells as f64).sqrt().ceil() as usize;
        let rows = cells.div_ceil(cols);
        let (cw, ch) = (area.width_m / cols as f64, area.height_m / rows as f64);
        let (col, row) = (cell % cols, cell / cols);
        // A margin inside the cell so neighbours' legs do not touch.
        let (x0, y0) = (
            -area.width_m / 2.0 + col as f64 * cw + 0.1 * cw,
            -area.height_m / 2.0 + row as f64 * ch + 0.1 * ch,
        );
        let (w, h) = (0.8 * cw, 0.8 * ch);
        let legs = ((w / LEG_SPACING_M).ceil() as usize + 1).max(2);
        let spacing = w / (legs - 1) as f64;
        let mut path = Vec::with_capacity(2 * legs);
        for k in 0..legs {
            let x = x0 + k as f64 * spacing;
            if k % 2 == 0 {
                path.extend([(x, y0), (x, y0 + h)]);
            } else {
                path.extend([(x, y0 + h), (x, y0)]);
            }
        }
        let mut at = vec![0.0];
        for pair in path.windows(2) {
            let d = ((pair[1].0 - pair[0].0).powi(2) + (pair[1].1 - pair[0].1).powi(2)).sqrt();
            at.push(at.last().copied().unwrap_or(0.0) + d);
        }
        // Spread the starts: a golden-ratio walk over the path and over the battery.
        let spread = (cell as f64 * 0.618_033_988_75).fract();
        let length = at.last().copied().unwrap_or(0.0);
        Ok(Survey {
            area,
            path,
            at,
            alt_m: 60.0 + 10.0 * (cell % 3) as f32,
            phase_m: spread * 2.0 * length,
            used_at_start: spread * 50.0,
        })
    }

    /// The pose `t_s` seconds into the flight.
    pub fn pose(&self, t_s: f64) -> Pose {
        let length = self.at.last().copied().unwrap_or(0.0);
        let t_s = t_s.max(0.0);
        let (mut e, mut n, mut heading) = (0.0, 0.0, 0.0);
        if length > 0.0 {
            // Back and forth along the path: the second half of each lap flies it in reverse.
            let s = (self.phase_m + SPEED_MPS * t_s).rem_euclid(2.0 * length);
            let (s, reverse) = if s > length {
                (2.0 * length - s, true)
            } else {
                (s, false)
            };
            let i = self
                .at
                .partition_point(|&a| a <= s)
                .clamp(1, self.path.len() - 1)
                - 1;
            let (a, b) = (self.path[i], self.path[i + 1]);
            let seg = self.at[i + 1] - self.at[i];
            let f = if seg > 0.0 {
                (s - self.at[i]) / seg
            } else {
                0.0
            };
            e = a.0 + f * (b.0 - a.0);
            n = a.1 + f * (b.1 - a.1);
            let (de, dn) = if reverse {
                (a.0 - b.0, a.1 - b.1)
            } else {
                (b.0 - a.0, b.1 - a.1)
            };
            heading = de.atan2(dn).to_degrees().rem_euclid(360.0);
        }
        let used = self.used_at_start + DRAIN_PER_S * t_s;
        let percent = 100.0 - used.rem_euclid(100.0 - SWAP_AT);
        Pose {
            position: Some(offset(self.area.centre, e, n, self.alt_m)),
            heading_deg: Some((heading as f32).rem_euclid(360.0).min(359.99)),
            battery_percent: Some(percent as f32),
            // A 4-cell pack: 3.5 V a cell empty, 4.2 V full.
            battery_v: Some((14.0 + 2.8 * percent / 100.0) as f32),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::local;

    #[test]
    fn each_drone_stays_in_its_own_cell_at_survey_speed() {
        let area = SurveyArea::DEFAULT;
        let cells = 7;
        let cols = 3.0;
        for cell in 0..cells {
            let s = Survey::new(area, cell, cells).unwrap();
            let mut last: Option<(f64, f64)> = None;
            let mut moved = 0.0;
            for k in 0..600 {
                let p = s.pose(k as f64 * 0.5);
                let pos = p.position.unwrap();
                let (e, n) = local(area.centre, pos);
                let col = ((e + 1000.0) / (2000.0 / cols)).floor() as usize;
                let row = ((n + 1000.0) / (2000.0 / 3.0)).floor() as usize;
                assert_eq!(
                    row * 3 + col,
                    cell,
                    "drone {cell} left its cell at {e:.0},{n:.0}"
                );
                if let Some((le, ln)) = last {
                    let d = ((e - le).powi(2) + (n - ln).powi(2)).sqrt();
                    assert!(d <= SPEED_MPS * 0.5 + 1e-6, "jumped {d} m");
                    moved += d;
                }
                last = Some((e, n));
                let b = p.battery_percent.unwrap();
                assert!((SWAP_AT as f32..=100.0).contains(&b), "battery {b}");
                let h = p.heading_deg.unwrap();
                assert!((0.0..360.0).contains(&h), "heading {h}");
                assert!(pos.alt_m >= 60.0);
            }
            // Corners cut nothing: 300 s at 10 m/s is 3 km of path (less only at a turn back).
            assert!(moved > 2900.0, "moved {moved} m");
        }
    }

    #[test]
    fn heading_follows_the_leg_and_the_battery_is_swapped() {
        let s = Survey::new(SurveyArea::DEFAULT, 0, 1).unwrap();
        let a = s.pose(100.0).position.unwrap();
        let b = s.pose(100.5).position.unwrap();
        let (de, dn) = crate::local(a, b);
        let want = de.atan2(dn).to_degrees().rem_euclid(360.0);
        let got = s.pose(100.0).heading_deg.unwrap() as f64;
        let diff = (got - want + 540.0).rem_euclid(360.0) - 180.0;
        assert!(diff.abs() < 1.0, "heading {got}, moved toward {want}");
        // Drained from full to 20 % and swapped: the level goes back up once in 25 minutes.
        let levels: Vec<f32> = (0..1500)
            .map(|t| s.pose(t as f64).battery_percent.unwrap())
            .collect();
        let rises = levels.windows(2).filter(|w| w[1] > w[0] + 1.0).count();
        assert_eq!(rises, 1);
    }

    #[test]
    fn bad_settings_are_refused_with_a_reason() {
        assert!(Survey::new(SurveyArea::DEFAULT, 3, 3).is_err());
        assert!(Survey::new(SurveyArea::DEFAULT, 0, 0).is_err());
        for (c, side) in [
            ("29.7", 2000.0),
            ("a,b", 2000.0),
            ("95,0", 2000.0),
            ("0,0", 1.0),
        ] {
            let e = SurveyArea::parse(c, side).unwrap_err().to_string();
            assert!(e.contains("survey"), "{e}");
        }
        let a = SurveyArea::parse(" 48.1, 11.6", 500.0).unwrap();
        assert_eq!((a.centre.lat_deg, a.width_m), (48.1, 500.0));
    }
}
