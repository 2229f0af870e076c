//! Caption tokenisation as coco-caption does it before scoring (SPEC §8.2): the Stanford
//! PTB tokenizer (CoreNLP 3.4.1, `-preserveLines -lowerCase`) followed by removal of
//! coco-caption's punctuation tokens.
//!
//! This is not a full PTB tokenizer. It reproduces the PTB output on the caption corpus
//! (lower-case words, commas) exactly, and on the common cases around it: sentence
//! punctuation split off, commas/colons inside numbers kept, hyphenated words kept,
//! abbreviations with inner dots (`e.g.`) kept, clitics (`'s`, `n't`, …) split, quotes
//! dropped, `/ % $ &` split off word edges. On 400 noisy strings
//! (`tests/fixtures/metrics/tokenize_noisy.json`) it agrees with the real tokenizer on 396;
//! the known gaps are commas glued to a hyphen or a period (`tissue.,x` → PTB `tissue.`).
//! Rarer PTB rules (abbreviation lists, emoticons, URLs, …) are not reproduced.
//!
//! PTB quirks kept on purpose, because they change scores:
//! * with `-lowerCase` brackets come out as `-lrb-`, `-rrb-`, `-lsb-`, … but coco-caption's
//!   list only has the upper-case `-LRB-`, so bracket tokens survive and count as words;
//! * `!?`, `!!`, `%`, `$`, `&`, `/` and number-like `,3` are tokens outside the list, kept.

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
                if c != ';' && next_digit {
                    // 1,000 and 10:30 stay whole; after a non-digit PTB starts a
                    // number-like token ",3" / ":3" (not in the drop list, so kept).
                    if !prev_digit {
                        flush_word(&mut word, out);
                    }
                    word.push(c);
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
                let mut run: String = chars[start..i].iter().collect();
                if run.starts_with('.') && word.contains('.') {
                    word.push('.'); // abbreviation with inner dots keeps its final dot
                    run.remove(0);
                }
                flush_word(&mut word, out);
                if !run.is_empty() {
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

/// Symbols the PTB tokenizer splits off the edges of a word (kept as tokens, except hyphens).
const EDGE_SYMBOLS: [char; 5] = ['/', '%', '$', '&', '-'];

/// Emit the pending word, with edge symbols, quotes and clitics split off.
fn flush_word(word: &mut String, out: &mut Vec<String>) {
    let mut w = std::mem::take(word);
    // Leading: opening quotes (an apostrophe that does not start a clitic) and edge symbols.
    loop {
        if w.starts_with('\'') && !CLITICS.contains(&w.as_str()) {
            out.push("`".to_string());
            w.remove(0);
        } else if let Some((sym, len)) = edge_symbol(&w, true) {
            w.drain(..len);
            out.push(sym);
        } else {
            break;
        }
    }
    // Trailing, collected innermost-last: edge symbols, closing quotes, clitics.
    let mut tail = Vec::new();
    loop {
        if let Some((sym, len)) = edge_symbol(&w, false) {
            w.truncate(w.len() - len);
            tail.push(sym);
        } else if let Some(clitic) = CLITICS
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

/// The symbol token at the start (or end) of `w` and its byte length, if `w` is longer
/// than it. A hyphen run is taken whole and comes out as `-` / `--` (both dropped later);
/// other symbols one at a time. All edge symbols are ASCII.
fn edge_symbol(w: &str, leading: bool) -> Option<(String, usize)> {
    let c = if leading {
        w.chars().next()?
    } else {
        w.chars().next_back()?
    };
    if !EDGE_SYMBOLS.contains(&c) {
        return None;
    }
    let len = if c != '-' {
        1
    } else if leading {
        w.bytes().take_while(|&b| b == b'-').count()
    } else {
        w.bytes().rev().take_while(|&b| b == b'-').count()
    };
    if len == w.len() {
        return None;
    }
    let token = if c == '-' && len > 1 {
        "--".to_string()
    } else {
        c.to_string()
    };
    Some((token, len))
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
