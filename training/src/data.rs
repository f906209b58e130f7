//! Training data: expert demonstrations of `adawam-world`, labelled by the
//! annotation pipeline of `adawam-annotation` (never by the world's ground
//! truth), rendered at the model's resolution, and the samplers that turn
//! them into stage-1 and stage-2 batches.
//!
//! A sample is one chunk boundary t of one demonstration:
//!
//! * o_t, the T-1 frames before it every `stride` steps (the latent history
//!   as a client that executes `stride` actions per chunk builds it), and the
//!   K frames after it every `stride` steps (the foresight target);
//! * the proprio state and the next `chunk_len` expert actions (padded past
//!   the end with "stay, keep the gripper as it is");
//! * the annotated subtask at t, the `<TR>` label (the subtask in force is
//!   stale) and the `<VR>` label (a fine-manipulation frame among the next
//!   `stride`).

use std::collections::HashMap;

use adawam_annotation::{annotate, Demonstration, FrameLabel, RenderVerifier, Settings};
use adawam_models::config::Normalization;
use adawam_models::tokenizer::TextTokenizer;
use adawam_models::training::{Stage1Batch, Stage2Batch, TokenBatch};
use adawam_models::{ImageU8, ModelConfig, Observation};
use adawam_world::expert::{demonstrate, Noise};
use adawam_world::render::{render, View};
use adawam_world::task::Split;
use adawam_world::World;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Tensor};

use crate::config::DataConfig;
use crate::TrainError;

/// First world seed of the validation demonstrations.
pub const VALIDATION_SEED: u64 = 1_000_000;

/// One rendered, annotated demonstration.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The task instruction.
    pub task: String,
    /// The instruction of every subtask, then "done".
    pub subtask_texts: Vec<String>,
    /// Each frame's pixels: every camera's HWC RGB, in the model's camera order.
    pub frames: Vec<Vec<u8>>,
    /// Proprio state of each frame.
    pub states: Vec<Vec<f32>>,
    /// The expert's action at each frame but the last.
    pub actions: Vec<[f32; 7]>,
    /// The annotation pipeline's labels of each frame (for a DAgger
    /// sample, the expert's subtask; see [`crate::dagger`]).
    pub labels: Vec<FrameLabel>,
    /// Where each time step's pixels are in `frames`, when not every step
    /// is stored (a DAgger sample stores only the frames a sample reads);
    /// `None`: frame t is `frames[t]`.
    pub frame_of: Option<Vec<usize>>,
    /// The time steps that are samples: every step of a demonstration, the
    /// one chunk boundary of a DAgger sample.
    pub positions: std::ops::Range<usize>,
    /// For a real-time chunking sample ([`crate::dagger`]), how many of the
    /// chunk's first actions are the prefix the robot executed (given to the
    /// ActionDiT, not learned); 0 for every other sample.
    pub given: usize,
}

impl Episode {
    /// Frames that have an action.
    pub fn steps(&self) -> usize {
        self.actions.len()
    }

    /// The pixels of time step `t` (the last frame past the end).
    pub fn frame(&self, t: usize) -> &[u8] {
        let i = match &self.frame_of {
            Some(map) => map[t.min(map.len() - 1)],
            None => t,
        };
        &self.frames[i.min(self.frames.len() - 1)]
    }
}

/// Both cameras of `scene` at the model's resolution, HWC RGB each, in the
/// model's camera order: one frame as [`Episode::frames`] stores it.
pub fn render_frame(scene: &adawam_world::scene::Scene, model: &ModelConfig) -> Vec<u8> {
    let size = model.observation.image_height;
    let mut px = Vec::new();
    for cam in &model.observation.cameras {
        let view = if cam == "wrist" {
            View::wrist(scene)
        } else {
            View::front()
        };
        px.extend(render(scene, view, size));
    }
    px
}

/// The observation a client sends for one frame: the cameras of `px` (as
/// [`render_frame`] lays them out) and the proprio `state`.
pub fn observation(px: &[u8], state: Vec<f32>, model: &ModelConfig) -> Observation {
    let size = model.observation.image_height;
    let n = size * size * 3;
    let images = model
        .observation
        .cameras
        .iter()
        .enumerate()
        .map(|(c, cam)| {
            (
                cam.clone(),
                ImageU8 {
                    height: size,
                    width: size,
                    channels: 3,
                    data: px[c * n..(c + 1) * n].to_vec(),
                },
            )
        })
        .collect();
    Observation { images, state }
}

