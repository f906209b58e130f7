//! The batched adaptive step (paper §3.4): one action chunk for each of B
//! sessions at once.
//!
//! ```text
//!  observations ─► visual encoder E (all B) ─► z_t
//!                  router R_ψ (all B) ─► p<TR>, p<VR> ─► bits (per sample mode)
//!                  text reasoner V_ω (only <TR> rows, one batched decode) ─► c̃_t, e_c̃
//!                  VideoDiT M_θ (only <VR> rows, one batched sampling) ─► z̃_f
//!                  ActionDiT π_φ (all B: one call without foresight, one with) ─► a_{t:t+H}
//! ```
//!
//! The stages are this family's [`StagedModel`] implementation; the
//! trait's [`StagedModel::step`] runs them in order.
//!
//! Each sample draws its noise from `(seed, step)` alone, so its outputs do not
//! depend on which other samples share the batch (up to float reduction order).

use std::sync::Arc;
use std::time::{Duration, Instant};

use tch::{Device, Kind, Tensor};

use crate::action_dit::ActionConditioning;
use crate::config::ModelConfig;
use crate::episode::{EpisodeState, LatentHistory};
use crate::error::ModelError;
use crate::flow::{seeded_noise, FlowSampler, NoiseStream};
use crate::model::{AdaWam, Module};
use crate::observation::{prepare, ImageU8, Observation, PreparedObservation};
use crate::postprocess;
use crate::realtime_chunking::{ActionPrefix, GivenPrefix, Guidance, PrefixFollow, PrefixSteering};
use crate::router;
use crate::runtime::{guarded, stopwatch};
use crate::staged::{
    BoxedEpisode, Capabilities, Decoding, Episode, Imagined, ModelSpec, ObservationPreparer,
    Perceived, StagedModel,
};
use crate::step::{
    ActionChunk, DreamFrame, ModuleTimings, RouterDecision, StepOutput, StepRequest,
};
use crate::text_encoder::TextEmbedding;
use crate::text_reasoner::ReasonerInput;

/// The tiny architecture's family name (its `config.json` has no `family`).
pub const FAMILY: &str = "tiny";

/// The tiny family's text decode in flight: the reasoner's decode and the
/// compute each row took part in (its prefill and every token while it
/// was active).
#[derive(Debug, Default)]
pub struct TextDecode {
    inner: crate::text_reasoner::Decode,
    compute: Vec<Duration>,
}

impl Decoding for TextDecode {
    fn active(&self) -> usize {
        self.inner.active()
    }
}

/// Stage-1 result for one row: the encoded observation, the history window,
/// the router's bits and the subtask in force (rewritten by
/// [`StagedModel::reason`] when `<TR>` fired). Visual reasoning and action
/// sampling consume it; it lives on the model's device.
#[derive(Debug)]
pub struct Perception {
    episode: EpisodeState,
    latents: Tensor,
    features: Option<Tensor>,
    history: Tensor,
    history_mask: Tensor,
    state: Tensor,
    router: RouterDecision,
    subtask: String,
    subtask_embedding: TextEmbedding,
    /// The reasoner's answer was cut at its token limit.
    subtask_truncated: bool,
    return_dreams: bool,
    prefix: Option<ActionPrefix>,
    timings: ModuleTimings,
}

impl Perception {
    /// The subtask in force for this chunk.
    pub fn subtask(&self) -> &str {
        &self.subtask
    }
}

impl Perceived for Perception {
    fn router(&self) -> RouterDecision {
        self.router
    }

    fn timings(&self) -> ModuleTimings {
        self.timings
    }
}

impl Foresight {
    /// Wall time of the VideoDiT call (and dream decoding) this row took part in.
    pub fn time(&self) -> Duration {
        self.time
    }
}

/// Stage-2 result for one row: the dreamed future latents z̃_f `[K·N, C]`,
/// their decoded frames when asked for, and the VideoDiT time.
#[derive(Debug)]
pub struct Foresight {
    latents: Tensor,
    dreams: Vec<DreamFrame>,
    time: Duration,
}

