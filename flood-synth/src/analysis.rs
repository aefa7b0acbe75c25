//! Resolution-independent analysis of a layout: coverage grids at [`ANALYSIS_RESOLUTION`], the
//! per-instance measurements that attributes are computed from, and the strict / exact / lenient
//! versions of every query predicate that define ambiguity (ignore masks).

use crate::geometry::{
    centroid, distance_to_polygon, for_each_span, point_in_polygon, spans_until, Pt,
};
use crate::ontology::{
    Category, Quadrant, Query, SubjectKind, FLOODED_THRESHOLD, NEAR_VEHICLE_DISTANCE,
    PARTIAL_SUBMERSION_THRESHOLD, ROAD_ACCESS_THRESHOLD,
};
use crate::scene::{Attributes, Instance, ANALYSIS_RESOLUTION};
use crate::RoofColour;

const N: usize = ANALYSIS_RESOLUTION as usize;

pub(crate) const WATER: u16 = 1;
pub(crate) const ROAD: u16 = 2;
pub(crate) const BUILDING: u16 = 4;
pub(crate) const OBJECT: u16 = 8;
const SLOT_SHIFT: u16 = 8;
const MAX_SLOTS: usize = 15;

/// Margin around the partially-submerged threshold inside which a vehicle is ambiguous.
pub(crate) const SUBMERSION_MARGIN: f32 = 0.05;
/// Strict / lenient thresholds for road access and flooding (exact ones are the public consts).
pub(crate) const ACCESS_STRICT: f32 = 0.10;
pub(crate) const ACCESS_LENIENT: f32 = 0.02;
pub(crate) const FLOOD_STRICT: f32 = 0.10;
pub(crate) const FLOOD_LENIENT: f32 = 0.02;
/// A person is certainly on a roof when at least this fraction of the disc is over the building,
/// possibly when at least `1 - ROOF_FULL`.
pub(crate) const ROOF_FULL: f32 = 0.85;
/// In-water band of the disc's open-water fraction.
pub(crate) const WATER_STRICT: f32 = 0.75;
pub(crate) const WATER_LENIENT: f32 = 0.25;
/// On-road band of the disc's dry-road fraction.
pub(crate) const ROAD_STRICT: f32 = 0.5;
pub(crate) const ROAD_LENIENT: f32 = 0.2;
/// Margin around [`NEAR_VEHICLE_DISTANCE`].
pub(crate) const NEAR_MARGIN: f32 = 0.015;
/// Margin around the quadrant boundary lines.
pub(crate) const REGION_MARGIN: f32 = 0.02;

/// Which version of a predicate to evaluate: strict implies exact implies lenient. An instance is
/// ambiguous for a query when its strict and lenient answers differ.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Mode {
    Strict,
    Exact,
    Lenient,
}

/// Cell counts of a polygon on the analysis grid.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Cover {
    pub cells: u32,
    pub water: u32,
    pub road: u32,
    /// Road and not water.
    pub dry_road: u32,
    pub building: u32,
    /// Water and not building.
    pub water_open: u32,
    /// Road, not water, not building.
    pub dry_road_open: u32,
    pub object: u32,
    /// Cells per building slot (slot 0: none).
    pub slots: [u32; MAX_SLOTS + 1],
}

impl Cover {
    pub fn frac(&self, n: u32) -> f32 {
        if self.cells == 0 {
            0.0
        } else {
            n as f32 / self.cells as f32
        }
    }
}

/// The analysis grid plus the shapes needed by point tests and distances.
pub(crate) struct World {
    grid: Vec<u16>,
    waters: Vec<Vec<Pt>>,
    roads: Vec<Vec<Pt>>,
    /// `(instance id, polygon)`, in slot order.
    buildings: Vec<(u32, Vec<Pt>)>,
    /// `(polygon, submerged fraction)`.
    vehicles: Vec<(Vec<Pt>, f32)>,
}

impl World {
    pub fn new() -> World {
        World {
            grid: vec![0; N * N],
            waters: Vec::new(),
            roads: Vec::new(),
            buildings: Vec::new(),
            vehicles: Vec::new(),
        }
    }

    fn paint(&mut self, poly: &[Pt], bits: u16) {
        let grid = &mut self.grid;
        for_each_span(poly, N, N, |j, a, b| {
            for g in &mut grid[j * N + a..j * N + b] {
                *g |= bits;
            }
        });
    }

    pub fn add_water(&mut self, poly: &[Pt]) {
        self.paint(poly, WATER);
        self.waters.push(poly.to_vec());
    }