/// Runs the expert on world `seed` of `split`, annotates and renders it.
pub fn episode(seed: u64, split: Split, data: &DataConfig, model: &ModelConfig) -> Episode {
    let world = World::new(seed, split);
    let noise = Noise {
        aim: data.noise_aim,
        jitter: data.noise_jitter,
    };
    let demo = demonstrate(world.clone(), noise);
    let size = model.observation.image_height;
    let d = Demonstration::from_demo(&demo);
    let labels = annotate(
        &d,
        &RenderVerifier { size },
        &Settings {
            render_size: size,
            ..Settings::default()
        },
    );
    let frames = d.scenes.iter().map(|s| render_frame(s, model)).collect();
    Episode {
        task: world.instruction(),
        subtask_texts: (0..=world.subtasks.len())
            .map(|i| world.subtask_text(i))
            .collect(),
        frames,
        states: d.states,
        actions: demo.frames.iter().map(|f| f.action).collect(),
        labels,
        frame_of: None,
        positions: 0..demo.frames.len(),
        given: 0,
    }
}

/// One frame's cameras (HWC RGB each) as the encoder reads them, CHW in
/// [-1, 1] (`x / 127.5 − 1`), appended to `out`.
fn pixels(px: &[u8], cams: usize, size: usize, out: &mut Vec<f32>) {
    let hw = size * size;
    for c in 0..cams {
        let img = &px[c * hw * 3..(c + 1) * hw * 3];
        for ch in 0..3 {
            out.extend((0..hw).map(|i| f32::from(img[i * 3 + ch]) / 127.5 - 1.0));
        }
    }
}

/// Every frame of `eps` as the encoder reads it: `[F, cams, 3, H, W]`,
/// `x / 127.5 − 1`, cameras in the model's order.
pub fn frame_images(eps: &[Episode], model: &ModelConfig) -> Tensor {
    let size = model.observation.image_height;
    let cams = model.observation.cameras.len();
    let mut out = Vec::new();
    let mut frames = 0i64;
    for px in eps.iter().flat_map(|e| &e.frames) {
        pixels(px, cams, size, &mut out);
        frames += 1;
    }
    Tensor::from_slice(&out).view([frames, cams as i64, 3, size as i64, size as i64])
}

/// Episodes of the seeds `seeds` of `split`.
pub fn episodes(
    seeds: std::ops::Range<u64>,
    split: Split,
    data: &DataConfig,
    model: &ModelConfig,
) -> Vec<Episode> {
    seeds.map(|s| episode(s, split, data, model)).collect()
}

/// Per-dimension mean and std of the states and actions of `eps` (a std
/// below 1e-4, as for the unused rotation dimensions, becomes 1).
pub fn normalization(eps: &[Episode]) -> Normalization {
    fn stats<'a>(rows: impl Iterator<Item = &'a [f32]>, dim: usize) -> (Vec<f32>, Vec<f32>) {
        let (mut s, mut s2, mut n) = (vec![0f64; dim], vec![0f64; dim], 0f64);
        for r in rows {
            for (i, &v) in r.iter().enumerate().take(dim) {
                s[i] += f64::from(v);
                s2[i] += f64::from(v) * f64::from(v);
            }
            n += 1.0;
        }
        let n = n.max(1.0);
        let mean: Vec<f32> = s.iter().map(|v| (v / n) as f32).collect();
        let std = s2
            .iter()
            .zip(&s)
            .map(|(q, m)| {
                let var = (q / n - (m / n).powi(2)).max(0.0);
                let sd = var.sqrt() as f32;
                if sd < 1e-4 {
                    1.0
                } else {
                    sd
                }
            })
            .collect();
        (mean, std)
    }
    let sdim = eps.first().map(|e| e.states[0].len()).unwrap_or(0);
    let (state_mean, state_std) = stats(
        eps.iter()
            .flat_map(|e| e.states.iter().map(|s| s.as_slice())),
        sdim,
    );
    let (action_mean, action_std) = stats(
        eps.iter()
            .flat_map(|e| e.actions.iter().map(|a| a.as_slice())),
        7,
    );
    Normalization {
        state_mean,
        state_std,
        action_mean,
        action_std,
    }
}

