//! Words: the prompt templates and paraphrases, number words, the tokenizer rule and the
//! vocabulary of everything the generator can write.

use rand::Rng;

use crate::ontology::{Quadrant, QuestionKind, RoofColour, SubjectKind};

/// Splits `text` the way the model's tokenizer does: lowercase, split on every
/// non-alphanumeric character, drop empty pieces.
pub fn tokenize(text: &str) -> Vec<String> {
    text.to_lowercase()
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_string)
        .collect()
}

/// Number words for counts `0..=MAX_COUNT` as used in answers (`8` is "eight or more").
pub(crate) const COUNT_WORDS: [&str; 9] = [
    "no",
    "one",
    "two",
    "three",
    "four",
    "five",
    "six",
    "seven",
    "eight or more",
];

/// Insight prompts with a plural noun phrase `{p}` and an optional region suffix `{r}`.
pub(crate) const INSIGHT_PLURAL: &[&str] = &[
    "highlight the {p}{r}",
    "segment the {p}{r}",
    "show me the {p}{r}",
    "outline the {p}{r}",
    "can you segment the {p}{r}?",
    "please highlight all the {p}{r} in this image",
    "where are the {p}{r}? please output the segmentation mask",
    "find the {p}{r} and mark them",
    "i need a mask of the {p}{r}",
    "rescue teams need the exact location of the {p}{r}, highlight them",
    "before we send help, outline the {p}{r}",
    "which pixels belong to the {p}{r}? segment them",
];

/// Insight prompts with a singular noun phrase `{s}`.
pub(crate) const INSIGHT_SINGULAR: &[&str] = &[
    "mark every {s}{r}",
    "highlight each {s}{r}",
    "segment any {s}{r} you can find",
    "mark each {s}{r} in the image",
];

/// Presence questions with a plural noun phrase.
pub(crate) const PRESENCE: &[&str] = &[
    "are there any {p}{r}?",
    "do you see any {p}{r}?",
    "can you spot any {p}{r}?",
    "is there any sign of {p}{r}?",
    "report whether there are {p}{r}",
];

/// Presence questions about people with a location phrase `{a}`.
pub(crate) const PRESENCE_ANYONE: &[&str] = &[
    "is anyone {a}{r}?",
    "is there anyone {a}{r}?",
    "can you see anyone {a}{r}?",
];

/// Count questions.
pub(crate) const COUNT: &[&str] = &[
    "how many {p} are there{r}?",
    "count the {p}{r}",
    "how many {p} can you see{r}?",
    "what is the number of {p}{r}?",
    "give me a count of the {p}{r}",
];

/// Where questions (no region).
pub(crate) const WHERE: &[&str] = &[
    "where are the {p}?",
    "in which quadrant are the {p}?",
    "which parts of the image contain {p}?",
    "tell me where the {p} are",
    "locate the {p} by quadrant",
];

/// Which-roof questions.
pub(crate) const WHICH_ROOF: &[&str] = &[
    "which roof are the people on?",
    "which roofs have people on them?",
    "on which roof is someone standing?",
    "what colour is the roof with people on it?",
    "which rooftop are the survivors waiting on?",
];

/// Sector summaries with a quadrant name `{q}` or image position `{alt}`.
pub(crate) const SUMMARY_REGION: &[&str] = &[
    "give me a short summary of the {q} sector",
    "summarise the {q} quadrant",
    "what is in the {q} sector?",
    "status report for the {q} quadrant",
    "brief me on the {alt} part of the image",
];

/// Whole-view summaries.
pub(crate) const SUMMARY_ALL: &[&str] = &[
    "give me a short summary of the scene",
    "summarise what you see",
    "status report for the whole view",
];

/// Region suffixes.
pub(crate) const REGION: &[&str] = &[
    " in the {q} quadrant",
    " in the {q} sector",
    " in the {alt} of the image",
    " in the {alt} part of the frame",
];

/// Fixed words of rendered answers.
const ANSWER_WORDS: &str = "yes no in view the quadrant quadrants and on roof roofs sector \
    whole none people person partially submerged vehicle vehicles boat boats flooded building \
    buildings";