    pub fn add_road(&mut self, poly: &[Pt]) {
        self.paint(poly, ROAD);
        self.roads.push(poly.to_vec());
    }

    pub fn add_building(&mut self, id: u32, poly: &[Pt]) {
        let slot = self.buildings.len() + 1;
        let slot_bits = if slot <= MAX_SLOTS {
            (slot as u16) << SLOT_SHIFT
        } else {
            0
        };
        // Buildings do not overlap in generated scenes; where they do, the later slot wins.
        let grid = &mut self.grid;
        for_each_span(poly, N, N, |j, a, b| {
            for g in &mut grid[j * N + a..j * N + b] {
                *g = (*g & !(0xF << SLOT_SHIFT)) | BUILDING | slot_bits;
            }
        });
        self.buildings.push((id, poly.to_vec()));
    }

    /// Adds a vehicle (water and roads must already be present); returns its submerged fraction.
    pub fn add_vehicle(&mut self, poly: &[Pt]) -> f32 {
        let cover = self.cover(poly);
        let sub = cover.frac(cover.water);
        self.paint(poly, OBJECT);
        self.vehicles.push((poly.to_vec(), sub));
        sub
    }

    pub fn add_object(&mut self, poly: &[Pt]) {
        self.paint(poly, OBJECT);
    }

    pub fn flags_at(&self, p: Pt) -> u16 {
        if !(p[0] >= 0.0 && p[0] < 1.0 && p[1] >= 0.0 && p[1] < 1.0) {
            return 0;
        }
        let i = ((p[0] * N as f32) as usize).min(N - 1);
        let j = ((p[1] * N as f32) as usize).min(N - 1);
        self.grid[j * N + i]
    }

    pub fn cover(&self, poly: &[Pt]) -> Cover {
        // Histogram of the flag nibble and of the building slot, then the counts from it.
        let mut flags = [0u32; 16];
        let mut c = Cover::default();
        for_each_span(poly, N, N, |j, a, b| {
            for &g in &self.grid[j * N + a..j * N + b] {
                flags[(g & 0xF) as usize] += 1;
                c.slots[((g >> SLOT_SHIFT) & 0xF) as usize] += 1;
            }
        });
        for (f, &n) in flags.iter().enumerate() {
            let f = f as u16;
            let w = f & WATER != 0;
            let r = f & ROAD != 0;
            let bu = f & BUILDING != 0;
            c.cells += n;
            c.water += n * w as u32;
            c.road += n * r as u32;
            c.dry_road += n * (r && !w) as u32;
            c.building += n * bu as u32;
            c.water_open += n * (w && !bu) as u32;
            c.dry_road_open += n * (r && !w && !bu) as u32;
            c.object += n * (f & OBJECT != 0) as u32;
        }
        c
    }

    /// Whether any cell of `poly` has one of `bits` set.
    pub fn touches(&self, poly: &[Pt], bits: u16) -> bool {
        spans_until(poly, N, N, |j, a, b| {
            self.grid[j * N + a..j * N + b]
                .iter()
                .any(|&g| g & bits != 0)
        })
    }

    /// Measurements of a polygon of `category` against the current world.
    pub fn metrics(&self, category: Category, poly: &[Pt]) -> Metrics {
        // Water and roads need no area measurements (only their centroid's quadrant).
        let cover = match category {
            Category::Water | Category::Road => Cover::default(),
            _ => self.cover(poly),
        };
        let c = centroid(poly);
        let mut m = Metrics {
            centroid: c,
            cover,
            roof_building: None,
            touch_building: None,
            centroid_in_water: self.waters.iter().any(|w| point_in_polygon(w, c)),
            centroid_on_road: self.roads.iter().any(|r| point_in_polygon(r, c)),
            near: [f32::INFINITY; 3],
        };
        if category == Category::Person {
            m.roof_building = self
                .buildings
                .iter()
                .rev()
                .find(|(_, b)| point_in_polygon(b, c))
                .map(|(id, _)| *id);
            let mut best = (0u32, None);
            for (slot, &n) in cover.slots.iter().enumerate().skip(1) {
                if n > best.0 {
                    best = (n, self.buildings.get(slot - 1).map(|(id, _)| *id));
                }
            }
            m.touch_building = best.1;
            let t = PARTIAL_SUBMERSION_THRESHOLD;
            let thresholds = [t - SUBMERSION_MARGIN, t, t + SUBMERSION_MARGIN];
            for (poly, sub) in &self.vehicles {
                if *sub < thresholds[0] {
                    continue;
                }
                let d = distance_to_polygon(poly, c);
                for (k, &th) in thresholds.iter().enumerate() {
                    if *sub >= th {
                        m.near[k] = m.near[k].min(d);
                    }
                }
            }
        }
        m
    }
}

