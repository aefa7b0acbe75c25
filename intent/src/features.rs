//! What the learned model reads of a prompt. Each feature is a name (so `--explain` can print
//! it) and a value; most are present-or-absent.
//!
//! - `w:` a word's stem, `n:` the stem under a negation ("don't highlight" gives `n:highlight`),
//! - `b:` two neighbouring stems in one clause ("you highlight", "the outlin"),
//! - `open:` the stem that opens a clause (an imperative "mark" against a question's "is"),
//!   `later:` one that opens a later sentence ("Which boats are adrift? Point them out."),
//! - `c:` character trigrams of words (typos and radio shorthand: "hilite", "outln"),
//! - `rule:` the cue rules' totals and verdict (`cues.rs`),
//! - `shape:` the prompt's form (a question, several sentences).

use rust_stemmers::{Algorithm, Stemmer};

use crate::cues::{self, Evidence};

/// Besides the cue rules' negators and "-n't" words, these put what follows under a negation
/// ("instead of marking them", "rather than a mask", "nothing drawn").
const MORE_NEGATORS: &[&str] = &["instead", "rather", "nothing"];

fn negates(word: &str) -> bool {
    cues::NEGATORS.contains(&word)
        || cues::NT_WORDS.contains(&word)
        || MORE_NEGATORS.contains(&word)
}

/// Words too common to mean anything on their own: no `w:` feature, though they still open
/// clauses and pair with their neighbours. Without this, a long preamble outweighs its request.
const FUNCTION_WORDS: &[&str] = &[
    "the", "a", "an", "of", "to", "and", "in", "on", "we", "i", "is", "are", "it", "this", "that",
    "for", "with", "at", "be", "was", "have", "has", "my", "our", "from", "there", "they", "some",
    "so", "as", "by", "or", "but", "if", "me", "you", "us", "them",
];

/// The words of a prompt weigh at most this much together (an L2 norm), for the same reason.
const WORDS_NORM: f32 = 3.0;
/// How many words after a negator it reaches.
const NEGATION_REACH: usize = 3;

/// A trigram counts for less than a word: there are many per word, and most say little.
const TRIGRAM_WEIGHT: f32 = 0.5;

/// A prompt in words: sentences of clauses of lowercase words.
struct Text {
    /// (word, clause index, sentence index)
    words: Vec<(String, usize, usize)>,
    sentences: usize,
    /// Whether each sentence ended with a question mark.
    questions: Vec<bool>,
}

fn split(prompt: &str) -> Text {
    let (mut words, mut questions) = (Vec::new(), Vec::new());
    let (mut clause, mut sentence, mut word) = (0, 0, String::new());
    let mut sentence_has_words = false;
    let flush = |word: &mut String,
                 words: &mut Vec<(String, usize, usize)>,
                 clause,
                 sentence,
                 has: &mut bool| {
        if !word.is_empty() {
            words.push((std::mem::take(word), clause, sentence));
            *has = true;
        }
    };
    for c in prompt.chars().chain(std::iter::once('\n')) {
        if c.is_alphanumeric() {
            word.extend(
                c.to_lowercase()
                    .map(|c| if c.is_ascii_digit() { '#' } else { c }),
            );
        } else if c == '\'' || c == '\u{2019}' {
            // "don't" reads as "dont".
        } else {
            flush(
                &mut word,
                &mut words,
                clause,
                sentence,
                &mut sentence_has_words,
            );
            match c {
                '.' | '?' | '!' | '\n' => {
                    if sentence_has_words {
                        questions.push(c == '?');
                        sentence += 1;
                        sentence_has_words = false;
                    } else if c == '?' {
                        if let Some(q) = questions.last_mut() {
                            *q = true;
                        }
                    }
                    clause += 1;
                }
                ',' | ';' | ':' | '(' | ')' | '\u{2014}' | '\u{2013}' => clause += 1,
                _ => {}
            }
        }
    }
    Text {
        words,
        sentences: sentence,
        questions,
    }
}

