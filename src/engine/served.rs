//! The backend that serves: a loaded critic and the version it is served under.

use super::{Backend, JobCost, JobKind};
use crate::load::LoadedCritic;
use crate::model::{CheckpointConfig, CriticInput, CriticOutput, Passes};

/// A loaded critic and the version it is served under.
pub struct ServedModel {
    pub critic: LoadedCritic,
    pub version: String,
}

impl ServedModel {
    /// Test builds (`--features failpoints`): `FAILPOINTS="poison-task=return(<task>)"` fails every batch that
    /// holds a request for that task, as a model bug would. Nothing in other builds.
    #[cfg_attr(not(feature = "failpoints"), allow(unused_variables))]
    fn injected_faults(&self, batch: &[CriticInput]) -> Result<(), String> {
        fail::fail_point!("poison-task", |task: Option<String>| {
            let poison = self.critic.preprocessor.prompt().task_ids(task.as_deref().unwrap_or_default());
            match poison {
                Ok(ids) if batch.iter().any(|i| i.task_ids == ids) => Err("injected fault: a poisonous task".into()),
                _ => Ok(()),
            }
        });
        Ok(())
    }
}

/// One request's answer, and when the passes of the batch that answered it ran.
#[derive(Debug)]
pub struct Answer {
    pub output: CriticOutput,
    pub passes: Passes,
}

/// Tokens a request occupies in a batch: its prefix (present cameras, task, subtask or the decode budget,
/// "\n") and its candidates' suffixes.
fn job_tokens(cfg: &CheckpointConfig, input: &CriticInput) -> usize {
    let images = input.images.iter().flatten().count() * cfg.vision_config.tokens_per_image();
    let subtask = input.subtask_ids.as_ref().map_or(cfg.seeq.max_subtask_tokens, Vec::len) + 1;
    let suffix = input.candidates.as_ref().map_or(0, |c| c.actions.dim(0).unwrap_or(0) * (c.valid_steps + 1));
    images + input.task_ids.len() + subtask + suffix
}

/// One sample per pass the batch ran: where a batch's compute goes (vision + prefix, decode steps, suffixes).
fn record_passes(passes: &Passes) {
    let passes = [("prefix", Some(passes.prefix)), ("decode", passes.decode), ("suffix", passes.suffix)];
    for (name, interval) in passes {
        if let Some(interval) = interval {
            metrics::histogram!("seeq_pass_duration_seconds", "pass" => name).record(interval.duration().as_secs_f64());
        }
    }
}

impl Backend for ServedModel {
    type Input = CriticInput;
    type Output = Answer;

    fn cost(&self, input: &CriticInput) -> JobCost {
        JobCost {
            kind: if input.candidates.is_some() { JobKind::Score } else { JobKind::Decode },
            tokens: job_tokens(&self.critic.config, input),
            candidates: input.candidates.as_ref().map_or(0, |c| c.actions.dim(0).unwrap_or(0)),
        }
    }

    fn run(&self, batch: &[CriticInput]) -> Result<Vec<Answer>, String> {
        self.injected_faults(batch)?;
        let (outputs, passes) = self.critic.network.run_timed(batch).map_err(|e| e.to_string())?;
        record_passes(&passes);
        for out in &outputs {
            if let Some(q) = &out.q_values {
                metrics::counter!("seeq_candidates_scored_total").increment(q.len() as u64);
            }
            if out.subtask_decoded {
                metrics::counter!("seeq_subtask_tokens_decoded_total").increment(out.subtask_ids.len() as u64);
            }
        }
        Ok(outputs.into_iter().map(|output| Answer { output, passes }).collect())
    }
}
