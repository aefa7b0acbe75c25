//! Insight requests (prompt + target mask) and context questions (prompt + structured answer),
//! drawn deterministically from a scene's seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::analysis::Analysis;
use crate::ontology::{
    Quadrant, Query, QuestionKind, RoofColour, SubjectKind, MAX_COUNT, SUMMARY_SUBJECTS,
};
use crate::scene::{Scene, NO_INSTANCE};
use crate::split::stream_seed;
use crate::text::{self, COUNT_WORDS};

const INSIGHT_STREAM: u64 = 0x0049_4e53_4947_4854;
const CONTEXT_STREAM: u64 = 0x0043_4f4e_5445_5854;
const PARAPHRASE_STREAM: u64 = 0x5041_5241;

/// A ReasonSeg-style segmentation request.
///
/// # Ignore masks
/// Every query predicate has a strict and a lenient version around its exact threshold; an
/// instance of the query's category whose strict and lenient answers differ is *ambiguous* and
/// its mask goes into [`InsightRequest::ignore`] (whether or not it is in the target). The bands:
///
/// * partially submerged: submerged fraction within ±0.05 of
///   [`PARTIAL_SUBMERSION_THRESHOLD`](crate::PARTIAL_SUBMERSION_THRESHOLD) (0.15..0.25); people
///   whose "near a submerged vehicle" status depends on such a vehicle or whose centroid is
///   within ±0.015 of [`NEAR_VEHICLE_DISTANCE`](crate::NEAR_VEHICLE_DISTANCE);
/// * accessible by road: dry-road fraction in 0.02..0.10 (exact threshold 0.05);
/// * flooded buildings: water fraction of the footprint in 0.02..0.10 (exact 0.05);
/// * on a roof: the person's disc straddles a roof edge (between 15% and 85% of it over a
///   building);
/// * in the water / on a road: the disc's open-water fraction in 0.25..0.75, resp. dry-road
///   fraction in 0.2..0.5, or the person straddles a roof edge;
/// * region: the instance's centroid within 0.02 (normalized) of the quadrant's inner boundary
///   lines `x = 0.5` / `y = 0.5`.
///
/// Fractions are measured on the analysis grid ([`ANALYSIS_RESOLUTION`](crate::ANALYSIS_RESOLUTION)),
/// so ignore sets do not depend on the output resolution. The generator avoids placing ambiguous
/// objects, so ignore masks are usually empty except for region queries.
/// Context questions are drawn only among queries without ambiguous instances (except
/// which-roof and summary questions).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InsightRequest {
    /// The operator's instruction.
    pub prompt: String,
    /// What it asks for.
    pub query: Query,
    /// `width * height` row-major 0/1: union of the masks of the instances matching `query`
    /// (occlusion removed, see [`Scene::instance_mask`]). May be all zeros.
    pub target: Vec<u8>,
    /// `width * height` row-major 0/1: pixels of ambiguous instances, to exclude from scoring
    /// (see the rule above). Often all zeros.
    pub ignore: Vec<u8>,
}

/// A context question and its answer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ContextQuestion {
    /// The operator's question.
    pub prompt: String,
    /// The structured answer.
    pub answer: ContextAnswer,
}

/// The structured answer to a context question. The model predicts every field;
/// [`ContextAnswer::key_matches`] says which ones are scored for the kind.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ContextAnswer {
    /// The kind of question.
    pub kind: QuestionKind,
    /// What it is about (for `Summary`: subject `People`, the region is the sector, `None` for
    /// the whole view).
    pub query: Query,
    /// Number of matching instances, clamped to `0..=MAX_COUNT`.
    pub count: u8,
    /// Quadrants (in [`Quadrant::index`] order) containing a matching instance's centroid.
    pub quadrants: [bool; 4],
    /// For `WhichRoof`: colours (in [`RoofColour::index`] order) of the roofs that matching
    /// people stand on; all false for other kinds.
    pub roof_colours: [bool; 5],
    /// For `Summary`: clamped counts of [`SUMMARY_SUBJECTS`] inside `query.region`; zeros for
    /// other kinds.
    pub summary: [u8; 4],
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().chain(c).collect(),
        None => String::new(),
    }
}

