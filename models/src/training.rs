//! The training objectives of paper §3.3, as differentiable losses over a
//! batch. The training loop, data and optimizer live in the `adawam-training`
//! crate; this module only holds the tensor math, beside the modules it
//! trains.
//!
//! * **Stage 1** ([`AdaWam::stage1_loss`]): the visual encoder and decoder
//!   (reconstruction), the VideoDiT and the ActionDiT (flow matching, eq. 1:
//!   `x_τ = τ·x_1 + (1-τ)·x_0`, regress `x_1 - x_0`), the text encoder
//!   (through everything that reads its embeddings) and the Dynamic Router
//!   (BCE against the annotated `<TR>` / `<VR>` labels):
//!   `L = L_FM + λ Σ L_BCE` (+ the encoder's own terms).
//! * **Stage 2** ([`AdaWam::stage2_loss`]): the Text Reasoning Module alone,
//!   NLL of the next subtask's tokens given z_≤t and the task, with the
//!   backbone frozen ([`AdaWam::freeze_all_but`]).

use tch::{Kind, Reduction, Tensor};

use crate::action_dit::ActionConditioning;
use crate::model::AdaWam;
use crate::realtime_chunking::GivenPrefix;
use crate::router;
use crate::text_encoder::TextEmbedding;
use crate::text_reasoner::ReasonerInput;

/// Padded token ids `[B, L]` (int64) and their validity `[B, L]` (bool), as
/// [`crate::tokenizer::TextTokenizer::padded`] makes them.
#[derive(Debug)]
pub struct TokenBatch {
    /// Ids.
    pub ids: Tensor,
    /// Validity.
    pub mask: Tensor,
}

/// One stage-1 batch. Images are `[.., cameras, 3, H, W]` in [-1, 1].
#[derive(Debug)]
pub struct Stage1Batch {
    /// The frame of the chunk, o_t: `[B, cams, 3, H, W]`.
    pub images: Tensor,
    /// The T-1 frames before it, oldest first: `[B, T-1, cams, 3, H, W]`
    /// (any content where invalid).
    pub past_images: Tensor,
    /// Validity of the history window `[past…, current]`: `[B, T]` (bool).
    pub history_mask: Tensor,
    /// The K future frames the VideoDiT learns to dream: `[B, K, cams, 3, H, W]`.
    pub future_images: Tensor,
    /// Normalized proprio state `[B, S]`.
    pub state: Tensor,
    /// Normalized action chunk `[B, H, A]`.
    pub actions: Tensor,
    /// The task instruction l.
    pub task: TokenBatch,
    /// The subtask the router sees: the one in force before this chunk.
    pub subtask_in_force: TokenBatch,
    /// The subtask the DiTs condition on (c̃_t, after text reasoning).
    pub subtask: TokenBatch,
    /// `<TR>` labels `[B]` (float, 0 or 1).
    pub text_label: Tensor,
    /// `<VR>` labels `[B]` (float, 0 or 1).
    pub visual_label: Tensor,
    /// Rows whose ActionDiT sees the foresight (the ground-truth future
    /// latents), `[B]` (bool). The others train the action-only path.
    pub with_foresight: Tensor,
    /// How many leading actions of each row are given to the ActionDiT
    /// (training-time action conditioning: clean, at flow time 1, left out
    /// of the loss), `[B]` (int64); 0: none.
    pub given: Tensor,
}

/// Weights of the stage-1 terms. A term whose weight is 0 is not computed
/// at all (its value in [`Stage1Loss`] is NaN): a partial run that trains
/// one module pays for that module's passes only.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage1Weights {
    /// Weight of the VideoDiT's flow matching (1 in stage 1). At 0 the
    /// history frames are not encoded and the VideoDiT does not run.
    pub video_fm: f64,
    /// Weight of the ActionDiT's flow matching (1 in stage 1).
    pub action_fm: f64,
    /// λ of the router's `<TR>` BCE term.
    pub bce_text: f64,
    /// λ of the router's `<VR>` BCE term.
    pub bce_visual: f64,
    /// Weight of the image reconstruction (encoder and decoder).
    pub reconstruction: f64,
    /// Weight of the penalty that keeps latents at unit mean square, the
    /// scale the VideoDiT's Gaussian noise assumes.
    pub latent_scale: f64,
    /// Flow-matching draws (τ, x_0) per sample for the ActionDiT, all on
    /// one context prefill; their losses are averaged. More draws lower the
    /// variance of the policy's gradient for little compute, since a
    /// velocity pass runs only the H action tokens (at least 1).
    pub action_draws: usize,
}

