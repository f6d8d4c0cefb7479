//! `seeq.v1.CriticService`: proto -> preprocessing -> engine -> proto. Thin on purpose; every decision is
//! made in `preprocess`, `engine` or `model`.

use std::sync::Arc;
use std::time::Instant;

use prost::Message;
use tonic::{Request, Response, Status};

use super::metrics::{RequestLog, RpcTimer};
use super::status::Failure;
use super::transport::{Admitted, Deadline};
use crate::engine::{Admission, EngineError, ModelSlot, ServedModel};
use crate::model::{best_index, CriticInput, Interval};
use crate::preprocess::{ImageData, Preprocessor, RawCandidates, RawObservation};
use crate::proto::v1::critic_service_server::CriticService;
use crate::proto::v1::{self as pb, image::Data};

pub struct CriticApi {
    slot: Arc<ModelSlot>,
    max_request_bytes: usize,
    /// Bounds how many requests are preprocessed (images decoded) at once.
    preprocess: Arc<tokio::sync::Semaphore>,
}

fn deadline_of<T>(request: &Request<T>) -> Option<Instant> {
    request.extensions().get::<Deadline>().map(|d| d.0)
}

/// The queue place the call layer took for this call before its body was read.
fn admission_of<T>(request: &Request<T>) -> Result<Admission<ServedModel>, Failure> {
    request
        .extensions()
        .get::<Admitted>()
        .and_then(Admitted::take)
        .ok_or_else(|| Failure::internal("the call was not admitted by the server's call layer"))
}

fn observation_of(obs: &pb::Observation) -> Result<RawObservation<'_>, Failure> {
    let images = obs
        .images
        .iter()
        .map(|img| {
            let data = match &img.data {
                Some(Data::Encoded(bytes)) => ImageData::Encoded(bytes),
                Some(Data::Raw(raw)) => ImageData::Raw { height: raw.height, width: raw.width, rgb8: &raw.rgb8 },
                None => return Err(Failure::invalid(format!("images[{}]: set either encoded or raw", img.camera))),
            };
            Ok((img.camera.as_str(), data))
        })
        .collect::<Result<_, _>>()?;
    Ok(RawObservation { task: &obs.task, embodiment: &obs.embodiment, images })
}

/// A DecodeSubtask request as model input, or the INVALID_ARGUMENT that says what is wrong with it.
pub fn prepare_decode(preprocessor: &Preprocessor, r: &pb::DecodeSubtaskRequest) -> Result<CriticInput, Failure> {
    let obs = r.observation.as_ref().ok_or_else(|| Failure::invalid("observation: required"))?;
    Ok(preprocessor.prepare(&observation_of(obs)?, None, None)?)
}

/// A ScoreCandidates request as model input, or the INVALID_ARGUMENT that says what is wrong with it.
pub fn prepare_score(preprocessor: &Preprocessor, r: &pb::ScoreCandidatesRequest) -> Result<CriticInput, Failure> {
    let obs = r.observation.as_ref().ok_or_else(|| Failure::invalid("observation: required"))?;
    let c = r.candidates.as_ref().ok_or_else(|| Failure::invalid("candidates: required"))?;
    let raw = RawCandidates {
        count: c.count as usize,
        steps: c.steps as usize,
        dims: c.dims as usize,
        values: &c.values,
        valid_steps: r.valid_steps.map(|v| v as usize),
        normalized: r.normalized,
    };
    Ok(preprocessor.prepare(&observation_of(obs)?, r.subtask.as_deref(), Some(&raw))?)
}

impl CriticApi {
    pub fn new(slot: Arc<ModelSlot>, config: &crate::config::ServeConfig, preprocess_permits: usize) -> Self {
        Self {
            slot,
            max_request_bytes: config.max_request_bytes,
            preprocess: Arc::new(tokio::sync::Semaphore::new(preprocess_permits.max(1))),
        }
    }

    fn model(&self) -> Result<Arc<ServedModel>, Failure> {
        self.slot.current().ok_or_else(|| Failure::unavailable("the model is still loading; retry shortly"))
    }

    fn check_size(&self, message: &impl Message) -> Result<(), Failure> {
        let len = message.encoded_len();
        if len > self.max_request_bytes {
            return Err(Failure::invalid(format!(
                "request is {len} bytes, the limit is {} bytes",
                self.max_request_bytes
            )));
        }
        Ok(())
    }

