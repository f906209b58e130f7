//! Typed errors of the model runtime.
//!
//! Every error that can be caused by input names the offending field, so the
//! serving layer can pass the message straight to the client.

use thiserror::Error;

/// A `config.json` that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The JSON does not parse or does not match the schema.
    #[error("config.json field `{field}`: {reason}")]
    Parse {
        /// Dotted path of the field (`.` for the document itself).
        field: String,
        /// serde's message, with line and column.
        reason: String,
    },
    /// A field parsed but holds an unusable value.
    #[error("config.json field `{field}`: {reason}")]
    Invalid {
        /// Dotted path of the field, e.g. `video_dit.heads`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl ConfigError {
    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ConfigError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// The first of `fields` (under `section`) that is below 1, as a config error.
pub(crate) fn at_least_one(section: &str, fields: &[(&str, i64)]) -> Result<(), ConfigError> {
    match fields.iter().find(|(_, v)| *v < 1) {
        Some((name, _)) => Err(ConfigError::invalid(
            format!("{section}.{name}"),
            "must be at least 1",
        )),
        None => Ok(()),
    }
}

/// A weights file that does not match the architecture in `config.json`.
#[derive(Debug, Error)]
pub enum WeightError {
    /// The model has a parameter that the file lacks.
    #[error("weights: missing tensor `{name}` (the model expects shape {expected:?})")]
    Missing {
        /// Parameter name.
        name: String,
        /// Shape the model expects.
        expected: Vec<i64>,
    },
    /// The file holds a tensor that the model does not have.
    #[error(
        "weights: unexpected tensor `{name}` with shape {shape:?}: the model has no such parameter"
    )]
    Unexpected {
        /// Tensor name in the file.
        name: String,
        /// Its shape.
        shape: Vec<i64>,
    },
    /// Both have the tensor, with different shapes.
    #[error(
        "weights: tensor `{name}` has shape {found:?} in the file, the model expects {expected:?}"
    )]
    Shape {
        /// Parameter name.
        name: String,
        /// Shape the model expects.
        expected: Vec<i64>,
        /// Shape found in the file.
        found: Vec<i64>,
    },
    /// A tensor is stored with a dtype the loader does not accept.
    #[error("weights: tensor `{name}` is stored as {dtype}; expected F32, BF16 or F16")]
    Dtype {
        /// Tensor name.
        name: String,
        /// The stored dtype.
        dtype: String,
    },
    /// Every problem found in one checkpoint, each naming its tensor.
    #[error("{file}: {} problem(s) with the checkpoint:\n{}", problems.len(), problems.iter().map(|p| format!("  - {p}")).collect::<Vec<_>>().join("\n"))]
    Checkpoint {
        /// The file (or source) the tensors came from.
        file: String,
        /// Missing, unexpected, wrong-shaped or wrong-dtype tensors.
        problems: Vec<WeightError>,
    },
    /// The bytes are not a safetensors file.
    #[error("weights: not a valid safetensors file: {0}")]
    Format(String),
}

/// An observation that does not match the model's observation spec.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ObservationError {
    /// A camera of the spec is absent.
    #[error("observation.images: missing camera `{camera}` (the model expects {expected:?})")]
    MissingCamera {
        /// The absent camera.
        camera: String,
        /// The cameras the model expects.
        expected: Vec<String>,
    },
    /// A camera that the spec does not name.
    #[error("observation.images: unknown camera `{camera}` (the model expects {expected:?})")]
    UnknownCamera {
        /// The unexpected camera.
        camera: String,
        /// The cameras the model expects.
        expected: Vec<String>,
    },
    /// The same camera twice.
    #[error("observation.images: camera `{camera}` appears more than once")]
    DuplicateCamera {
        /// The repeated camera.
        camera: String,
    },
    /// Wrong resolution.
    #[error(
        "observation.images.{camera}: image is {height}x{width} (HxW), the model expects {expected_height}x{expected_width}"
    )]
    ImageSize {
        /// Camera name.
        camera: String,
        /// Received height.
        height: usize,
        /// Received width.
        width: usize,
        /// Expected height.
        expected_height: usize,
        /// Expected width.
        expected_width: usize,
    },
    /// Not three channels.
    #[error(
        "observation.images.{camera}: image has {channels} channels, the model expects 3 (RGB)"
    )]
    Channels {
        /// Camera name.
        camera: String,
        /// Received channel count.
        channels: usize,
    },
    /// Pixel buffer length does not match the declared shape.
    #[error("observation.images.{camera}: {len} bytes do not match the shape {height}x{width}x{channels} (HWC)")]
    DataLength {
        /// Camera name.
        camera: String,
        /// Buffer length.
        len: usize,
        /// Declared height.
        height: usize,
        /// Declared width.
        width: usize,
        /// Declared channels.
        channels: usize,
    },
    /// An image that cannot be used for another reason (its aspect ratio).
    #[error("observation.images.{camera}: {reason}")]
    Image {
        /// Camera name.
        camera: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Wrong proprio length.
    #[error("observation.state: has {len} values, the model expects {expected}")]
    StateLength {
        /// Received length.
        len: usize,
        /// Expected length (`observation.state_dim`).
        expected: usize,
    },
    /// NaN or infinity.
    #[error("observation.state[{index}]: value {value} is not finite")]
    NonFinite {
        /// Index of the bad value.
        index: usize,
        /// The value.
        value: f32,
    },
}

/// A text input (task instruction) that cannot be used.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TextError {
    /// Empty after tokenization.
    #[error("{field}: must not be empty")]
    Empty {
        /// Field name, e.g. `task`.
        field: String,
    },
    /// More tokens than the text encoder accepts.
    #[error("{field}: has {tokens} tokens, the model accepts at most {max}")]
    TooLong {
        /// Field name.
        field: String,
        /// Token count.
        tokens: usize,
        /// The limit (`text_encoder.max_len - 1`).
        max: usize,
    },
    /// The tokenizer itself failed.
    #[error("{field}: tokenizer failed: {reason}")]
    Tokenizer {
        /// Field name.
        field: String,
        /// The tokenizer's message.
        reason: String,
    },
}

/// Any error of the model runtime.
#[derive(Debug, Error)]
pub enum ModelError {
    /// Bad `config.json`.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Weights do not match the config.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// Bad observation.
    #[error(transparent)]
    Observation(#[from] ObservationError),
    /// Bad text input.
    #[error(transparent)]
    Text(#[from] TextError),
    /// `tokenizer.json` could not be loaded or does not fit the config.
    #[error("tokenizer.json: {0}")]
    Tokenizer(String),
    /// A file of the model directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A step request that the runtime cannot serve (e.g. an episode from another model).
    #[error("{0}")]
    InvalidRequest(String),
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// libtorch raised inside an infallible call; the step was abandoned.
    #[error("internal error in the model runtime: {0}")]
    Internal(String),
}

impl ModelError {
    pub(crate) fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
}
