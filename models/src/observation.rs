//! Observations: named camera images (uint8 HWC) and the proprio state,
//! validated against the model's observation spec and turned into tensors.
//!
//! Validation happens here, before an observation can join a batch, so a bad
//! input is a typed [`ObservationError`] for its own request and never
//! disturbs the other samples of a step.

use tch::Tensor;

use crate::config::ModelConfig;
use crate::error::ObservationError;
use crate::realtime_chunking::ActionPrefix;

/// A decoded image: `height x width x channels` bytes, row-major HWC.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageU8 {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels (3 for RGB).
    pub channels: usize,
    /// `height * width * channels` bytes.
    pub data: Vec<u8>,
}

impl ImageU8 {
    /// An RGB image filled by `f(row, col) -> [r, g, b]`.
    pub fn from_fn(height: usize, width: usize, f: impl Fn(usize, usize) -> [u8; 3]) -> Self {
        let mut data = Vec::with_capacity(height * width * 3);
        for r in 0..height {
            for c in 0..width {
                data.extend_from_slice(&f(r, c));
            }
        }
        ImageU8 {
            height,
            width,
            channels: 3,
            data,
        }
    }
}

/// One observation o_t as a client sends it.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `(camera name, image)` pairs, in any order.
    pub images: Vec<(String, ImageU8)>,
    /// Proprio state, `observation.state_dim` values, un-normalized.
    pub state: Vec<f32>,
}

impl Observation {
    /// A deterministic synthetic observation of the spec, different for each
    /// `variant`: the input of the benchmarks and of the load generator's
    /// in-process reference.
    pub fn synthetic(spec: &crate::config::ObservationSpec, variant: usize) -> Observation {
        let images = spec
            .cameras
            .iter()
            .map(|cam| {
                let img = ImageU8::from_fn(spec.image_height, spec.image_width, |r, c| {
                    [
                        ((r * 3 + variant) % 256) as u8,
                        ((c * 5 + variant) % 256) as u8,
                        90,
                    ]
                });
                (cam.clone(), img)
            })
            .collect();
        Observation {
            images,
            state: vec![0.1 * variant as f32; spec.state_dim],
        }
    }
}

/// A validated observation: images `[cameras, 3, H, W]` in [-1, 1] (spec
/// order) and the normalized state `[S]`, both f32 on the CPU, and the
/// real-time chunking prefix when the robot sent one.
#[derive(Debug)]
pub struct PreparedObservation {
    pub(crate) images: Tensor,
    pub(crate) state: Tensor,
    pub(crate) prefix: Option<ActionPrefix>,
}

impl PreparedObservation {
    /// A shallow copy (shares storage).
    pub fn shallow_clone(&self) -> Self {
        PreparedObservation {
            images: self.images.shallow_clone(),
            state: self.state.shallow_clone(),
            prefix: self.prefix.clone(),
        }
    }

    /// This observation with the actions the robot will still execute
    /// from its previous chunk, already checked against the model's chunk
    /// shape (`crate::realtime_chunking`).
    pub fn with_prefix(mut self, prefix: Option<ActionPrefix>) -> Self {
        self.prefix = prefix;
        self
    }

    /// The real-time chunking prefix, if any.
    pub fn prefix(&self) -> Option<&ActionPrefix> {
        self.prefix.as_ref()
    }
}

/// The proprio state has `expected` values, all finite; the error names
/// the field (and the first bad index).
pub fn check_state(state: &[f32], expected: usize) -> Result<(), ObservationError> {
    if state.len() != expected {
        return Err(ObservationError::StateLength {
            len: state.len(),
            expected,
        });
    }
    if let Some((index, &value)) = state.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ObservationError::NonFinite { index, value });
    }
    Ok(())
}

