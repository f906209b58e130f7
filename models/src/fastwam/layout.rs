//! Embodiment conventions of Fast-WAM's released checkpoints: which camera
//! views make the canvas the VAE encodes, how the state is normalized going
//! in and the actions de-normalized coming out (from the training run's
//! `dataset_stats.json`), and LIBERO's gripper channel.
//!
//! - **LIBERO** (`libero_uncond_2cam224`): views `agentview` and `wrist`,
//!   upright, each resized to 224×224, side by side (224×448). LIBERO's
//!   simulator renders its cameras upside down; Fast-WAM's evaluation and
//!   openpi's LIBERO client both turn them 180° before the policy sees them,
//!   so this server takes the views as openpi's client sends them: upright;
//!   8-D state and 7-D actions, min/max normalization; the gripper channel
//!   is mapped `g·2 − 1`, inverted and binarized to ±1, as Fast-WAM's LIBERO
//!   client does.
//! - **RoboTwin** (`robotwin_uncond_3cam_384`): `head` resized to 320×256
//!   (W×H) above `left` and `right` at 160×128 each (a 320×384 canvas);
//!   14-D state and actions, z-score normalization.
//!
//! Pixels become `x·2/255 − 1`; the normalized state is clamped to ±5.

use image::imageops::FilterType;
use image::{imageops, RgbImage};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::{ConfigError, ModelError, ObservationError};
use crate::observation::ImageU8;

/// Which embodiment's conventions a checkpoint was trained with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// LIBERO: two views side by side, 224×448.
    Libero,
    /// RoboTwin: three views in a 320×384 canvas.
    Robotwin,
}

/// One view: its camera name and where it goes on the canvas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct View {
    /// Camera name in observations.
    pub camera: &'static str,
    /// Top-left corner on the canvas, (row, column).
    pub at: (u32, u32),
    /// Size on the canvas, (height, width).
    pub size: (u32, u32),
}

