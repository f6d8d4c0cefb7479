//! The SeeQ critic on batches of observations from different robots: one prefix pass (images + task
//! [+ subtask + "\n"]), batched greedy subtask decoding on the prefix cache, and one batched suffix pass that
//! scores every robot's candidates against its cached prefix.

use std::time::Instant;

use candle_core::{DType, Device, IndexOp, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::config::CheckpointConfig;
use super::gemma::{Gemma, KvCache};
use super::layout::{Layout, RowTokens, Token};
use super::ops::{self, Linear, Weights};
use super::siglip::VisionTower;

/// Token ids the critic itself needs (the tokenizer lives in `preprocess`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecialTokens {
    pub pad: u32,
    pub eos: u32,
    /// The "\n" that terminates a subtask.
    pub newline: u32,
}

/// Normalized action candidates of one observation.
#[derive(Debug, Clone)]
pub struct Candidates {
    /// [N, steps, action_dim] in the model's normalized action space.
    pub actions: Tensor,
    /// Leading steps that are real; the rest are masked (SPEC §3). 1..=steps.
    pub valid_steps: usize,
}

/// One observation, already preprocessed and tokenized.
#[derive(Debug, Clone)]
pub struct CriticInput {
    /// One entry per camera in `seeq.camera_names` order: [3, size, size] in [-1, 1], or None if missing.
    pub images: Vec<Option<Tensor>>,
    /// `[BOS] + enc(task + " ")`.
    pub task_ids: Vec<u32>,
    /// `enc(subtask)` without the trailing "\n"; None to decode it.
    pub subtask_ids: Option<Vec<u32>>,
    /// Candidates to score; None for a decode-only request.
    pub candidates: Option<Candidates>,
}

/// What the critic answers for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticOutput {
    pub subtask_ids: Vec<u32>,
    pub subtask_decoded: bool,
    pub q_values: Option<Vec<f32>>,
}

/// Index of the highest Q-value (the first one on ties): the candidate to execute.
pub fn best_index(q: &[f32]) -> usize {
    q.iter().enumerate().fold(0, |best, (i, v)| if *v > q[best] { i } else { best })
}

/// A stretch of time (monotonic clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interval {
    pub start: Instant,
    pub end: Instant,
}

impl Interval {
    pub fn duration(&self) -> std::time::Duration {
        self.end.saturating_duration_since(self.start)
    }
}

/// When the passes of one batch ran; every request of the batch shares them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Passes {
    /// Observations in the batch.
    pub rows: usize,
    pub prefix: Interval,
    /// None when every row had its subtask.
    pub decode: Option<Interval>,
    /// None when no row had candidates.
    pub suffix: Option<Interval>,
}

/// Which passes of a batch run its rows together (the results are the same either way, to float tolerance).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PassBatching {
    /// Every pass: one wide pass uses a GPU far better than several narrow ones.
    All,
    /// Only the decode steps, which read every weight for a single token per row, so that rows share that read.
    /// The prefix and suffix passes, each already hundreds of tokens wide and compute-bound, run one row at a
    /// time: on a CPU a batch of them costs more than its rows apart (measured: README, "Performance"), their
    /// score and activation buffers growing with the batch past the caches and the allocator's reuse.
    DecodeOnly,
}

impl PassBatching {
    /// DecodeOnly on the CPU, All elsewhere.
    pub fn for_device(device: &Device) -> Self {
        if device.is_cpu() {
            PassBatching::DecodeOnly
        } else {
            PassBatching::All
        }
    }
}

/// The state after the prefix pass: the KV cache of every row and, for rows whose subtask is still to be
/// decoded, the hidden state that predicts its first token.
#[derive(Debug, Clone)]
pub struct Prefix {
    cache: KvCache,
    hidden: Tensor,
    /// Valid prefix tokens per row (images + text).
    lens: Vec<usize>,
    /// Image tokens per row: where the text starts.
    text_starts: Vec<usize>,
    /// `[BOS] + enc(task + " ")` length per row.
    task_lens: Vec<usize>,
    /// Per row: Some(ids) when the subtask is known (given, or decoded and appended with its "\n").
    subtasks: Vec<Option<Vec<u32>>>,
    /// Cache columns holding each row's subtask tokens and "\n", hidden from the value when the model is
    /// not subtask-conditioned.
    subtask_columns: Vec<Vec<usize>>,
    decoded: Vec<bool>,
}