fn join_and(items: &[&str]) -> String {
    match items {
        [] => String::new(),
        [a] => a.to_string(),
        [rest @ .., last] => format!("{} and {last}", rest.join(", ")),
    }
}

fn counted(n: u8, noun_plural: &str, noun_singular: &str) -> String {
    let n = (n as usize).min(MAX_COUNT);
    format!(
        "{} {}",
        COUNT_WORDS[n],
        if n == 1 { noun_singular } else { noun_plural }
    )
}

fn summary_noun(s: SubjectKind, plural: bool) -> String {
    match s {
        SubjectKind::VehiclesPartiallySubmerged => if plural {
            "partially submerged vehicles"
        } else {
            "partially submerged vehicle"
        }
        .to_string(),
        _ => s.phrase(plural, None),
    }
}

impl ContextAnswer {
    /// The sentence an operator reads, e.g. "Yes: two people on the grey roof, north-east
    /// quadrant." / "No: no people on roofs in view." / "Three vehicles partially submerged." /
    /// "Boats: north-west and south-east quadrants." / "On the grey and red roofs." /
    /// "North-east sector: two people, one partially submerged vehicle, no boats, three flooded
    /// buildings."
    pub fn render(&self) -> String {
        let colour = self.query.effective_colour();
        let subject = self.query.subject;
        let plural = subject.phrase(true, colour);
        let singular = subject.phrase(false, colour);
        let in_region = |q: Quadrant| format!(" in the {} quadrant", q.name());
        let quadrant_list = || {
            let names: Vec<&str> = Quadrant::ALL
                .iter()
                .filter(|q| self.quadrants[q.index()])
                .map(|q| q.name())
                .collect();
            match names.len() {
                0 => None,
                1 => Some(format!("{} quadrant", names[0])),
                _ => Some(format!("{} quadrants", join_and(&names))),
            }
        };
        match self.kind {
            QuestionKind::Presence => {
                if self.count > 0 {
                    let place = match self.query.region {
                        Some(q) => in_region(q),
                        None => quadrant_list().map_or(String::new(), |l| format!(", {l}")),
                    };
                    format!("Yes: {}{place}.", counted(self.count, &plural, &singular))
                } else {
                    let place = self.query.region.map_or(" in view".to_string(), in_region);
                    format!("No: no {plural}{place}.")
                }
            }
            QuestionKind::Count => {
                let place = self.query.region.map_or(String::new(), in_region);
                capitalise(&format!(
                    "{}{place}.",
                    counted(self.count, &plural, &singular)
                ))
            }
            QuestionKind::Where => match quadrant_list() {
                Some(l) => format!("{}: {l}.", capitalise(&plural)),
                None => format!("{}: none in view.", capitalise(&plural)),
            },
            QuestionKind::WhichRoof => {
                let names: Vec<&str> = RoofColour::ALL
                    .iter()
                    .filter(|c| self.roof_colours[c.index()])
                    .map(|c| c.name())
                    .collect();
                match names.len() {
                    0 => "No people on roofs.".to_string(),
                    1 => format!("On the {} roof.", names[0]),
                    _ => format!("On the {} roofs.", join_and(&names)),
                }
            }
            QuestionKind::Summary => {
                let head = match self.query.region {
                    Some(q) => format!("{} sector", capitalise(q.name())),
                    None => "Whole view".to_string(),
                };
                let parts: Vec<String> = SUMMARY_SUBJECTS
                    .iter()
                    .zip(self.summary)
                    .map(|(&s, n)| counted(n, &summary_noun(s, true), &summary_noun(s, false)))
                    .collect();
                format!("{head}: {}.", parts.join(", "))
            }
        }
    }

