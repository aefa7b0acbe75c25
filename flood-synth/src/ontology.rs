//! The closed vocabulary of the scenes: roof colours, quadrants, categories, question subjects,
//! queries and the thresholds that define them.

use serde::{Deserialize, Serialize};

use crate::scene::{Instance, Scene};

/// Counts are clamped to `0..=MAX_COUNT`; the model classifies `MAX_COUNT + 1` classes and
/// `MAX_COUNT` is rendered as "eight or more".
pub const MAX_COUNT: usize = 8;

/// Vehicles whose submerged fraction is at least this are "partially submerged".
pub const PARTIAL_SUBMERSION_THRESHOLD: f32 = 0.2;

/// A vehicle is accessible by road when at least this fraction of its footprint lies on road that
/// is not under water.
pub const ROAD_ACCESS_THRESHOLD: f32 = 0.05;

/// A building is flooded when at least this fraction of its footprint lies inside flood water.
pub const FLOODED_THRESHOLD: f32 = 0.05;

/// A person is near a submerged vehicle when the distance (normalized units) from the person's
/// centroid to the polygon of a partially submerged vehicle is at most this.
pub const NEAR_VEHICLE_DISTANCE: f32 = 0.06;

/// Categories reported by a sector summary, in order.
pub const SUMMARY_SUBJECTS: [SubjectKind; 4] = [
    SubjectKind::People,
    SubjectKind::VehiclesPartiallySubmerged,
    SubjectKind::Boats,
    SubjectKind::FloodedBuildings,
];