/// The `<VR>` label of the chunk boundary at frame `t`: whether any of the
/// `window` frames from `t` on (`data.visual_window`, or the stride) is
/// annotated as fine manipulation.
pub fn visual_label(labels: &[FrameLabel], t: usize, window: usize) -> bool {
    labels[t..(t + window).min(labels.len())]
        .iter()
        .any(|l| l.visual)
}

/// Turns episodes into batches for one model configuration.
pub struct Sampler<'a> {
    eps: &'a [Episode],
    data: DataConfig,
    norm: Normalization,
    tokenizer: &'a TextTokenizer,
    cams: usize,
    size: usize,
    history: usize,
    future: usize,
    horizon: usize,
    action_dim: usize,
    stage1: Vec<(usize, usize)>,
    stage2: Vec<(usize, usize)>,
    tokens: HashMap<String, (Vec<i64>, Vec<bool>)>,
    rename_objects: f64,
    action_prefix: Option<(usize, f64)>,
    rng: ChaCha8Rng,
}

impl std::fmt::Debug for Sampler<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sampler")
            .field("episodes", &self.eps.len())
            .field("stage1_samples", &self.stage1.len())
            .field("stage2_samples", &self.stage2.len())
            .finish()
    }
}

impl<'a> Sampler<'a> {
    /// A sampler over `eps`, drawing with `seed`.
    pub fn new(
        eps: &'a [Episode],
        data: &DataConfig,
        stage2_window: usize,
        norm: &Normalization,
        tokenizer: &'a TextTokenizer,
        model: &ModelConfig,
        seed: u64,
    ) -> Result<Self, TrainError> {
        if model.action.action_dim != 7 {
            return Err(TrainError::Config(format!(
                "action.action_dim is {}; the world's actions have 7",
                model.action.action_dim
            )));
        }
        let mut stage1 = Vec::new();
        let mut stage2 = Vec::new();
        for (e, ep) in eps.iter().enumerate() {
            for t in ep.positions.clone() {
                stage1.push((e, t));
                let lo = (t + 1).saturating_sub(stage2_window.max(1));
                if ep.labels[lo..=t].iter().any(|l| l.text) {
                    stage2.push((e, t));
                }
            }
        }
        if stage1.is_empty() {
            return Err(TrainError::Config(
                "data: the demonstrations have no steps".into(),
            ));
        }
        Ok(Sampler {
            eps,
            data: data.clone(),
            norm: norm.clone(),
            tokenizer,
            cams: model.observation.cameras.len(),
            size: model.observation.image_height,
            history: model.video_dit.history_frames,
            future: model.video_dit.future_frames,
            horizon: model.action.chunk_len,
            action_dim: model.action.action_dim,
            stage1,
            stage2,
            tokens: HashMap::new(),
            rename_objects: 0.0,
            action_prefix: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Renames the objects of each stage-2 sample with probability `p`
    /// (`stage2.rename_objects`, [`crate::rename`]); a new sampler renames
    /// none, as validation must not.
    pub fn with_renamed_objects(mut self, p: f64) -> Self {
        self.rename_objects = p;
        self
    }

    /// Gives each stage-1 sample's first `d` actions to the ActionDiT
    /// (training-time action conditioning) with probability `p`, `d`
    /// uniform in `1..=max_delay`; a sample that carries its own prefix
    /// ([`Episode::given`]) always gives it. A new sampler gives none but
    /// those.
    pub fn with_action_prefix(mut self, max_delay: usize, p: f64) -> Self {
        self.action_prefix = (max_delay > 0).then_some((max_delay, p));
        self
    }

    /// Restarts the sampler's random draws from `seed` (validation uses
    /// the same draws every time).
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Stage-1 sample positions.
    pub fn stage1_len(&self) -> usize {
        self.stage1.len()
    }

    /// Stage-2 sample positions (frames of transition segments).
    pub fn stage2_len(&self) -> usize {
        self.stage2.len()
    }

    fn text(&mut self, s: &str) -> Result<(Vec<i64>, Vec<bool>), TrainError> {
        if let Some(t) = self.tokens.get(s) {
            return Ok(t.clone());
        }
        let ids = self
            .tokenizer
            .encode("text", s)
            .map_err(|e| TrainError::Data(e.to_string()))?;
        let p = self.tokenizer.padded(&ids);
        self.tokens.insert(s.to_string(), p.clone());
        Ok(p)
    }

    fn token_batch(&mut self, texts: &[String]) -> Result<TokenBatch, TrainError> {
        let mut ids = Vec::new();
        let mut mask = Vec::new();
        let mut len = 0;
        for t in texts {
            let (i, m) = self.text(t)?;
            len = i.len();
            ids.extend(i);
            mask.extend(m);
        }
        let b = texts.len() as i64;
        Ok(TokenBatch {
            ids: Tensor::from_slice(&ids).view([b, len as i64]),
            mask: Tensor::from_slice(&mask).view([b, len as i64]),
        })
    }

    /// Pixels of frame `t` of `ep` as CHW floats in [-1, 1], appended to `out`.
    fn push_frame(&self, ep: &Episode, t: usize, out: &mut Vec<f32>) {
        pixels(ep.frame(t), self.cams, self.size, out);
    }

    fn images(&self, v: Vec<f32>, lead: &[i64]) -> Tensor {
        let mut shape = lead.to_vec();
        shape.extend([self.cams as i64, 3, self.size as i64, self.size as i64]);
        Tensor::from_slice(&v).view(shape.as_slice())
    }

    /// The history part of a sample: past frames, validity, current frame.
    fn history(
        &self,
        ep: &Episode,
        t: usize,
        past: &mut Vec<f32>,
        mask: &mut Vec<bool>,
        now: &mut Vec<f32>,
    ) {
        let s = self.data.stride;
        for j in (1..self.history).rev() {
            let back = j * s;
            mask.push(t >= back);
            self.push_frame(ep, t.saturating_sub(back), past);
        }
        mask.push(true);
        self.push_frame(ep, t, now);
    }

    /// A random stage-1 batch of `b` samples.
    pub fn stage1_batch(&mut self, b: usize) -> Result<Stage1Batch, TrainError> {
        let picks: Vec<(usize, usize)> = (0..b)
            .map(|_| self.stage1[self.rng.random_range(0..self.stage1.len())])
            .collect();
        self.stage1_of(&picks)
    }

    /// The stage-1 batch of the given `(episode, frame)` positions.
    pub fn stage1_of(&mut self, picks: &[(usize, usize)]) -> Result<Stage1Batch, TrainError> {
        let b = picks.len();
        let s = self.data.stride;
        let (mut now, mut past, mut future, mut hmask) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut state, mut actions) = (Vec::new(), Vec::new());
        let (mut tasks, mut in_force, mut subtasks) = (Vec::new(), Vec::new(), Vec::new());
        let (mut tr, mut vr, mut fs) = (Vec::new(), Vec::new(), Vec::new());
        let mut given = Vec::with_capacity(b);
        let eps = self.eps;
        for &(e, t) in picks {
            let ep = &eps[e];
            given.push(match self.action_prefix {
                _ if ep.given > 0 => ep.given as i64,
                Some((max, p)) if self.rng.random_bool(p) => self.rng.random_range(1..=max) as i64,
                _ => 0,
            });
            self.history(ep, t, &mut past, &mut hmask, &mut now);
            for k in 1..=self.future {
                self.push_frame(ep, t + k * s, &mut future);
            }
            state.extend(
                ep.states[t]
                    .iter()
                    .zip(self.norm.state_mean.iter().zip(&self.norm.state_std))
                    .map(|(v, (m, sd))| (v - m) / sd),
            );
            let last_grip = ep.actions[ep.steps() - 1][6];
            for h in 0..self.horizon {
                let a = ep
                    .actions
                    .get(t + h)
                    .copied()
                    .unwrap_or([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, last_grip]);
                actions.extend(
                    a.iter()
                        .zip(self.norm.action_mean.iter().zip(&self.norm.action_std))
                        .map(|(v, (m, sd))| (v - m) / sd),
                );
            }
            let label = &ep.labels[t];
            let current = label.subtask_text.clone();
            // The subtask in force before this chunk: stale (the previous one,
            // or the task itself before the first) at episode start, within
            // `stride` frames of an annotated transition, or at random.
            let lo = (t + 1).saturating_sub(s);
            let fresh_transition = ep.labels[lo..=t].iter().any(|l| l.text);
            let stale =
                t == 0 || fresh_transition || self.rng.random_bool(self.data.p_stale_subtask);
            let previous = match label.subtask {
                0 => ep.task.clone(),
                i => ep.subtask_texts[i - 1].clone(),
            };
            in_force.push(if stale { previous } else { current.clone() });
            tr.push(if stale { 1.0f32 } else { 0.0 });
            subtasks.push(if self.rng.random_bool(self.data.p_task_as_subtask) {
                ep.task.clone()
            } else {
                current
            });
            tasks.push(ep.task.clone());
            let window = self.data.visual_window.unwrap_or(s);
            vr.push(if visual_label(&ep.labels, t, window) {
                1.0f32
            } else {
                0.0
            });
            fs.push(self.rng.random_bool(self.data.p_foresight));
        }
        let bi = b as i64;
        let past_n = (self.history - 1) as i64;
        Ok(Stage1Batch {
            images: self.images(now, &[bi]),
            past_images: self.images(past, &[bi, past_n]),
            history_mask: Tensor::from_slice(&hmask).view([bi, self.history as i64]),
            future_images: self.images(future, &[bi, self.future as i64]),
            state: Tensor::from_slice(&state).view([bi, -1]),
            actions: Tensor::from_slice(&actions).view([
                bi,
                self.horizon as i64,
                self.action_dim as i64,
            ]),
            task: self.token_batch(&tasks)?,
            subtask_in_force: self.token_batch(&in_force)?,
            subtask: self.token_batch(&subtasks)?,
            text_label: Tensor::from_slice(&tr),
            visual_label: Tensor::from_slice(&vr),
            with_foresight: Tensor::from_slice(&fs).to_kind(Kind::Bool),
            given: Tensor::from_slice(&given),
        })
    }

    /// A random stage-2 batch of `b` samples from transition segments.
    pub fn stage2_batch(&mut self, b: usize) -> Result<Stage2Batch, TrainError> {
        if self.stage2.is_empty() {
            return Err(TrainError::Data(
                "no frame lies in a transition segment".into(),
            ));
        }
        let picks: Vec<(usize, usize)> = (0..b)
            .map(|_| self.stage2[self.rng.random_range(0..self.stage2.len())])
            .collect();
        self.stage2_of(&picks)
    }

    /// The stage-2 batch of the given positions (their target texts:
    /// [`Sampler::subtask_texts`]).
    pub fn stage2_of(&mut self, picks: &[(usize, usize)]) -> Result<Stage2Batch, TrainError> {
        let (mut now, mut past, mut hmask, mut tasks) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut targets = Vec::new();
        let eps = self.eps;
        for &(e, t) in picks {
            let ep = &eps[e];
            self.history(ep, t, &mut past, &mut hmask, &mut now);
            let target = &ep.labels[t].subtask_text;
            let (task, target) =
                if self.rename_objects > 0.0 && self.rng.random_bool(self.rename_objects) {
                    crate::rename::rename_objects(&ep.task, target, &mut self.rng)
                } else {
                    (ep.task.clone(), target.clone())
                };
            tasks.push(task);
            targets.push(
                self.tokenizer
                    .encode("subtask", &target)
                    .map_err(|e| TrainError::Data(e.to_string()))?,
            );
        }
        let b = picks.len() as i64;
        let s = targets.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let target_len: Vec<i64> = targets.iter().map(|t| t.len() as i64).collect();
        let pad = self.tokenizer.pad;
        let ids: Vec<i64> = targets
            .iter()
            .flat_map(|t| t.iter().copied().chain(std::iter::repeat(pad)).take(s))
            .collect();
        Ok(Stage2Batch {
            images: self.images(now, &[b]),
            past_images: self.images(past, &[b, (self.history - 1) as i64]),
            history_mask: Tensor::from_slice(&hmask).view([b, self.history as i64]),
            task: self.token_batch(&tasks)?,
            target_ids: Tensor::from_slice(&ids).view([b, s as i64]),
            target_len,
        })
    }

    /// The annotated subtask texts of the given positions.
    pub fn subtask_texts(&self, picks: &[(usize, usize)]) -> Vec<String> {
        picks
            .iter()
            .map(|&(e, t)| self.eps[e].labels[t].subtask_text.clone())
            .collect()
    }

    /// `n` fixed stage-1 positions (evenly spread), for validation.
    pub fn fixed_stage1(&self, n: usize) -> Vec<(usize, usize)> {
        spread(&self.stage1, n)
    }

    /// `n` fixed stage-2 positions, for validation.
    pub fn fixed_stage2(&self, n: usize) -> Vec<(usize, usize)> {
        spread(&self.stage2, n)
    }
}

fn spread(v: &[(usize, usize)], n: usize) -> Vec<(usize, usize)> {
    if v.is_empty() {
        return Vec::new();
    }
    let n = n.min(v.len()).max(1);
    (0..n).map(|i| v[i * v.len() / n]).collect()
}

/// The word-level tokenizer of the default vocabulary: for unit tests.
#[cfg(test)]
pub(crate) fn test_tokenizer(cfg: &ModelConfig) -> TextTokenizer {
    use adawam_models::tokenizer::{word_level_json, DEFAULT_WORDS};
    TextTokenizer::from_json(word_level_json(DEFAULT_WORDS).as_bytes(), cfg)
        .expect("the default vocabulary builds a tokenizer")
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_models::presets;

    fn data() -> DataConfig {
        crate::config::tiny().data
    }

    #[test]
    fn samples_follow_the_annotation_and_the_stride() {
        let cfg = presets::tiny();
        let eps = episodes(0..3, Split::Seen, &data(), &cfg);
        let norm = normalization(&eps);
        assert!(norm.action_std.iter().all(|s| *s > 0.0));
        // The unused rotation dimensions are constant: std 1, not 0.
        assert_eq!(norm.action_std[3], 1.0);
        let tok = test_tokenizer(&cfg);
        let mut s = Sampler::new(&eps, &data(), 8, &norm, &tok, &cfg, 1).unwrap();
        let b = s.stage1_of(&[(0, 0), (0, 9)]).unwrap();
        assert_eq!(b.images.size(), [2, 2, 3, 64, 64]);
        assert_eq!(b.past_images.size(), [2, 1, 2, 3, 64, 64]);
        assert_eq!(b.future_images.size(), [2, 2, 2, 3, 64, 64]);
        assert_eq!(b.actions.size(), [2, 16, 7]);
        // Frame 0 has no history; frame 9 has frame 1.
        assert_eq!(
            Vec::<bool>::try_from(b.history_mask.reshape([-1])).unwrap(),
            [false, true, true, true]
        );
        // Frame 0 always asks for text reasoning: the task is in force.
        assert_eq!(f64::try_from(b.text_label.get(0)).unwrap(), 1.0);
        // The future of frame 9 is frame 17, rendered.
        let mut f17 = Vec::new();
        s.push_frame(&eps[0], 17, &mut f17);
        let got = Vec::<f32>::try_from(b.future_images.get(1).get(0).reshape([-1])).unwrap();
        assert_eq!(got, f17);
        // Stage 2 draws only from transition segments, and its targets are
        // the annotated subtasks.
        assert!(s.stage2_len() > 0 && s.stage2_len() < s.stage1_len());
        let picks = s.fixed_stage2(4);
        let b2 = s.stage2_of(&picks).unwrap();
        let texts = s.subtask_texts(&picks);
        for (i, t) in texts.iter().enumerate() {
            let want = tok.encode("t", t).unwrap();
            assert_eq!(b2.target_len[i] as usize, want.len());
        }
    }

    #[test]
    fn the_visual_label_reads_the_window_of_frames_from_the_boundary() {
        let cfg = presets::tiny();
        let eps = episodes(0..2, Split::Seen, &data(), &cfg);
        let norm = normalization(&eps);
        let tok = test_tokenizer(&cfg);
        let picks: Vec<(usize, usize)> = (0..2)
            .flat_map(|e| (0..eps[e].steps()).map(move |t| (e, t)))
            .collect();
        let label = |window: Option<usize>| {
            let d = DataConfig {
                visual_window: window,
                ..data()
            };
            let mut s = Sampler::new(&eps, &d, 8, &norm, &tok, &cfg, 1).unwrap();
            Vec::<f32>::try_from(s.stage1_of(&picks).unwrap().visual_label).unwrap()
        };
        let fine = |e: usize, t: usize, w: usize| {
            let l = &eps[e].labels;
            l[t..(t + w).min(l.len())].iter().any(|x| x.visual)
        };
        let (default, one, four) = (label(None), label(Some(1)), label(Some(4)));
        for (i, &(e, t)) in picks.iter().enumerate() {
            assert_eq!(default[i] == 1.0, fine(e, t, data().stride), "{e} {t}");
            assert_eq!(one[i] == 1.0, eps[e].labels[t].visual, "{e} {t}");
            assert_eq!(four[i] == 1.0, fine(e, t, 4), "{e} {t}");
        }
        // A shorter window labels fewer chunks, and some.
        let n = |v: &[f32]| v.iter().filter(|x| **x == 1.0).count();
        assert!(0 < n(&one) && n(&one) < n(&four) && n(&four) < n(&default));
    }

    #[test]
    fn renamed_stage2_samples_name_in_the_target_only_what_the_task_names() {
        let cfg = presets::tiny();
        let eps = episodes(0..3, Split::Seen, &data(), &cfg);
        let norm = normalization(&eps);
        let tok = test_tokenizer(&cfg);
        let words = |ids: &[i64]| -> Vec<String> {
            tok.decode(ids).split(' ').map(str::to_string).collect()
        };
        let colours = |w: &[String]| -> Vec<String> {
            w.iter()
                .filter(|x| crate::rename::COLOURS.contains(&x.as_str()))
                .cloned()
                .collect()
        };
        let plain = Sampler::new(&eps, &data(), 8, &norm, &tok, &cfg, 1).unwrap();
        let mut s = plain.with_renamed_objects(1.0);
        let picks = s.fixed_stage2(24);
        let b = s.stage2_of(&picks).unwrap();
        let task_ids = Vec::<i64>::try_from(b.task.ids.reshape([-1])).unwrap();
        let target_ids = Vec::<i64>::try_from(b.target_ids.reshape([-1])).unwrap();
        let (l, n) = (
            b.task.ids.size()[1] as usize,
            b.target_ids.size()[1] as usize,
        );
        let mut renamed = 0;
        for (i, (&(e, t), want)) in picks.iter().zip(s.subtask_texts(&picks)).enumerate() {
            let task = words(&task_ids[i * l..(i + 1) * l]);
            let target = words(&target_ids[i * n..i * n + b.target_len[i] as usize]);
            // Same sentence shapes as the annotated texts.
            assert_eq!(
                task.len(),
                tok.decode(&tok.encode("t", &eps[e].task).unwrap())
                    .split(' ')
                    .count()
            );
            assert_eq!(
                target.len(),
                want.split(' ').count(),
                "{t}: {target:?} for {want}"
            );
            // Every colour of the target stands in the task, followed there
            // by the shape the target gives it.
            for (j, c) in target.iter().enumerate() {
                if colours(std::slice::from_ref(c)).is_empty() {
                    continue;
                }
                let k = task
                    .iter()
                    .position(|x| x == c)
                    .expect("the colour is in the task");
                assert_eq!(task[k + 1], target[j + 1], "{task:?} -> {target:?}");
            }
            renamed += usize::from(
                colours(&task) != colours(&words(&tok.encode("t", &eps[e].task).unwrap())),
            );
        }
        assert!(renamed > 12, "{renamed} of {} renamed", picks.len());
    }
}