/// Paraphrases of a subject: plural noun phrases, singular noun phrases and, for people, the
/// location used after "anyone" (`{c}` is the roof colour).
fn variants(
    subject: SubjectKind,
    colour: bool,
) -> (
    &'static [&'static str],
    &'static [&'static str],
    Option<&'static str>,
) {
    use SubjectKind::*;
    match (subject, colour) {
        (People, _) => (
            &[
                "people",
                "persons",
                "individuals",
                "survivors",
                "living beings",
            ],
            &["person", "individual", "survivor"],
            Some("visible"),
        ),
        (PeopleOnRoofs, false) => (
            &[
                "people on roofs",
                "people on the rooftops",
                "survivors stranded on roofs",
                "living beings on the rooftops",
                "people waiting on top of buildings",
            ],
            &["person on a roof", "survivor on a rooftop"],
            Some("on a roof"),
        ),
        (PeopleOnRoofs, true) => (
            &[
                "people on the {c} roof",
                "survivors on the {c} rooftop",
                "people standing on the {c} roof",
                "living beings on the {c} roof",
                "people stranded on top of the {c} building",
            ],
            &["person on the {c} roof", "survivor on the {c} rooftop"],
            Some("on the {c} roof"),
        ),
        (PeopleInWater, _) => (
            &[
                "people in the water",
                "people in the flood water",
                "individuals wading through the water",
                "survivors in the water",
                "people standing in the flood",
            ],
            &["person in the water", "individual in the flood water"],
            Some("in the water"),
        ),
        (PeopleOnRoads, _) => (
            &[
                "people on roads",
                "people standing on a road",
                "pedestrians on the road",
                "individuals on a dry road",
            ],
            &["person on a road", "pedestrian on the road"],
            Some("on the road"),
        ),
        (PeopleNearSubmergedVehicles, _) => (
            &[
                "people near submerged vehicles",
                "individuals near submerged vehicles",
                "people next to flooded cars",
                "people standing close to stranded vehicles",
                "survivors beside submerged cars",
            ],
            &[
                "person near a submerged vehicle",
                "individual next to a flooded car",
            ],
            Some("near a submerged vehicle"),
        ),
        (Vehicles, _) => (
            &["vehicles", "cars", "automobiles", "motor vehicles"],
            &["vehicle", "car"],
            None,
        ),
        (VehiclesPartiallySubmerged, _) => (
            &[
                "vehicles partially submerged",
                "partially submerged vehicles",
                "cars stuck in the flood water",
                "stranded cars partly under water",
                "vehicles that are partly under water",
            ],
            &[
                "partially submerged vehicle",
                "car stuck in the flood water",
            ],
            None,
        ),
        (VehiclesSubmergedButAccessible, _) => (
            &[
                "vehicles partially submerged but still accessible by road",
                "stranded cars that rescue trucks can still reach",
                "partly flooded vehicles reachable by road",
                "submerged cars next to a dry road",
            ],
            &[
                "partially submerged vehicle still accessible by road",
                "stranded car that rescue trucks can still reach",
            ],
            None,
        ),
        (Boats, _) => (
            &["boats", "rescue boats", "watercraft", "small boats"],
            &["boat", "rescue boat"],
            None,
        ),
        (Buildings, false) => (
            &["buildings", "houses", "structures", "rooftops"],
            &["building", "house", "rooftop"],
            None,
        ),
        (Buildings, true) => (
            &[
                "buildings with a {c} roof",
                "houses with a {c} roof",
                "{c} roofs",
                "buildings whose roof is {c}",
            ],
            &["building with a {c} roof", "{c} roof"],
            None,
        ),
        (FloodedBuildings, _) => (
            &[
                "flooded buildings",
                "buildings surrounded by water",
                "houses hit by the flood",
                "buildings the water has reached",
                "inundated houses",
            ],
            &["flooded building", "inundated house"],
            None,
        ),
        (Debris, _) => (
            &[
                "debris",
                "floating debris",
                "pieces of debris",
                "wreckage in the water",
            ],
            &["piece of debris", "piece of floating wreckage"],
            None,
        ),
    }
}

pub(crate) fn choose<'a, R: Rng>(rng: &mut R, xs: &[&'a str]) -> &'a str {
    if xs.is_empty() {
        ""
    } else {
        xs[rng.random_range(0..xs.len())]
    }
}

fn colour_name(c: Option<RoofColour>) -> &'static str {
    c.map_or("", RoofColour::name)
}

/// Replaces `{key}` placeholders.
pub(crate) fn fill(template: &str, pairs: &[(&str, &str)]) -> String {
    let mut s = template.to_string();
    for (k, v) in pairs {
        s = s.replace(&format!("{{{k}}}"), v);
    }
    s
}

fn region_suffix<R: Rng>(rng: &mut R, region: Option<Quadrant>) -> String {
    match region {
        None => String::new(),
        Some(q) => fill(
            choose(rng, REGION),
            &[("q", q.name()), ("alt", q.image_position())],
        ),
    }
}