impl Prefix {
    /// The prefixes of several batches as one, rows in order: hidden states padded to the longest, caches to the
    /// most columns (the padding invalid, so each row reads only its own).
    fn concat(parts: &[&Prefix]) -> Result<Self> {
        let longest = parts.iter().map(|p| p.hidden.dim(1)).collect::<Result<Vec<_>>>()?.into_iter().max().unwrap_or(0);
        let hidden = parts
            .iter()
            .map(|p| p.hidden.pad_with_zeros(1, 0, longest - p.hidden.dim(1)?))
            .collect::<Result<Vec<_>>>()?;
        fn joined<T: Clone>(parts: &[&Prefix], field: impl Fn(&Prefix) -> &[T]) -> Vec<T> {
            parts.iter().flat_map(|p| field(p).iter().cloned()).collect()
        }
        Ok(Prefix {
            cache: KvCache::concat_rows(&parts.iter().map(|p| &p.cache).collect::<Vec<_>>())?,
            hidden: Tensor::cat(&hidden, 0)?,
            lens: joined(parts, |p| &p.lens),
            text_starts: joined(parts, |p| &p.text_starts),
            task_lens: joined(parts, |p| &p.task_lens),
            subtasks: joined(parts, |p| &p.subtasks),
            subtask_columns: joined(parts, |p| &p.subtask_columns),
            decoded: joined(parts, |p| &p.decoded),
        })
    }

    /// Rows `range` alone (their cache copied out).
    fn rows(&self, range: std::ops::Range<usize>) -> Result<Self> {
        let rows: Vec<usize> = range.clone().collect();
        Ok(Prefix {
            cache: self.cache.select_rows(&rows)?,
            hidden: self.hidden.narrow(0, range.start, range.len())?,
            lens: self.lens[range.clone()].to_vec(),
            text_starts: self.text_starts[range.clone()].to_vec(),
            task_lens: self.task_lens[range.clone()].to_vec(),
            subtasks: self.subtasks[range.clone()].to_vec(),
            subtask_columns: self.subtask_columns[range.clone()].to_vec(),
            decoded: self.decoded[range].to_vec(),
        })
    }

    /// Final-normed hidden states of row `row`'s prefix tokens [len, hidden], as computed by the prefix
    /// pass (images of present cameras, then the text).
    pub fn hidden_states(&self, row: usize) -> Result<Tensor> {
        let valid: Vec<u32> = (0..self.lens[row] as u32).collect();
        let idx = Tensor::new(valid.as_slice(), self.hidden.device())?;
        self.hidden.i(row)?.index_select(&idx, 0)
    }
}

/// SeeQ heads on top of PaliGemma.
#[derive(Debug, Clone)]
struct Heads {
    action_proj: Linear,
    value_token: Tensor,
    q_head: Linear,
}

/// The SeeQ critic.
#[derive(Debug, Clone)]
pub struct Critic {
    vision: VisionTower,
    gemma: Gemma,
    heads: Heads,
    tokens: SpecialTokens,
    cfg: CheckpointConfig,
    device: Device,
    dtype: DType,
    pass_batching: PassBatching,
}

/// Where the PaliGemma tensors live inside a checkpoint (hub layout or transformers 5 layout).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorPrefixes {
    pub vision: String,
    pub projector: String,
    pub text: String,
}

