//! Beam search as the authors run it (SPEC §4.6, §9.26): a fixed number of steps, finished
//! beams propose only token 0 with their score unchanged, top-k over the flattened
//! (beam × vocabulary) candidates with ties broken by the lower flat index, no length penalty.
//! All beams of all samples are decoded together, one token per step, with cached keys/values.
//! Once every beam has finished, the remaining steps skip the decoder (its output would not be
//! read): the same answer as running it to the last step, for less.

use std::cmp::Ordering;

use candle_core::{bail, Result, Tensor, D};

use super::decoder::{DecoderState, MeshedDecoder};

/// Score of every continuation of a finished beam other than token 0 (the reference's −999).
const FINISHED_OTHER: f32 = -999.0;

/// Descending by score (NaN first, as `torch.sort(descending=True)` places it), then ascending
/// by index, so the order is deterministic.
fn rank(a: (usize, f32), b: (usize, f32)) -> Ordering {
    let by_score = match (a.1.is_nan(), b.1.is_nan()) {
        (true, true) => Ordering::Equal,
        (true, false) => Ordering::Less,
        (false, true) => Ordering::Greater,
        (false, false) => b.1.partial_cmp(&a.1).unwrap_or(Ordering::Equal),
    };
    by_score.then(a.0.cmp(&b.0))
}

/// Indices of the `k` best candidates, best first. `rank` is a strict total order (indices
/// differ), so selecting the k best and sorting only them gives the full sort's prefix.
pub fn top_k(candidates: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<(usize, f32)> = candidates.iter().copied().enumerate().collect();
    if k == 0 {
        return Vec::new();
    }
    if k < idx.len() {
        idx.select_nth_unstable_by(k - 1, |&a, &b| rank(a, b));
        idx.truncate(k);
    }
    idx.sort_by(|&a, &b| rank(a, b));
    idx.into_iter().map(|(i, _)| i).collect()
}

/// One decoding step for every row, and beam re-selection: what the beam search needs from a
/// decoder, so the candle decoder and the fast inference decoder share one search.
pub trait StepDecoder {
    /// Decoding rows now (sample-major).
    fn rows(&self) -> usize;
    /// Feeds one token per row; the next token's log-probabilities `[rows, V]`, row-major.
    fn step_log_probs(&mut self, tokens: &[u32]) -> Result<Vec<f32>>;
    /// New row i continues old row `parents[i]`.
    fn select_rows(&mut self, parents: &[u32]) -> Result<()>;
}

/// The candle decoder with its cached state.
struct CandleStepper<'a> {
    decoder: &'a MeshedDecoder,
    state: DecoderState,
}

impl StepDecoder for CandleStepper<'_> {
    fn rows(&self) -> usize {
        self.state.rows()
    }

    fn step_log_probs(&mut self, tokens: &[u32]) -> Result<Vec<f32>> {
        let logits = self.decoder.step(&mut self.state, tokens)?;
        candle_nn::ops::log_softmax(&logits, D::Minus1)?.flatten_all()?.to_vec1()
    }

    fn select_rows(&mut self, parents: &[u32]) -> Result<()> {
        self.state.select_rows(parents)
    }
}

/// Per sample of `enc`: the best beam's `max_steps` tokens and its total log-probability.
pub fn beam_search(
    decoder: &MeshedDecoder,
    enc: &Tensor,
    enc_mask: &Tensor,
    beam_size: usize,
    max_steps: usize,
    bos: u32,
    eos: u32,
) -> Result<Vec<(Vec<u32>, f32)>> {
    check_args(decoder.vocab_size(), beam_size, max_steps)?;
    let mut stepper = CandleStepper { decoder, state: decoder.start(enc, enc_mask)? };
    search(&mut stepper, decoder.vocab_size(), beam_size, max_steps, bos, eos)
}

/// The argument checks of every beam search.
pub fn check_args(vocab: usize, beam_size: usize, max_steps: usize) -> Result<()> {
    if beam_size == 0 || beam_size > vocab {
        bail!("beam search: beam size {beam_size} must be in 1..={vocab} (the vocabulary size)");
    }
    if max_steps == 0 {
        bail!("beam search: max_steps must be at least 1");
    }
    Ok(())
}

/// The search itself over any [`StepDecoder`] whose rows start as one per sample.
pub fn search(dec: &mut impl StepDecoder, v: usize, beam_size: usize, max_steps: usize, bos: u32, eos: u32) -> Result<Vec<(Vec<u32>, f32)>> {
    search_steps(dec, v, beam_size, max_steps, bos, eos, true)
}

