//! The ergonomic request and response types, and their conversion to and from the generated messages.

use crate::proto::v1 as pb;
use crate::ClientError;

/// One camera's image: raw RGB8 pixels, or the bytes of a JPEG/PNG file.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    pub camera: String,
    pub data: ImageData,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ImageData {
    /// Row-major height x width x 3 bytes, RGB.
    Raw { height: u32, width: u32, rgb8: Vec<u8> },
    /// A JPEG or PNG file's bytes, sent as they are.
    Encoded(Vec<u8>),
}

impl CameraImage {
    /// Raw HxWx3 RGB8 pixels; `rgb8.len()` must be `height * width * 3`.
    pub fn raw(camera: impl Into<String>, height: u32, width: u32, rgb8: Vec<u8>) -> Result<Self, ClientError> {
        let camera = camera.into();
        let want = height as usize * width as usize * 3;
        if rgb8.len() != want {
            return Err(ClientError::InvalidInput(format!(
                "images[{camera}]: {} bytes for a {height}x{width}x3 image, which has {want}",
                rgb8.len()
            )));
        }
        Ok(Self { camera, data: ImageData::Raw { height, width, rgb8 } })
    }

    /// A JPEG or PNG file's bytes.
    pub fn encoded(camera: impl Into<String>, bytes: Vec<u8>) -> Self {
        Self { camera: camera.into(), data: ImageData::Encoded(bytes) }
    }

    /// HxWx3 RGB8 pixels, JPEG-encoded here at `quality` (1..=100) to save bandwidth.
    #[cfg(feature = "jpeg")]
    pub fn jpeg(
        camera: impl Into<String>,
        height: u32,
        width: u32,
        rgb8: &[u8],
        quality: u8,
    ) -> Result<Self, ClientError> {
        let camera = camera.into();
        let image = rgb_image(&camera, height, width, rgb8)?;
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100))
            .encode_image(&image)
            .map_err(|e| ClientError::InvalidInput(format!("images[{camera}]: JPEG encoding failed: {e}")))?;
        Ok(Self::encoded(camera, out))
    }

    /// HxWx3 RGB8 pixels, PNG-encoded here (lossless).
    #[cfg(feature = "jpeg")]
    pub fn png(camera: impl Into<String>, height: u32, width: u32, rgb8: &[u8]) -> Result<Self, ClientError> {
        let camera = camera.into();
        let image = rgb_image(&camera, height, width, rgb8)?;
        let mut out = std::io::Cursor::new(Vec::new());
        image
            .write_to(&mut out, image::ImageFormat::Png)
            .map_err(|e| ClientError::InvalidInput(format!("images[{camera}]: PNG encoding failed: {e}")))?;
        Ok(Self::encoded(camera, out.into_inner()))
    }

    pub(crate) fn to_proto(&self) -> pb::Image {
        let data = match &self.data {
            ImageData::Raw { height, width, rgb8 } => {
                pb::image::Data::Raw(pb::RawImage { height: *height, width: *width, rgb8: rgb8.clone() })
            }
            ImageData::Encoded(bytes) => pb::image::Data::Encoded(bytes.clone()),
        };
        pb::Image { camera: self.camera.clone(), data: Some(data) }
    }
}

#[cfg(feature = "jpeg")]
fn rgb_image(camera: &str, height: u32, width: u32, rgb8: &[u8]) -> Result<image::RgbImage, ClientError> {
    image::RgbImage::from_raw(width, height, rgb8.to_vec()).ok_or_else(|| {
        ClientError::InvalidInput(format!(
            "images[{camera}]: {} bytes for a {height}x{width}x3 image, which has {}",
            rgb8.len(),
            height as usize * width as usize * 3
        ))
    })
}

/// What one robot sees now.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    /// The task instruction, e.g. "fold the towel".
    pub task: String,
    /// Embodiment name (selects the normalization statistics). Empty: the critic's only one (an error when
    /// it has several) unless the actions are normalized, which need none.
    pub embodiment: String,
    /// Identifies the robot in the server's logs.
    pub robot_id: String,
    /// Any subset of the model's cameras.
    pub images: Vec<CameraImage>,
}