impl Stage1Weights {
    /// Only the ActionDiT's flow matching, `draws` draws per sample (an
    /// `--action-prefix` step of `adawam-train`): neither the VideoDiT nor
    /// the decoder runs, the history is not encoded.
    pub fn action_only(draws: usize) -> Self {
        Stage1Weights {
            video_fm: 0.0,
            action_fm: 1.0,
            bce_text: 0.0,
            bce_visual: 0.0,
            reconstruction: 0.0,
            latent_scale: 0.0,
            action_draws: draws,
        }
    }
}

/// Stage-1 loss: the total to back-propagate and each term's value.
#[derive(Debug)]
pub struct Stage1Loss {
    /// The weighted sum.
    pub total: Tensor,
    /// VideoDiT flow matching (NaN when its weight is 0).
    pub video_fm: f64,
    /// ActionDiT flow matching (NaN when its weight is 0).
    pub action_fm: f64,
    /// Router BCE of `<TR>` (always computed: the router is cheap and its
    /// logits are reported).
    pub router_text: f64,
    /// Router BCE of `<VR>` (always computed).
    pub router_visual: f64,
    /// Reconstruction MSE (NaN when its weight is 0).
    pub reconstruction: f64,
    /// Router logits `[B, 2]` (detached), for accuracy.
    pub router_logits: Tensor,
}

/// One stage-2 batch.
#[derive(Debug)]
pub struct Stage2Batch {
    /// o_t: `[B, cams, 3, H, W]`.
    pub images: Tensor,
    /// The T-1 frames before it: `[B, T-1, cams, 3, H, W]`.
    pub past_images: Tensor,
    /// Validity of `[past…, current]`: `[B, T]` (bool).
    pub history_mask: Tensor,
    /// The task instruction l.
    pub task: TokenBatch,
    /// The subtask to write, unpadded ids padded with PAD to `[B, S]` (int64).
    pub target_ids: Tensor,
    /// Length of each target row `[B]`, before padding.
    pub target_len: Vec<i64>,
}

fn scalar(t: &Tensor) -> f64 {
    f64::try_from(t.detach().to_kind(Kind::Double)).unwrap_or(f64::NAN)
}

/// Mean squared error.
fn mse(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).square().mean(Kind::Float)
}

impl AdaWam {
    fn embed(&self, t: &TokenBatch) -> TextEmbedding {
        self.text_encoder.forward(&t.ids, &t.mask)
    }

    /// Encodes `[B, F, cams, 3, H, W]` → latents `[B, F, N, C]`.
    fn encode_frames(&self, frames: &Tensor) -> Tensor {
        self.encode_frames_full(frames).0
    }

    /// [`encode_frames`](Self::encode_frames), with the feature maps the
    /// ActionDiT's keypoints read, `[B, F, cams, c, h, w]`.
    fn encode_frames_full(&self, frames: &Tensor) -> (Tensor, Tensor) {
        let s = frames.size();
        let (b, f) = (s[0], s[1]);
        let e = self
            .visual_encoder
            .encode_full(&frames.reshape([b * f, s[2], s[3], s[4], s[5]]));
        let zs = e.latents.size();
        let mut fs = e.features.size();
        fs[0] = f;
        fs.insert(0, b);
        (
            e.latents.view([b, f, zs[1], zs[2]]),
            e.features.view(fs.as_slice()),
        )
    }