/// [`search`], or with `skip_finished` false the decoder run for every one of the `max_steps`
/// as the reference does (the tests' check that skipping changes nothing).
fn search_steps(
    dec: &mut impl StepDecoder,
    v: usize,
    beam_size: usize,
    max_steps: usize,
    bos: u32,
    eos: u32,
    skip_finished: bool,
) -> Result<Vec<(Vec<u32>, f32)>> {
    check_args(v, beam_size, max_steps)?;
    let samples = dec.rows();
    // Per decoding row (sample-major, `cur` beams per sample).
    let mut cur = 1;
    let mut words = vec![bos; samples];
    let mut scores = vec![0f32; samples];
    let mut alive = vec![true; samples];
    let mut history: Vec<Vec<u32>> = vec![Vec::with_capacity(max_steps); samples];
    for t in 0..max_steps {
        if t > 0 {
            for (a, &w) in alive.iter_mut().zip(&words) {
                *a &= w != eos;
            }
        }
        // Once every beam has finished, the log-probabilities are never read again (a finished
        // beam proposes token 0 at its unchanged score, whatever the decoder says), so the
        // remaining steps are bookkeeping only: the same tokens and scores as running the
        // decoder to `max_steps`, without its cost.
        let decoding = !skip_finished || alive.iter().any(|&a| a);
        let logp = if decoding { dec.step_log_probs(&words)? } else { Vec::new() };
        if decoding && logp.len() != samples * cur * v {
            bail!("beam search: the decoder returned {} log-probabilities for {} rows of {v}", logp.len(), samples * cur);
        }
        let rows = samples * beam_size;
        let (mut parents, mut next_words, mut next_scores, mut next_alive, mut next_history) =
            (Vec::with_capacity(rows), Vec::with_capacity(rows), Vec::with_capacity(rows), Vec::with_capacity(rows), Vec::with_capacity(rows));
        let mut candidates = vec![0f32; cur * v];
        for s in 0..samples {
            for (f, c) in candidates.iter_mut().enumerate() {
                let (row, w) = (s * cur + f / v, f % v);
                *c = if alive[row] {
                    scores[row] + logp[row * v + w]
                } else if w == 0 {
                    scores[row]
                } else {
                    FINISHED_OTHER
                };
            }
            for f in top_k(&candidates, beam_size) {
                let row = s * cur + f / v;
                parents.push(row as u32);
                next_words.push((f % v) as u32);
                next_scores.push(candidates[f]);
                next_alive.push(alive[row]);
                let mut h = history[row].clone();
                h.push((f % v) as u32);
                next_history.push(h);
            }
        }
        if decoding {
            dec.select_rows(&parents)?;
        }
        words = next_words;
        scores = next_scores;
        alive = next_alive;
        history = next_history;
        cur = beam_size;
    }
    Ok((0..samples)
        .map(|s| {
            let beams = &scores[s * cur..(s + 1) * cur];
            let best = top_k(beams, 1)[0];
            (history[s * cur + best].clone(), beams[best])
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_breaks_ties_by_lower_index() {
        let c = [0.5f32, 1.0, -2.0, 1.0, 0.5, 1.0];
        assert_eq!(top_k(&c, 4), vec![1, 3, 5, 0]);
        assert_eq!(top_k(&c, 10).len(), 6);
    }

    /// A decoder whose log-probabilities depend on each row's whole history (a running
    /// hash), with `<eos>` likelier every step at a rate of the test's choosing: beams end at
    /// different steps, some searches end early and some run to the end.
    struct HashDecoder {
        v: usize,
        eos: u32,
        /// How much likelier `<eos>` gets per step (0: never more than any word).
        eos_rate: f32,
        rows: Vec<u64>,
        t: usize,
        calls: usize,
    }

    impl StepDecoder for HashDecoder {
        fn rows(&self) -> usize {
            self.rows.len()
        }

        fn step_log_probs(&mut self, tokens: &[u32]) -> Result<Vec<f32>> {
            self.calls += 1;
            self.t += 1;
            let mut out = Vec::with_capacity(tokens.len() * self.v);
            for (h, &w) in self.rows.iter_mut().zip(tokens) {
                *h = (*h ^ u64::from(w)).wrapping_mul(0x9e37_79b9_7f4a_7c15).rotate_left(17);
                let logits: Vec<f32> = (0..self.v as u64)
                    .map(|i| {
                        let r = (*h ^ i).wrapping_mul(0xbf58_476d_1ce4_e5b9) >> 40;
                        let eos_bonus = if i == u64::from(self.eos) { self.eos_rate * self.t as f32 } else { 0.0 };
                        r as f32 / (1u64 << 24) as f32 * 3.0 + eos_bonus
                    })
                    .collect();
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let log_sum = logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln() + max;
                out.extend(logits.iter().map(|l| l - log_sum));
            }
            Ok(out)
        }

        fn select_rows(&mut self, parents: &[u32]) -> Result<()> {
            self.rows = parents.iter().map(|&p| self.rows[p as usize]).collect();
            Ok(())
        }
    }

    /// Skipping the decoder once every beam has finished gives the tokens and scores of
    /// running it for all steps, and does skip steps.
    #[test]
    fn skipping_finished_steps_changes_no_answer() {
        let (v, beam, max_steps, bos, eos) = (12, 4, 20, 1, 2);
        let (mut skipped_some, mut ran_to_the_end) = (false, false);
        for seed in 0..40u64 {
            let samples = 1 + (seed % 3) as usize;
            let fresh = || HashDecoder { v, eos, eos_rate: (seed % 4) as f32 * 0.2, rows: (0..samples as u64).map(|s| seed * 31 + s).collect(), t: 0, calls: 0 };
            let (mut full, mut early) = (fresh(), fresh());
            let want = search_steps(&mut full, v, beam, max_steps, bos, eos, false).unwrap();
            let got = search(&mut early, v, beam, max_steps, bos, eos).unwrap();
            assert_eq!(got, want, "seed {seed}");
            assert_eq!(full.calls, max_steps);
            skipped_some |= early.calls < max_steps;
            ran_to_the_end |= early.calls == max_steps;
        }
        assert!(skipped_some && ran_to_the_end, "the cases should cover both ends (skipped {skipped_some}, full {ran_to_the_end})");
    }

    #[test]
    fn top_k_puts_nan_first_and_handles_infinities() {
        let c = [f32::NEG_INFINITY, f32::NAN, 0.0, f32::INFINITY];
        assert_eq!(top_k(&c, 4), vec![1, 3, 2, 0]);
    }
}