impl Layout {
    /// The views, in canvas order.
    pub fn views(self) -> &'static [View] {
        const LIBERO: [View; 2] = [
            View {
                camera: "agentview",
                at: (0, 0),
                size: (224, 224),
            },
            View {
                camera: "wrist",
                at: (0, 224),
                size: (224, 224),
            },
        ];
        const ROBOTWIN: [View; 3] = [
            View {
                camera: "head",
                at: (0, 0),
                size: (256, 320),
            },
            View {
                camera: "left",
                at: (256, 0),
                size: (128, 160),
            },
            View {
                camera: "right",
                at: (256, 160),
                size: (128, 160),
            },
        ];
        match self {
            Layout::Libero => &LIBERO,
            Layout::Robotwin => &ROBOTWIN,
        }
    }

    /// The layout's name in `config.json` (`libero`, `robotwin`).
    pub fn name(self) -> &'static str {
        match self {
            Layout::Libero => "libero",
            Layout::Robotwin => "robotwin",
        }
    }

    /// Cuts a canvas (e.g. a decoded dream frame) back into its views, each
    /// at its slot's size.
    pub fn split_canvas(self, canvas: &ImageU8) -> Vec<(String, ImageU8)> {
        self.views()
            .iter()
            .map(|v| {
                let (top, left) = (v.at.0 as usize, v.at.1 as usize);
                let (h, w) = (v.size.0 as usize, v.size.1 as usize);
                let image = ImageU8::from_fn(h, w, |r, c| {
                    let at = ((top + r) * canvas.width + left + c) * canvas.channels;
                    match canvas.data.get(at..at + 3) {
                        Some(px) => [px[0], px[1], px[2]],
                        None => [0, 0, 0],
                    }
                });
                (v.camera.to_string(), image)
            })
            .collect()
    }

    /// Canvas (height, width).
    pub fn canvas(self) -> (u32, u32) {
        match self {
            Layout::Libero => (224, 448),
            Layout::Robotwin => (384, 320),
        }
    }

    /// The normalization the layout's checkpoints use.
    pub fn norm_mode(self) -> NormMode {
        match self {
            Layout::Libero => NormMode::MinMax,
            Layout::Robotwin => NormMode::ZScore,
        }
    }

    /// The camera names, for messages.
    pub fn cameras(self) -> Vec<String> {
        self.views().iter().map(|v| v.camera.to_string()).collect()
    }

    /// Composes the canvas from `images` (camera → image) as `[1, 3, H, W]`
    /// float32 in [−1, 1]. Views are resized (bilinear, antialiased) when
    /// their size differs from the canvas slot, and turned 180° first with
    /// `turn_180` (LIBERO's raw renders).
    pub fn canvas_tensor(
        self,
        images: &[(String, ImageU8)],
        turn_180: bool,
    ) -> Result<Tensor, ModelError> {
        let expected = self.cameras();
        for (name, img) in images {
            if !expected.contains(name) {
                return Err(ObservationError::UnknownCamera {
                    camera: name.clone(),
                    expected,
                }
                .into());
            }
            if img.channels != 3 {
                return Err(ObservationError::Channels {
                    camera: name.clone(),
                    channels: img.channels,
                }
                .into());
            }
        }
        let (ch, cw) = self.canvas();
        let mut canvas = RgbImage::new(cw, ch);
        for view in self.views() {
            let matching: Vec<&ImageU8> = images
                .iter()
                .filter(|(n, _)| n == view.camera)
                .map(|(_, i)| i)
                .collect();
            let img = match matching.as_slice() {
                [one] => *one,
                [] => {
                    return Err(ObservationError::MissingCamera {
                        camera: view.camera.into(),
                        expected: self.cameras(),
                    }
                    .into())
                }
                _ => {
                    return Err(ObservationError::DuplicateCamera {
                        camera: view.camera.into(),
                    }
                    .into())
                }
            };
            if img.height == 0 || img.width == 0 {
                return Err(ObservationError::ImageSize {
                    camera: view.camera.into(),
                    height: img.height,
                    width: img.width,
                    expected_height: view.size.0 as usize,
                    expected_width: view.size.1 as usize,
                }
                .into());
            }
            let rgb = RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
                .ok_or_else(|| ObservationError::DataLength {
                    camera: view.camera.into(),
                    len: img.data.len(),
                    height: img.height,
                    width: img.width,
                    channels: 3,
                })?;
            let rgb = if turn_180 {
                imageops::rotate180(&rgb)
            } else {
                rgb
            };
            let (h, w) = view.size;
            let rgb = if rgb.dimensions() == (w, h) {
                rgb
            } else {
                imageops::resize(&rgb, w, h, FilterType::Triangle)
            };
            imageops::replace(
                &mut canvas,
                &rgb,
                i64::from(view.at.1),
                i64::from(view.at.0),
            );
        }
        let t = Tensor::from_slice(canvas.as_raw())
            .view([i64::from(ch), i64::from(cw), 3])
            .permute([2, 0, 1])
            .unsqueeze(0)
            .to_kind(Kind::Float);
        Ok(t * (2.0 / 255.0) - 1.0)
    }
}

/// How state and actions are normalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// To [−1, 1] by the global min and max (LIBERO).
    MinMax,
    /// By the global mean and standard deviation (RoboTwin).
    ZScore,
}

/// Global statistics of one quantity (`dataset_stats.json`'s `global_*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stats {
    /// `global_min`.
    pub min: Vec<f64>,
    /// `global_max`.
    pub max: Vec<f64>,
    /// `global_mean`.
    pub mean: Vec<f64>,
    /// `global_std`.
    pub std: Vec<f64>,
}

impl Stats {
    /// Per-dimension `(scale, offset)` with `normalized = x·scale + offset`.
    fn affine(&self, mode: NormMode) -> Vec<(f64, f64)> {
        match mode {
            NormMode::MinMax => self
                .min
                .iter()
                .zip(&self.max)
                .map(|(&lo, &hi)| {
                    if hi - lo < 1e-4 {
                        (1.0, -lo)
                    } else {
                        let s = 2.0 / (hi - lo);
                        (s, -1.0 - s * lo)
                    }
                })
                .collect(),
            NormMode::ZScore => self
                .mean
                .iter()
                .zip(&self.std)
                .map(|(&m, &sd)| {
                    let s = 1.0 / (sd + 1e-8);
                    (s, -m * s)
                })
                .collect(),
        }
    }

    fn dim(&self) -> usize {
        self.min.len()
    }
}

/// State and action normalization of a checkpoint (`normalization` in its config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Min/max or z-score.
    pub mode: NormMode,
    /// Of the proprio state.
    pub state: Stats,
    /// Of the actions.
    pub action: Stats,
}