    /// Stage-1 objective on one batch (see the module docs). Terms whose
    /// weight in `w` is 0 are skipped (see [`Stage1Weights`]).
    pub fn stage1_loss(&self, batch: &Stage1Batch, w: &Stage1Weights) -> Stage1Loss {
        let b = batch.images.size()[0];
        let dev = batch.images.device();
        let past = batch.past_images.size()[1];
        let k = batch.future_images.size()[1];
        let video = w.video_fm != 0.0;
        // One encoder pass with gradient over the frames the computed terms
        // learn from (the history only for the VideoDiT), and one without
        // over the K future frames, whose latents are only targets: their
        // backward pass would carry no gradient.
        let mut frames = Vec::with_capacity(2);
        if video {
            frames.push(batch.past_images.shallow_clone());
        }
        frames.push(batch.images.unsqueeze(1));
        let (z_all, features_all) = self.encode_frames_full(&Tensor::cat(&frames, 1));
        let future = tch::no_grad(|| self.encode_frames(&batch.future_images));
        let now = if video { past } else { 0 };
        let z = z_all.select(1, now); // [B, N, C]
        let features = features_all.select(1, now); // [B, cams, c, h, w]
        let (n, c) = (z.size()[1], z.size()[2]);
        let z1 = future.reshape([b, k * n, c]);
        let skipped = || Tensor::full([], f64::NAN, (Kind::Float, dev));
        let zero = || Tensor::zeros([], (Kind::Float, dev));

        // The decoder reconstructs the current frame; the latents keep unit scale.
        let recon = if w.reconstruction != 0.0 {
            mse(&self.visual_encoder.decode(&z), &batch.images)
        } else {
            skipped()
        };
        let scale = if w.latent_scale != 0.0 {
            (z.square().mean(Kind::Float) - 1.0).square()
        } else {
            zero()
        };

        let task = self.embed(&batch.task);
        let in_force = self.embed(&batch.subtask_in_force);
        let subtask = self.embed(&batch.subtask);

        // Router BCE.
        let logits = self.router.forward(&z, &task.pooled, &in_force.pooled);
        let bce = |i: i64, y: &Tensor| {
            logits
                .select(1, i)
                .binary_cross_entropy_with_logits::<Tensor>(y, None, None, Reduction::Mean)
        };
        let l_text = bce(router::TEXT, &batch.text_label);
        let l_visual = bce(router::VISUAL, &batch.visual_label);

        // VideoDiT flow matching on the K future latents.
        let l_video = if video {
            let history = z_all.narrow(1, 0, past + 1); // [B, T, N, C]
            let hist_masked = history * batch.history_mask.unsqueeze(-1).unsqueeze(-1);
            let ctx = self
                .video_dit
                .prefill(&hist_masked, &batch.history_mask, &subtask);
            let (tau_v, x_v, v_target) = flow_pair(&z1);
            let v_pred = self.video_dit.velocity(&ctx, &x_v, &tau_v);
            mse(&v_pred, &v_target)
        } else {
            skipped()
        };

        // ActionDiT flow matching, with and without foresight.
        let l_action = if w.action_fm != 0.0 {
            self.action_loss(batch, &z, &features, &z1, &subtask, w.action_draws)
        } else {
            skipped()
        };

        let weighted = |l: &Tensor, weight: f64| {
            if weight != 0.0 {
                l * weight
            } else {
                zero()
            }
        };
        let total = weighted(&l_video, w.video_fm)
            + weighted(&l_action, w.action_fm)
            + &l_text * w.bce_text
            + &l_visual * w.bce_visual
            + weighted(&recon, w.reconstruction)
            + &scale * w.latent_scale;
        Stage1Loss {
            video_fm: scalar(&l_video),
            action_fm: scalar(&l_action),
            router_text: scalar(&l_text),
            router_visual: scalar(&l_visual),
            reconstruction: scalar(&recon),
            router_logits: logits.detach(),
            total,
        }
    }

