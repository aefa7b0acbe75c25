//! Context answers: rendering, key matching, and the vocabulary.

use flood_synth::{
    tokenize, vocabulary, ContextAnswer, Quadrant, Query, QuestionKind, RoofColour, Scene,
    SceneConfig, SubjectKind, MAX_COUNT,
};

fn answer(kind: QuestionKind, query: Query) -> ContextAnswer {
    ContextAnswer {
        kind,
        query,
        count: 0,
        quadrants: [false; 4],
        roof_colours: [false; 5],
        summary: [0; 4],
    }
}

fn q(subject: SubjectKind) -> Query {
    Query::new(subject)
}

#[test]
fn render_examples() {
    let mut a = answer(
        QuestionKind::Presence,
        Query {
            subject: SubjectKind::PeopleOnRoofs,
            roof_colour: Some(RoofColour::Grey),
            region: None,
        },
    );
    a.count = 2;
    a.quadrants[Quadrant::NorthEast.index()] = true;
    assert_eq!(
        a.render(),
        "Yes: two people on the grey roof, north-east quadrant."
    );
    a.count = 1;
    assert_eq!(
        a.render(),
        "Yes: one person on the grey roof, north-east quadrant."
    );

    let a = answer(QuestionKind::Presence, q(SubjectKind::PeopleOnRoofs));
    assert_eq!(a.render(), "No: no people on roofs in view.");

    let mut a = answer(
        QuestionKind::Presence,
        Query {
            subject: SubjectKind::Boats,
            roof_colour: None,
            region: Some(Quadrant::SouthWest),
        },
    );
    assert_eq!(a.render(), "No: no boats in the south-west quadrant.");
    a.count = 3;
    a.quadrants[Quadrant::SouthWest.index()] = true;
    assert_eq!(a.render(), "Yes: three boats in the south-west quadrant.");

    let mut a = answer(
        QuestionKind::Count,
        q(SubjectKind::VehiclesPartiallySubmerged),
    );
    a.count = 3;
    assert_eq!(a.render(), "Three vehicles partially submerged.");
    a.count = 1;
    assert_eq!(a.render(), "One vehicle partially submerged.");
    a.count = 0;
    assert_eq!(a.render(), "No vehicles partially submerged.");
    a.count = MAX_COUNT as u8;
    assert_eq!(a.render(), "Eight or more vehicles partially submerged.");
    let mut a = answer(QuestionKind::Count, q(SubjectKind::Debris));
    a.count = 2;
    a.query.region = Some(Quadrant::NorthWest);
    assert_eq!(
        a.render(),
        "Two pieces of debris in the north-west quadrant."
    );
    let mut a = answer(
        QuestionKind::Count,
        q(SubjectKind::VehiclesSubmergedButAccessible),
    );
    a.count = 2;
    assert_eq!(
        a.render(),
        "Two vehicles partially submerged but still accessible by road."
    );

    let mut a = answer(QuestionKind::Where, q(SubjectKind::Boats));
    assert_eq!(a.render(), "Boats: none in view.");
    a.quadrants = [true, false, false, true];
    assert_eq!(a.render(), "Boats: north-west and south-east quadrants.");
    a.quadrants = [true, true, false, true];
    assert_eq!(
        a.render(),
        "Boats: north-west, north-east and south-east quadrants."
    );
    a.quadrants = [false, false, true, false];
    assert_eq!(a.render(), "Boats: south-west quadrant.");

    let mut a = answer(QuestionKind::WhichRoof, q(SubjectKind::PeopleOnRoofs));
    assert_eq!(a.render(), "No people on roofs.");
    a.roof_colours[RoofColour::Grey.index()] = true;
    assert_eq!(a.render(), "On the grey roof.");
    a.roof_colours[RoofColour::Red.index()] = true;
    assert_eq!(a.render(), "On the grey and red roofs.");

    let mut a = answer(
        QuestionKind::Summary,
        Query {
            subject: SubjectKind::People,
            roof_colour: None,
            region: Some(Quadrant::NorthEast),
        },
    );
    a.summary = [2, 1, 0, 3];
    assert_eq!(a.render(), "North-east sector: two people, one partially submerged vehicle, no boats, three flooded buildings.");
    a.query.region = None;
    a.summary = [1, 0, 2, 8];
    assert_eq!(a.render(), "Whole view: one person, no partially submerged vehicles, two boats, eight or more flooded buildings.");
}