macro_rules! indexed_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident => $text:literal, )+
        }
    ) => {
        $(#[$meta])*
        #[derive(
            Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize,
        )]
        #[serde(rename_all = "kebab-case")]
        pub enum $name {
            $( $(#[$vmeta])* $variant, )+
        }

        impl $name {
            /// Number of variants.
            pub const COUNT: usize = [$(stringify!($variant)),+].len();
            /// Every variant, in index order.
            pub const ALL: [Self; Self::COUNT] = [$(Self::$variant),+];

            /// Position of this variant in [`Self::ALL`].
            pub fn index(self) -> usize {
                self as usize
            }

            /// The variant at `index` of [`Self::ALL`], if any.
            pub fn from_index(index: usize) -> Option<Self> {
                Self::ALL.get(index).copied()
            }

            /// Lowercase name as used in prompts and answers (also the serde spelling).
            pub fn name(self) -> &'static str {
                match self {
                    $( Self::$variant => $text, )+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

indexed_enum! {
    /// Colour of a building's roof. Buildings of one scene have distinct roof colours.
    pub enum RoofColour {
        /// Grey roof.
        Grey => "grey",
        /// Red roof.
        Red => "red",
        /// Blue roof.
        Blue => "blue",
        /// Green roof.
        Green => "green",
        /// White roof.
        White => "white",
    }
}

indexed_enum! {
    /// A quarter of the frame; north is the top of the image.
    pub enum Quadrant {
        /// Top left.
        NorthWest => "north-west",
        /// Top right.
        NorthEast => "north-east",
        /// Bottom left.
        SouthWest => "south-west",
        /// Bottom right.
        SouthEast => "south-east",
    }
}

indexed_enum! {
    /// What an instance is.
    pub enum Category {
        /// Flood water.
        Water => "water",
        /// A road (the visible, not flooded part is what its mask shows).
        Road => "road",
        /// A building seen from above (its roof).
        Building => "building",
        /// A car or van.
        Vehicle => "vehicle",
        /// A person.
        Person => "person",
        /// A boat (always in water).
        Boat => "boat",
        /// A piece of floating debris.
        Debris => "debris",
    }
}

indexed_enum! {
    /// What a question is about. The flat list is what the model's "subject" head classifies.
    pub enum SubjectKind {
        /// Every person.
        People => "people",
        /// People standing on a roof (optionally of one colour).
        PeopleOnRoofs => "people-on-roofs",
        /// People in the flood water (not on a roof).
        PeopleInWater => "people-in-water",
        /// People on a road that is not under water.
        PeopleOnRoads => "people-on-roads",
        /// People near a partially submerged vehicle.
        PeopleNearSubmergedVehicles => "people-near-submerged-vehicles",
        /// Every vehicle.
        Vehicles => "vehicles",
        /// Vehicles with a submerged fraction of at least [`PARTIAL_SUBMERSION_THRESHOLD`].
        VehiclesPartiallySubmerged => "vehicles-partially-submerged",
        /// Partially submerged vehicles that are also accessible by road.
        VehiclesSubmergedButAccessible => "vehicles-submerged-but-accessible",
        /// Every boat.
        Boats => "boats",
        /// Every building (optionally of one roof colour).
        Buildings => "buildings",
        /// Buildings reached by the water.
        FloodedBuildings => "flooded-buildings",
        /// Every piece of debris.
        Debris => "debris",
    }
}

indexed_enum! {
    /// The kind of a context question.
    pub enum QuestionKind {
        /// Is there any?
        Presence => "presence",
        /// How many?
        Count => "count",
        /// In which quadrants?
        Where => "where",
        /// On which roof colours are the people?
        WhichRoof => "which-roof",
        /// A sector summary over [`SUMMARY_SUBJECTS`].
        Summary => "summary",
    }
}

impl Quadrant {
    /// The quadrant of a normalized point (`x` right, `y` down; `0.5` belongs to east/south).
    pub fn of_point(x_norm: f32, y_norm: f32) -> Quadrant {
        match (x_norm >= 0.5, y_norm >= 0.5) {
            (false, false) => Quadrant::NorthWest,
            (true, false) => Quadrant::NorthEast,
            (false, true) => Quadrant::SouthWest,
            (true, true) => Quadrant::SouthEast,
        }
    }

    /// Plain-language position, e.g. "top left".
    pub fn image_position(self) -> &'static str {
        match self {
            Quadrant::NorthWest => "top left",
            Quadrant::NorthEast => "top right",
            Quadrant::SouthWest => "bottom left",
            Quadrant::SouthEast => "bottom right",
        }
    }

    /// Whether `p` lies in this quadrant grown (`margin > 0`) or shrunk (`margin < 0`) by
    /// `margin` along the two inner boundary lines.
    pub(crate) fn contains_with_margin(self, p: [f32; 2], margin: f32) -> bool {
        let east = matches!(self, Quadrant::NorthEast | Quadrant::SouthEast);
        let south = matches!(self, Quadrant::SouthWest | Quadrant::SouthEast);
        let x_ok = if east {
            p[0] >= 0.5 - margin
        } else {
            p[0] < 0.5 + margin
        };
        let y_ok = if south {
            p[1] >= 0.5 - margin
        } else {
            p[1] < 0.5 + margin
        };
        x_ok && y_ok
    }
}

impl SubjectKind {
    /// The category of the instances this subject selects from.
    pub fn category(self) -> Category {
        use SubjectKind::*;
        match self {
            People
            | PeopleOnRoofs
            | PeopleInWater
            | PeopleOnRoads
            | PeopleNearSubmergedVehicles => Category::Person,
            Vehicles | VehiclesPartiallySubmerged | VehiclesSubmergedButAccessible => {
                Category::Vehicle
            }
            Boats => Category::Boat,
            Buildings | FloodedBuildings => Category::Building,
            Debris => Category::Debris,
        }
    }

    /// Whether [`Query::roof_colour`] restricts this subject (only `PeopleOnRoofs` and
    /// `Buildings`).
    pub fn takes_roof_colour(self) -> bool {
        matches!(self, SubjectKind::PeopleOnRoofs | SubjectKind::Buildings)
    }

    /// The canonical noun phrase, e.g. `"people on the grey roof"`, `"person on a roof"`,
    /// `"vehicles partially submerged but still accessible by road"`. `colour` is used only by
    /// subjects that [take a roof colour](Self::takes_roof_colour).
    pub fn phrase(self, plural: bool, colour: Option<RoofColour>) -> String {
        use SubjectKind::*;
        let pick = |p: &str, s: &str| if plural { p.to_string() } else { s.to_string() };
        let people = if plural { "people" } else { "person" };
        match self {
            People => pick("people", "person"),
            PeopleOnRoofs => match colour {
                Some(c) => format!("{people} on the {} roof", c.name()),
                None => pick("people on roofs", "person on a roof"),
            },
            PeopleInWater => pick("people in the water", "person in the water"),
            PeopleOnRoads => pick("people on roads", "person on a road"),
            PeopleNearSubmergedVehicles => pick(
                "people near submerged vehicles",
                "person near a submerged vehicle",
            ),
            Vehicles => pick("vehicles", "vehicle"),
            VehiclesPartiallySubmerged => pick(
                "vehicles partially submerged",
                "vehicle partially submerged",
            ),
            VehiclesSubmergedButAccessible => pick(
                "vehicles partially submerged but still accessible by road",
                "vehicle partially submerged but still accessible by road",
            ),
            Boats => pick("boats", "boat"),
            Buildings => match colour {
                Some(c) => format!(
                    "{} with a {} roof",
                    if plural { "buildings" } else { "building" },
                    c.name()
                ),
                None => pick("buildings", "building"),
            },
            FloodedBuildings => pick("flooded buildings", "flooded building"),
            Debris => pick("pieces of debris", "piece of debris"),
        }
    }
}

/// What a question is about: a subject, optionally a roof colour and a quadrant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Query {
    /// The subject.
    pub subject: SubjectKind,
    /// Roof colour; only meaningful for `PeopleOnRoofs` and `Buildings` (ignored otherwise).
    pub roof_colour: Option<RoofColour>,
    /// Restrict to instances whose centroid lies in this quadrant.
    pub region: Option<Quadrant>,
}

impl Query {
    /// A query on `subject` without colour or region.
    pub fn new(subject: SubjectKind) -> Query {
        Query {
            subject,
            roof_colour: None,
            region: None,
        }
    }

    /// The roof colour that actually applies (`None` for subjects that take none).
    pub fn effective_colour(&self) -> Option<RoofColour> {
        if self.subject.takes_roof_colour() {
            self.roof_colour
        } else {
            None
        }
    }

    /// Whether `instance` of `scene` is selected by this query, from its [`Attributes`]
    /// (the roof colour of `on_roof_of` is looked up in `scene`).
    ///
    /// [`Attributes`]: crate::Attributes
    pub fn matches(&self, scene: &Scene, instance: &Instance) -> bool {
        use SubjectKind::*;
        let a = &instance.attributes;
        if instance.category != self.subject.category() {
            return false;
        }
        let colour = self.effective_colour();
        let subject_ok = match self.subject {
            People | Vehicles | Boats | Debris => true,
            PeopleOnRoofs => match a.on_roof_of {
                None => false,
                Some(b) => match colour {
                    None => true,
                    Some(c) => scene.instance(b).and_then(|i| i.attributes.roof_colour) == Some(c),
                },
            },
            PeopleInWater => a.in_water,
            PeopleOnRoads => a.on_road,
            PeopleNearSubmergedVehicles => a.near_submerged_vehicle,
            VehiclesPartiallySubmerged => a.submerged_fraction >= PARTIAL_SUBMERSION_THRESHOLD,
            VehiclesSubmergedButAccessible => {
                a.submerged_fraction >= PARTIAL_SUBMERSION_THRESHOLD && a.accessible_by_road
            }
            Buildings => colour.is_none() || a.roof_colour == colour,
            FloodedBuildings => a.flooded,
        };
        subject_ok && self.region.is_none_or(|q| a.quadrant == q)
    }
}