    /// The ActionDiT's flow-matching loss of a stage-1 batch, on its current
    /// latents `z` `[B, N, C]`, feature maps, ground-truth future latents
    /// `z1` `[B, K·N, C]` (read by the rows with foresight) and subtask
    /// embedding: the mean over `draws` draws of (τ, x_0), each row's given
    /// prefix clean at τ = 1 and left out of the mean.
    fn action_loss(
        &self,
        batch: &Stage1Batch,
        z: &Tensor,
        features: &Tensor,
        z1: &Tensor,
        subtask: &TextEmbedding,
        draws: usize,
    ) -> Tensor {
        let b = z.size()[0];
        let dev = z.device();
        let mut l_action = Tensor::zeros([], (Kind::Float, dev));
        let with: Vec<bool> = Vec::<bool>::try_from(batch.with_foresight.to_kind(Kind::Bool))
            .unwrap_or_else(|_| vec![false; b as usize]);
        let draws = draws.max(1);
        for group in [true, false] {
            let rows: Vec<i64> = (0..b).filter(|&i| with[i as usize] == group).collect();
            if rows.is_empty() {
                continue;
            }
            let idx = Tensor::from_slice(&rows).to_device(dev);
            let pick = |t: &Tensor| t.index_select(0, &idx);
            let sub = TextEmbedding {
                tokens: pick(&subtask.tokens),
                mask: pick(&subtask.mask),
                pooled: pick(&subtask.pooled),
            };
            let foresight = group.then(|| pick(z1));
            let actions = pick(&batch.actions);
            let given = pick(&batch.given.to_device(dev));
            let any_given = given.gt(0).any().int64_value(&[]) != 0;
            let g = any_given.then(|| GivenPrefix::from_lengths(actions.shallow_clone(), &given));
            let actx = self.action_dit.prefill(&ActionConditioning {
                latents: &pick(z),
                features: Some(&pick(features)),
                state: &pick(&batch.state),
                subtask: &sub,
                foresight: foresight.as_ref(),
                given_prefix: g.as_ref(),
            });
            let share = rows.len() as f64 / (b as f64 * draws as f64);
            for _ in 0..draws {
                let (tau_a, x_a, a_target) = flow_pair(&actions);
                if let Some(g) = &g {
                    // The given tokens clean at τ = 1; the loss is the mean
                    // over the sampled ones.
                    let pred = self
                        .action_dit
                        .velocity(&actx, &g.apply(&x_a), &g.times(&tau_a));
                    let w = g.sampled();
                    let n = w.sum(Kind::Float) * actions.size()[2] as f64;
                    l_action += ((pred - a_target).square() * &w).sum(Kind::Float) / n * share;
                } else {
                    let pred = self.action_dit.velocity(&actx, &x_a, &tau_a);
                    l_action += mse(&pred, &a_target) * share;
                }
            }
        }
        l_action
    }