/// A VideoDiT pass in progress (see [`StagedModel::imagine_begin`]).
#[derive(Debug)]
pub struct Imagining {
    rows: usize,
    ctx: crate::video_dit::VideoContext,
    x: Tensor,
    schedule: Vec<f64>,
    next: usize,
    steps: usize,
    time: Duration,
}

impl Imagined for Imagining {
    fn steps_left(&self) -> usize {
        self.steps - self.next.min(self.steps)
    }
}

impl Imagining {
    /// Rows in the pass.
    pub fn rows(&self) -> usize {
        self.rows
    }
}

fn index_tensor(rows: &[usize], device: Device) -> Tensor {
    let v: Vec<i64> = rows.iter().map(|&i| i as i64).collect();
    Tensor::from_slice(&v).to_device(device)
}

impl AdaWam {
    /// Starts an episode for `task` with noise seed `seed`. The subtask starts
    /// as the task itself; the text reasoner replaces it when `<TR>` fires.
    pub fn new_episode(&self, task: &str, seed: u64) -> Result<EpisodeState, ModelError> {
        let ids = self.tokenizer.encode("task", task)?;
        let padded = self.tokenizer.padded(&ids);
        let emb = tch::no_grad(|| {
            self.text_encoder
                .embed_rows(std::slice::from_ref(&padded), self.device)
        });
        Ok(EpisodeState {
            task: task.trim().to_string(),
            subtask: task.trim().to_string(),
            step: 0,
            seed,
            task_ids: padded,
            subtask_embedding: emb.shallow_clone(),
            task_embedding: emb,
            history: LatentHistory::new(self.config.video_dit.history_frames),
        })
    }

    /// An episode from a snapshot written by [`EpisodeState::to_snapshot`],
    /// on this model's device and dtype; refused if its shapes are not this
    /// model's.
    pub fn restore_episode(&self, snapshot: &[u8]) -> Result<EpisodeState, ModelError> {
        EpisodeState::from_snapshot(
            snapshot,
            &crate::episode::SnapshotShape::of(&self.config),
            self.device,
            self.kind,
        )
    }

    /// A fresh episode with the same task and seed (see [`EpisodeState::restart`]).
    pub fn reset_episode(&self, episode: &EpisodeState) -> EpisodeState {
        episode.restart()
    }

    /// Validates an observation against this model's spec.
    pub fn prepare(&self, obs: &Observation) -> Result<PreparedObservation, ModelError> {
        Ok(prepare(&self.config, obs)?)
    }

