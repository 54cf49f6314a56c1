//! The prompt: `"Task: ..., State: b1 b2 ...;\nAction: "` with the normalised state as
//! 256-bin integers, tokenised by the checkpoint's `tokenizer.json`, with a BOS token first,
//! padded or truncated to `max_token_len`.
//!
//! [`tiny_tokenizer_json`] writes the small word-level vocabulary random checkpoints ship
//! (nothing is downloaded at run time); real checkpoints bring the PaliGemma tokenizer.

use serde_json::json;
use tokenizers::Tokenizer;

use crate::NetError;
use crate::norm::discretize;

/// Padding id (Gemma convention).
pub const PAD_ID: u32 = 0;
/// End-of-sequence id.
pub const EOS_ID: u32 = 1;
/// Beginning-of-sequence id, prepended to every prompt.
pub const BOS_ID: u32 = 2;
/// Unknown-word id.
pub const UNK_ID: u32 = 3;

const SPECIALS: [&str; 4] = ["<pad>", "<eos>", "<bos>", "<unk>"];
const PUNCTUATION: [&str; 6] = [",", ":", ";", ".", "-", "/"];
const WORDS: [&str; 48] = [
    "task",
    "state",
    "action",
    "acquire",
    "the",
    "a",
    "of",
    "and",
    "to",
    "in",
    "on",
    "at",
    "through",
    "left",
    "right",
    "kidney",
    "long",
    "short",
    "axis",
    "view",
    "plane",
    "transverse",
    "sagittal",
    "oblique",
    "renal",
    "hilum",
    "abdominal",
    "aorta",
    "subxiphoid",
    "subcostal",
    "hepatic",
    "dome",
    "liver",
    "spleen",
    "probe",
    "scan",
    "move",
    "hold",
    "keep",
    "contact",
    "centre",
    "center",
    "image",
    "upper",
    "lower",
    "vena",
    "cava",
    "inferior",
];

/// Vocabulary size of [`tiny_tokenizer_json`].
pub const TINY_VOCAB_SIZE: usize = SPECIALS.len() + 256 + PUNCTUATION.len() + WORDS.len();

/// A lowercase word-level `tokenizer.json` (whitespace / punctuation split): the special
/// tokens, the numbers 0..=255, punctuation and clinical words.
pub fn tiny_tokenizer_json() -> String {
    let numbers: Vec<String> = (0..256).map(|i| i.to_string()).collect();
    let vocab: serde_json::Map<String, serde_json::Value> = SPECIALS
        .iter()
        .map(|s| s.to_string())
        .chain(numbers)
        .chain(PUNCTUATION.iter().map(|s| s.to_string()))
        .chain(WORDS.iter().map(|s| s.to_string()))
        .enumerate()
        .map(|(i, w)| (w, json!(i)))
        .collect();
    let doc = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [],
        "normalizer": { "type": "Lowercase" },
        "pre_tokenizer": { "type": "Whitespace" },
        "post_processor": null,
        "decoder": null,
        "model": { "type": "WordLevel", "vocab": vocab, "unk_token": "<unk>" },
    });
    serde_json::to_string_pretty(&doc).unwrap_or_default()
}

/// The pi0.5 prompt text for a task and a normalised state.
pub fn prompt_text(task: &str, normalized_state: &[f64]) -> String {
    let cleaned = task.trim().replace(['_', '\n'], " ");
    let state: Vec<String> = normalized_state
        .iter()
        .map(|&x| discretize(x).to_string())
        .collect();
    format!("Task: {cleaned}, State: {};\nAction: ", state.join(" "))
}

/// A loaded tokenizer that produces fixed-length token rows.
pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    vocab_size: usize,
}

impl PromptTokenizer {
    /// Parses `tokenizer.json` bytes; ids must fit `vocab_size`.
    pub fn from_bytes(bytes: &[u8], vocab_size: usize) -> Result<Self, NetError> {
        // `tokenizers` 0.23 panics (`expect("Helper")` in its decoder deserialiser) on some
        // malformed files instead of returning an error: contain that here.
        let parsed = std::panic::catch_unwind(|| Tokenizer::from_bytes(bytes)).map_err(|_| {
            NetError::Tokenizer("tokenizer.json: malformed (parser panicked)".into())
        })?;
        let tokenizer = parsed.map_err(|e| NetError::Tokenizer(format!("tokenizer.json: {e}")))?;
        let size = tokenizer.get_vocab_size(true);
        if size > vocab_size {
            return Err(NetError::Tokenizer(format!(
                "tokenizer.json has {size} tokens, the network only {vocab_size}"
            )));
        }
        Ok(Self {
            tokenizer,
            vocab_size,
        })
    }