    /// The reasoner's input for a batch, with the backbone run without
    /// gradient (it is frozen in stage 2).
    fn reasoner_inputs(
        &self,
        images: &Tensor,
        past: &Tensor,
        history_mask: &Tensor,
    ) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let all = Tensor::cat(&[past.shallow_clone(), images.unsqueeze(1)], 1);
            let z_all = self.encode_frames(&all); // [B, T, N, C]
            let t = z_all.size()[1];
            let z = z_all.select(1, t - 1);
            let pooled =
                z_all.mean_dim(2, false, None) * history_mask.unsqueeze(-1).to_kind(z_all.kind());
            (z, pooled)
        })
    }

    /// Stage-2 objective: the token NLL of each target subtask and its EOS.
    pub fn stage2_loss(&self, batch: &Stage2Batch) -> Tensor {
        let (z, pooled) =
            self.reasoner_inputs(&batch.images, &batch.past_images, &batch.history_mask);
        let logits = self.text_reasoner.forward_teacher(
            &ReasonerInput {
                latents: &z,
                history: &pooled,
                history_mask: &batch.history_mask,
                task_ids: &batch.task.ids,
                task_mask: &batch.task.mask,
            },
            &batch.target_ids,
        ); // [B, S+1, V]
        let s = batch.target_ids.size()[1];
        let eos = self.tokenizer.eos;
        let ids = Vec::<i64>::try_from(batch.target_ids.reshape([-1])).unwrap_or_default();
        let mut labels = vec![-100i64; batch.target_len.len() * (s as usize + 1)];
        for (r, &len) in batch.target_len.iter().enumerate() {
            let row = r * (s as usize + 1);
            for j in 0..len as usize {
                labels[row + j] = ids[r * s as usize + j];
            }
            labels[row + len as usize] = eos;
        }
        let labels = Tensor::from_slice(&labels).to_device(logits.device());
        let v = logits.size()[2];
        logits.reshape([-1, v]).cross_entropy_loss::<Tensor>(
            &labels,
            None,
            Reduction::Mean,
            -100,
            0.0,
        )
    }

    /// Greedy subtask decodes for a stage-2 batch (for validation accuracy).
    pub fn stage2_decode(&self, batch: &Stage2Batch) -> Result<Vec<String>, tch::TchError> {
        let (z, pooled) =
            self.reasoner_inputs(&batch.images, &batch.past_images, &batch.history_mask);
        let ids = tch::no_grad(|| {
            self.text_reasoner.generate(&ReasonerInput {
                latents: &z,
                history: &pooled,
                history_mask: &batch.history_mask,
                task_ids: &batch.task.ids,
                task_mask: &batch.task.mask,
            })
        })?;
        Ok(ids.iter().map(|i| self.tokenizer.decode(i)).collect())
    }

    /// Makes only the parameters whose names start with `prefix` trainable
    /// (stage 2: `"text_reasoner."`). Returns how many tensors stay trainable.
    pub fn freeze_all_but(&self, prefix: &str) -> usize {
        self.vs.variables().len() - self.freeze_where(|name| !name.starts_with(prefix))
    }

    /// Replaces every parameter outside the text reasoner with the tensor
    /// of the same name in the model directory `dir`'s `model.safetensors`
    /// (strictly: every such name, every shape), to resume training after
    /// stage 1. The text reasoner keeps its initialization, which is what
    /// stage 1 leaves it (it gets no gradient there), and `dir`'s reasoner
    /// tensors, of whatever architecture, are ignored.
    pub fn load_stage1_from(
        &self,
        dir: impl AsRef<std::path::Path>,
    ) -> Result<(), crate::ModelError> {
        self.load_from_except(dir, |n| n.starts_with("text_reasoner."))
    }

    /// Loads every parameter from the model directory `dir`'s
    /// `model.safetensors` (strictly: every name, every shape), the text
    /// reasoner's included: to fine-tune part of a finished model.
    pub fn load_all_from(&self, dir: impl AsRef<std::path::Path>) -> Result<(), crate::ModelError> {
        self.load_from_except(dir, |_| false)
    }

    /// [`load_all_from`](Self::load_all_from), except that the parameters
    /// named in `gained` may be missing from the file: a model that gains a
    /// tensor (such as `action_dit.global.prefix.weight`, initialised to
    /// zero) fine-tunes one that lacks it. Returns the gained names the file
    /// lacked, which keep their initial values.
    pub fn load_all_gaining(
        &self,
        dir: impl AsRef<std::path::Path>,
        gained: &[&str],
    ) -> Result<Vec<String>, crate::ModelError> {
        crate::weights::load_into_gaining(&self.vs, &weight_bytes(dir.as_ref())?, gained)
    }

    /// Loads `dir`'s `model.safetensors` strictly into every parameter
    /// whose name is not `skipped`.
    fn load_from_except(
        &self,
        dir: impl AsRef<std::path::Path>,
        skipped: impl Fn(&str) -> bool,
    ) -> Result<(), crate::ModelError> {
        crate::weights::load_into_except(&self.vs, &weight_bytes(dir.as_ref())?, skipped)
    }

    /// Freezes the parameters whose names start with `prefix` and makes
    /// every other one trainable; returns how many were frozen.
    pub fn freeze_prefix(&self, prefix: &str) -> usize {
        self.freeze_where(|name| name.starts_with(prefix))
    }

    /// Freezes the parameters whose names satisfy `frozen` and makes every
    /// other one trainable; returns how many were frozen.
    fn freeze_where(&self, frozen: impl Fn(&str) -> bool) -> usize {
        let mut n = 0;
        for (name, t) in self.vs.variables() {
            let freeze = frozen(&name);
            n += usize::from(freeze);
            let _ = t.set_requires_grad(!freeze);
        }
        n
    }

    /// Makes every parameter trainable again.
    pub fn unfreeze(&self) {
        for t in self.vs.variables().values() {
            let _ = t.set_requires_grad(true);
        }
    }

    /// Replaces the normalization statistics (computed from the training
    /// data) in the config that [`AdaWam::save_dir`] writes.
    pub fn set_normalization(&mut self, n: crate::config::Normalization) {
        self.config.normalization = n;
    }

    /// Sets `action.execute_len`, the actions of each chunk a client should
    /// execute (the stride the model is trained for), in the config that
    /// [`AdaWam::save_dir`] writes.
    pub fn set_execute_len(&mut self, n: usize) {
        self.config.action.execute_len = Some(n);
    }

    /// Sets `action_dit.max_prefix_delay`: the largest delay its ActionDiT
    /// was trained to condition on (training-time action conditioning).
    pub fn set_max_prefix_delay(&mut self, d: usize) {
        self.config.action_dit.max_prefix_delay = d;
    }

    /// Fits `router.input_reference` (the input-novelty signal of every
    /// reply) to reference frames `images` `[F, cams, 3, H, W]` in [-1, 1]
    /// (held-out frames of the training distribution), encoded 256 at a
    /// time, and sets it.
    pub fn fit_input_reference(
        &mut self,
        images: &Tensor,
    ) -> Result<crate::config::InputReference, crate::ModelError> {
        let (dev, kind) = (self.device, self.kind);
        let frames = images.size().first().copied().unwrap_or(0);
        if frames < 2 {
            return Err(crate::ModelError::InvalidRequest(format!(
                "the input reference needs at least 2 frames, got {frames}"
            )));
        }
        let latents = tch::no_grad(|| {
            let parts: Vec<Tensor> = (0..frames)
                .step_by(256)
                .map(|at| {
                    let n = (frames - at).min(256);
                    self.visual_encoder
                        .encode(&images.narrow(0, at, n).to_device(dev).to_kind(kind))
                        .to_kind(Kind::Float)
                        .to_device(tch::Device::Cpu)
                })
                .collect();
            Tensor::cat(&parts, 0)
        });
        let r = router::fit_input_reference(&latents)?;
        self.config.router.input_reference = Some(r.clone());
        Ok(r)
    }
}

