//! Caption tokenisation as coco-caption does it before scoring (SPEC §8.2): the Stanford
//! PTB tokenizer (CoreNLP 3.4.1, `-preserveLines -lowerCase`) followed by removal of
//! coco-caption's punctuation tokens.
//!
//! This is not a full PTB tokenizer. It reproduces the PTB output on the caption corpus
//! (lower-case words, commas) exactly, and on the common cases around it: sentence
//! punctuation split off, commas/colons inside numbers kept, hyphenated words kept,
//! abbreviations with inner dots (`e.g.`) kept, clitics (`'s`, `n't`, …) split, quotes
//! dropped. `tests/fixtures/metrics/tokenize.json` holds the real tokenizer's output on
//! these cases. Rarer PTB rules (abbreviation lists, currency, emoticons, …) are not
//! reproduced.
//!
//! Quirk kept on purpose: with `-lowerCase` the tokenizer writes brackets as `-lrb-`,
//! `-rrb-`, `-lsb-`, … but coco-caption's list only has the upper-case `-LRB-`, so the
//! bracket tokens survive and are scored as words.

/// coco-caption's `PUNCTUATIONS`: tokens dropped after tokenisation.
pub const PUNCTUATIONS: [&str; 17] = [
    "''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--",
    "...", ";",
];

/// Clitics the PTB tokenizer splits off the end of a word, as separate tokens.
const CLITICS: [&str; 7] = ["n't", "'s", "'re", "'ll", "'ve", "'m", "'d"];

/// Tokenise one caption: lower-case, PTB-style split, punctuation tokens removed.
pub fn tokenize(text: &str) -> Vec<String> {
    let lower = text.to_lowercase();
    let mut out = Vec::new();
    for chunk in lower.split_whitespace() {
        tokenize_chunk(chunk, &mut out);
    }
    out.retain(|t| !PUNCTUATIONS.contains(&t.as_str()));
    out
}

/// The tokenised caption joined with single spaces, as coco-caption hands it to the scorers.
pub fn tokenize_to_string(text: &str) -> String {
    tokenize(text).join(" ")
}

/// Split one whitespace-free chunk into PTB tokens (punctuation tokens included).
fn tokenize_chunk(chunk: &str, out: &mut Vec<String>) {
    let chars: Vec<char> = chunk.chars().collect();
    let mut word = String::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let prev_digit = i > 0 && chars[i - 1].is_ascii_digit();
        let next = chars.get(i + 1).copied();
        let next_digit = next.is_some_and(|n| n.is_ascii_digit());
        match c {
            '(' | ')' | '[' | ']' | '{' | '}' => {
                flush_word(&mut word, out);
                out.push(bracket_token(c).to_string());
            }
            '"' | '`' => {
                // PTB turns these into `` / '' / ` which are all dropped.
                flush_word(&mut word, out);
                out.push("``".to_string());
            }
            ',' | ':' | ';' => {
                if c != ';' && prev_digit && next_digit {
                    word.push(c); // 1,000 and 10:30 stay whole
                } else {
                    flush_word(&mut word, out);
                    out.push(c.to_string());
                }
            }
            '.' | '?' | '!' => {
                if c == '.' && !word.is_empty() && next.is_some_and(|n| n.is_alphanumeric()) {
                    word.push(c); // e.g / 3.5 / u.s: an inner dot belongs to the word
                    i += 1;
                    continue;
                }
                let start = i;
                while i < chars.len() && matches!(chars[i], '.' | '?' | '!') {
                    i += 1;
                }
                let run: String = chars[start..i].iter().collect();
                if run == "." && word.contains('.') {
                    word.push('.'); // abbreviation with inner dots keeps its final dot
                } else {
                    flush_word(&mut word, out);
                    out.push(run);
                }
                continue;
            }
            _ => word.push(c),
        }
        i += 1;
    }
    flush_word(&mut word, out);
}

/// Emit the pending word, with leading/trailing quotes and clitics split off.
fn flush_word(word: &mut String, out: &mut Vec<String>) {
    if word.is_empty() {
        return;
    }
    let mut w = std::mem::take(word);
    // A leading apostrophe that does not start a clitic is an opening quote.
    while w.starts_with('\'') && !CLITICS.contains(&w.as_str()) {
        out.push("`".to_string());
        w.remove(0);
    }
    let mut tail = Vec::new();
    loop {
        if let Some(clitic) = CLITICS
            .iter()
            .find(|c| w.len() > c.len() && w.ends_with(*c))
        {
            tail.push(clitic.to_string());
            w.truncate(w.len() - clitic.len());
        } else if w.len() > 1 && w.ends_with('\'') {
            tail.push("'".to_string());
            w.pop();
        } else {
            break;
        }
    }
    if !w.is_empty() {
        out.push(w);
    }
    out.extend(tail.into_iter().rev());
}

fn bracket_token(c: char) -> &'static str {
    match c {
        '(' => "-lrb-",
        ')' => "-rrb-",
        '[' => "-lsb-",
        ']' => "-rsb-",
        '{' => "-lcb-",
        _ => "-rcb-",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corpus_caption() {
        assert_eq!(
            tokenize("Bipolar forceps and large needle driver are looping tissue, prograsp forceps is manipulating tissue"),
            "bipolar forceps and large needle driver are looping tissue prograsp forceps is manipulating tissue"
                .split(' ')
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn punctuation_and_clitics() {
        assert_eq!(
            tokenize("It's done; don't stop..."),
            ["it", "'s", "done", "do", "n't", "stop"]
        );
        assert_eq!(
            tokenize("1,000 3.5 e.g. end."),
            ["1,000", "3.5", "e.g.", "end"]
        );
        assert_eq!(
            tokenize("(left) ok!?"),
            ["-lrb-", "left", "-rrb-", "ok", "!?"]
        );
        assert_eq!(tokenize("  "), Vec::<String>::new());
    }
}