impl Observation {
    pub fn new(task: impl Into<String>) -> Self {
        Self { task: task.into(), ..Self::default() }
    }

    pub fn embodiment(mut self, embodiment: impl Into<String>) -> Self {
        self.embodiment = embodiment.into();
        self
    }

    pub fn robot_id(mut self, robot_id: impl Into<String>) -> Self {
        self.robot_id = robot_id.into();
        self
    }

    pub fn image(mut self, image: CameraImage) -> Self {
        self.images.push(image);
        self
    }

    pub fn to_proto(&self) -> pb::Observation {
        pb::Observation {
            robot_id: self.robot_id.clone(),
            task: self.task.clone(),
            embodiment: self.embodiment.clone(),
            images: self.images.iter().map(CameraImage::to_proto).collect(),
        }
    }
}

/// N candidate chunks of H steps of D values, row-major [N, H, D].
#[derive(Debug, Clone, PartialEq)]
pub struct Candidates {
    count: usize,
    steps: usize,
    dims: usize,
    values: Vec<f32>,
}

impl Candidates {
    /// From flat row-major values; `values.len()` must be `count * steps * dims`.
    pub fn new(count: usize, steps: usize, dims: usize, values: Vec<f32>) -> Result<Self, ClientError> {
        if values.len() != count * steps * dims {
            return Err(ClientError::InvalidInput(format!(
                "candidates: {} values for [{count}, {steps}, {dims}], which has {}",
                values.len(),
                count * steps * dims
            )));
        }
        Ok(Self { count, steps, dims, values })
    }

    /// From chunks of steps of values (`chunks[n][h][d]`); every chunk and step must have the same length.
    pub fn from_chunks<C, S>(chunks: &[C]) -> Result<Self, ClientError>
    where
        C: AsRef<[S]>,
        S: AsRef<[f32]>,
    {
        let count = chunks.len();
        let steps = chunks.first().map_or(0, |c| c.as_ref().len());
        let dims = chunks.first().and_then(|c| c.as_ref().first()).map_or(0, |s| s.as_ref().len());
        let mut values = Vec::with_capacity(count * steps * dims);
        for (n, chunk) in chunks.iter().enumerate() {
            let chunk = chunk.as_ref();
            if chunk.len() != steps {
                return Err(ClientError::InvalidInput(format!(
                    "candidates[{n}]: {} steps, candidate 0 has {steps}",
                    chunk.len()
                )));
            }
            for (h, step) in chunk.iter().enumerate() {
                let step = step.as_ref();
                if step.len() != dims {
                    return Err(ClientError::InvalidInput(format!(
                        "candidates[{n}][{h}]: {} values, the first step has {dims}",
                        step.len()
                    )));
                }
                values.extend_from_slice(step);
            }
        }
        Ok(Self { count, steps, dims, values })
    }

    /// [N, H, D].
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.count, self.steps, self.dims)
    }

    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// Candidate `n`'s H x D values, row-major.
    pub fn chunk(&self, n: usize) -> &[f32] {
        let len = self.steps * self.dims;
        &self.values[n * len..(n + 1) * len]
    }

    pub fn to_proto(&self) -> pb::ActionCandidates {
        pb::ActionCandidates {
            count: self.count as u32,
            steps: self.steps as u32,
            dims: self.dims as u32,
            values: self.values.clone(),
        }
    }
}

/// The optional parts of a ScoreCandidates call.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScoreOptions {
    /// The active subtask. None: the critic decodes it on the same pass and returns it.
    pub subtask: Option<String>,
    /// Leading steps that are real; None: all.
    pub valid_steps: Option<u32>,
    /// The actions are already quantile-normalized.
    pub normalized: bool,
}

impl ScoreOptions {
    pub fn subtask(mut self, subtask: impl Into<String>) -> Self {
        self.subtask = Some(subtask.into());
        self
    }

    pub fn valid_steps(mut self, steps: u32) -> Self {
        self.valid_steps = Some(steps);
        self
    }

