//! Task and subtask text -> token ids, as the critic was trained: `[BOS] + enc(task + " ")`, then
//! `enc(subtask)`, then `enc("\n")`, each piece encoded separately (SPEC §2).

use std::path::Path;

use tokenizers::Tokenizer;

use crate::error::{Error, InputError};
use crate::model::SpecialTokens;

#[derive(Clone)]
pub struct Prompt {
    tokenizer: Tokenizer,
    bos: u32,
    special: SpecialTokens,
    max_task_tokens: usize,
}

/// openpi's prompt cleaning: trim, underscores and newlines to spaces (a newline inside a task would read
/// as the subtask terminator).
fn clean(text: &str) -> String {
    text.trim().replace(['_', '\n'], " ")
}

impl Prompt {
    pub fn load(path: &Path, max_task_tokens: usize) -> Result<Self, Error> {
        let tokenizer =
            Tokenizer::from_file(path).map_err(|e| Error::checkpoint(path, format!("invalid tokenizer: {e}")))?;
        Self::new(tokenizer, max_task_tokens).map_err(|m| Error::checkpoint(path, m))
    }

    pub fn new(tokenizer: Tokenizer, max_task_tokens: usize) -> Result<Self, String> {
        let id = |name: &str| tokenizer.token_to_id(name).ok_or_else(|| format!("tokenizer has no {name} token"));
        let newline = tokenizer.encode_fast("\n", false).map_err(|e| e.to_string())?.get_ids().to_vec();
        let [newline] = newline[..] else {
            return Err(format!("\"\\n\" must be one token (the subtask terminator), it encodes to {newline:?}"));
        };
        let special = SpecialTokens { pad: id("<pad>")?, eos: id("<eos>")?, newline };
        Ok(Self { bos: id("<bos>")?, special, tokenizer, max_task_tokens })
    }

    pub fn special_tokens(&self) -> SpecialTokens {
        self.special
    }

    fn encode(&self, text: &str) -> Vec<u32> {
        // Encoding plain text with no added special tokens cannot fail for BPE/Unigram models with byte
        // fallback or an unk token; an empty result is the only degenerate case and callers check length.
        self.tokenizer.encode_fast(text, false).map(|e| e.get_ids().to_vec()).unwrap_or_default()
    }

    /// `[BOS] + enc(task + " ")`.
    pub fn task_ids(&self, task: &str) -> Result<Vec<u32>, InputError> {
        let task = clean(task);
        if task.is_empty() {
            return Err(InputError::EmptyTask);
        }
        let ids: Vec<u32> = std::iter::once(self.bos).chain(self.encode(&format!("{task} "))).collect();
        if ids.len() > self.max_task_tokens {
            return Err(InputError::TaskTooLong { tokens: ids.len(), max: self.max_task_tokens });
        }
        Ok(ids)
    }

    /// `enc(subtask)`, without the "\n" the critic appends itself. An empty subtask is valid (the critic
    /// can decode one, and a robot sends back what it decoded).
    pub fn subtask_ids(&self, subtask: &str) -> Result<Vec<u32>, InputError> {
        let subtask = clean(subtask);
        let ids = if subtask.is_empty() { Vec::new() } else { self.encode(&subtask) };
        if ids.len() > self.max_task_tokens {
            return Err(InputError::SubtaskTooLong { tokens: ids.len(), max: self.max_task_tokens });
        }
        Ok(ids)
    }

    /// Text of decoded subtask tokens, trimmed.
    pub fn decode(&self, ids: &[u32]) -> String {
        self.tokenizer.decode(ids, true).map(|s| s.trim().to_string()).unwrap_or_default()
    }
}