impl TensorPrefixes {
    const VISION: [&'static str; 4] =
        ["vision_tower.vision_model", "model.vision_tower.vision_model", "vision_tower", "model.vision_tower"];
    const PROJECTOR: [&'static str; 2] = ["multi_modal_projector.linear", "model.multi_modal_projector.linear"];
    const TEXT: [&'static str; 3] = ["language_model.model", "model.language_model", "language_model"];

    /// The hub layout, which this project writes.
    pub fn hub() -> Self {
        Self { vision: Self::VISION[0].into(), projector: Self::PROJECTOR[0].into(), text: Self::TEXT[0].into() }
    }

    /// Finds the layout from the tensor names present; None names the part that was not found.
    pub fn detect(has: impl Fn(&str) -> bool) -> std::result::Result<Self, String> {
        let find = |candidates: &[&str], probe: &str, what: &str| {
            candidates.iter().find(|p| has(&format!("{p}.{probe}"))).map(|p| p.to_string()).ok_or_else(|| {
                format!(
                    "no {what} tensors: looked for {}",
                    candidates.iter().map(|p| format!("{p}.{probe}")).collect::<Vec<_>>().join(", ")
                )
            })
        };
        Ok(Self {
            vision: find(&Self::VISION, "embeddings.patch_embedding.weight", "SigLIP vision tower")?,
            projector: find(&Self::PROJECTOR, "weight", "multi-modal projector")?,
            text: find(&Self::TEXT, "embed_tokens.weight", "Gemma language model")?,
        })
    }
}

impl Critic {
    /// Builds the critic from a VarBuilder over the checkpoint's tensors, which are `weights`.
    pub fn load(
        vb: VarBuilder,
        prefixes: &TensorPrefixes,
        cfg: &CheckpointConfig,
        tokens: SpecialTokens,
        weights: Weights,
    ) -> Result<Self> {
        let hidden = cfg.hidden_size();
        let vision = VisionTower::load(
            vb.pp(&prefixes.vision),
            vb.pp(&prefixes.projector),
            &cfg.vision_config,
            hidden,
            weights,
        )?;
        let gemma = Gemma::load(vb.pp(&prefixes.text), &cfg.text_config, weights)?;
        let hv = vb.pp("seeq");
        let heads = Heads {
            action_proj: ops::linear(cfg.seeq.action_dim, hidden, true, hv.pp("action_proj"), weights)?,
            value_token: hv.get(hidden, "value_token")?,
            q_head: ops::linear(hidden, 1, true, hv.pp("q_head"), weights)?,
        };
        let device = vb.device().clone();
        let pass_batching = PassBatching::for_device(&device);
        Ok(Self { vision, gemma, heads, tokens, cfg: cfg.clone(), device, dtype: vb.dtype(), pass_batching })
    }

    pub fn config(&self) -> &CheckpointConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn pass_batching(&self) -> PassBatching {
        self.pass_batching
    }

    /// Overrides [`PassBatching::for_device`] (tests check that both give the same results).
    pub fn set_pass_batching(&mut self, pass_batching: PassBatching) {
        self.pass_batching = pass_batching;
    }

    pub fn special_tokens(&self) -> SpecialTokens {
        self.tokens
    }

    /// Image features [n, tokens_per_image, hidden] for pixels [n, 3, size, size] in [-1, 1].
    pub fn image_features(&self, pixels: &Tensor) -> Result<Tensor> {
        self.vision.forward(&pixels.to_dtype(self.dtype)?)
    }

    /// Decodes (where needed) and scores a batch of observations: the prefix pass, batched decode steps, the
    /// suffix pass (the prefix and suffix passes over all rows at once or row by row: [`PassBatching`]).
    pub fn run(&self, batch: &[CriticInput]) -> Result<Vec<CriticOutput>> {
        Ok(self.run_timed(batch)?.0)
    }

    /// [`Critic::run`], also saying when each pass ran (the device synchronized at each pass's end, so the
    /// times are the passes' and not the launches').
    pub fn run_timed(&self, batch: &[CriticInput]) -> Result<(Vec<CriticOutput>, Passes)> {
        let start = Instant::now();
        // The batch's prefixes: one over all rows, or one per row ([`PassBatching`]; one row is its own batch
        // either way). Decoding then runs over the rows of all of them at once, scoring over each.
        let row_by_row = self.pass_batching == PassBatching::DecodeOnly && batch.len() > 1;
        let mut prefixes = if row_by_row {
            batch.iter().map(|row| self.prefill(std::slice::from_ref(row))).collect::<Result<Vec<_>>>()?
        } else {
            vec![self.prefill(batch)?]
        };
        self.device.synchronize()?;
        let prefix_pass = Interval { start, end: Instant::now() };
        let decoding = prefixes.iter().any(|p| p.subtasks.iter().any(Option::is_none));
        self.decode_together(&mut prefixes)?;
        let decode_pass = decoding.then(|| Interval { start: prefix_pass.end, end: Instant::now() });
        let candidates: Vec<Option<&Candidates>> = batch.iter().map(|b| b.candidates.as_ref()).collect();
        let suffix_start = Instant::now();
        let mut q = Vec::with_capacity(batch.len());
        let mut first_row = 0;
        for prefix in &prefixes {
            let rows = prefix.subtasks.len();
            q.extend(self.score(prefix, &candidates[first_row..first_row + rows])?);
            first_row += rows;
        }
        let suffix_pass =
            candidates.iter().any(Option::is_some).then(|| Interval { start: suffix_start, end: Instant::now() });
        let subtasks: Vec<&Option<Vec<u32>>> = prefixes.iter().flat_map(|p| &p.subtasks).collect();
        let decoded: Vec<bool> = prefixes.iter().flat_map(|p| p.decoded.iter().copied()).collect();
        let outputs = q
            .into_iter()
            .enumerate()
            .map(|(row, q_values)| CriticOutput {
                subtask_ids: subtasks[row].clone().unwrap_or_default(),
                subtask_decoded: decoded[row],
                q_values,
            })
            .collect();
        Ok((outputs, Passes { rows: batch.len(), prefix: prefix_pass, decode: decode_pass, suffix: suffix_pass }))
    }

    /// The prefix pass. Rows with a subtask get images + task + subtask + "\n"; rows without get images +
    /// task, to be continued by [`Critic::decode`].
    pub fn prefill(&self, batch: &[CriticInput]) -> Result<Prefix> {
        let cameras = self.cfg.seeq.camera_names.len();
        // All robots' images in one vision pass.
        let present: Vec<&Tensor> = batch.iter().flat_map(|b| b.images.iter().flatten()).collect();
        let features = if present.is_empty() {
            None
        } else {
            Some(self.image_features(&Tensor::stack(&present, 0)?.to_device(&self.device)?)?)
        };
        // All robots' text in one embedding lookup.
        let texts: Vec<Vec<u32>> = batch
            .iter()
            .map(|b| match &b.subtask_ids {
                Some(s) => b.task_ids.iter().chain(s).copied().chain([self.tokens.newline]).collect(),
                None => b.task_ids.clone(),
            })
            .collect();
        let all_ids: Vec<u32> = texts.iter().flatten().copied().collect();
        let text_embeds = self.gemma.embed_text(&Tensor::new(all_ids.as_slice(), &self.device)?)?;

        let mut rows = Vec::with_capacity(batch.len());
        let mut flags = Vec::with_capacity(batch.len());
        let mut text_starts = Vec::with_capacity(batch.len());
        let (mut image_index, mut text_offset) = (0, 0);
        for (input, text) in batch.iter().zip(&texts) {
            if input.images.len() != cameras {
                candle_core::bail!(
                    "critic input has {} image slots, the model has {cameras} cameras",
                    input.images.len()
                );
            }
            let mut parts = Vec::new();
            for _ in input.images.iter().flatten() {
                parts.push(features.as_ref().expect("present images have features").i(image_index)?);
                image_index += 1;
            }
            parts.push(text_embeds.narrow(0, text_offset, text.len())?);
            text_offset += text.len();
            let image_tokens = parts[..parts.len() - 1].iter().map(|p| p.dim(0)).sum::<Result<usize>>()?;
            text_starts.push(image_tokens);
            let bidirectional = image_tokens + input.task_ids.len();
            let mut row_flags = vec![Token::BIDIRECTIONAL; bidirectional];
            row_flags.resize(bidirectional + text.len() - input.task_ids.len(), Token::CAUSAL);
            rows.push(Tensor::cat(&parts, 0)?);
            flags.push(RowTokens::single(row_flags));
        }
        let empty = self.gemma.empty_cache(batch.len());
        let (hidden, cache) = self.forward_rows(&rows, &flags, &empty)?;
        let lens: Vec<usize> = rows.iter().map(|r| r.dim(0)).collect::<Result<_>>()?;
        let task_lens: Vec<usize> = batch.iter().map(|b| b.task_ids.len()).collect();
        let subtask_columns = (0..batch.len()).map(|r| (text_starts[r] + task_lens[r]..lens[r]).collect()).collect();
        Ok(Prefix {
            cache,
            hidden,
            lens,
            text_starts,
            task_lens,
            subtasks: batch.iter().map(|b| b.subtask_ids.clone()).collect(),
            subtask_columns,
            decoded: vec![false; batch.len()],
        })
    }

    /// [`Critic::decode`] over the rows of several prefixes at once: the prefixes holding rows to decode are joined
    /// for it (their caches copied into one) and split again after; the others are not touched.
    fn decode_together(&self, prefixes: &mut [Prefix]) -> Result<()> {
        let pending: Vec<usize> =
            (0..prefixes.len()).filter(|&i| prefixes[i].subtasks.iter().any(Option::is_none)).collect();
        if let [only] = pending[..] {
            return self.decode(&mut prefixes[only]);
        }
        if pending.is_empty() {
            return Ok(());
        }
        let mut joined = Prefix::concat(&pending.iter().map(|&i| &prefixes[i]).collect::<Vec<_>>())?;
        self.decode(&mut joined)?;
        let mut first_row = 0;
        for &i in &pending {
            let rows = prefixes[i].subtasks.len();
            prefixes[i] = joined.rows(first_row..first_row + rows)?;
            first_row += rows;
        }
        Ok(())
    }

    /// Greedy decoding of every row that has no subtask yet, those rows stepping together (rows that have
    /// their subtask sit out). The first token is read at the last task token; decoding stops at "\n", at EOS,
    /// or after `max_subtask_tokens`, and the "\n" is then appended to the cache so the row is ready to score.
    pub fn decode(&self, prefix: &mut Prefix) -> Result<()> {
        enum Row {
            Idle,
            Next(u32),
            Closing,
        }
        let pending: Vec<usize> = (0..prefix.subtasks.len()).filter(|&r| prefix.subtasks[r].is_none()).collect();
        if pending.is_empty() {
            return Ok(());
        }
        let all_rows = pending.len() == prefix.subtasks.len();
        let mut cache = if all_rows { prefix.cache.clone() } else { prefix.cache.select_rows(&pending)? };
        let last: Vec<Tensor> =
            pending.iter().map(|&r| prefix.hidden.i((r, prefix.lens[r] - 1))).collect::<Result<_>>()?;
        let mut state: Vec<Row> = self.greedy(&Tensor::stack(&last, 0)?)?.into_iter().map(Row::Next).collect();
        let mut generated: Vec<Vec<u32>> = vec![Vec::new(); pending.len()];
        let max = self.cfg.seeq.max_subtask_tokens;
        loop {
            let mut feed = vec![None; pending.len()];
            let mut wants_logits = Vec::new();
            for (j, row) in state.iter_mut().enumerate() {
                match *row {
                    Row::Idle => {}
                    Row::Closing => {
                        feed[j] = Some(self.tokens.newline);
                        *row = Row::Idle;
                    }
                    Row::Next(tok) if tok == self.tokens.newline || tok == self.tokens.eos => {
                        feed[j] = Some(self.tokens.newline);
                        *row = Row::Idle;
                    }
                    Row::Next(tok) => {
                        generated[j].push(tok);
                        feed[j] = Some(tok);
                        if generated[j].len() >= max {
                            *row = Row::Closing;
                        } else {
                            wants_logits.push(j);
                        }
                    }
                }
            }
            if feed.iter().all(Option::is_none) {
                break;
            }
            let ids: Vec<u32> = feed.iter().map(|f| f.unwrap_or(self.tokens.pad)).collect();
            let embeds = self.gemma.embed_text(&Tensor::new(ids.as_slice(), &self.device)?)?.unsqueeze(1)?;
            let flags: Vec<RowTokens> =
                feed.iter().map(|f| RowTokens::single(vec![Token { ar: true, valid: f.is_some() }])).collect();
            let column = cache.columns();
            for (j, f) in feed.iter().enumerate() {
                if f.is_some() {
                    prefix.subtask_columns[pending[j]].push(column);
                }
            }
            let layout = Layout::build(cache.valid(), &flags).map_err(candle_core::Error::wrap)?;
            let (hidden, grown) = self.forward_layout(&embeds, &layout, &cache)?;
            cache = grown;
            if !wants_logits.is_empty() {
                let idx =
                    Tensor::new(wants_logits.iter().map(|&j| j as u32).collect::<Vec<_>>().as_slice(), &self.device)?;
                let next = self.greedy(&hidden.squeeze(1)?.index_select(&idx, 0)?)?;
                for (&j, tok) in wants_logits.iter().zip(next) {
                    state[j] = Row::Next(tok);
                }
            }
        }
        prefix.cache = if all_rows { cache } else { prefix.cache.merge_rows(&pending, &cache)? };
        for (j, r) in pending.into_iter().enumerate() {
            prefix.subtasks[r] = Some(std::mem::take(&mut generated[j]));
            prefix.decoded[r] = true;
        }
        Ok(())
    }

    /// Scores every row's candidates in one suffix pass against the prefix cache. Each candidate is one
    /// segment `[valid action tokens][CLS]`; the segments of all candidates of all robots run together.
    pub fn score(&self, prefix: &Prefix, candidates: &[Option<&Candidates>]) -> Result<Vec<Option<Vec<f32>>>> {
        if candidates.iter().all(Option::is_none) {
            return Ok(vec![None; candidates.len()]);
        }
        let q: Vec<f32> = self.score_tensor(prefix, candidates)?.to_dtype(DType::F32)?.to_vec1()?;
        let mut q = q.into_iter();
        Ok(candidates.iter().map(|c| c.map(|c| q.by_ref().take(c.actions.dim(0).unwrap_or(0)).collect())).collect())
    }

    /// Q-values [total candidates] of every row's candidates, in row order, as a tensor (differentiable
    /// when the weights are trainable).
    pub fn score_tensor(&self, prefix: &Prefix, candidates: &[Option<&Candidates>]) -> Result<Tensor> {
        if candidates.len() != prefix.subtasks.len() {
            candle_core::bail!("{} candidate sets for a prefix of {} rows", candidates.len(), prefix.subtasks.len());
        }
        if let Some(row) = (0..candidates.len()).find(|&r| candidates[r].is_some() && prefix.subtasks[r].is_none()) {
            candle_core::bail!("row {row} has candidates but no subtask: decode before scoring");
        }
        let cls = self.heads.value_token.reshape((1, 1, ()))?;
        let mut rows = Vec::with_capacity(candidates.len());
        let mut flags = Vec::with_capacity(candidates.len());
        for c in candidates {
            let Some(c) = c else {
                rows.push(Tensor::zeros((0, self.cfg.hidden_size()), self.dtype, &self.device)?);
                flags.push(RowTokens::default());
                continue;
            };
            let (n, steps, _) = c.actions.dims3()?;
            if c.valid_steps == 0 || c.valid_steps > steps {
                candle_core::bail!("valid_steps {} outside 1..={steps}", c.valid_steps);
            }
            let actions = c.actions.narrow(1, 0, c.valid_steps)?.to_device(&self.device)?.to_dtype(self.dtype)?;
            let tokens = self.heads.action_proj.forward(&actions)?;
            let segment = Tensor::cat(&[tokens, cls.broadcast_as((n, 1, self.cfg.hidden_size()))?], 1)?;
            rows.push(segment.reshape((n * (c.valid_steps + 1), ()))?);
            let mut seg = vec![Token::BIDIRECTIONAL; c.valid_steps + 1];
            seg[0] = Token::CAUSAL;
            seg[c.valid_steps] = Token::CAUSAL;
            flags.push(RowTokens { segments: vec![seg; n] });
        }
        // Without subtask conditioning the value reads the prefix as if the subtask were absent.
        let mut context = std::borrow::Cow::Borrowed(prefix.cache.valid());
        if !self.cfg.seeq.subtask_conditioning {
            for (valid, columns) in context.to_mut().iter_mut().zip(&prefix.subtask_columns) {
                for &c in columns {
                    valid[c] = false;
                }
            }
        }
        let layout = Layout::build(&context, &flags).map_err(candle_core::Error::wrap)?;
        let embeds = self.pad_rows(&rows, layout.new_len)?;
        let (hidden, _) = self.forward_layout(&embeds, &layout, &prefix.cache)?;
        // Gather every candidate's CLS hidden state, then one q_head call.
        let mut cls_index = Vec::new();
        for (row, c) in candidates.iter().enumerate() {
            if let Some(c) = c {
                cls_index.extend(
                    layout.segment_starts[row].iter().map(|s| (row * layout.new_len + s + c.valid_steps) as u32),
                );
            }
        }
        let flat = hidden.reshape(((), self.cfg.hidden_size()))?;
        let cls_hidden = flat.index_select(&Tensor::new(cls_index.as_slice(), &self.device)?, 0)?;
        self.heads.q_head.forward(&cls_hidden)?.squeeze(D::Minus1)
    }

    /// Teacher-forced next-token loss on every row's (given) subtask and its "\n": the mean NLL over a row's
    /// tokens, averaged over rows. The first subtask token is predicted at the last task token.
    pub fn subtask_nll(&self, prefix: &Prefix) -> Result<Tensor> {
        let p_max = prefix.hidden.dim(1)?;
        let (mut index, mut targets, mut weights) = (Vec::new(), Vec::new(), Vec::new());
        let rows = prefix.subtasks.iter().filter(|s| s.is_some()).count().max(1) as f32;
        for (r, subtask) in prefix.subtasks.iter().enumerate() {
            let Some(subtask) = subtask else { continue };
            let first = prefix.text_starts[r] + prefix.task_lens[r] - 1;
            for (k, &target) in subtask.iter().chain([&self.tokens.newline]).enumerate() {
                index.push((r * p_max + first + k) as u32);
                targets.push(target);
                weights.push(1.0 / ((subtask.len() + 1) as f32 * rows));
            }
        }
        let hidden = prefix.hidden.reshape(((), self.cfg.hidden_size()))?;
        let hidden = hidden.index_select(&Tensor::new(index.as_slice(), &self.device)?, 0)?;
        let log_probs = candle_nn::ops::log_softmax(&self.gemma.logits(&hidden)?.to_dtype(DType::F32)?, D::Minus1)?;
        let picked = log_probs.gather(&Tensor::new(targets.as_slice(), &self.device)?.unsqueeze(1)?, 1)?.squeeze(1)?;
        let weights = Tensor::new(weights.as_slice(), &self.device)?;
        (picked * weights)?.sum_all()?.neg()
    }

    /// Scores each candidate of one observation with its own full forward pass over the whole sequence
    /// (missing cameras and masked steps kept in place as invalid tokens), with no cache and no sharing.
    /// N times the cost of [`Critic::score`]: it is the literal SPEC §2 formulation that the shared-prefix
    /// path is verified against.
    pub fn score_unshared(&self, input: &CriticInput) -> Result<Vec<f32>> {
        let (Some(subtask), Some(c)) = (&input.subtask_ids, &input.candidates) else {
            candle_core::bail!("score_unshared needs a subtask and candidates");
        };
        let hidden = self.cfg.hidden_size();
        let per_image = self.cfg.vision_config.tokens_per_image();
        let (n, steps, _) = c.actions.dims3()?;
        let mut parts = Vec::new();
        let mut flags = Vec::new();
        for image in &input.images {
            match image {
                Some(pixels) => {
                    parts.push(self.image_features(&pixels.unsqueeze(0)?)?.squeeze(0)?);
                    flags.extend(vec![Token::BIDIRECTIONAL; per_image]);
                }
                None => {
                    parts.push(Tensor::zeros((per_image, hidden), self.dtype, &self.device)?);
                    flags.extend(vec![Token::MASKED; per_image]);
                }
            }
        }
        let text: Vec<u32> = input.task_ids.iter().chain(subtask).copied().chain([self.tokens.newline]).collect();
        parts.push(self.gemma.embed_text(&Tensor::new(text.as_slice(), &self.device)?)?);
        flags.extend(vec![Token::BIDIRECTIONAL; input.task_ids.len()]);
        flags.extend(vec![Token::CAUSAL; text.len() - input.task_ids.len()]);
        flags.extend((0..steps).map(|s| Token { ar: s == 0, valid: s < c.valid_steps }));
        flags.push(Token::CAUSAL);
        let shared = Tensor::cat(&parts, 0)?;
        let actions = self.heads.action_proj.forward(&c.actions.to_device(&self.device)?.to_dtype(self.dtype)?)?;
        let cls = self.heads.value_token.unsqueeze(0)?;
        let rows: Vec<Tensor> =
            (0..n).map(|i| Tensor::cat(&[&shared, &actions.i(i)?, &cls], 0)).collect::<Result<_>>()?;
        let empty = self.gemma.empty_cache(n);
        let (out, _) = self.forward_rows(&rows, &vec![RowTokens::single(flags.clone()); n], &empty)?;
        let cls_hidden = out.i((.., flags.len() - 1))?;
        self.heads.q_head.forward(&cls_hidden)?.squeeze(D::Minus1)?.to_dtype(DType::F32)?.to_vec1()
    }

    /// Whether greedy decoding reads an int8 screen of the LM head instead of all of it, where that pays (the
    /// CPU, f32); the tokens are the same either way. For weights that no longer change: see
    /// [`Gemma::set_greedy_screen`].
    pub fn set_greedy_screen(&mut self, enabled: bool) -> Result<()> {
        self.gemma.set_greedy_screen(enabled)
    }

    fn greedy(&self, hidden: &Tensor) -> Result<Vec<u32>> {
        self.gemma.greedy_tokens(hidden)
    }

    fn layout(&self, cache: &KvCache, rows: &[RowTokens]) -> Result<Layout> {
        Layout::build(cache.valid(), rows).map_err(candle_core::Error::wrap)
    }

    fn pad_rows(&self, rows: &[Tensor], len: usize) -> Result<Tensor> {
        let padded = rows.iter().map(|r| r.pad_with_zeros(0, 0, len - r.dim(0)?)).collect::<Result<Vec<_>>>()?;
        Tensor::stack(&padded, 0)
    }

    fn forward_rows(&self, rows: &[Tensor], flags: &[RowTokens], cache: &KvCache) -> Result<(Tensor, KvCache)> {
        let layout = self.layout(cache, flags)?;
        let embeds = self.pad_rows(rows, layout.new_len)?;
        self.forward_layout(&embeds, &layout, cache)
    }

    fn forward_layout(&self, embeds: &Tensor, layout: &Layout, cache: &KvCache) -> Result<(Tensor, KvCache)> {
        let mask = layout.mask_tensor(&self.device)?;
        let positions = layout.positions_tensor(&self.device)?;
        self.gemma.forward(&embeds.to_dtype(self.dtype)?, &positions, &mask, cache, &layout.new_valid)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn best_index_takes_the_first_maximum() {
        assert_eq!(super::best_index(&[0.1, 0.7, 0.7, -1.0]), 1);
        assert_eq!(super::best_index(&[2.0]), 0);
    }
}
