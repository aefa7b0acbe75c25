//! The random layout of a scene in normalized coordinates: water, roads, buildings, vehicles,
//! debris, boats and people, placed by rejection sampling against the analysis grid so that most
//! objects are clearly on one side of every attribute threshold.

use std::f32::consts::{PI, TAU};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::analysis::{Mode, World, BUILDING, OBJECT, ROAD, WATER};
use crate::geometry::{area, bbox, clip_to_unit, disc, thick_polyline, Frame, Pt};
use crate::ontology::{Category, RoofColour};
use crate::split::stream_seed;

const LAYOUT_STREAM: u64 = 0x4c41_594f_5554;

/// How an instance is drawn.
#[derive(Clone, Debug)]
pub(crate) enum Style {
    Road,
    Water,
    Building {
        colour: RoofColour,
        frame: Frame,
    },
    Vehicle {
        rgb: [u8; 3],
        frame: Frame,
    },
    Debris {
        rgb: [u8; 3],
    },
    Boat {
        rgb: [u8; 3],
        deck: [u8; 3],
        frame: Frame,
    },
    Person {
        cloth: [u8; 3],
        skin: [u8; 3],
        centre: Pt,
        radius: f32,
    },
}

/// An instance before attributes: category, outline, style.
#[derive(Clone, Debug)]
pub(crate) struct Proto {
    pub category: Category,
    pub polygon: Vec<Pt>,
    pub style: Style,
}

const CAR_COLOURS: [[u8; 3]; 7] = [
    [200, 32, 30],
    [30, 62, 170],
    [228, 228, 226],
    [28, 28, 32],
    [168, 172, 178],
    [226, 186, 30],
    [30, 92, 52],
];
const CLOTH_COLOURS: [[u8; 3]; 7] = [
    [235, 40, 40],
    [255, 140, 20],
    [250, 232, 40],
    [120, 235, 40],
    [40, 205, 235],
    [225, 40, 205],
    [50, 90, 245],
];
const SKIN_TONES: [[u8; 3]; 4] = [
    [240, 202, 172],
    [204, 152, 112],
    [142, 96, 62],
    [92, 62, 42],
];
const DEBRIS_COLOURS: [[u8; 3]; 3] = [[72, 52, 36], [58, 56, 54], [104, 78, 46]];

struct Road {
    line: Vec<Pt>,
    half_width: f32,
    poly: Vec<Pt>,
}

#[derive(Clone, Copy)]
enum VehicleKind {
    DryRoad,
    EdgeRoad,
    EdgeLand,
    DryLand,
}

#[derive(Clone, Copy, PartialEq)]
enum PersonKind {
    Roof,
    Water,
    Road,
    Near,
}

struct Gen {
    rng: ChaCha8Rng,
    world: World,
    waters: Vec<Vec<Pt>>,
    roads: Vec<Road>,
    buildings: Vec<(Frame, RoofColour, Vec<Pt>)>,
    vehicles: Vec<(Frame, [u8; 3], Vec<Pt>, f32)>,
    debris: Vec<(Vec<Pt>, [u8; 3])>,
    boats: Vec<Proto>,
    people: Vec<Proto>,
}

fn inside_frame(poly: &[Pt], margin: f32) -> bool {
    let b = bbox(poly);
    b[0] >= margin && b[1] >= margin && b[2] <= 1.0 - margin && b[3] <= 1.0 - margin
}

/// Generates the layout of `seed`, in draw order, with the analysis world it was placed in.
pub(crate) fn generate(seed: u64) -> (Vec<Proto>, World) {
    let mut g = Gen {
        rng: ChaCha8Rng::seed_from_u64(stream_seed(seed, LAYOUT_STREAM)),
        world: World::new(),
        waters: Vec::new(),
        roads: Vec::new(),
        buildings: Vec::new(),
        vehicles: Vec::new(),
        debris: Vec::new(),
        boats: Vec::new(),
        people: Vec::new(),
    };
    g.water();
    g.roads();
    g.buildings();
    g.vehicles();
    g.debris();
    g.boats();
    g.people();
    g.into_protos()
}