#[test]
fn phrases() {
    assert_eq!(
        SubjectKind::PeopleOnRoofs.phrase(true, Some(RoofColour::Grey)),
        "people on the grey roof"
    );
    assert_eq!(
        SubjectKind::VehiclesSubmergedButAccessible.phrase(true, None),
        "vehicles partially submerged but still accessible by road"
    );
    assert_eq!(
        SubjectKind::Buildings.phrase(false, Some(RoofColour::Red)),
        "building with a red roof"
    );
    assert_eq!(
        SubjectKind::Boats.phrase(true, Some(RoofColour::Red)),
        "boats"
    );
}

#[test]
fn key_matches_compares_only_the_key() {
    let mut reference = answer(QuestionKind::Presence, q(SubjectKind::People));
    reference.count = 3;
    let mut other = reference.clone();
    other.count = 1;
    other.quadrants = [true; 4];
    assert!(reference.key_matches(&other));
    other.count = 0;
    assert!(!reference.key_matches(&other));

    reference.kind = QuestionKind::Count;
    other.count = 3;
    assert!(reference.key_matches(&other));
    other.count = 2;
    assert!(!reference.key_matches(&other));

    reference.kind = QuestionKind::Where;
    reference.quadrants = [true, false, false, false];
    other.quadrants = [true, false, false, false];
    assert!(reference.key_matches(&other));
    other.quadrants = [true, true, false, false];
    assert!(!reference.key_matches(&other));

    reference.kind = QuestionKind::WhichRoof;
    reference.roof_colours = [false, true, false, false, false];
    other.roof_colours = reference.roof_colours;
    assert!(reference.key_matches(&other));
    other.roof_colours = [true, true, false, false, false];
    assert!(!reference.key_matches(&other));

    reference.kind = QuestionKind::Summary;
    reference.summary = [1, 2, 0, 0];
    other.summary = [1, 2, 0, 0];
    assert!(reference.key_matches(&other));
    other.summary = [1, 2, 0, 1];
    assert!(!reference.key_matches(&other));
}

fn all_queries() -> Vec<Query> {
    let mut out = Vec::new();
    for subject in SubjectKind::ALL {
        for roof_colour in std::iter::once(None).chain(RoofColour::ALL.map(Some)) {
            for region in std::iter::once(None).chain(Quadrant::ALL.map(Some)) {
                out.push(Query {
                    subject,
                    roof_colour,
                    region,
                });
            }
        }
    }
    out
}

#[test]
fn vocabulary_covers_everything() {
    let vocab = vocabulary();
    assert!(vocab.len() < 400, "{} words", vocab.len());
    assert!(
        vocab.windows(2).all(|w| w[0] < w[1]),
        "sorted and deduplicated"
    );
    assert!(vocab
        .iter()
        .all(|w| !w.is_empty() && *w == w.to_lowercase() && w.chars().all(char::is_alphanumeric)));
    let check = |text: &str| {
        for w in tokenize(text) {
            assert!(
                vocab.binary_search(&w).is_ok(),
                "{w:?} of {text:?} not in the vocabulary"
            );
        }
    };
    for seed in 0..200u64 {
        let scene = Scene::generate(seed, &SceneConfig::new(32, 32));
        for r in scene.insight_requests() {
            check(&r.prompt);
        }
        for c in scene.context_questions() {
            check(&c.prompt);
            check(&c.answer.render());
        }
    }
    // Every renderable answer shape.
    for kind in QuestionKind::ALL {
        for query in all_queries() {
            for count in [0u8, 1, 2, 5, 8] {
                let mut a = answer(kind, query);
                a.count = count;
                a.quadrants = [count > 0, count > 1, false, count > 2];
                a.roof_colours = [count == 1, count > 1, count > 2, count > 4, count > 7];
                a.summary = [count, 1, 0, 8];
                check(&a.render());
            }
        }
    }
}

#[test]
fn tokenizer() {
    assert_eq!(
        tokenize("Yes: two people, north-east quadrant."),
        ["yes", "two", "people", "north", "east", "quadrant"]
    );
}
