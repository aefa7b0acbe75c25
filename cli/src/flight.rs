//! Where a drone is (`avery agent`'s flight flags): a synthetic survey cell, or a real
//! autopilot over MAVLink.

use avery_flight::autopilot::Listen;
use avery_flight::{FlightPlan, Survey, SurveyArea};
use clap::Args;

/// The survey area's default centre, `LAT,LON`.
pub const DEFAULT_CENTRE: &str = "29.7604,-95.3698";

/// Flags that say where a drone is.
#[derive(Args, Clone, Debug)]
pub struct FlightArgs {
    /// Read position, heading and battery from this autopilot instead of flying a synthetic
    /// survey (MAVLink `GLOBAL_POSITION_INT` and `BATTERY_STATUS`): `udpin:127.0.0.1:14550`,
    /// `udpout:HOST:PORT`, `tcpin:HOST:PORT` or `tcpout:HOST:PORT`.
    #[arg(long, value_name = "URL")]
    pub mavlink: Option<String>,
    /// Let `--mavlink udpin:`/`tcpin:` listen beyond loopback (MAVLink has no authentication:
    /// anyone on that network can feed the drone a position).
    #[arg(long)]
    pub mavlink_insecure: bool,
    /// Centre of the area the synthetic fleet surveys, `LAT,LON`.
    #[arg(long, default_value = DEFAULT_CENTRE, value_name = "LAT,LON")]
    pub survey_centre: String,
    /// Side of that square area, metres.
    #[arg(long, default_value_t = 2000.0)]
    pub survey_side_m: f64,
    /// This drone's cell of the area (0-based; default: from the digits of its id).
    #[arg(long)]
    pub survey_cell: Option<usize>,
    /// Cells the area is split into (one per drone of the fleet).
    #[arg(long, default_value_t = 16)]
    pub survey_cells: usize,
}

impl FlightArgs {
    /// The plan for drone `id`.
    pub fn plan(&self, id: &str) -> anyhow::Result<FlightPlan> {
        if let Some(url) = &self.mavlink {
            let listen = if self.mavlink_insecure {
                tracing::warn!(
                    "--mavlink-insecure: {url} may listen beyond loopback; MAVLink has no \
                     authentication, so anyone on that network can feed this drone a position"
                );
                Listen::Anywhere
            } else {
                Listen::Loopback
            };
            return Ok(FlightPlan::Mavlink {
                url: url.clone(),
                listen,
            });
        }
        anyhow::ensure!(
            !self.mavlink_insecure,
            "--mavlink-insecure goes with --mavlink"
        );
        let cells = self.survey_cells;
        let cell = self
            .survey_cell
            .unwrap_or_else(|| cell_of(id, cells.max(1)));
        survey_plan(&self.survey_centre, self.survey_side_m, cell, cells)
    }
}

/// Cell `cell` of `cells` over the square of side `side_m` around `centre`.
pub fn survey_plan(
    centre: &str,
    side_m: f64,
    cell: usize,
    cells: usize,
) -> anyhow::Result<FlightPlan> {
    let area = SurveyArea::parse(centre, side_m)?;
    Ok(FlightPlan::Survey(Survey::new(area, cell, cells)?))
}

/// The survey cells of a fleet of `real` drones and `simulated` ones: the real ones spread evenly
/// over the area's cells (so they are apart on the map), the simulated ones in the rest.
pub fn fleet_cells(real: usize, simulated: usize) -> (Vec<usize>, Vec<usize>) {
    let cells = real + simulated;
    let real_cells: Vec<usize> = (0..real)
        .map(|i| (2 * i + 1) * cells / (2 * real))
        .collect();
    let rest = (0..cells).filter(|c| !real_cells.contains(c)).collect();
    (real_cells, rest)
}

/// A drone's default cell: the number in its id (`uav-3` is cell 2), else 0.
fn cell_of(id: &str, cells: usize) -> usize {
    let digits: String = id
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits
        .parse::<usize>()
        .map_or(0, |n| n.saturating_sub(1) % cells)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fleet_s_cells_are_each_flown_once_and_the_real_drones_spread() {
        let (real, sims) = fleet_cells(3, 50);
        assert_eq!(real, [8, 26, 44]);
        let mut all: Vec<usize> = real.iter().chain(&sims).copied().collect();
        all.sort();
        assert_eq!(all, (0..53).collect::<Vec<_>>());
        assert_eq!(fleet_cells(3, 0).0, [0, 1, 2]);
    }

    #[test]
    fn a_drone_s_default_cell_comes_from_its_id() {
        assert_eq!(cell_of("uav-3", 16), 2);
        assert_eq!(cell_of("uav-17", 16), 0);
        assert_eq!(cell_of("scout", 16), 0);
        assert_eq!(cell_of("uav-0", 16), 0);
    }
}