/// The bytes of model directory `dir`'s `model.safetensors`.
fn weight_bytes(dir: &std::path::Path) -> Result<Vec<u8>, crate::ModelError> {
    let path = dir.join(crate::model::WEIGHTS_FILE);
    std::fs::read(&path).map_err(|e| crate::ModelError::io(&path, e))
}

/// A flow-matching pair for data `x1` `[B, ...]`: per-row τ ~ U(0, 1), the
/// noised point x_τ and the velocity target x_1 − x_0.
fn flow_pair(x1: &Tensor) -> (Tensor, Tensor, Tensor) {
    let b = x1.size()[0];
    let x0 = x1.randn_like();
    let tau = Tensor::rand([b], (Kind::Float, x1.device()));
    let mut shape = vec![b];
    shape.extend(std::iter::repeat_n(1, x1.dim() - 1));
    let t = tau.view(shape.as_slice());
    let xt = &t * x1 + (1.0 - &t) * &x0;
    (tau, xt, x1 - x0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action_dit::PREFIX_SUMMARY_WEIGHT;
    use crate::presets;
    use crate::tokenizer::{word_level_json, DEFAULT_WORDS};
    use tch::nn::OptimizerConfig;

    fn model() -> AdaWam {
        let tok = word_level_json(DEFAULT_WORDS);
        AdaWam::seeded(presets::tiny(), tok.as_bytes(), 3).unwrap()
    }

    #[test]
    fn a_model_gaining_the_prefix_summary_loads_one_without_it_and_starts_at_zero() {
        let old = model();
        let dir = tempfile::tempdir().unwrap();
        old.save_dir(dir.path()).unwrap();
        let mut cfg = presets::tiny();
        cfg.action_dit.prefix_summary = true;
        let tok = word_level_json(DEFAULT_WORDS);
        let new = AdaWam::seeded(cfg, tok.as_bytes(), 4).unwrap();
        // Strictly, the file lacks a tensor, named.
        let e = new.load_all_from(dir.path()).unwrap_err().to_string();
        assert!(e.contains(PREFIX_SUMMARY_WEIGHT), "{e}");
        let gained = new
            .load_all_gaining(dir.path(), &[PREFIX_SUMMARY_WEIGHT])
            .unwrap();
        assert_eq!(gained, [PREFIX_SUMMARY_WEIGHT]);
        let (a, b) = (old.var_store().variables(), new.var_store().variables());
        assert_eq!(b.len(), a.len() + 1);
        for (name, t) in &a {
            assert!(t.equal(&b[name]), "{name}");
        }
        assert_eq!(
            b[PREFIX_SUMMARY_WEIGHT]
                .abs()
                .sum(Kind::Float)
                .double_value(&[]),
            0.0
        );
        // From a directory that has it, nothing is gained: all is loaded.
        let dir2 = tempfile::tempdir().unwrap();
        new.save_dir(dir2.path()).unwrap();
        assert!(new
            .load_all_gaining(dir2.path(), &[PREFIX_SUMMARY_WEIGHT])
            .unwrap()
            .is_empty());
    }

    fn tokens(m: &AdaWam, text: &str, b: i64) -> TokenBatch {
        let ids = m.tokenizer().encode("t", text).unwrap();
        let (ids, mask) = m.tokenizer().padded(&ids);
        let l = ids.len() as i64;
        TokenBatch {
            ids: Tensor::from_slice(&ids).view([1, l]).repeat([b, 1]),
            mask: Tensor::from_slice(&mask).view([1, l]).repeat([b, 1]),
        }
    }

    fn stage1(m: &AdaWam) -> Stage1Batch {
        tch::manual_seed(0);
        let cfg = m.config();
        let (b, cams) = (4i64, cfg.observation.cameras.len() as i64);
        let (h, w) = (
            cfg.observation.image_height as i64,
            cfg.observation.image_width as i64,
        );
        let t = cfg.video_dit.history_frames as i64;
        let k = cfg.video_dit.future_frames as i64;
        let img = |f: &[i64]| Tensor::rand(f, (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0;
        Stage1Batch {
            images: img(&[b, cams, 3, h, w]),
            past_images: img(&[b, t - 1, cams, 3, h, w]),
            history_mask: Tensor::from_slice(&[false, true, true, true, true, true, true, true])
                .view([b, t]),
            future_images: img(&[b, k, cams, 3, h, w]),
            state: Tensor::randn(
                [b, cfg.observation.state_dim as i64],
                (Kind::Float, tch::Device::Cpu),
            ),
            actions: Tensor::randn(
                [b, cfg.action.chunk_len as i64, cfg.action.action_dim as i64],
                (Kind::Float, tch::Device::Cpu),
            ),
            task: tokens(m, "put the red cube in the bowl", b),
            subtask_in_force: tokens(m, "pick up the red cube", b),
            subtask: tokens(m, "put the red cube in the bowl", b),
            text_label: Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0]),
            visual_label: Tensor::from_slice(&[0.0f32, 1.0, 0.0, 1.0]),
            with_foresight: Tensor::from_slice(&[true, false, true, false]),
            given: Tensor::from_slice(&[0i64, 3, 0, 0]),
        }
    }

    #[test]
    fn stage1_steps_reduce_the_loss_on_a_fixed_batch() {
        let m = model();
        let batch = stage1(&m);
        let w = Stage1Weights {
            video_fm: 1.0,
            action_fm: 1.0,
            bce_text: 0.5,
            bce_visual: 0.5,
            reconstruction: 1.0,
            latent_scale: 0.1,
            action_draws: 2,
        };
        let mut opt = tch::nn::AdamW::default()
            .build(m.var_store(), 1e-3)
            .unwrap();
        // Fixed noise draws per evaluation, so the comparison is of parameters only.
        let eval = |m: &AdaWam| {
            tch::manual_seed(11);
            let l = tch::no_grad(|| m.stage1_loss(&batch, &w));
            (l.router_text + l.router_visual, l.reconstruction)
        };
        let before = eval(&m);
        for i in 0..30 {
            tch::manual_seed(100 + i);
            let l = m.stage1_loss(&batch, &w);
            assert!(l.video_fm.is_finite() && l.action_fm.is_finite());
            opt.backward_step(&l.total);
        }
        let after = eval(&m);
        assert!(after.0 < before.0, "router BCE {before:?} -> {after:?}");
        assert!(after.1 < before.1, "reconstruction {before:?} -> {after:?}");
    }

    #[test]
    fn a_term_at_weight_zero_is_not_computed_and_only_the_video_dit_reads_the_history() {
        let m = model();
        let batch = stage1(&m);
        let action_only = Stage1Weights::action_only(2);
        let at = |w: &Stage1Weights, b: &Stage1Batch| {
            tch::manual_seed(5);
            tch::no_grad(|| m.stage1_loss(b, w))
        };
        let l = at(&action_only, &batch);
        assert!(l.video_fm.is_nan() && l.reconstruction.is_nan());
        assert!(l.action_fm.is_finite() && l.router_text.is_finite());
        let total = f64::try_from(&l.total).unwrap();
        assert!(
            (total - l.action_fm).abs() < 1e-6,
            "{total} vs {}",
            l.action_fm
        );
        // The history frames are not read when the VideoDiT is off (NaN
        // there leaves every computed term finite), and are when it is on.
        let full = Stage1Weights {
            video_fm: 1.0,
            ..action_only
        };
        let mut batch = batch;
        batch.past_images = batch.past_images.full_like(f64::NAN);
        let l = at(&action_only, &batch);
        assert!(l.action_fm.is_finite() && f64::try_from(&l.total).unwrap().is_finite());
        assert!(at(&full, &batch).video_fm.is_nan());
        // Only the router: neither DiT runs, and its BCE is the total.
        let router_only = Stage1Weights {
            action_fm: 0.0,
            bce_visual: 1.0,
            ..action_only
        };
        let r = at(&router_only, &batch);
        assert!(r.action_fm.is_nan() && r.video_fm.is_nan());
        let total = f64::try_from(&r.total).unwrap();
        assert!((total - r.router_visual).abs() < 1e-6);
    }

    #[test]
    fn stage2_trains_only_the_reasoner_and_learns_a_subtask() {
        let m = model();
        let s1 = stage1(&m);
        let s1_images = s1.images.shallow_clone();
        let s1_past = s1.past_images.shallow_clone();
        let s1_mask = s1.history_mask.shallow_clone();
        let s1_task = TokenBatch {
            ids: s1.task.ids.shallow_clone(),
            mask: s1.task.mask.shallow_clone(),
        };
        let target = m.tokenizer().encode("t", "pick up the red cube").unwrap();
        let len = target.len() as i64;
        let batch = Stage2Batch {
            images: s1_images,
            past_images: s1_past,
            history_mask: s1_mask,
            task: s1_task,
            target_ids: Tensor::from_slice(&target).view([1, len]).repeat([4, 1]),
            target_len: vec![len; 4],
        };
        // A few stage-1 steps first, so every parameter has a gradient and
        // AdamW state from stage 1, as in the real two-stage run.
        let w = Stage1Weights {
            video_fm: 1.0,
            action_fm: 1.0,
            bce_text: 0.5,
            bce_visual: 0.5,
            reconstruction: 1.0,
            latent_scale: 0.1,
            action_draws: 2,
        };
        let mut opt1 = tch::nn::AdamW::default()
            .build(m.var_store(), 1e-3)
            .unwrap();
        for _ in 0..2 {
            let l = m.stage1_loss(&s1, &w);
            opt1.backward_step(&l.total);
        }
        drop(opt1);
        let kept = m.freeze_all_but("text_reasoner.");
        assert!(kept > 0);
        let frozen: Vec<(String, Tensor)> = m
            .var_store()
            .variables()
            .into_iter()
            .filter(|(n, _)| !n.starts_with("text_reasoner."))
            .map(|(n, t)| (n, t.copy()))
            .collect();
        let mut opt = tch::nn::AdamW::default()
            .build(m.var_store(), 3e-3)
            .unwrap();
        let first = f64::try_from(m.stage2_loss(&batch)).unwrap();
        for _ in 0..60 {
            let l = m.stage2_loss(&batch);
            opt.backward_step(&l);
        }
        let last = f64::try_from(m.stage2_loss(&batch)).unwrap();
        assert!(last < first * 0.2, "NLL {first} -> {last}");
        let vars = m.var_store().variables();
        for (n, t) in frozen {
            assert!(t.equal(&vars[&n]), "{n} changed while frozen");
        }
        let decoded = m.stage2_decode(&batch).unwrap();
        assert_eq!(decoded[0], "pick up the red cube");
    }
}