    pub fn normalized(mut self, normalized: bool) -> Self {
        self.normalized = normalized;
        self
    }
}

/// One Q-value per candidate (request order), the best candidate, and the subtask the scores assume.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreResult {
    pub q_values: Vec<f32>,
    pub best_index: usize,
    pub subtask: String,
    pub subtask_decoded: bool,
    pub model_version: String,
}

impl From<pb::ScoreCandidatesResponse> for ScoreResult {
    fn from(r: pb::ScoreCandidatesResponse) -> Self {
        Self {
            q_values: r.q_values,
            best_index: r.best_index as usize,
            subtask: r.subtask,
            subtask_decoded: r.subtask_decoded,
            model_version: r.model_version,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodeResult {
    pub subtask: String,
    pub model_version: String,
}

impl From<pb::DecodeSubtaskResponse> for DecodeResult {
    fn from(r: pb::DecodeSubtaskResponse) -> Self {
        Self { subtask: r.subtask, model_version: r.model_version }
    }
}

/// What the values of one action step mean. Scores of actions in another space are silently wrong: state
/// your policy's space and convert to this one, or refuse, before scoring.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ActionSpace {
    /// "eef_chunk_delta" for SeeQ: end-effector poses as chunk-wise deltas w.r.t. the current state (docs/method.md);
    /// empty from a server too old to say.
    pub kind: String,
    /// One name per value of a step, e.g. "left_x", ..., "right_gripper".
    pub dimension_names: Vec<String>,
}

/// What the server hosts, to shape requests with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelInfo {
    pub model_version: String,
    pub camera_names: Vec<String>,
    pub action_dim: usize,
    pub action_horizon: usize,
    pub max_candidates: usize,
    pub embodiments: Vec<String>,
    pub demo: bool,
    pub image_size: u32,
    pub max_subtask_tokens: usize,
    pub action_space: ActionSpace,
}

impl From<pb::GetModelInfoResponse> for ModelInfo {
    fn from(r: pb::GetModelInfoResponse) -> Self {
        Self {
            model_version: r.model_version,
            camera_names: r.camera_names,
            action_dim: r.action_dim as usize,
            action_horizon: r.action_horizon as usize,
            max_candidates: r.max_candidates as usize,
            embodiments: r.embodiments,
            demo: r.demo,
            image_size: r.image_size,
            max_subtask_tokens: r.max_subtask_tokens as usize,
            action_space: r
                .action_space
                .map(|a| ActionSpace { kind: a.kind, dimension_names: a.dimension_names })
                .unwrap_or_default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_check_their_shape() {
        let c = Candidates::from_chunks(&[vec![vec![1.0, 2.0], vec![3.0, 4.0]], vec![vec![5.0, 6.0], vec![7.0, 8.0]]])
            .unwrap();
        assert_eq!(c.shape(), (2, 2, 2));
        assert_eq!(c.chunk(1), &[5.0, 6.0, 7.0, 8.0]);
        assert_eq!(c.to_proto().values, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        let ragged = Candidates::from_chunks(&[vec![vec![1.0, 2.0]], vec![vec![1.0]]]).unwrap_err();
        assert!(matches!(ragged, ClientError::InvalidInput(m) if m.contains("candidates[1][0]: 1 values")));
        assert!(Candidates::new(2, 3, 14, vec![0.0; 10]).is_err());
        assert!(CameraImage::raw("base_0_rgb", 2, 2, vec![0; 11]).is_err());
    }

    #[cfg(feature = "jpeg")]
    #[test]
    fn jpeg_and_png_produce_files() {
        let rgb: Vec<u8> = (0..8 * 8 * 3).map(|i| (i % 251) as u8).collect();
        let ImageData::Encoded(jpeg) = CameraImage::jpeg("c", 8, 8, &rgb, 90).unwrap().data else { panic!() };
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8]);
        let ImageData::Encoded(png) = CameraImage::png("c", 8, 8, &rgb).unwrap().data else { panic!() };
        assert_eq!(&png[..4], b"\x89PNG");
        assert!(CameraImage::jpeg("c", 8, 8, &rgb[1..], 90).is_err());
    }
}