impl Normalization {
    /// Reads the `state.default` and `action.default` entries of a
    /// training run's `dataset_stats.json`; an error names the missing key.
    pub fn from_dataset_stats(json: &str, mode: NormMode) -> Result<Self, ConfigError> {
        let v: serde_json::Value = serde_json::from_str(json).map_err(|e| ConfigError::Parse {
            field: "dataset_stats.json".into(),
            reason: e.to_string(),
        })?;
        let stats = |q: &str| -> Result<Stats, ConfigError> {
            let entry = &v[q]["default"];
            let get = |k: &str| -> Result<Vec<f64>, ConfigError> {
                entry[k]
                    .as_array()
                    .and_then(|a| a.iter().map(|x| x.as_f64()).collect::<Option<Vec<f64>>>())
                    .ok_or_else(|| {
                        ConfigError::invalid(
                            format!("dataset_stats.json: {q}.default.{k}"),
                            "missing, or not a list of numbers",
                        )
                    })
            };
            Ok(Stats {
                min: get("global_min")?,
                max: get("global_max")?,
                mean: get("global_mean")?,
                std: get("global_std")?,
            })
        };
        let n = Normalization {
            mode,
            state: stats("state")?,
            action: stats("action")?,
        };
        n.validate_dims(None, None)?;
        Ok(n)
    }