/// Measurements of one instance.
#[derive(Clone, Debug)]
pub(crate) struct Metrics {
    pub centroid: Pt,
    pub cover: Cover,
    /// Person: the (topmost) building whose polygon contains the centroid.
    pub roof_building: Option<u32>,
    /// Person: the building covering most of the disc.
    pub touch_building: Option<u32>,
    pub centroid_in_water: bool,
    pub centroid_on_road: bool,
    /// Person: distance from the centroid to the nearest vehicle whose submerged fraction is at
    /// least the lenient / exact / strict threshold.
    pub near: [f32; 3],
}

impl Metrics {
    pub fn submerged(&self) -> f32 {
        self.cover.frac(self.cover.water)
    }

    pub fn partial(&self, mode: Mode) -> bool {
        let t = PARTIAL_SUBMERSION_THRESHOLD;
        let s = self.submerged();
        match mode {
            Mode::Strict => s >= t + SUBMERSION_MARGIN,
            Mode::Exact => s >= t,
            Mode::Lenient => s >= t - SUBMERSION_MARGIN,
        }
    }

    pub fn accessible(&self, mode: Mode) -> bool {
        let f = self.cover.frac(self.cover.dry_road);
        match mode {
            Mode::Strict => f >= ACCESS_STRICT,
            Mode::Exact => f >= ROAD_ACCESS_THRESHOLD,
            Mode::Lenient => f >= ACCESS_LENIENT,
        }
    }

    pub fn flooded(&self, mode: Mode) -> bool {
        let f = self.submerged();
        match mode {
            Mode::Strict => f >= FLOOD_STRICT,
            Mode::Exact => f >= FLOODED_THRESHOLD,
            Mode::Lenient => f >= FLOOD_LENIENT,
        }
    }

    fn roof_frac(&self) -> f32 {
        self.cover.frac(self.cover.building)
    }

    pub fn on_roof(&self, mode: Mode) -> bool {
        let exact = self.roof_building.is_some();
        match mode {
            Mode::Strict => exact && self.roof_frac() >= ROOF_FULL,
            Mode::Exact => exact,
            Mode::Lenient => exact || self.roof_frac() >= 1.0 - ROOF_FULL,
        }
    }

    pub fn in_water(&self, mode: Mode) -> bool {
        let exact = !self.on_roof(Mode::Exact) && self.centroid_in_water;
        let f = self.cover.frac(self.cover.water_open);
        match mode {
            Mode::Strict => exact && f >= WATER_STRICT && !self.on_roof(Mode::Lenient),
            Mode::Exact => exact,
            Mode::Lenient => exact || (f >= WATER_LENIENT && !self.on_roof(Mode::Strict)),
        }
    }

    pub fn on_road(&self, mode: Mode) -> bool {
        let exact =
            !self.on_roof(Mode::Exact) && !self.in_water(Mode::Exact) && self.centroid_on_road;
        let f = self.cover.frac(self.cover.dry_road_open);
        match mode {
            Mode::Strict => {
                exact
                    && f >= ROAD_STRICT
                    && !self.on_roof(Mode::Lenient)
                    && !self.in_water(Mode::Lenient)
            }
            Mode::Exact => exact,
            Mode::Lenient => {
                exact
                    || (f >= ROAD_LENIENT
                        && !self.on_roof(Mode::Strict)
                        && !self.in_water(Mode::Strict))
            }
        }
    }

    pub fn near(&self, mode: Mode) -> bool {
        match mode {
            Mode::Strict => self.near[2] <= NEAR_VEHICLE_DISTANCE - NEAR_MARGIN,
            Mode::Exact => self.near[1] <= NEAR_VEHICLE_DISTANCE,
            Mode::Lenient => self.near[0] <= NEAR_VEHICLE_DISTANCE + NEAR_MARGIN,
        }
    }

    /// Whether any person predicate is ambiguous.
    pub fn person_ambiguous(&self) -> bool {
        [Self::on_roof, Self::in_water, Self::on_road, Self::near]
            .iter()
            .any(|p| p(self, Mode::Strict) != p(self, Mode::Lenient))
    }