impl Gen {
    fn u(&mut self, a: f32, b: f32) -> f32 {
        a + (b - a) * self.rng.random::<f32>()
    }

    fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p.clamp(0.0, 1.0))
    }

    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            self.rng.random_range(0..n)
        }
    }

    fn weighted(&mut self, weights: &[f32]) -> usize {
        let total: f32 = weights.iter().sum();
        let mut x = self.u(0.0, total);
        for (i, w) in weights.iter().enumerate() {
            if x < *w {
                return i;
            }
            x -= w;
        }
        weights.len().saturating_sub(1)
    }

    fn point(&mut self, margin: f32) -> Pt {
        [self.u(margin, 1.0 - margin), self.u(margin, 1.0 - margin)]
    }

    fn water_point(&mut self) -> Option<Pt> {
        for _ in 0..40 {
            let p = self.point(0.03);
            if self.world.flags_at(p) & WATER != 0 {
                return Some(p);
            }
        }
        None
    }

    /// A random vertex of the main water outline away from the frame border (on the shore).
    fn shore_point(&mut self) -> Option<Pt> {
        let edge: Vec<Pt> = self
            .waters
            .first()?
            .iter()
            .copied()
            .filter(|p| p.iter().all(|v| (0.05..=0.95).contains(v)))
            .collect();
        if edge.is_empty() {
            None
        } else {
            Some(edge[self.below(edge.len())])
        }
    }

    /// A star-shaped blob around `centre` whose clipped area is about `target`.
    fn blob(&mut self, centre: Pt, target: f32, n: usize) -> Vec<Pt> {
        let terms: Vec<(f32, f32, f32)> = (2..=6)
            .map(|k| {
                let k = k as f32;
                (k, self.u(0.0, 0.28) / k.sqrt(), self.u(0.0, TAU))
            })
            .collect();
        let profile: Vec<(f32, f32)> = (0..n)
            .map(|i| {
                let t = TAU * i as f32 / n as f32;
                let r: f32 = 1.0
                    + terms
                        .iter()
                        .map(|&(k, a, ph)| a * (k * t + ph).sin())
                        .sum::<f32>()
                    + self.u(-0.035, 0.035);
                (t, r.max(0.3))
            })
            .collect();
        let make = |s: f32| {
            let ring: Vec<Pt> = profile
                .iter()
                .map(|&(t, r)| [centre[0] + s * r * t.cos(), centre[1] + s * r * t.sin()])
                .collect();
            clip_to_unit(&ring)
        };
        let (mut lo, mut hi) = (0.005f32, 2.5f32);
        for _ in 0..18 {
            let mid = 0.5 * (lo + hi);
            if area(&make(mid)) < target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        make(0.5 * (lo + hi))
    }

    fn water(&mut self) {
        let centre = if self.chance(0.5) {
            self.point(0.25)
        } else {
            let along = self.u(0.2, 0.8);
            let depth = self.u(-0.05, 0.18);
            match self.below(4) {
                0 => [along, depth],
                1 => [along, 1.0 - depth],
                2 => [depth, along],
                _ => [1.0 - depth, along],
            }
        };
        let target = self.u(0.2, 0.42);
        let main = self.blob(centre, target, 64);
        self.world.add_water(&main);
        self.waters.push(main);
        if self.chance(0.35) {
            let c = self.point(0.12);
            let t = self.u(0.03, 0.07);
            let extra = self.blob(c, t, 40);
            if extra.len() >= 3 {
                self.world.add_water(&extra);
                self.waters.push(extra);
            }
        }
    }

    fn road_line(&mut self, horizontal: bool) -> Vec<Pt> {
        let a = self.u(0.12, 0.88);
        let b = (a + self.u(-0.3, 0.3)).clamp(0.1, 0.9);
        let x1 = self.u(0.28, 0.42);
        let x2 = self.u(0.58, 0.72);
        let y1 = a + (b - a) * x1 + self.u(-0.07, 0.07);
        let y2 = a + (b - a) * x2 + self.u(-0.07, 0.07);
        let pts = [
            [-0.2, a - (b - a) * 0.2],
            [x1, y1],
            [x2, y2],
            [1.2, b + (b - a) * 0.2],
        ];
        pts.iter()
            .map(|&[x, y]| if horizontal { [x, y] } else { [y, x] })
            .collect()
    }

    fn roads(&mut self) {
        let n = if self.chance(0.5) { 1 } else { 2 };
        let first_horizontal = self.chance(0.5);
        for k in 0..n {
            let horizontal = if k == 0 {
                first_horizontal
            } else if self.chance(0.7) {
                !first_horizontal
            } else {
                first_horizontal
            };
            let goal = if k == 0 { 0.35 } else { 0.25 };
            let mut best: Option<(f32, Road)> = None;
            for _ in 0..6 {
                let line = self.road_line(horizontal);
                let half_width = self.u(0.028, 0.04);
                let poly = clip_to_unit(&thick_polyline(&line, half_width));
                if poly.len() < 3 {
                    continue;
                }
                let c = self.world.cover(&poly);
                let wet = c.frac(c.water);
                let mut score = (wet - goal).abs();
                if !(0.08..=0.7).contains(&wet) {
                    score += 0.5;
                }
                if c.frac(c.road) > 0.25 {
                    score += 1.0;
                }
                if best.as_ref().is_none_or(|(s, _)| score < *s) {
                    best = Some((
                        score,
                        Road {
                            line,
                            half_width,
                            poly,
                        },
                    ));
                }
            }
            if let Some((_, road)) = best {
                self.world.add_road(&road.poly);
                self.roads.push(road);
            }
        }
    }

    /// A point on a road's centre line inside the frame, and the road direction there.
    fn road_point(&mut self, road: usize) -> Option<(Pt, f32)> {
        let line = self.roads.get(road)?.line.clone();
        let lens: Vec<f32> = line
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
            .collect();
        let total: f32 = lens.iter().sum();
        for _ in 0..12 {
            let mut s = self.u(0.0, total);
            for (i, &l) in lens.iter().enumerate() {
                if s <= l || i == lens.len() - 1 {
                    let t = if l > 0.0 {
                        (s / l).clamp(0.0, 1.0)
                    } else {
                        0.0
                    };
                    let (a, b) = (line[i], line[i + 1]);
                    let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
                    if (0.06..=0.94).contains(&p[0]) && (0.06..=0.94).contains(&p[1]) {
                        return Some((p, (b[1] - a[1]).atan2(b[0] - a[0])));
                    }
                    break;
                }
                s -= l;
            }
        }
        None
    }

    fn building_id(&self) -> u32 {
        (self.roads.len() + self.waters.len() + self.buildings.len()) as u32
    }

    fn buildings(&mut self) {
        let n = 2 + self.below(4);
        let mut colours = RoofColour::ALL;
        for i in (1..colours.len()).rev() {
            let j = self.below(i + 1);
            colours.swap(i, j);
        }
        for &colour in colours.iter().take(n) {
            let want_flooded = self.chance(0.5);
            for attempt in 0..160 {
                let relaxed = attempt >= 100;
                let half = [self.u(0.075, 0.13), self.u(0.075, 0.13)];
                let angle = if self.chance(0.6) {
                    self.u(-0.12, 0.12)
                } else {
                    self.u(-0.8, 0.8)
                };
                // Flooded buildings are sampled around the water's edge.
                let shore = if want_flooded && !relaxed {
                    self.shore_point()
                } else {
                    None
                };
                let c = match shore {
                    Some(p) => [
                        (p[0] + self.u(-0.1, 0.1)).clamp(0.08, 0.92),
                        (p[1] + self.u(-0.1, 0.1)).clamp(0.08, 0.92),
                    ],
                    None => self.point(0.08),
                };
                let frame = Frame::new(c, half, angle);
                let r_in = half[0].min(half[1]);
                let clash = self.buildings.iter().any(|(f, _, _)| {
                    let d = ((f.c[0] - c[0]).powi(2) + (f.c[1] - c[1]).powi(2)).sqrt();
                    d < r_in + f.half[0].min(f.half[1])
                });
                if clash {
                    continue;
                }
                let poly = frame.rect();
                if !inside_frame(&poly, 0.02) {
                    continue;
                }
                if self
                    .world
                    .touches(&frame.grown(0.012).rect(), ROAD | BUILDING)
                {
                    continue;
                }
                let cov = self.world.cover(&poly);
                let wet = cov.frac(cov.water);
                if wet > 0.92 {
                    continue;
                }
                let ok = if relaxed {
                    !(0.02..0.10).contains(&wet)
                } else if want_flooded {
                    (0.15..=0.9).contains(&wet)
                } else {
                    cov.water == 0
                };
                if ok {
                    let id = self.building_id();
                    self.world.add_building(id, &poly);
                    self.buildings.push((frame, colour, poly));
                    break;
                }
            }
        }
    }

    fn vehicles(&mut self) {
        let n = 1 + self.below(5);
        for _ in 0..n {
            let kind = match self.weighted(&[0.3, 0.3, 0.2, 0.2]) {
                0 => VehicleKind::DryRoad,
                1 => VehicleKind::EdgeRoad,
                2 => VehicleKind::EdgeLand,
                _ => VehicleKind::DryLand,
            };
            let rgb = CAR_COLOURS[self.below(CAR_COLOURS.len())];
            for attempt in 0..120 {
                let relaxed = attempt >= 70;
                let len = self.u(0.06, 0.09);
                let wid = len * self.u(0.45, 0.55);
                let placed = match (relaxed, kind) {
                    (false, VehicleKind::DryRoad | VehicleKind::EdgeRoad) => {
                        let r = self.below(self.roads.len());
                        let hw = self.roads.get(r).map_or(0.0, |r| r.half_width);
                        self.road_point(r).map(|(p, a)| {
                            let off = (hw - wid * 0.5).max(0.0) * 0.7 * self.u(-1.0, 1.0);
                            let flip = if self.chance(0.5) { PI } else { 0.0 };
                            let c = [p[0] - a.sin() * off, p[1] + a.cos() * off];
                            (c, a + flip + self.u(-0.1, 0.1))
                        })
                    }
                    (false, VehicleKind::EdgeLand) => self.shore_point().map(|p| {
                        let c = [p[0] + self.u(-0.03, 0.03), p[1] + self.u(-0.03, 0.03)];
                        (c, self.u(0.0, PI))
                    }),
                    _ => Some((self.point(0.06), self.u(0.0, PI))),
                };
                let Some((c, angle)) = placed else { continue };
                let frame = Frame::new(c, [len * 0.5, wid * 0.5], angle);
                let poly = frame.rect();
                if !inside_frame(&poly, 0.02) {
                    continue;
                }
                if self
                    .world
                    .touches(&frame.grown(0.008).rect(), BUILDING | OBJECT)
                {
                    continue;
                }
                let m = self.world.metrics(Category::Vehicle, &poly);
                let sub = m.submerged();
                let acc = m.cover.frac(m.cover.dry_road);
                if sub > 0.85 || (m.vehicle_ambiguous() && attempt < 110) {
                    continue;
                }
                let ok = relaxed
                    || match kind {
                        VehicleKind::DryRoad => m.cover.water == 0 && acc >= 0.5,
                        VehicleKind::EdgeRoad => (0.3..=0.75).contains(&sub) && acc >= 0.15,
                        VehicleKind::EdgeLand => (0.3..=0.75).contains(&sub) && m.cover.road == 0,
                        VehicleKind::DryLand => m.cover.water == 0 && m.cover.road == 0,
                    };
                if ok {
                    let sub = self.world.add_vehicle(&poly);
                    self.vehicles.push((frame, rgb, poly, sub));
                    break;
                }
            }
        }
    }

    fn debris(&mut self) {
        let n = self.below(5);
        for _ in 0..n {
            let rgb = DEBRIS_COLOURS[self.below(DEBRIS_COLOURS.len())];
            for _ in 0..40 {
                let Some(c) = self.water_point() else { break };
                let r = self.u(0.015, 0.028);
                let k = 6 + self.below(3);
                let poly: Vec<Pt> = (0..k)
                    .map(|i| {
                        let t = TAU * (i as f32 + self.u(-0.3, 0.3)) / k as f32;
                        let rr = r * self.u(0.55, 1.0);
                        [c[0] + rr * t.cos(), c[1] + rr * t.sin()]
                    })
                    .collect();
                if !inside_frame(&poly, 0.02) {
                    continue;
                }
                if self
                    .world
                    .touches(&disc(c, r + 0.006, 12), BUILDING | OBJECT)
                {
                    continue;
                }
                let cov = self.world.cover(&poly);
                if cov.cells > 0 && cov.frac(cov.water) >= 0.95 {
                    self.world.add_object(&poly);
                    self.debris.push((poly, rgb));
                    break;
                }
            }
        }
    }

    fn boats(&mut self) {
        let n = self.weighted(&[0.4, 0.4, 0.2]);
        for _ in 0..n {
            let orange = self.chance(0.5);
            let (rgb, deck) = if orange {
                ([245, 122, 22], [70, 70, 76])
            } else {
                ([242, 242, 236], [162, 122, 80])
            };
            for _ in 0..40 {
                let Some(c) = self.water_point() else { break };
                let len = self.u(0.09, 0.13);
                let wid = len * self.u(0.32, 0.4);
                let frame = Frame::new(c, [len * 0.5, wid * 0.5], self.u(0.0, TAU));
                let poly = boat_polygon(&frame);
                if !inside_frame(&poly, 0.02) {
                    continue;
                }
                if self
                    .world
                    .touches(&frame.grown(0.008).rect(), BUILDING | OBJECT)
                {
                    continue;
                }
                let cov = self.world.cover(&poly);
                if cov.cells > 0 && cov.frac(cov.water) >= 0.97 {
                    self.world.add_object(&poly);
                    self.boats.push(Proto {
                        category: Category::Boat,
                        polygon: poly,
                        style: Style::Boat { rgb, deck, frame },
                    });
                    break;
                }
            }
        }
    }

    fn people(&mut self) {
        let n = self.below(7);
        let partial: Vec<usize> = (0..self.vehicles.len())
            .filter(|&i| self.vehicles[i].3 >= crate::PARTIAL_SUBMERSION_THRESHOLD + 0.05)
            .collect();
        for _ in 0..n {
            let weights = [
                if self.buildings.is_empty() { 0.0 } else { 0.3 },
                0.25,
                if self.roads.is_empty() { 0.0 } else { 0.2 },
                if partial.is_empty() { 0.0 } else { 0.25 },
            ];
            let kind = [
                PersonKind::Roof,
                PersonKind::Water,
                PersonKind::Road,
                PersonKind::Near,
            ][self.weighted(&weights)];
            let cloth = CLOTH_COLOURS[self.below(CLOTH_COLOURS.len())];
            let skin = SKIN_TONES[self.below(SKIN_TONES.len())];
            for attempt in 0..90 {
                let relaxed = attempt >= 60;
                let r = self.u(0.025, 0.035);
                let c = if relaxed {
                    Some(self.point(0.05))
                } else {
                    match kind {
                        PersonKind::Roof => {
                            let b = self.below(self.buildings.len());
                            let f = self.buildings[b].0;
                            let m = r + 0.01;
                            if f.half[0] <= m || f.half[1] <= m {
                                None
                            } else {
                                let l = [
                                    self.u(-(f.half[0] - m), f.half[0] - m),
                                    self.u(-(f.half[1] - m), f.half[1] - m),
                                ];
                                Some(f.to_world(l))
                            }
                        }
                        PersonKind::Water => self.water_point(),
                        PersonKind::Road => {
                            let k = self.below(self.roads.len());
                            let hw = self.roads.get(k).map_or(0.0, |r| r.half_width);
                            self.road_point(k).map(|(p, a)| {
                                let off = hw * self.u(-0.3, 0.3);
                                [p[0] - a.sin() * off, p[1] + a.cos() * off]
                            })
                        }
                        PersonKind::Near => {
                            let v = partial[self.below(partial.len())];
                            let f = self.vehicles[v].0;
                            let phi = self.u(0.0, TAU);
                            let d = [phi.cos(), phi.sin()];
                            let l = f.dir_to_local(d);
                            let t = (f.half[0] / l[0].abs().max(1e-6))
                                .min(f.half[1] / l[1].abs().max(1e-6));
                            let gap = self.u(0.004, (0.042 - r).max(0.0045));
                            let s = t + r + gap;
                            Some([f.c[0] + d[0] * s, f.c[1] + d[1] * s])
                        }
                    }
                };
                let Some(c) = c else { continue };
                let poly = disc(c, r, 14);
                if !inside_frame(&poly, 0.01) {
                    continue;
                }
                let around_poly = disc(c, r + 0.004, 14);
                if self.world.touches(&around_poly, OBJECT) {
                    continue;
                }
                let m = self.world.metrics(Category::Person, &poly);
                if !relaxed {
                    let on_roof_fully = m.cover.building == m.cover.cells;
                    let clear = if kind == PersonKind::Roof {
                        on_roof_fully
                    } else {
                        !self.world.touches(&around_poly, BUILDING)
                    };
                    if !clear {
                        continue;
                    }
                }
                if m.person_ambiguous() && attempt < 85 {
                    continue;
                }
                let ok = relaxed
                    || match kind {
                        PersonKind::Roof => m.on_roof(Mode::Exact),
                        PersonKind::Water => m.in_water(Mode::Exact),
                        PersonKind::Road => m.on_road(Mode::Exact),
                        PersonKind::Near => m.near(Mode::Exact),
                    };
                if ok {
                    self.world.add_object(&poly);
                    self.people.push(Proto {
                        category: Category::Person,
                        polygon: poly,
                        style: Style::Person {
                            cloth,
                            skin,
                            centre: c,
                            radius: r,
                        },
                    });
                    break;
                }
            }
        }
    }

    fn into_protos(self) -> (Vec<Proto>, World) {
        let mut out = Vec::new();
        for r in self.roads {
            out.push(Proto {
                category: Category::Road,
                polygon: r.poly,
                style: Style::Road,
            });
        }
        for w in self.waters {
            out.push(Proto {
                category: Category::Water,
                polygon: w,
                style: Style::Water,
            });
        }
        for (frame, colour, poly) in self.buildings {
            out.push(Proto {
                category: Category::Building,
                polygon: poly,
                style: Style::Building { colour, frame },
            });
        }
        for (frame, rgb, poly, _) in self.vehicles {
            out.push(Proto {
                category: Category::Vehicle,
                polygon: poly,
                style: Style::Vehicle { rgb, frame },
            });
        }
        for (poly, rgb) in self.debris {
            out.push(Proto {
                category: Category::Debris,
                polygon: poly,
                style: Style::Debris { rgb },
            });
        }
        out.extend(self.boats);
        out.extend(self.people);
        (out, self.world)
    }
}

/// A pointed hull: flat stern at local `-x`, bow at `+x`.
fn boat_polygon(f: &Frame) -> Vec<Pt> {
    let [a, b] = f.half;
    [
        [-a, -0.8 * b],
        [-0.4 * a, -b],
        [0.3 * a, -0.9 * b],
        [0.7 * a, -0.5 * b],
        [a, 0.0],
        [0.7 * a, 0.5 * b],
        [0.3 * a, 0.9 * b],
        [-0.4 * a, b],
        [-a, 0.8 * b],
    ]
    .iter()
    .map(|&l| f.to_world(l))
    .collect()
}