    /// Whether `other` agrees with `self` (the reference) on the key facts of `self.kind`:
    /// Presence: `count > 0`; Count: `count`; Where: `quadrants`; WhichRoof: `roof_colours`;
    /// Summary: `summary`. `other.kind` and the other fields are not compared.
    pub fn key_matches(&self, other: &ContextAnswer) -> bool {
        match self.kind {
            QuestionKind::Presence => (self.count > 0) == (other.count > 0),
            QuestionKind::Count => self.count == other.count,
            QuestionKind::Where => self.quadrants == other.quadrants,
            QuestionKind::WhichRoof => self.roof_colours == other.roof_colours,
            QuestionKind::Summary => self.summary == other.summary,
        }
    }
}

/// A candidate query with its exact match count and whether any instance is ambiguous for it.
struct Candidate {
    query: Query,
    count: usize,
    ambiguous: bool,
}

fn candidates(scene: &Scene, analysis: &Analysis) -> Vec<Candidate> {
    let mut present: Vec<RoofColour> = scene
        .instances
        .iter()
        .filter_map(|i| i.attributes.roof_colour)
        .collect();
    present.sort();
    present.dedup();
    let mut out = Vec::new();
    for subject in SubjectKind::ALL {
        let mut colours = vec![None];
        if subject.takes_roof_colour() {
            colours.extend(present.iter().copied().map(Some));
        }
        for &roof_colour in &colours {
            for region in std::iter::once(None).chain(Quadrant::ALL.map(Some)) {
                let query = Query {
                    subject,
                    roof_colour,
                    region,
                };
                let mut count = 0;
                let mut ambiguous = false;
                for (k, inst) in scene.instances.iter().enumerate() {
                    if inst.category != subject.category() {
                        continue;
                    }
                    count += query.matches(scene, inst) as usize;
                    ambiguous |= analysis.ambiguous(&scene.instances, &query, k);
                }
                out.push(Candidate {
                    query,
                    count,
                    ambiguous,
                });
            }
        }
    }
    out
}

/// Picks an unused candidate passing `filter`: a subject uniformly among those available, then
/// a variant by `weight`.
fn pick<R: Rng>(
    rng: &mut R,
    cands: &[Candidate],
    used: &[bool],
    filter: impl Fn(&Candidate) -> bool,
    weight: impl Fn(&Candidate) -> f64,
) -> Option<usize> {
    let pool: Vec<usize> = (0..cands.len())
        .filter(|&i| !used[i] && filter(&cands[i]))
        .collect();
    let mut subjects: Vec<SubjectKind> = pool.iter().map(|&i| cands[i].query.subject).collect();
    subjects.dedup();
    if subjects.is_empty() {
        return None;
    }
    let s = subjects[rng.random_range(0..subjects.len())];
    let sub: Vec<usize> = pool
        .into_iter()
        .filter(|&i| cands[i].query.subject == s)
        .collect();
    let total: f64 = sub.iter().map(|&i| weight(&cands[i])).sum();
    let mut x = rng.random::<f64>() * total;
    for &i in &sub {
        let w = weight(&cands[i]);
        if x < w {
            return Some(i);
        }
        x -= w;
    }
    sub.last().copied()
}

fn insight_weight(c: &Candidate) -> f64 {
    let r = if c.query.region.is_none() { 6.0 } else { 1.0 };
    let col = if c.query.roof_colour.is_some() {
        2.0
    } else {
        1.0
    };
    let amb = if c.ambiguous { 0.25 } else { 1.0 };
    r * col * amb
}

fn context_weight(c: &Candidate) -> f64 {
    let r = if c.query.region.is_none() { 5.0 } else { 1.0 };
    let col = if c.query.roof_colour.is_some() {
        1.5
    } else {
        1.0
    };
    r * col
}

impl Scene {
    /// Deterministic insight requests of this scene (3 to 6, drawn with the scene's seed; about
    /// 85% have a non-empty target). The prompt, query and ignore rule do not depend on the
    /// resolution; the masks are at the scene's resolution.
    pub fn insight_requests(&self) -> Vec<InsightRequest> {
        self.insight_requests_at_least(0)
    }

