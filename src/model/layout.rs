//! The SeeQ attention layout (SPEC §2) as one tested function: per-token ar flags -> additive attention
//! mask and RoPE positions.
//!
//! The rule: with c = cumsum(ar), token i attends to token j iff c[j] <= c[i] and both are valid; positions
//! are cumsum(valid) - 1. A forward pass here adds tokens to each batch row on top of a cached context, in
//! *segments*: a token sees every valid context key and the tokens of its own segment by the cumsum rule,
//! but never another segment. That is what lets N candidate suffixes of one robot run in one pass against
//! one shared prefix cache, each exactly as if it had been appended alone.

use candle_core::{Device, Tensor};

/// One token's flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Token {
    /// Starts a new attention group (ar = 1): earlier tokens cannot see it.
    pub ar: bool,
    /// False for padding, a missing camera or a masked action step: it takes no position and nothing
    /// attends to it.
    pub valid: bool,
}

impl Token {
    pub const BIDIRECTIONAL: Token = Token { ar: false, valid: true };
    pub const CAUSAL: Token = Token { ar: true, valid: true };
    pub const MASKED: Token = Token { ar: false, valid: false };
}

/// What one batch row adds in one pass.
#[derive(Debug, Clone, Default)]
pub struct RowTokens {
    pub segments: Vec<Vec<Token>>,
}

impl RowTokens {
    pub fn single(tokens: Vec<Token>) -> Self {
        Self { segments: vec![tokens] }
    }

    fn len(&self) -> usize {
        self.segments.iter().map(Vec::len).sum()
    }
}

/// The mask and positions of one pass over a batch.
#[derive(Debug, Clone)]
pub struct Layout {
    pub batch: usize,
    /// Context columns (cached keys) every row has.
    pub context_len: usize,
    /// New tokens per row, padded to the longest row.
    pub new_len: usize,
    /// [batch * new_len] RoPE positions.
    pub positions: Vec<u32>,
    /// [batch * new_len * (context_len + new_len)], 1 where attention is allowed.
    pub allowed: Vec<bool>,
    /// Validity of each new column per row, to extend the cache's validity with.
    pub new_valid: Vec<Vec<bool>>,
    /// Offset of each segment inside its row.
    pub segment_starts: Vec<Vec<usize>>,
}

#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    #[error("layout has {rows} rows but the context has {context} rows")]
    BatchMismatch { rows: usize, context: usize },
    #[error("row {row}: a segment appended to a non-empty context must start with ar = 1, or the context would have to see it")]
    ContextWouldSeeSegment { row: usize },
}

impl Layout {
    /// Builds the layout for `rows` appended to a context whose column validity per row is
    /// `context_valid` (all rows have the same number of columns).
    pub fn build(context_valid: &[Vec<bool>], rows: &[RowTokens]) -> Result<Self, LayoutError> {
        if context_valid.len() != rows.len() {
            return Err(LayoutError::BatchMismatch { rows: rows.len(), context: context_valid.len() });
        }
        let batch = rows.len();
        let context_len = context_valid.first().map_or(0, Vec::len);
        let new_len = rows.iter().map(RowTokens::len).max().unwrap_or(0);
        let keys = context_len + new_len;
        let mut positions = vec![0u32; batch * new_len];
        let mut allowed = vec![false; batch * new_len * keys];
        let mut new_valid = Vec::with_capacity(batch);
        let mut segment_starts = Vec::with_capacity(batch);

        for (row, (tokens, ctx)) in rows.iter().zip(context_valid).enumerate() {
            let ctx_positions = ctx.iter().filter(|v| **v).count() as u32;
            let mut valid_row = vec![false; new_len];
            let mut starts = Vec::with_capacity(tokens.segments.len());
            let mut offset = 0;
            for segment in &tokens.segments {
                if ctx_positions > 0 && segment.first().is_some_and(|t| !t.ar) {
                    return Err(LayoutError::ContextWouldSeeSegment { row });
                }
                starts.push(offset);
                let groups: Vec<u32> = segment
                    .iter()
                    .scan(0u32, |c, t| {
                        *c += u32::from(t.ar);
                        Some(*c)
                    })
                    .collect();
                let mut next_position = ctx_positions;
                for (i, token) in segment.iter().enumerate() {
                    let q = offset + i;
                    let row_base = (row * new_len + q) * keys;
                    positions[row * new_len + q] = next_position.saturating_sub(u32::from(!token.valid));
                    if !token.valid {
                        // Padding still needs one key, or its softmax row would be all -inf (NaN).
                        allowed[row_base + context_len + q] = true;
                        continue;
                    }
                    next_position += 1;
                    valid_row[q] = true;
                    for (j, &v) in ctx.iter().enumerate() {
                        allowed[row_base + j] = v;
                    }
                    for (j, key) in segment.iter().enumerate() {
                        if key.valid && groups[j] <= groups[i] {
                            allowed[row_base + context_len + offset + j] = true;
                        }
                    }
                }
                offset += segment.len();
            }
            for q in offset..new_len {
                allowed[(row * new_len + q) * keys + context_len + q] = true;
            }
            new_valid.push(valid_row);
            segment_starts.push(starts);
        }
        Ok(Self { batch, context_len, new_len, positions, allowed, new_valid, segment_starts })
    }

