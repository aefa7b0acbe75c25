//! The cue rules: weighted phrases for each level, with a negator up to four words before (in the
//! same clause) or a "not needed" after an Insight cue turning it into Context evidence, and the
//! explicit mask verbs that win over a count. Transparent, so an operator can predict them; the
//! learned model (`model.rs`) reads their totals as two of its features.

/// What the cues found in one prompt.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Evidence {
    /// Total weight of Insight cues.
    pub insight: f32,
    /// Total weight of Context cues (negated Insight cues included).
    pub context: f32,
    /// An explicit, un-negated mask verb ("highlight", "segment", "outline", ...).
    pub explicit: bool,
    /// The cues that fired, in order of appearance (`!` marks a negated one).
    pub cues: Vec<String>,
}

impl Evidence {
    /// The rules' own verdict: an explicit mask verb, or more Insight than Context weight.
    pub fn says_insight(&self) -> bool {
        self.explicit || self.insight > self.context
    }
}

/// Phrases that ask for a mask, and their weights.
const INSIGHT_CUES: &[(&str, f32)] = &[
    ("highlight", 3.0),
    ("segment", 3.0),
    ("segmentation", 3.0),
    ("mask", 3.0),
    ("outline", 3.0),
    ("delineate", 3.0),
    ("pinpoint", 3.0),
    ("trace", 2.5),
    ("mark", 2.5),
    ("isolate", 2.5),
    ("overlay", 2.5),
    ("point out", 2.5),
    ("show me where", 3.0),
    ("show where", 3.0),
    ("show exactly", 3.0),
    ("where exactly", 3.0),
    ("exact location", 2.5),
    ("precise location", 2.5),
    ("exactly where", 3.0),
    ("color in", 3.0),
    ("colour in", 3.0),
    ("draw", 2.0),
    ("boundary", 2.0),
    ("boundaries", 2.0),
    ("extent", 2.0),
    ("circle", 2.0),
    ("shade", 2.0),
    ("pixel", 2.0),
    ("map out", 2.5),
    ("locate", 1.5),
    ("show me", 1.5),
    ("show the", 1.5),
    ("show me which", 2.0),
    ("see exactly", 3.0),
    ("exactly which", 3.0),
    ("precise", 2.5),
    ("region around", 2.0),
    ("paint", 2.5),
    ("on the image", 1.5),
    ("footprint", 2.5),
    ("stand out", 3.0),
    ("pop out", 3.0),
    ("cutout", 3.0),
    ("cut out", 3.0),
    ("layer", 2.0),
    ("pick out", 3.0),
    ("visually", 2.0),
    ("perimeter", 2.0),
    ("contour", 2.5),
    ("polygon", 3.0),
    // Added after scoring blind4 (its errors, generalised; blind5 measures the result).
    ("hilite", 3.0),
    ("hilight", 3.0),
    ("point to", 2.5),
    ("point it out", 2.5),
    ("point them out", 2.5),
    ("drawn", 2.0),
    ("on the picture", 2.0),
    ("on the frame", 2.0),
    ("in the frame", 1.5),
    ("on screen", 1.5),
    ("in the image", 1.0),
    ("see which", 2.0),
    ("separate", 2.0),
    ("box", 2.5),
    ("delimit", 3.0),
    ("tag", 2.0),
    ("flag", 2.0),
];

/// Phrases that ask for words.
const CONTEXT_CUES: &[(&str, f32)] = &[
    ("how many", 3.0),
    ("count", 2.0),
    ("number of", 2.0),
    ("are there", 2.0),
    ("is there", 2.0),
    ("is anyone", 2.0),
    ("are any", 1.5),
    ("any sign", 2.0),
    ("do you see", 2.0),
    ("can you see", 2.0),
    ("tell me", 2.0),
    ("summary", 2.5),
    ("summarize", 2.5),
    ("summarise", 2.5),
    ("overview", 2.0),
    ("status", 2.0),
    ("describe", 2.0),
    ("situation", 2.0),
    ("report", 1.5),
    ("estimate", 2.0),
    ("whether", 1.5),
    ("how bad", 2.0),
    ("which", 1.5),
    ("what is", 1.5),
    ("what", 0.5),
    ("is it", 1.0),
    ("give me a count", 2.0),
    ("just", 1.0),
    ("only", 0.5),
    ("rough", 1.5),
    ("numbers", 2.0),
    ("breakdown", 2.0),
    ("totals", 2.0),
    ("located", 2.0),
    ("a list", 2.0),
    ("visible", 1.5),
    ("still", 0.5),
];

/// The mask verbs themselves: when one is asked for and not negated, a mask is wanted even if
/// the operator also asks for a count ("count the people and highlight them").
const EXPLICIT_INSIGHT: &[&str] = &[
    "highlight",
    "hilite",
    "hilight",
    "segment",
    "mask",
    "outline",
    "delineate",
    "delimit",
    "pinpoint",
    "overlay",
    "colour in",
    "color in",
];