/// A plural paraphrase of a subject.
pub(crate) fn plural_phrase<R: Rng>(
    rng: &mut R,
    subject: SubjectKind,
    colour: Option<RoofColour>,
) -> String {
    let (p, _, _) = variants(subject, colour.is_some());
    fill(choose(rng, p), &[("c", colour_name(colour))])
}

/// An insight prompt for a subject, colour and region.
pub(crate) fn insight_prompt<R: Rng>(
    rng: &mut R,
    subject: SubjectKind,
    colour: Option<RoofColour>,
    region: Option<Quadrant>,
) -> String {
    let (p, s, _) = variants(subject, colour.is_some());
    let c = colour_name(colour);
    let r = region_suffix(rng, region);
    if rng.random_bool(0.25) {
        let noun = fill(choose(rng, s), &[("c", c)]);
        fill(choose(rng, INSIGHT_SINGULAR), &[("s", &noun), ("r", &r)])
    } else {
        let noun = fill(choose(rng, p), &[("c", c)]);
        fill(choose(rng, INSIGHT_PLURAL), &[("p", &noun), ("r", &r)])
    }
}

/// A context question prompt.
pub(crate) fn context_prompt<R: Rng>(
    rng: &mut R,
    kind: QuestionKind,
    subject: SubjectKind,
    colour: Option<RoofColour>,
    region: Option<Quadrant>,
) -> String {
    let (_, _, anyone) = variants(subject, colour.is_some());
    let c = colour_name(colour);
    match kind {
        QuestionKind::Presence => {
            let r = region_suffix(rng, region);
            match anyone {
                Some(a) if rng.random_bool(0.4) => {
                    let a = fill(a, &[("c", c)]);
                    fill(choose(rng, PRESENCE_ANYONE), &[("a", &a), ("r", &r)])
                }
                _ => {
                    let p = plural_phrase(rng, subject, colour);
                    fill(choose(rng, PRESENCE), &[("p", &p), ("r", &r)])
                }
            }
        }
        QuestionKind::Count => {
            let r = region_suffix(rng, region);
            let p = plural_phrase(rng, subject, colour);
            fill(choose(rng, COUNT), &[("p", &p), ("r", &r)])
        }
        QuestionKind::Where => {
            let p = plural_phrase(rng, subject, colour);
            fill(choose(rng, WHERE), &[("p", &p)])
        }
        QuestionKind::WhichRoof => choose(rng, WHICH_ROOF).to_string(),
        QuestionKind::Summary => match region {
            Some(q) => fill(
                choose(rng, SUMMARY_REGION),
                &[("q", q.name()), ("alt", q.image_position())],
            ),
            None => choose(rng, SUMMARY_ALL).to_string(),
        },
    }
}

fn strip_placeholders(t: &str) -> String {
    let mut out = String::with_capacity(t.len());
    let mut depth = 0;
    for ch in t.chars() {
        match ch {
            '{' => depth += 1,
            '}' => {
                depth -= 1;
                out.push(' ');
            }
            _ if depth == 0 => out.push(ch),
            _ => {}
        }
    }
    out
}

/// All words any prompt or answer of the generator can contain (lowercase, sorted,
/// deduplicated, split as by [`tokenize`]), for the model's tokenizer.
pub fn vocabulary() -> Vec<String> {
    let mut words: Vec<String> = Vec::new();
    let mut add = |t: &str| words.extend(tokenize(&strip_placeholders(t)));
    for list in [
        INSIGHT_PLURAL,
        INSIGHT_SINGULAR,
        PRESENCE,
        PRESENCE_ANYONE,
        COUNT,
        WHERE,
        WHICH_ROOF,
        SUMMARY_REGION,
        SUMMARY_ALL,
        REGION,
        &COUNT_WORDS,
    ] {
        for t in list {
            add(t);
        }
    }
    add(ANSWER_WORDS);
    for s in SubjectKind::ALL {
        for colour in [false, true] {
            let (p, si, a) = variants(s, colour);
            for t in p.iter().chain(si).chain(a.iter()) {
                add(t);
            }
        }
        add(&s.phrase(true, None));
        add(&s.phrase(false, None));
        add(&s.phrase(true, Some(RoofColour::Grey)));
        add(&s.phrase(false, Some(RoofColour::Grey)));
    }
    for c in RoofColour::ALL {
        add(c.name());
    }
    for q in Quadrant::ALL {
        add(q.name());
        add(q.image_position());
    }
    words.sort();
    words.dedup();
    words
}