    /// Additive mask [batch, 1, new_len, context_len + new_len]: 0 where allowed, -inf elsewhere.
    pub fn mask_tensor(&self, device: &Device) -> candle_core::Result<Tensor> {
        let values: Vec<f32> = self.allowed.iter().map(|&a| if a { 0.0 } else { f32::NEG_INFINITY }).collect();
        Tensor::from_vec(values, (self.batch, 1, self.new_len, self.context_len + self.new_len), device)
    }

    /// Positions [batch, new_len] as f32, ready for RoPE.
    pub fn positions_tensor(&self, device: &Device) -> candle_core::Result<Tensor> {
        let values: Vec<f32> = self.positions.iter().map(|&p| p as f32).collect();
        Tensor::from_vec(values, (self.batch, self.new_len), device)
    }

    pub fn is_allowed(&self, row: usize, query: usize, key: usize) -> bool {
        self.allowed[(row * self.new_len + query) * (self.context_len + self.new_len) + key]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The SPEC rule applied literally to one whole sequence.
    fn reference(tokens: &[Token]) -> (Vec<Vec<bool>>, Vec<i64>) {
        let c: Vec<u32> = tokens
            .iter()
            .scan(0, |c, t| {
                *c += u32::from(t.ar);
                Some(*c)
            })
            .collect();
        let mask = (0..tokens.len())
            .map(|i| (0..tokens.len()).map(|j| c[j] <= c[i] && tokens[i].valid && tokens[j].valid).collect())
            .collect();
        let positions = tokens
            .iter()
            .scan(0i64, |n, t| {
                *n += i64::from(t.valid);
                Some(*n - 1)
            })
            .collect();
        (mask, positions)
    }

    fn seeq_sequence(
        image_valid: &[bool],
        task: usize,
        subtask: usize,
        actions: usize,
        valid_actions: usize,
    ) -> Vec<Token> {
        let mut t: Vec<Token> = image_valid.iter().map(|&v| Token { ar: false, valid: v }).collect();
        t.extend(std::iter::repeat_n(Token::BIDIRECTIONAL, task));
        t.extend(std::iter::repeat_n(Token::CAUSAL, subtask + 1));
        for a in 0..actions {
            t.push(Token { ar: a == 0, valid: a < valid_actions });
        }
        t.push(Token::CAUSAL);
        t
    }

    #[test]
    fn one_segment_without_context_is_the_spec_rule() {
        let tokens = seeq_sequence(&[true, true, false, false, true], 3, 2, 4, 3);
        let layout = Layout::build(&[vec![]], &[RowTokens::single(tokens.clone())]).unwrap();
        let (mask, positions) = reference(&tokens);
        for i in 0..tokens.len() {
            if !tokens[i].valid {
                continue;
            }
            assert_eq!(layout.positions[i] as i64, positions[i], "position of token {i}");
            for (j, &allowed) in mask[i].iter().enumerate() {
                assert_eq!(layout.is_allowed(0, i, j), allowed, "mask[{i}][{j}]");
            }
        }
        // The CLS sees every valid token, and no other token sees the CLS.
        let cls = tokens.len() - 1;
        assert!((0..cls).all(|j| layout.is_allowed(0, cls, j) == tokens[j].valid));
        assert!((0..cls).all(|i| !layout.is_allowed(0, i, cls)));
    }

    #[test]
    fn segments_on_a_cached_prefix_match_independent_full_sequences() {
        // Prefix: 4 image tokens (one masked), 2 task tokens, subtask of 2 + "\n".
        let prefix: Vec<Token> = seeq_sequence(&[true, false, true, true], 2, 2, 0, 0);
        let prefix = &prefix[..prefix.len() - 1]; // drop the CLS that seeq_sequence appends
        let pre = Layout::build(&[vec![]], &[RowTokens::single(prefix.to_vec())]).unwrap();
        let suffix = |valid: usize| -> Vec<Token> {
            let mut s: Vec<Token> = (0..3).map(|a| Token { ar: a == 0, valid: a < valid }).collect();
            s.push(Token::CAUSAL);
            s
        };
        let suffixes = vec![suffix(3), suffix(2), suffix(1)];
        let layout = Layout::build(&pre.new_valid, &[RowTokens { segments: suffixes.clone() }]).unwrap();
        for (n, seg) in suffixes.iter().enumerate() {
            let full: Vec<Token> = prefix.iter().chain(seg).copied().collect();
            let (mask, positions) = reference(&full);
            let start = layout.segment_starts[0][n];
            for (i, t) in seg.iter().enumerate() {
                if !t.valid {
                    continue;
                }
                let q = start + i;
                let fi = prefix.len() + i;
                assert_eq!(layout.positions[q] as i64, positions[fi]);
                for (j, &allowed) in mask[fi][..prefix.len()].iter().enumerate() {
                    assert_eq!(layout.is_allowed(0, q, j), allowed, "suffix {n} token {i} -> prefix {j}");
                }
                for (m, other) in suffixes.iter().enumerate() {
                    for j in 0..other.len() {
                        let key = layout.context_len + layout.segment_starts[0][m] + j;
                        let expected = m == n && mask[fi][prefix.len() + j];
                        assert_eq!(
                            layout.is_allowed(0, q, key),
                            expected,
                            "suffix {n} token {i} -> suffix {m} token {j}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn padding_rows_attend_only_to_themselves() {
        let rows = [RowTokens::single(vec![Token::BIDIRECTIONAL; 3]), RowTokens::single(vec![Token::BIDIRECTIONAL])];
        let layout = Layout::build(&[vec![], vec![]], &rows).unwrap();
        assert_eq!(layout.new_len, 3);
        assert_eq!(layout.new_valid[1], vec![true, false, false]);
        for q in 1..3 {
            for k in 0..3 {
                assert_eq!(layout.is_allowed(1, q, k), k == q);
            }
        }
        assert!(!layout.is_allowed(1, 0, 1) && !layout.is_allowed(1, 0, 2));
    }

    #[test]
    fn appending_a_bidirectional_segment_to_a_context_is_refused() {
        let ctx = vec![vec![true, true]];
        let err = Layout::build(&ctx, &[RowTokens::single(vec![Token::BIDIRECTIONAL])]).unwrap_err();
        assert!(matches!(err, LayoutError::ContextWouldSeeSegment { row: 0 }));
    }

    #[test]
    fn invalid_context_columns_are_hidden_and_take_no_position() {
        let ctx = vec![vec![true, false, true]];
        let layout = Layout::build(&ctx, &[RowTokens::single(vec![Token::CAUSAL])]).unwrap();
        assert_eq!(layout.positions[0], 2);
        assert!(layout.is_allowed(0, 0, 0) && !layout.is_allowed(0, 0, 1) && layout.is_allowed(0, 0, 2));
        assert!(layout.is_allowed(0, 0, 3));
    }
}