/// Checks `obs` against the spec of `cfg` and converts it.
pub fn prepare(
    cfg: &ModelConfig,
    obs: &Observation,
) -> Result<PreparedObservation, ObservationError> {
    let spec = &cfg.observation;
    let expected = || spec.cameras.clone();
    for (i, (name, _)) in obs.images.iter().enumerate() {
        if !spec.cameras.contains(name) {
            return Err(ObservationError::UnknownCamera {
                camera: name.clone(),
                expected: expected(),
            });
        }
        if obs.images[..i].iter().any(|(n, _)| n == name) {
            return Err(ObservationError::DuplicateCamera {
                camera: name.clone(),
            });
        }
    }
    // One host buffer `[cameras, 3, H, W]` in [-1, 1], built in one pass and
    // handed to libtorch once: a dozen small tensor ops per camera cost more
    // than the conversion itself (about 0.5 ms per request on the tiny model).
    let plane = spec.image_height * spec.image_width;
    let mut pixels = vec![0f32; spec.cameras.len() * 3 * plane];
    for (k, cam) in spec.cameras.iter().enumerate() {
        let img = obs
            .images
            .iter()
            .find(|(n, _)| n == cam)
            .map(|(_, img)| img)
            .ok_or_else(|| ObservationError::MissingCamera {
                camera: cam.clone(),
                expected: expected(),
            })?;
        if img.channels != 3 {
            return Err(ObservationError::Channels {
                camera: cam.clone(),
                channels: img.channels,
            });
        }
        if img.data.len() != img.height * img.width * img.channels {
            return Err(ObservationError::DataLength {
                camera: cam.clone(),
                len: img.data.len(),
                height: img.height,
                width: img.width,
                channels: img.channels,
            });
        }
        if img.height != spec.image_height || img.width != spec.image_width {
            return Err(ObservationError::ImageSize {
                camera: cam.clone(),
                height: img.height,
                width: img.width,
                expected_height: spec.image_height,
                expected_width: spec.image_width,
            });
        }
        let planes = &mut pixels[k * 3 * plane..(k + 1) * 3 * plane];
        for (i, rgb) in img.data.chunks_exact(3).enumerate() {
            for (c, &v) in rgb.iter().enumerate() {
                planes[c * plane + i] = v as f32 / 127.5 - 1.0;
            }
        }
    }
    check_state(&obs.state, spec.state_dim)?;
    let n = &cfg.normalization;
    let state: Vec<f32> = obs
        .state
        .iter()
        .zip(n.state_mean.iter().zip(&n.state_std))
        .map(|(x, (m, s))| (x - m) / s)
        .collect();
    Ok(PreparedObservation {
        prefix: None,
        images: Tensor::from_slice(&pixels).view([
            spec.cameras.len() as i64,
            3,
            spec.image_height as i64,
            spec.image_width as i64,
        ]),
        state: Tensor::from_slice(&state),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good(cfg: &ModelConfig) -> Observation {
        let img = ImageU8::from_fn(64, 64, |r, c| [r as u8, c as u8, 7]);
        Observation {
            images: vec![("wrist".into(), img.clone()), ("front".into(), img)],
            state: vec![0.5; cfg.observation.state_dim],
        }
    }

    #[test]
    fn pixels_are_scaled_in_channel_planes_exactly_as_libtorch_would() {
        let cfg = crate::presets::tiny();
        let mut obs = good(&cfg);
        obs.images[0].1 =
            ImageU8::from_fn(64, 64, |r, c| [(r * 4) as u8, 255 - c as u8, (r ^ c) as u8]);
        let p = prepare(&cfg, &obs).unwrap();
        // The reference: the same scaling written as libtorch ops, camera by
        // camera in the config's order (front, then wrist).
        let planes: Vec<Tensor> = cfg
            .observation
            .cameras
            .iter()
            .map(|cam| {
                let img = &obs.images.iter().find(|(n, _)| n == cam).unwrap().1;
                Tensor::from_slice(&img.data)
                    .view([64, 64, 3])
                    .permute([2, 0, 1])
                    .to_kind(tch::Kind::Float)
                    / 127.5
                    - 1.0
            })
            .collect();
        assert!(p.images.equal(&Tensor::stack(&planes, 0)));
    }

    #[test]
    fn accepts_a_good_observation_in_any_camera_order() {
        let cfg = crate::presets::tiny();
        let p = prepare(&cfg, &good(&cfg)).unwrap();
        assert_eq!(p.images.size(), vec![2, 3, 64, 64]);
        let max = f64::try_from(p.images.abs().max()).unwrap();
        assert!(max <= 1.0);
    }

    #[test]
    fn every_bad_field_is_named() {
        let cfg = crate::presets::tiny();
        let mut cases: Vec<(Observation, &str)> = Vec::new();
        let mut o = good(&cfg);
        o.images.pop();
        cases.push((o, "missing camera `front`"));
        let mut o = good(&cfg);
        o.images.push(("side".into(), o.images[0].1.clone()));
        cases.push((o, "unknown camera `side`"));
        let mut o = good(&cfg);
        o.images.push(("front".into(), o.images[0].1.clone()));
        cases.push((o, "camera `front` appears more than once"));
        let mut o = good(&cfg);
        o.images[0].1 = ImageU8::from_fn(32, 64, |_, _| [0, 0, 0]);
        cases.push((o, "observation.images.wrist: image is 32x64"));
        let mut o = good(&cfg);
        o.images[0].1 = ImageU8 {
            height: 64,
            width: 64,
            channels: 4,
            data: vec![0; 64 * 64 * 4],
        };
        cases.push((o, "observation.images.wrist: image has 4 channels"));
        let mut o = good(&cfg);
        o.images[0].1.data.pop();
        cases.push((o, "observation.images.wrist: 12287 bytes"));
        let mut o = good(&cfg);
        o.state.push(1.0);
        cases.push((o, "observation.state: has 9 values, the model expects 8"));
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut o = good(&cfg);
            o.state[3] = bad;
            cases.push((o, "observation.state[3]"));
        }
        for (obs, want) in cases {
            let err = prepare(&cfg, &obs).unwrap_err().to_string();
            assert!(err.contains(want), "expected `{want}` in `{err}`");
        }
    }
}