    /// [`Scene::insight_requests`], drawing at least `min` of them while the scene has queries
    /// left: the first are the scene's usual requests, the rest more of the same draw. Training
    /// asks for more than a scene's 3 to 6 where the frame's encoder costs more than a request.
    pub fn insight_requests_at_least(&self, min: usize) -> Vec<InsightRequest> {
        let analysis = Analysis::new(&self.instances);
        let cands = candidates(self, &analysis);
        let mut used = vec![false; cands.len()];
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, INSIGHT_STREAM));
        let n = rng.random_range(3..=6).max(min);
        let labels = self.index_map();
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let nonempty = rng.random_bool(0.85);
            let Some(i) = pick(
                &mut rng,
                &cands,
                &used,
                |c| (c.count > 0) == nonempty,
                insight_weight,
            )
            .or_else(|| {
                pick(
                    &mut rng,
                    &cands,
                    &used,
                    |c| (c.count > 0) != nonempty,
                    insight_weight,
                )
            }) else {
                break;
            };
            used[i] = true;
            let query = cands[i].query;
            let prompt = text::insight_prompt(
                &mut rng,
                query.subject,
                query.effective_colour(),
                query.region,
            );
            out.push(self.insight_for(&analysis, &labels, prompt, query));
        }
        out
    }

    /// A request for an arbitrary query, with masks built like those of
    /// [`Scene::insight_requests`].
    pub fn insight_request(&self, prompt: String, query: Query) -> InsightRequest {
        let analysis = Analysis::new(&self.instances);
        self.insight_for(&analysis, &self.index_map(), prompt, query)
    }

    fn insight_for(
        &self,
        analysis: &Analysis,
        labels: &[u32],
        prompt: String,
        query: Query,
    ) -> InsightRequest {
        let n = self.instances.len();
        let matching: Vec<bool> = self
            .instances
            .iter()
            .map(|i| query.matches(self, i))
            .collect();
        let ambiguous: Vec<bool> = (0..n)
            .map(|k| analysis.ambiguous(&self.instances, &query, k))
            .collect();
        let lookup = |flags: &[bool]| -> Vec<u8> {
            labels
                .iter()
                .map(|&l| {
                    (l != NO_INSTANCE && flags.get(l as usize).copied().unwrap_or(false)) as u8
                })
                .collect()
        };
        InsightRequest {
            prompt,
            query,
            target: lookup(&matching),
            ignore: lookup(&ambiguous),
        }
    }

    /// Ids of the instances ambiguous for `query` (the rule documented on [`InsightRequest`]).
    pub fn ambiguous_instances(&self, query: &Query) -> Vec<u32> {
        let analysis = Analysis::new(&self.instances);
        (0..self.instances.len())
            .filter(|&k| analysis.ambiguous(&self.instances, query, k))
            .map(|k| self.instances[k].id)
            .collect()
    }

    /// Alternative wordings of an insight request (deterministic per scene and request index),
    /// different from `request.prompt`; at most `n`.
    pub(crate) fn paraphrases(
        &self,
        index: usize,
        request: &InsightRequest,
        n: usize,
    ) -> Vec<String> {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(
            self.seed ^ (index as u64).wrapping_mul(0x9E37_79B9),
            PARAPHRASE_STREAM,
        ));
        let q = request.query;
        let mut out: Vec<String> = Vec::new();
        for _ in 0..4 * n {
            if out.len() >= n {
                break;
            }
            let p = text::insight_prompt(&mut rng, q.subject, q.effective_colour(), q.region);
            if p != request.prompt && !out.contains(&p) {
                out.push(p);
            }
        }
        out
    }

    /// The structured answer to a question of `kind` about `query` in this scene.
    pub fn answer(&self, kind: QuestionKind, query: Query) -> ContextAnswer {
        let mut count = 0usize;
        let mut quadrants = [false; 4];
        let mut roof_colours = [false; 5];
        for inst in &self.instances {
            if !query.matches(self, inst) {
                continue;
            }
            count += 1;
            quadrants[inst.attributes.quadrant.index()] = true;
            if kind == QuestionKind::WhichRoof {
                if let Some(c) = inst
                    .attributes
                    .on_roof_of
                    .and_then(|b| self.instance(b))
                    .and_then(|b| b.attributes.roof_colour)
                {
                    roof_colours[c.index()] = true;
                }
            }
        }
        let mut summary = [0u8; 4];
        if kind == QuestionKind::Summary {
            for (slot, &s) in summary.iter_mut().zip(SUMMARY_SUBJECTS.iter()) {
                let q = Query {
                    subject: s,
                    roof_colour: None,
                    region: query.region,
                };
                let n = self.instances.iter().filter(|i| q.matches(self, i)).count();
                *slot = n.min(MAX_COUNT) as u8;
            }
        }
        ContextAnswer {
            kind,
            query,
            count: count.min(MAX_COUNT) as u8,
            quadrants,
            roof_colours,
            summary,
        }
    }

    /// Deterministic context questions of this scene (3 to 6, kinds mixed evenly, presence
    /// questions about half yes / half no).
    pub fn context_questions(&self) -> Vec<ContextQuestion> {
        self.context_questions_at_least(0)
    }

    /// [`Scene::context_questions`], asking at least `min` while the scene has questions left
    /// (a question already asked is not asked again, so a scene may give fewer): the first are
    /// the scene's usual questions, the rest more of the same draw, kinds still in turn.
    pub fn context_questions_at_least(&self, min: usize) -> Vec<ContextQuestion> {
        let analysis = Analysis::new(&self.instances);
        let cands = candidates(self, &analysis);
        let mut used = vec![false; cands.len()];
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, CONTEXT_STREAM));
        let n = rng.random_range(3..=6).max(min);
        let mut kinds = QuestionKind::ALL;
        for i in (1..kinds.len()).rev() {
            kinds.swap(i, rng.random_range(0..=i));
        }
        let mut out: Vec<ContextQuestion> = Vec::with_capacity(n);
        let mut asked: Vec<(QuestionKind, Query)> = Vec::new();
        for k in 0..n {
            let kind = kinds[k % kinds.len()];
            let query = match kind {
                QuestionKind::Presence | QuestionKind::Count | QuestionKind::Where => {
                    let p_nonzero = match kind {
                        QuestionKind::Presence => 0.5,
                        QuestionKind::Count => 0.75,
                        _ => 0.8,
                    };
                    let nonzero = rng.random_bool(p_nonzero);
                    let ok = |c: &Candidate, nz: bool| {
                        !c.ambiguous
                            && (c.count > 0) == nz
                            && (kind != QuestionKind::Where || c.query.region.is_none())
                    };
                    let Some(i) = pick(&mut rng, &cands, &used, |c| ok(c, nonzero), context_weight)
                        .or_else(|| {
                            pick(&mut rng, &cands, &used, |c| ok(c, !nonzero), context_weight)
                        })
                    else {
                        continue;
                    };
                    used[i] = true;
                    cands[i].query
                }
                QuestionKind::WhichRoof => Query::new(SubjectKind::PeopleOnRoofs),
                QuestionKind::Summary => {
                    let region = if rng.random_bool(0.85) {
                        Quadrant::from_index(rng.random_range(0..Quadrant::COUNT))
                    } else {
                        None
                    };
                    Query {
                        subject: SubjectKind::People,
                        roof_colour: None,
                        region,
                    }
                }
            };
            if asked.contains(&(kind, query)) {
                continue;
            }
            asked.push((kind, query));
            let prompt = text::context_prompt(
                &mut rng,
                kind,
                query.subject,
                query.effective_colour(),
                query.region,
            );
            out.push(ContextQuestion {
                prompt,
                answer: self.answer(kind, query),
            });
        }
        out
    }
}