    /// BOS + tokens of `text`, truncated / padded to `max_len`: ids and validity.
    pub fn encode(&self, text: &str, max_len: usize) -> Result<(Vec<u32>, Vec<bool>), NetError> {
        let encoding = self
            .tokenizer
            .encode(text, false)
            .map_err(|e| NetError::Tokenizer(format!("cannot tokenise the prompt: {e}")))?;
        let mut ids = vec![BOS_ID];
        ids.extend_from_slice(encoding.get_ids());
        if let Some(bad) = ids.iter().find(|&&i| i as usize >= self.vocab_size) {
            return Err(NetError::Tokenizer(format!(
                "token id {bad} outside the vocabulary"
            )));
        }
        ids.truncate(max_len);
        let n = ids.len();
        ids.resize(max_len, PAD_ID);
        let valid = (0..max_len).map(|i| i < n).collect();
        Ok((ids, valid))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompt_format_matches_pi05() {
        let text = prompt_text(" acquire_the aorta\n", &[-1.0, 0.0, 0.999]);
        assert_eq!(text, "Task: acquire the aorta, State: 0 128 255;\nAction: ");
    }

    #[test]
    fn tiny_tokenizer_encodes_prompts() {
        let t =
            PromptTokenizer::from_bytes(tiny_tokenizer_json().as_bytes(), TINY_VOCAB_SIZE).unwrap();
        let (ids, valid) = t
            .encode("Task: Acquire the left kidney, State: 0 255;\nAction: ", 16)
            .unwrap();
        // BOS, task, :, acquire, the, left, kidney, ",", state, :, 0, 255, ;, action, :
        let word = |w: &str| {
            (SPECIALS.len() + 256 + PUNCTUATION.len() + WORDS.iter().position(|x| *x == w).unwrap())
                as u32
        };
        let punct = |p: &str| {
            (SPECIALS.len() + 256 + PUNCTUATION.iter().position(|x| *x == p).unwrap()) as u32
        };
        let expected = vec![
            BOS_ID,
            word("task"),
            punct(":"),
            word("acquire"),
            word("the"),
            word("left"),
            word("kidney"),
            punct(","),
            word("state"),
            punct(":"),
            4,
            4 + 255,
            punct(";"),
            word("action"),
            punct(":"),
            PAD_ID,
        ];
        assert_eq!(ids, expected);
        assert_eq!(valid.iter().filter(|&&v| v).count(), 15);
        let (ids, valid) = t.encode("zebra", 4).unwrap();
        assert_eq!(ids, vec![BOS_ID, UNK_ID, PAD_ID, PAD_ID]);
        assert_eq!(valid, vec![true, true, false, false]);
        let (ids, _) = t.encode("the the the the the", 3).unwrap();
        assert_eq!(ids.len(), 3);
    }

    proptest::proptest! {
        #[test]
        fn tokenizer_parser_never_panics(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..512)) {
            let _ = PromptTokenizer::from_bytes(&bytes, TINY_VOCAB_SIZE);
        }

        #[test]
        fn mutated_tokenizer_never_panics(pos in 0usize..10_000, byte in proptest::prelude::any::<u8>()) {
            let mut text = tiny_tokenizer_json().into_bytes();
            let i = pos % text.len();
            text[i] = byte;
            if let Ok(t) = PromptTokenizer::from_bytes(&text, TINY_VOCAB_SIZE) {
                let _ = t.encode("Task: acquire the aorta, State: 1 2;\nAction: ", 48);
            }
        }
    }

    #[test]
    fn broken_tokenizer_files_are_errors() {
        assert!(PromptTokenizer::from_bytes(b"{not json", 10).is_err());
        assert!(PromptTokenizer::from_bytes(tiny_tokenizer_json().as_bytes(), 10).is_err());
    }
}