    /// Checks the request's size, preprocesses it off the async runtime (image decoding is CPU work, at most
    /// `max_concurrent_preprocess` at once) for the current model, queues the job with its admission (taken by
    /// the call layer before the body was read) and the call's deadline, and waits for its result.
    async fn run<R: Message + Send + 'static>(
        &self,
        request: Request<R>,
        log: &mut RequestLog,
        prepare: impl FnOnce(&ServedModel, &R) -> Result<CriticInput, Failure> + Send + 'static,
    ) -> Result<(crate::model::CriticOutput, R, Arc<ServedModel>), Failure> {
        let deadline = deadline_of(&request);
        let admission = admission_of(&request)?;
        let request = request.into_inner();
        self.check_size(&request)?;
        let model = self.model()?;
        log.model_version = Some(model.version.clone());
        let for_prep = model.clone();
        let waited = Instant::now();
        let permit = self.preprocess.clone().acquire_owned().await.map_err(|_| EngineError::ShuttingDown)?;
        let started = Instant::now();
        let (input, request) = tokio::task::spawn_blocking(move || {
            let prepared = prepare(&for_prep, &request).map(|i| (i, request));
            drop(permit);
            prepared
        })
        .await
        .map_err(|e| Failure::internal(format!("preprocessing panicked: {e}")))??;
        let queued = Instant::now();
        metrics::histogram!("seeq_preprocess_duration_seconds").record((queued - started).as_secs_f64());
        log.preprocess = Some(Interval { start: waited, end: queued });
        let submitted = admission.submit(model.clone(), input, deadline);
        let out = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), submitted).await.map_err(|_| EngineError::DeadlineExceeded),
            None => Ok(submitted.await),
        };
        log.engine = Some(Interval { start: queued, end: Instant::now() });
        let done = out??;
        (log.queue, log.compute, log.passes) = (Some(done.queued), Some(done.compute), Some(done.output.passes));
        Ok((done.output.output, request, model))
    }

    async fn decode(
        &self,
        request: Request<pb::DecodeSubtaskRequest>,
        log: &mut RequestLog,
    ) -> Result<pb::DecodeSubtaskResponse, Failure> {
        if let Some(obs) = &request.get_ref().observation {
            log.set_robot_id(&obs.robot_id);
        }
        log.decode = Some(true);
        let (out, _, model) = self.run(request, log, |m, r| prepare_decode(&m.critic.preprocessor, r)).await?;
        Ok(pb::DecodeSubtaskResponse {
            subtask: model.critic.preprocessor.prompt().decode(&out.subtask_ids),
            model_version: model.version.clone(),
        })
    }

    async fn score(
        &self,
        request: Request<pb::ScoreCandidatesRequest>,
        log: &mut RequestLog,
    ) -> Result<pb::ScoreCandidatesResponse, Failure> {
        let r = request.get_ref();
        if let Some(obs) = &r.observation {
            log.set_robot_id(&obs.robot_id);
        }
        log.candidates = r.candidates.as_ref().map(|c| u64::from(c.count));
        log.decode = Some(r.subtask.is_none());
        let (out, request, model) = self.run(request, log, |m, r| prepare_score(&m.critic.preprocessor, r)).await?;
        log.decode = Some(out.subtask_decoded);
        let q_values = out.q_values.unwrap_or_default();
        let subtask = match request.subtask {
            Some(given) => given,
            None => model.critic.preprocessor.prompt().decode(&out.subtask_ids),
        };
        Ok(pb::ScoreCandidatesResponse {
            best_index: best_index(&q_values) as u32,
            q_values,
            subtask,
            subtask_decoded: out.subtask_decoded,
            model_version: model.version.clone(),
        })
    }

    fn info(&self, log: &mut RequestLog) -> Result<pb::GetModelInfoResponse, Failure> {
        let model = self.model()?;
        log.model_version = Some(model.version.clone());
        let cfg = &model.critic.config;
        Ok(pb::GetModelInfoResponse {
            model_version: model.version.clone(),
            camera_names: cfg.seeq.camera_names.clone(),
            action_dim: cfg.seeq.action_dim as u32,
            action_horizon: cfg.seeq.action_horizon as u32,
            max_candidates: model.critic.preprocessor.max_candidates() as u32,
            embodiments: model.critic.preprocessor.norm_stats().embodiments(),
            demo: cfg.seeq.demo,
            image_size: cfg.vision_config.image_size as u32,
            max_subtask_tokens: cfg.seeq.max_subtask_tokens as u32,
            action_space: Some(pb::ActionSpace {
                kind: cfg.seeq.action_space.kind.clone(),
                dimension_names: cfg.seeq.action_space.names(cfg.seeq.action_dim),
            }),
            lineage: Some(pb::Lineage {
                random_weights: cfg.seeq.demo,
                trained_from: cfg.seeq.trained.as_ref().map(|t| t.init.clone()).unwrap_or_default(),
                objective: cfg.seeq.trained.as_ref().map(|t| t.objective.clone()).unwrap_or_default(),
                steps: cfg.seeq.trained.as_ref().map_or(0, |t| t.steps),
            }),
        })
    }
}

const CRITIC_SERVICE: &str = "seeq.v1.CriticService";

#[tonic::async_trait]
impl CriticService for CriticApi {
    async fn decode_subtask(
        &self,
        request: Request<pb::DecodeSubtaskRequest>,
    ) -> Result<Response<pb::DecodeSubtaskResponse>, Status> {
        let mut timer = RpcTimer::start(CRITIC_SERVICE, "DecodeSubtask", request.metadata());
        let result = self.decode(request, timer.log()).await;
        timer.finish(result)
    }

    async fn score_candidates(
        &self,
        request: Request<pb::ScoreCandidatesRequest>,
    ) -> Result<Response<pb::ScoreCandidatesResponse>, Status> {
        let mut timer = RpcTimer::start(CRITIC_SERVICE, "ScoreCandidates", request.metadata());
        let result = self.score(request, timer.log()).await;
        timer.finish(result)
    }

    async fn get_model_info(
        &self,
        request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::GetModelInfoResponse>, Status> {
        let mut timer = RpcTimer::start(CRITIC_SERVICE, "GetModelInfo", request.metadata());
        let result = self.info(timer.log());
        timer.finish(result)
    }
}