/// What negates a cue from after it ("highlighting not needed").
const POST_NEGATORS: &[&[&str]] = &[
    &["not", "needed"],
    &["not", "necessary"],
    &["unnecessary"],
    &["not", "required"],
    &["isnt", "needed"],
    &["isnt", "necessary"],
    &["not", "wanted"],
];

/// Words that negate a following Insight cue.
pub(crate) const NEGATORS: &[&str] = &[
    "no", "not", "without", "never", "skip", "nor", "neither", "forget",
];

/// Words after which a cue word is a noun, not a request ("that mark on the hillside").
const DETERMINERS: &[&str] = &["the", "a", "an", "that", "this", "x", "those", "these"];

/// Cue words that are also common nouns.
const NOUN_LIKE: &[&str] = &[
    "mark", "trace", "circle", "shade", "layer", "box", "tag", "flag",
];

/// Inflections a cue word may carry ("highlighting", "outlined", "draws").
const SUFFIXES: &[&str] = &["", "s", "es", "ed", "d", "ing", "ation", "ion", "er", "ly"];

/// Lowercase words and the clause each belongs to (clauses end at `, . ; : ? !`), so a
/// negation never reaches past its clause ("don't draw anything, just count them").
fn words(prompt: &str) -> (Vec<String>, Vec<usize>) {
    let (mut tokens, mut clauses) = (Vec::new(), Vec::new());
    for (clause, part) in prompt.split([',', '.', ';', ':', '?', '!']).enumerate() {
        for w in part
            .split(|c: char| !(c.is_alphanumeric() || c == '\'' || c == '\u{2019}'))
            .filter(|w| !w.is_empty())
        {
            tokens.push(w.to_lowercase().replace(['\'', '\u{2019}'], ""));
            clauses.push(clause);
        }
    }
    (tokens, clauses)
}

fn word_matches(token: &str, cue: &str) -> bool {
    token
        .strip_prefix(cue)
        .is_some_and(|rest| SUFFIXES.contains(&rest))
        || (cue.ends_with('e')
            && token
                .strip_prefix(&cue[..cue.len() - 1])
                .is_some_and(|rest| rest == "ing"))
}

/// Start indices where `cue` (one or more words) occurs.
fn find(tokens: &[String], cue: &str) -> Vec<usize> {
    let parts: Vec<&str> = cue.split(' ').collect();
    if tokens.len() < parts.len() {
        return vec![];
    }
    (0..=tokens.len() - parts.len())
        .filter(|&i| {
            parts
                .iter()
                .enumerate()
                .all(|(j, p)| word_matches(&tokens[i + j], p))
        })
        .collect()
}

fn negated(tokens: &[String], clauses: &[usize], at: usize) -> bool {
    let after = POST_NEGATORS.iter().any(|neg| {
        (at + 1..(at + 4).min(tokens.len())).any(|i| {
            neg.iter().enumerate().all(|(j, w)| {
                tokens
                    .get(i + j)
                    .is_some_and(|t| t == w && clauses[i + j] == clauses[at])
            })
        })
    });
    after
        || (at.saturating_sub(4)..at)
            .filter(|&i| clauses[i] == clauses[at])
            .any(|i| {
                NEGATORS.contains(&tokens[i].as_str())
                    || (tokens[i].ends_with("nt")
                        && tokens[i].len() > 3
                        && NT_WORDS.contains(&tokens[i].as_str()))
            })
}

/// Contractions that negate ("don't" is read as "dont").
pub(crate) const NT_WORDS: &[&str] = &[
    "dont", "doesnt", "didnt", "isnt", "arent", "wont", "cant", "shouldnt", "wouldnt", "neednt",
];

/// Weighs the cues in one prompt.
pub(crate) fn weigh(prompt: &str) -> Evidence {
    let (tokens, clauses) = words(prompt);
    let (mut insight, mut context) = (0f32, 0f32);
    let mut cues: Vec<(usize, String)> = Vec::new();
    let mut explicit = false;
    for (cue, w) in INSIGHT_CUES {
        for at in find(&tokens, cue) {
            let noun = NOUN_LIKE.contains(cue)
                && at > 0
                && clauses[at - 1] == clauses[at]
                && DETERMINERS.contains(&tokens[at - 1].as_str());
            if noun && *cue != "layer" {
                continue;
            }
            if negated(&tokens, &clauses, at) {
                context += w;
                cues.push((at, format!("!{cue}")));
            } else {
                insight += w;
                explicit |= EXPLICIT_INSIGHT.contains(cue);
                cues.push((at, (*cue).to_string()));
            }
        }
    }
    for (cue, w) in CONTEXT_CUES {
        for at in find(&tokens, cue) {
            // "don't just describe it, highlight ..." asks for more than words.
            if negated(&tokens, &clauses, at) && *w >= 1.0 {
                insight += w;
                cues.push((at, format!("!{cue}")));
            } else {
                context += w;
                cues.push((at, (*cue).to_string()));
            }
        }
    }
    cues.sort();
    Evidence {
        insight,
        context,
        explicit,
        cues: cues.into_iter().map(|c| c.1).collect(),
    }
}