/// The features of one prompt, each name once.
pub(crate) fn extract(prompt: &str, rules: &Evidence) -> Vec<(String, f32)> {
    let stemmer = Stemmer::create(Algorithm::English);
    let text = split(prompt);
    let mut out: Vec<(String, f32)> = Vec::new();
    let stems: Vec<String> = text
        .words
        .iter()
        .map(|(w, _, _)| stemmer.stem(w).into_owned())
        .collect();
    let mut negated_until: Option<(usize, usize)> = None; // (clause, last index)
    for (i, ((word, clause, sentence), stem)) in text.words.iter().zip(&stems).enumerate() {
        let under_negation = negated_until.is_some_and(|(c, last)| c == *clause && i <= last);
        if !FUNCTION_WORDS.contains(&word.as_str()) {
            out.push((
                format!("{}:{stem}", if under_negation { "n" } else { "w" }),
                1.0,
            ));
        }
        if negates(word) {
            negated_until = Some((*clause, i + NEGATION_REACH));
        }
        let opens = i == 0 || text.words[i - 1].1 != *clause;
        if opens {
            out.push((format!("open:{stem}"), 1.0));
            if *sentence > 0 && (i == 0 || text.words[i - 1].2 != *sentence) {
                out.push((format!("later:{stem}"), 1.0));
            }
        }
        if text.words.get(i + 1).is_some_and(|next| next.1 == *clause) {
            out.push((format!("b:{stem}_{}", stems[i + 1]), 1.0));
        }
        let padded: Vec<char> = format!("<{word}>").chars().collect();
        if padded.len() <= 12 {
            for t in padded.windows(3) {
                out.push((
                    format!("c:{}", t.iter().collect::<String>()),
                    TRIGRAM_WEIGHT,
                ));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out.dedup_by(|a, b| a.0 == b.0);
    let norm = out.iter().map(|f| f.1 * f.1).sum::<f32>().sqrt();
    if norm > WORDS_NORM {
        out.iter_mut().for_each(|f| f.1 *= WORDS_NORM / norm);
    }
    out.push(("rule:insight".into(), rules.insight.min(9.0) / 3.0));
    out.push(("rule:context".into(), rules.context.min(9.0) / 3.0));
    out.push(("rule:explicit".into(), f32::from(u8::from(rules.explicit))));
    out.push((
        "rule:verdict".into(),
        if rules.says_insight() { 1.0 } else { -1.0 },
    ));
    if text.questions.last() == Some(&true) {
        out.push(("shape:ends-with-question".into(), 1.0));
    }
    if text.sentences > 1 {
        out.push(("shape:several-sentences".into(), 1.0));
        if text.questions.first() == Some(&true) && text.questions.last() == Some(&false) {
            out.push(("shape:question-then-request".into(), 1.0));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out.dedup_by(|a, b| a.0 == b.0);
    out
}

/// Whether a prompt has any word at all.
pub(crate) fn has_words(prompt: &str) -> bool {
    prompt.chars().any(char::is_alphanumeric)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(prompt: &str) -> Vec<String> {
        let rules = Evidence {
            insight: 0.0,
            context: 0.0,
            explicit: false,
            cues: vec![],
        };
        extract(prompt, &rules)
            .into_iter()
            .map(|f| f.0)
            .filter(|n| !n.starts_with("c:"))
            .collect()
    }

    #[test]
    fn negation_reaches_three_words_in_its_clause() {
        let n = names("don't bother to highlight, just mark them");
        assert!(n.contains(&"n:highlight".to_string()), "{n:?}");
        assert!(n.contains(&"w:mark".to_string()), "{n:?}");
    }

    #[test]
    fn a_later_sentence_and_its_opening_word() {
        let n = names("Which boats are adrift? Point them out.");
        assert!(n.contains(&"later:point".to_string()), "{n:?}");
        assert!(
            n.contains(&"shape:question-then-request".to_string()),
            "{n:?}"
        );
        assert!(
            !n.contains(&"shape:ends-with-question".to_string()),
            "{n:?}"
        );
    }

    #[test]
    fn punctuation_only_has_no_words() {
        assert!(!has_words("???"));
        assert!(names("???").iter().all(|n| n.starts_with("rule:")));
    }
}