    /// Every list of a quantity has the same length (and, when given, the
    /// model's state / action width).
    pub fn validate_dims(
        &self,
        state_dim: Option<usize>,
        action_dim: Option<usize>,
    ) -> Result<(), ConfigError> {
        for (name, s, want) in [
            ("state", &self.state, state_dim),
            ("action", &self.action, action_dim),
        ] {
            let n = want.unwrap_or(s.dim());
            for (k, v) in [
                ("min", &s.min),
                ("max", &s.max),
                ("mean", &s.mean),
                ("std", &s.std),
            ] {
                if v.len() != n {
                    return Err(ConfigError::invalid(
                        format!("normalization.{name}.{k}"),
                        format!("has {} values, expected {n}", v.len()),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The model's input: the normalized state, clamped to ±5.
    pub fn normalize_state(&self, state: &[f32]) -> Vec<f32> {
        state
            .iter()
            .zip(self.state.affine(self.mode))
            .map(|(&x, (s, o))| (f64::from(x) * s + o).clamp(-5.0, 5.0) as f32)
            .collect()
    }

    /// Actions in robot units from the model's normalized ones (no clamp).
    pub fn denormalize_action(&self, normalized: &[f32]) -> Vec<f32> {
        let affine = self.action.affine(self.mode);
        normalized
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let (s, o) = affine[i % affine.len()];
                ((f64::from(x) - o) / s) as f32
            })
            .collect()
    }
}

impl Normalization {
    /// The inverse of [`Normalization::denormalize_action`] (and, with
    /// `libero`, of [`libero_gripper`]: a gripper command ±1 maps back to
    /// the normalized value that gives it), for the real-time chunking
    /// prefix, which the robot sends in its own units.
    pub fn normalize_action(&self, actions: &[f32], libero: bool) -> Vec<f32> {
        let affine = self.action.affine(self.mode);
        let a = affine.len().max(1);
        actions
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let d = i % a;
                let raw = if libero && d == a - 1 {
                    (1.0 - f64::from(x)) / 2.0
                } else {
                    f64::from(x)
                };
                let (s, o) = affine[d];
                (raw * s + o) as f32
            })
            .collect()
    }
}

/// LIBERO's gripper convention on a de-normalized action row: `g·2 − 1`,
/// inverted, binarized to ±1 (the last channel).
pub fn libero_gripper(row: &mut [f32]) {
    if let Some(g) = row.last_mut() {
        let v = -(*g * 2.0 - 1.0);
        *g = if v > 0.0 {
            1.0
        } else if v < 0.0 {
            -1.0
        } else {
            0.0
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(n: usize) -> Stats {
        Stats {
            min: (0..n).map(|i| -(i as f64) - 1.0).collect(),
            max: (0..n).map(|i| i as f64 + 1.0).collect(),
            mean: vec![0.5; n],
            std: vec![2.0; n],
        }
    }

    #[test]
    fn min_max_round_trips_and_handles_flat_dims() {
        let mut s = stats(3);
        s.max[1] = s.min[1]; // a flat dimension: scale 1, offset −min
        let n = Normalization {
            mode: NormMode::MinMax,
            state: s.clone(),
            action: s,
        };
        let x = [0.0f32, -2.0, 30.0];
        let y = n.normalize_state(&x);
        assert!((y[0] - 0.0).abs() < 1e-6);
        assert!((y[1] - 0.0).abs() < 1e-6); // −2 − (−2)
        assert_eq!(y[2], 5.0); // clamped
        let back = n.denormalize_action(&[0.25, 0.0, 1.0]);
        assert!((back[0] - 0.25).abs() < 1e-6 && (back[2] - 3.0).abs() < 1e-6);
    }

    #[test]
    fn z_score_and_the_gripper() {
        let n = Normalization {
            mode: NormMode::ZScore,
            state: stats(2),
            action: stats(2),
        };
        let y = n.normalize_state(&[4.5, 0.5]);
        assert!((y[0] - 2.0).abs() < 1e-5 && y[1].abs() < 1e-6);
        let mut row = [0.1f32, 0.9];
        libero_gripper(&mut row);
        assert_eq!(row[1], -1.0);
        let mut row = [0.1f32, 0.2];
        libero_gripper(&mut row);
        assert_eq!(row[1], 1.0);
    }

    #[test]
    fn a_stats_file_without_a_key_is_named() {
        let err = Normalization::from_dataset_stats(
            r#"{"state": {"default": {"global_min": [0]}}}"#,
            NormMode::MinMax,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("state.default.global_max"), "{err}");
    }

    #[test]
    fn the_canvas_places_the_views_upright_and_splits_back() {
        let a = ImageU8::from_fn(224, 224, |r, c| {
            if r == 0 && c == 0 {
                [255, 0, 0]
            } else {
                [0, 0, 0]
            }
        });
        let b = ImageU8::from_fn(224, 224, |_, _| [255, 255, 255]);
        let t = Layout::Libero
            .canvas_tensor(
                &[("agentview".into(), a.clone()), ("wrist".into(), b.clone())],
                false,
            )
            .unwrap();
        assert_eq!(t.size(), [1, 3, 224, 448]);
        // The red corner stays at the top left of the left view.
        assert_eq!(f64::try_from(t.get(0).get(0).get(0).get(0)).unwrap(), 1.0);
        assert_eq!(
            f64::try_from(t.get(0).get(0).get(223).get(223)).unwrap(),
            -1.0
        );
        assert_eq!(f64::try_from(t.get(0).get(2).get(5).get(300)).unwrap(), 1.0);
        // Raw LIBERO renders are turned when the config says so: the red
        // corner moves to the bottom right of the left view.
        let turned = Layout::Libero
            .canvas_tensor(
                &[("agentview".into(), a.clone()), ("wrist".into(), b.clone())],
                true,
            )
            .unwrap();
        assert_eq!(
            f64::try_from(turned.get(0).get(0).get(223).get(223)).unwrap(),
            1.0
        );
        assert_eq!(
            f64::try_from(turned.get(0).get(0).get(0).get(0)).unwrap(),
            -1.0
        );
        // A canvas (a decoded dream frame) splits back into the same views.
        let canvas = ImageU8::from_fn(224, 448, |r, c| {
            let (img, c) = if c < 224 { (&a, c) } else { (&b, c - 224) };
            let at = (r * 224 + c) * 3;
            [img.data[at], img.data[at + 1], img.data[at + 2]]
        });
        let views = Layout::Libero.split_canvas(&canvas);
        assert_eq!(views[0], ("agentview".to_string(), a.clone()));
        assert_eq!(views[1], ("wrist".to_string(), b.clone()));
        let empty = ImageU8 {
            height: 0,
            width: 224,
            channels: 3,
            data: Vec::new(),
        };
        let err = Layout::Libero
            .canvas_tensor(
                &[("agentview".into(), b.clone()), ("wrist".into(), empty)],
                false,
            )
            .unwrap_err()
            .to_string();
        assert!(err.contains("wrist") && err.contains("0x224"), "{err}");
        let err = Layout::Libero
            .canvas_tensor(&[("agentview".into(), b.clone())], false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("wrist"), "{err}");
    }
}