    /// Whether any vehicle predicate is ambiguous.
    pub fn vehicle_ambiguous(&self) -> bool {
        self.partial(Mode::Strict) != self.partial(Mode::Lenient)
            || self.accessible(Mode::Strict) != self.accessible(Mode::Lenient)
    }

    /// The attributes of an instance with these measurements.
    pub fn attributes(&self, category: Category, roof_colour: Option<RoofColour>) -> Attributes {
        let mut a = Attributes {
            roof_colour: None,
            flooded: false,
            on_roof_of: None,
            in_water: false,
            on_road: false,
            near_submerged_vehicle: false,
            submerged_fraction: 0.0,
            accessible_by_road: false,
            quadrant: Quadrant::of_point(self.centroid[0], self.centroid[1]),
        };
        match category {
            Category::Building => {
                a.roof_colour = roof_colour;
                a.flooded = self.flooded(Mode::Exact);
            }
            Category::Vehicle => {
                a.submerged_fraction = self.submerged();
                a.accessible_by_road = self.accessible(Mode::Exact);
            }
            Category::Person => {
                a.on_roof_of = self.roof_building;
                a.in_water = self.in_water(Mode::Exact);
                a.on_road = self.on_road(Mode::Exact);
                a.near_submerged_vehicle = self.near(Mode::Exact);
            }
            Category::Boat | Category::Debris => a.in_water = self.centroid_in_water,
            Category::Water | Category::Road => {}
        }
        a
    }
}

/// The analysis of a list of instances.
pub(crate) struct Analysis {
    pub metrics: Vec<Metrics>,
}

impl Analysis {
    /// Builds the world from the instances' polygons (water and roads first, then buildings,
    /// vehicles and the rest, whatever the list order) and measures every instance.
    pub fn new(instances: &[Instance]) -> Analysis {
        let mut world = World::new();
        for inst in instances {
            match inst.category {
                Category::Water => world.add_water(&inst.polygon),
                Category::Road => world.add_road(&inst.polygon),
                _ => {}
            }
        }
        for inst in instances
            .iter()
            .filter(|i| i.category == Category::Building)
        {
            world.add_building(inst.id, &inst.polygon);
        }
        for inst in instances.iter().filter(|i| i.category == Category::Vehicle) {
            world.add_vehicle(&inst.polygon);
        }
        let metrics = instances
            .iter()
            .map(|i| world.metrics(i.category, &i.polygon))
            .collect();
        Analysis { metrics }
    }

    /// Evaluates `query` on instance `idx` in `mode` (`Mode::Exact` agrees with
    /// [`Query::matches`]).
    pub fn eval(&self, instances: &[Instance], query: &Query, idx: usize, mode: Mode) -> bool {
        use SubjectKind::*;
        let (Some(inst), Some(m)) = (instances.get(idx), self.metrics.get(idx)) else {
            return false;
        };
        if inst.category != query.subject.category() {
            return false;
        }
        let colour_of = |id: Option<u32>| {
            id.and_then(|b| instances.iter().find(|i| i.id == b))
                .and_then(|i| i.attributes.roof_colour)
        };
        let colour = query.effective_colour();
        let ok = match query.subject {
            People | Vehicles | Boats | Debris => true,
            PeopleOnRoofs => {
                m.on_roof(mode)
                    && colour.is_none_or(|c| {
                        colour_of(m.roof_building) == Some(c)
                            || (mode == Mode::Lenient && colour_of(m.touch_building) == Some(c))
                    })
            }
            PeopleInWater => m.in_water(mode),
            PeopleOnRoads => m.on_road(mode),
            PeopleNearSubmergedVehicles => m.near(mode),
            VehiclesPartiallySubmerged => m.partial(mode),
            VehiclesSubmergedButAccessible => m.partial(mode) && m.accessible(mode),
            Buildings => colour.is_none_or(|c| inst.attributes.roof_colour == Some(c)),
            FloodedBuildings => m.flooded(mode),
        };
        ok && query.region.is_none_or(|q| {
            let margin = match mode {
                Mode::Strict => -REGION_MARGIN,
                Mode::Exact => 0.0,
                Mode::Lenient => REGION_MARGIN,
            };
            q.contains_with_margin(m.centroid, margin)
        })
    }

    /// Whether instance `idx` is ambiguous for `query` (strict and lenient answers differ).
    pub fn ambiguous(&self, instances: &[Instance], query: &Query, idx: usize) -> bool {
        self.eval(instances, query, idx, Mode::Strict)
            != self.eval(instances, query, idx, Mode::Lenient)
    }
}