    /// The seeded noise of `episodes`, stacked: `[rows, shape…]` on the model's
    /// device and dtype, scaled by the module's `flow.noise_scale`. Each
    /// row's draw depends only on its own seed and step.
    fn batch_noise<'e>(
        &self,
        episodes: impl Iterator<Item = &'e EpisodeState>,
        stream: NoiseStream,
        shape: &[i64],
    ) -> Tensor {
        let len: i64 = shape.iter().product();
        let mut rows = 0i64;
        let mut noise: Vec<f32> = Vec::new();
        for e in episodes {
            noise.extend(seeded_noise(e.seed, e.step, stream, len as usize));
            rows += 1;
        }
        let mut full = vec![rows];
        full.extend_from_slice(shape);
        match stream {
            NoiseStream::Action => self.config.action_dit.flow.scale_noise(&mut noise),
            NoiseStream::Video => self.config.video_dit.flow.scale_noise(&mut noise),
        }
        Tensor::from_slice(&noise)
            .view(full.as_slice())
            .to_device(self.device)
            .to_kind(self.kind)
    }

    fn perceive_inner(&self, batch: &[StepRequest<'_>]) -> Result<Vec<Perception>, ModelError> {
        let cfg = &self.config;
        let dev = self.device;
        let kind = self.kind;
        let elapsed = stopwatch(dev);
        let b = batch.len();
        for (i, r) in batch.iter().enumerate() {
            if r.episode.history.capacity() != cfg.video_dit.history_frames {
                return Err(ModelError::InvalidRequest(format!(
                    "batch[{i}]: episode was created by a model with another history length"
                )));
            }
        }

        // Visual encoder E on all rows.
        let t0 = Instant::now();
        let images: Vec<&Tensor> = batch.iter().map(|r| &r.observation.images).collect();
        let images = Tensor::stack(&images, 0).to_device(dev).to_kind(kind);
        let encoded = self.visual_encoder.encode_full(&images);
        let has_keypoints = cfg.keypoints_per_frame() > 0;
        let z = encoded.latents; // [B, N, C]
        let t_encoder = elapsed(t0);
        self.invocations.record(Module::Encoder, b);

        // The latent history window z_{t-T+1..t} of every row.
        let mut windows = Vec::with_capacity(b);
        let mut window_masks = Vec::with_capacity(b);
        let mut current = Vec::with_capacity(b);
        for (i, r) in batch.iter().enumerate() {
            let zi = z.get(i as i64).copy(); // own storage: kept in the session's ring
            if let Some(f) = r.episode.history.frames().next() {
                if f.size() != zi.size() {
                    return Err(ModelError::InvalidRequest(format!(
                        "batch[{i}]: episode latents are {:?}, this model makes {:?}",
                        f.size(),
                        zi.size()
                    )));
                }
            }
            let (w, m) = r.episode.history.window_with(&zi);
            windows.push(w);
            window_masks.push(m);
            current.push(zi);
        }
        let history = Tensor::stack(&windows, 0); // [B, T, N, C]
        let history_mask = Tensor::stack(&window_masks, 0); // [B, T]

        // Router on all rows.
        let t0 = Instant::now();
        let task_rows: Vec<&Tensor> = batch
            .iter()
            .map(|r| &r.episode.task_embedding.pooled)
            .collect();
        let sub_rows: Vec<&Tensor> = batch
            .iter()
            .map(|r| &r.episode.subtask_embedding.pooled)
            .collect();
        let logits =
            self.router
                .forward(&z, &Tensor::cat(&task_rows, 0), &Tensor::cat(&sub_rows, 0));
        let probs = Vec::<f32>::try_from(
            logits
                .sigmoid()
                .to_kind(Kind::Float)
                .to_device(Device::Cpu)
                .reshape([-1]),
        )?;
        // The router's visual input against the training frames' (one
        // small reduction; part of the router's time).
        let novelty = match &cfg.router.input_reference {
            Some(r) => Some(Vec::<f32>::try_from(
                router::input_novelty(r, &z).to_device(Device::Cpu),
            )?),
            None => None,
        };
        let t_router = elapsed(t0);
        self.invocations.record(Module::Router, b);
        let decisions: Vec<RouterDecision> = batch
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let tp = probs[2 * i + router::TEXT as usize];
                let vp = probs[2 * i + router::VISUAL as usize];
                let (text, visual) = r.mode.decide(
                    tp >= cfg.router.text_threshold,
                    vp >= cfg.router.visual_threshold,
                );
                RouterDecision {
                    text_prob: tp,
                    visual_prob: vp,
                    text,
                    visual,
                    input_novelty: novelty.as_ref().map(|n| n[i]),
                }
            })
            .collect();

        let mut out = Vec::with_capacity(b);
        for (i, (r, latents)) in batch.iter().zip(current).enumerate() {
            out.push(Perception {
                episode: r.episode.clone(),
                latents,
                features: has_keypoints.then(|| encoded.features.get(i as i64)),
                history: history.get(i as i64),
                history_mask: history_mask.get(i as i64),
                state: r.observation.state.to_device(dev).to_kind(kind),
                router: decisions[i],
                subtask: r.episode.subtask.clone(),
                subtask_embedding: r.episode.subtask_embedding.shallow_clone(),
                subtask_truncated: false,
                return_dreams: r.return_dreams,
                prefix: r.observation.prefix.clone(),
                timings: ModuleTimings {
                    encoder: t_encoder,
                    router: t_router,
                    ..ModuleTimings::default()
                },
            });
        }
        Ok(out)
    }

    /// The text stage: one batched greedy decode over `rows`, then their new
    /// subtasks embedded in one call. A generation that decodes to no text
    /// keeps the previous subtask.
    /// Adds `rows` to `decode`: their current latents, pooled history and
    /// task ids, batched on the device, prefilled by the text reasoner.
    fn reasoner_join(
        &self,
        decode: &mut TextDecode,
        rows: &[&Perception],
    ) -> Result<(), ModelError> {
        if rows.is_empty() {
            return Ok(());
        }
        let dev = self.device;
        let elapsed = stopwatch(dev);
        let t0 = Instant::now();
        let n = rows.len() as i64;
        let task_ids: Vec<i64> = rows
            .iter()
            .flat_map(|p| p.episode.task_ids.0.iter().copied())
            .collect();
        let task_mask: Vec<bool> = rows
            .iter()
            .flat_map(|p| p.episode.task_ids.1.iter().copied())
            .collect();
        let task_ids = Tensor::from_slice(&task_ids).view([n, -1]).to_device(dev);
        let task_mask = Tensor::from_slice(&task_mask)
            .view([n, -1])
            .to_kind(Kind::Bool)
            .to_device(dev);
        let stack = |f: fn(&Perception) -> &Tensor| {
            Tensor::stack(&rows.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        let latents = stack(|p| &p.latents);
        let history_mask = stack(|p| &p.history_mask);
        let pooled_history = stack(|p| &p.history).mean_dim(2, false, None); // [n, T, C]
        self.text_reasoner.join(
            &mut decode.inner,
            &ReasonerInput {
                latents: &latents,
                history: &pooled_history,
                history_mask: &history_mask,
                task_ids: &task_ids,
                task_mask: &task_mask,
            },
        )?;
        self.invocations.record(Module::TextReasoner, rows.len());
        let took = elapsed(t0);
        decode.compute.extend(std::iter::repeat_n(took, rows.len()));
        Ok(())
    }

    /// One token for every active row; each active row is charged the call.
    fn reasoner_advance(&self, decode: &mut TextDecode) -> Result<Vec<usize>, ModelError> {
        let elapsed = stopwatch(self.device);
        let t0 = Instant::now();
        let active: Vec<usize> = (0..decode.inner.len())
            .filter(|&i| !decode.inner.is_done(i))
            .collect();
        let finished = self.text_reasoner.advance(&mut decode.inner)?;
        let took = elapsed(t0);
        for i in active {
            decode.compute[i] += took;
        }
        Ok(finished)
    }

    /// The finished rows' subtasks: decoded to text and re-embedded in one
    /// batch. A row that wrote nothing keeps the subtask in force.
    fn reasoner_finish(
        &self,
        decode: &mut TextDecode,
        rows: &mut [(usize, &mut Perception)],
    ) -> Result<(), ModelError> {
        let elapsed = stopwatch(self.device);
        let t0 = Instant::now();
        let updated: Vec<(usize, Vec<i64>, String)> = rows
            .iter()
            .enumerate()
            .filter_map(|(j, (i, _))| {
                let ids = decode.inner.output(*i)?.to_vec();
                let text = self.tokenizer.decode(&ids);
                (!text.trim().is_empty()).then_some((j, ids, text))
            })
            .collect();
        if !updated.is_empty() {
            let padded: Vec<(Vec<i64>, Vec<bool>)> = updated
                .iter()
                .map(|(_, ids, _)| self.tokenizer.padded(ids))
                .collect();
            let emb = self.text_encoder.embed_rows(&padded, self.device);
            for (k, (j, _, text)) in updated.into_iter().enumerate() {
                let row = emb.row(k as i64);
                let p = &mut rows[j].1;
                p.subtask = text;
                p.subtask_embedding = TextEmbedding {
                    tokens: row.tokens.copy(),
                    mask: row.mask.copy(),
                    pooled: row.pooled.copy(),
                };
            }
        }
        let embedding = elapsed(t0);
        for (i, p) in rows.iter_mut() {
            p.timings.text_reasoner =
                decode.compute.get(*i).copied().unwrap_or_default() + embedding;
            p.subtask_truncated = decode.inner.cut(*i);
        }
        Ok(())
    }

    fn imagine_inner(
        &self,
        pass: Imagining,
        rows: &[&Perception],
    ) -> Result<Vec<Foresight>, ModelError> {
        let cfg = &self.config;
        let dev = self.device;
        let elapsed = stopwatch(dev);
        let t0 = Instant::now();
        let (n, c) = (
            cfg.tokens_per_frame() as i64,
            cfg.visual_encoder.latent_channels as i64,
        );
        let k = cfg.video_dit.future_frames as i64;
        let b = rows.len();
        let future = self.video_dit.unflatten(pass.x); // [b, K, N, C]
        self.invocations.record(Module::VideoDit, b);

        let mut dreams: Vec<Vec<DreamFrame>> = vec![Vec::new(); b];
        let want: Vec<usize> = (0..b).filter(|&j| rows[j].return_dreams).collect();
        if !want.is_empty() {
            let sel = future.index_select(0, &index_tensor(&want, dev));
            let frames = self
                .visual_encoder
                .decode(&sel.reshape([want.len() as i64 * k, n, c]));
            let rgb = ((frames.to_kind(Kind::Float) + 1.0) * 127.5)
                .round()
                .clamp(0.0, 255.0)
                .to_kind(Kind::Uint8)
                .permute([0, 1, 3, 4, 2]) // [b·K, cams, H, W, 3]
                .to_device(Device::Cpu)
                .contiguous();
            let (hh, ww) = (cfg.observation.image_height, cfg.observation.image_width);
            let bytes = Vec::<u8>::try_from(rgb.reshape([-1]))?;
            let per_image = hh * ww * 3;
            let cams = &cfg.observation.cameras;
            for (wj, &j) in want.iter().enumerate() {
                for kk in 0..k as usize {
                    for (ci, cam) in cams.iter().enumerate() {
                        let off = ((wj * k as usize + kk) * cams.len() + ci) * per_image;
                        dreams[j].push(DreamFrame {
                            future: kk + 1,
                            camera: cam.clone(),
                            image: ImageU8 {
                                height: hh,
                                width: ww,
                                channels: 3,
                                data: bytes[off..off + per_image].to_vec(),
                            },
                        });
                    }
                }
            }
        }
        let future = future.reshape([b as i64, k * n, c]);
        let took = pass.time + elapsed(t0);
        Ok(dreams
            .into_iter()
            .enumerate()
            .map(|(j, dreams)| Foresight {
                latents: future.get(j as i64),
                dreams,
                time: took,
            })
            .collect())
    }

    fn act_inner(
        &self,
        rows: Vec<(Perception, Option<Foresight>)>,
    ) -> Result<Vec<StepOutput>, ModelError> {
        let cfg = &self.config;
        let elapsed = stopwatch(self.device);
        let (h, a) = self.action_dit.chunk_shape();
        let b = rows.len();
        let mut actions: Vec<Vec<f32>> = vec![Vec::new(); b];
        let mut follows: Vec<Option<PrefixFollow>> = vec![None; b];
        let mut t_action = vec![Duration::ZERO; b];
        // One sampling call per kind of row: with or without foresight,
        // and without a real-time chunking prefix, with one given (a delay
        // the ActionDiT was trained to condition on) or with one guided
        // (sampled apart, so the others' chunks are unchanged).
        let max_given = cfg.action_dit.max_prefix_delay;
        let kind_of = |i: usize| {
            let steer = match &rows[i].0.prefix {
                None => Steer::None,
                Some(p) if max_given > 0 && p.delay <= max_given => Steer::Given,
                Some(_) => Steer::Guided,
            };
            (rows[i].1.is_some(), steer)
        };
        let kinds = [false, true]
            .into_iter()
            .flat_map(|f| [Steer::None, Steer::Given, Steer::Guided].map(|s| (f, s)));
        for k in kinds {
            let group: Vec<usize> = (0..b).filter(|&i| kind_of(i) == k).collect();
            if group.is_empty() {
                continue;
            }
            let t0 = Instant::now();
            let stack = |f: fn(&Perception) -> &Tensor| {
                Tensor::stack(&group.iter().map(|&i| f(&rows[i].0)).collect::<Vec<_>>(), 0)
            };
            let latents = stack(|p| &p.latents);
            let features: Option<Tensor> = group
                .iter()
                .map(|&i| rows[i].0.features.as_ref())
                .collect::<Option<Vec<_>>>()
                .map(|k| Tensor::stack(&k, 0));
            let state = stack(|p| &p.state);
            let subtask = TextEmbedding::stack(
                &group
                    .iter()
                    .map(|&i| &rows[i].0.subtask_embedding)
                    .collect::<Vec<_>>(),
            );
            let foresight: Option<Tensor> = rows[group[0]].1.as_ref().map(|_| {
                Tensor::stack(
                    &group
                        .iter()
                        .filter_map(|&i| rows[i].1.as_ref().map(|f| &f.latents))
                        .collect::<Vec<_>>(),
                    0,
                )
            });
            // Each row's prefix in the model's space, once: the guidance's
            // target and what the chunk's follow is measured against.
            let targets: Vec<Option<ActionPrefix>> = group
                .iter()
                .map(|&i| {
                    rows[i].0.prefix.as_ref().map(|p| {
                        p.normalized(|r| postprocess::normalize_actions(r, &cfg.normalization))
                    })
                })
                .collect();
            let prefixes: Vec<&ActionPrefix> = targets.iter().flatten().collect();
            let (hu, au) = (h as usize, a as usize);
            let steering = match k.1 {
                Steer::None => None,
                Steer::Given => Some(PrefixSteering::Given(GivenPrefix::new(
                    &prefixes,
                    hu,
                    au,
                    self.kind,
                    self.device,
                ))),
                Steer::Guided => Some(PrefixSteering::Guided(Guidance::new(
                    &prefixes,
                    hu,
                    au,
                    self.kind,
                    self.device,
                ))),
            };
            let ctx = self.action_dit.prefill(&ActionConditioning {
                latents: &latents,
                features: features.as_ref(),
                state: &state,
                subtask: &subtask,
                foresight: foresight.as_ref(),
                given_prefix: match &steering {
                    Some(PrefixSteering::Given(g)) => Some(g),
                    _ => None,
                },
            });
            let len = (h * a) as usize;
            let noise = self.batch_noise(
                group.iter().map(|&i| &rows[i].0.episode),
                NoiseStream::Action,
                &[h, a],
            );
            let out = self
                .action_dit
                .sample(&ctx, noise, &self.action_sampler, steering.as_ref());
            let out = Vec::<f32>::try_from(
                out.to_kind(Kind::Float)
                    .to_device(Device::Cpu)
                    .reshape([-1]),
            )?;
            self.invocations.record(Module::ActionDit, group.len());
            let took = elapsed(t0);
            for (j, &i) in group.iter().enumerate() {
                let normalized = &out[j * len..(j + 1) * len];
                follows[i] = targets[j]
                    .as_ref()
                    .map(|t| t.follow(normalized, a as usize));
                actions[i] = postprocess::denormalize_actions(normalized, &cfg.normalization);
                t_action[i] = took;
            }
        }

        let mut outputs = Vec::with_capacity(b);
        for (i, (p, foresight)) in rows.into_iter().enumerate() {
            let mut timings = p.timings;
            timings.action_dit = t_action[i];
            let dreams = match foresight {
                Some(f) => {
                    timings.video_dit = f.time;
                    f.dreams
                }
                None => Vec::new(),
            };
            let actions = std::mem::take(&mut actions[i]);
            let chunk = ActionChunk {
                step: p.episode.step,
                horizon: h as usize,
                action_dim: a as usize,
                prefix_follow: follows[i],
                actions,
                router: p.router,
                subtask: p.subtask.clone(),
                subtask_truncated: p.subtask_truncated,
                dreams,
                timings,
            };
            let episode =
                postprocess::next_episode(p.episode, p.subtask, p.subtask_embedding, p.latents);
            outputs.push(StepOutput { chunk, episode });
        }
        Ok(outputs)
    }
}

/// How one group of rows of a sampling call follows its prefixes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Steer {
    /// No prefix.
    None,
    /// Training-time action conditioning.
    Given,
    /// Inference-time guidance.
    Guided,
}

impl Episode for EpisodeState {
    fn task(&self) -> &str {
        &self.task
    }

    fn subtask(&self) -> &str {
        &self.subtask
    }

    fn step(&self) -> u64 {
        self.step
    }

    fn seed(&self) -> u64 {
        self.seed
    }

    fn history_frames(&self) -> usize {
        self.history.len()
    }

    fn to_snapshot(&self) -> Result<Vec<u8>, ModelError> {
        EpisodeState::to_snapshot(self)
    }

    fn restart(&self) -> BoxedEpisode {
        Box::new(EpisodeState::restart(self))
    }

    fn clone_boxed(&self) -> BoxedEpisode {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

impl StagedModel for AdaWam {
    type Episode = EpisodeState;
    type Perception = Perception;
    type Decode = TextDecode;
    type Imagining = Imagining;
    type Foresight = Foresight;

    fn spec(&self) -> ModelSpec {
        let c = &self.config;
        ModelSpec {
            family: FAMILY.to_string(),
            name: c.name.clone(),
            observation: c.observation.clone(),
            action: c.action.clone(),
            capabilities: Capabilities {
                router: true,
                text_reasoner: true,
                visual_reasoner: true,
            },
            config: serde_json::to_value(c).unwrap_or_default(),
            origin: self.origin().to_string(),
            parameters: self.parameter_count() as u64,
            device: format!("{:?}", self.device),
            dtype: format!("{:?}", self.kind),
        }
    }

    fn preparer(&self) -> Arc<dyn ObservationPreparer> {
        Arc::new(Preparer(self.config.clone()))
    }

    fn new_episode(&self, task: &str, seed: u64) -> Result<EpisodeState, ModelError> {
        AdaWam::new_episode(self, task, seed)
    }

    fn restore_episode(&self, snapshot: &[u8]) -> Result<EpisodeState, ModelError> {
        AdaWam::restore_episode(self, snapshot)
    }

    /// Stage 1, on all rows: the visual encoder and the router (one call
    /// each for the batch). The returned perceptions carry the decided bits
    /// and the episode's subtask; [`reason`](StagedModel::reason) rewrites
    /// it on the `<TR>` rows.
    fn perceive(&self, batch: &[StepRequest<'_>]) -> Result<Vec<Perception>, ModelError> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        guarded(|| self.perceive_inner(batch))
    }

    /// The text reasoner on `rows`: one batched greedy decode, then the new
    /// subtasks embedded.
    fn reason_begin(&self, rows: &[&Perception]) -> Result<TextDecode, ModelError> {
        let mut decode = TextDecode::default();
        self.reason_join(&mut decode, rows)?;
        Ok(decode)
    }

    fn reason_join(&self, decode: &mut TextDecode, rows: &[&Perception]) -> Result<(), ModelError> {
        guarded(|| self.reasoner_join(decode, rows))
    }

    fn reason_advance(&self, decode: &mut TextDecode) -> Result<Vec<usize>, ModelError> {
        guarded(|| self.reasoner_advance(decode))
    }

    fn reason_finish(
        &self,
        decode: &mut TextDecode,
        rows: &mut [(usize, &mut Perception)],
    ) -> Result<(), ModelError> {
        guarded(|| self.reasoner_finish(decode, rows))
    }

    /// Stage 2 in pieces, so a caller can pause a VideoDiT pass between flow
    /// steps and run other work (the scheduler answers action-only rows that
    /// arrive meanwhile): the VideoDiT prefill and the seeded noise of
    /// `rows` (possibly gathered from several stage-1 batches). Then
    /// [`imagine_advance`](StagedModel::imagine_advance) until
    /// [`Imagined::done`], then [`imagine_finish`](StagedModel::imagine_finish)
    /// with the same rows.
    fn imagine_begin(&self, rows: &[&Perception]) -> Result<Imagining, ModelError> {
        guarded(|| {
            let cfg = &self.config;
            let elapsed = stopwatch(self.device);
            let t0 = Instant::now();
            let (n, c) = (
                cfg.tokens_per_frame() as i64,
                cfg.visual_encoder.latent_channels as i64,
            );
            let k = cfg.video_dit.future_frames as i64;
            let history = Tensor::stack(&rows.iter().map(|p| &p.history).collect::<Vec<_>>(), 0);
            let history_mask =
                Tensor::stack(&rows.iter().map(|p| &p.history_mask).collect::<Vec<_>>(), 0);
            let subtask = TextEmbedding::stack(
                &rows
                    .iter()
                    .map(|p| &p.subtask_embedding)
                    .collect::<Vec<_>>(),
            );
            let ctx = self.video_dit.prefill(&history, &history_mask, &subtask);
            let x = self.batch_noise(
                rows.iter().map(|p| &p.episode),
                NoiseStream::Video,
                &[k * n, c],
            );
            Ok(Imagining {
                rows: rows.len(),
                ctx,
                x,
                schedule: self.video_sampler.schedule(),
                next: 0,
                steps: self.video_sampler.steps,
                time: elapsed(t0),
            })
        })
    }

    fn imagine_advance(&self, pass: &mut Imagining, steps: usize) -> Result<(), ModelError> {
        guarded(|| {
            let elapsed = stopwatch(self.device);
            let t0 = Instant::now();
            let end = pass.steps.min(pass.next.saturating_add(steps));
            while pass.next < end {
                let ctx = &pass.ctx;
                FlowSampler::euler_step(&pass.schedule, pass.next, &mut pass.x, |x, tau| {
                    self.video_dit.velocity_at(ctx, x, tau)
                });
                pass.next += 1;
            }
            pass.time += elapsed(t0);
            Ok(())
        })
    }

    /// Ends a VideoDiT pass: the foresight of each row of `rows`, with
    /// decoded dream frames for the rows that asked for them.
    fn imagine_finish(
        &self,
        pass: Imagining,
        rows: &[&Perception],
    ) -> Result<Vec<Foresight>, ModelError> {
        if !pass.done() || pass.rows != rows.len() {
            return Err(ModelError::InvalidRequest(format!(
                "imagine_finish: the pass has {} of {} flow steps done for {} rows; given {} rows",
                pass.next,
                pass.steps,
                pass.rows,
                rows.len()
            )));
        }
        guarded(|| self.imagine_inner(pass, rows))
    }

    /// Stage 3: the ActionDiT over every row, one call for the rows without
    /// foresight and one for the rows with it.
    fn act(
        &self,
        rows: Vec<(Perception, Option<Foresight>)>,
    ) -> Result<Vec<StepOutput>, ModelError> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        guarded(|| self.act_inner(rows))
    }
}

/// The tiny family's observation converter: [`prepare`] against its config.
#[derive(Debug)]
struct Preparer(ModelConfig);

impl ObservationPreparer for Preparer {
    fn prepare(&self, observation: &Observation) -> Result<PreparedObservation, ModelError> {
        Ok(prepare(&self.0, observation)?)
    }
}
