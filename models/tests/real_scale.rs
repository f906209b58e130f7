//! The same code at the real-scale widths of `shared/reference/real-scale.md`
//! (VideoDiT 3072 wide with FFN 14336, text encoder 4096, text reasoner 2560,
//! ActionDiT 1024, 2 x 224x224 views giving 98 latent tokens of 48 channels,
//! H = 32). Depth is cut to one layer per module, the vocabulary to the
//! default word list, and the flow steps to one or two, so that one step fits
//! a CPU test; every width and token count is the real one.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use adawam_models::config::VocabConfig;
use adawam_models::{
    presets, tokenizer, AdaWam, ImageU8, Observation, ReasoningMode, StagedModel, StepRequest,
};

#[test]
fn real_scale_widths_run_a_full_step() {
    let mut cfg = presets::real_scale_libero();
    cfg.video_dit.layers = 1;
    cfg.action_dit.layers = 1;
    cfg.action_dit.context_layers = 1;
    cfg.text_reasoner.layers = 1;
    cfg.text_encoder.layers = 1;
    cfg.video_dit.flow.steps = 1;
    cfg.action_dit.flow.steps = 2;
    cfg.text_reasoner.max_new_tokens = 3;
    cfg.vocab = VocabConfig {
        size: 128,
        pad_token: "[PAD]".into(),
        bos_token: "[BOS]".into(),
        eos_token: "[EOS]".into(),
    };
    assert_eq!(cfg.tokens_per_frame(), 98);
    let tok = tokenizer::word_level_json(tokenizer::DEFAULT_WORDS);
    let m = AdaWam::build(cfg.clone(), tok.as_bytes(), tch::Device::Cpu).unwrap();
    let spec = &cfg.observation;
    let img = ImageU8::from_fn(spec.image_height, spec.image_width, |r, c| {
        [(r % 256) as u8, (c % 256) as u8, 50]
    });
    let obs = m
        .prepare(&Observation {
            images: spec
                .cameras
                .iter()
                .map(|c| (c.clone(), img.clone()))
                .collect(),
            state: vec![0.0; spec.state_dim],
        })
        .unwrap();
    let ep = m
        .new_episode("put the cream cheese in the bowl", 0)
        .unwrap();
    let out = m
        .step(&[StepRequest {
            episode: &ep,
            observation: &obs,
            mode: ReasoningMode::Forced {
                text: true,
                visual: true,
            },
            return_dreams: true,
        }])
        .unwrap()
        .remove(0);
    assert_eq!((out.chunk.horizon, out.chunk.action_dim), (32, 7));
    assert!(out.chunk.actions.iter().all(|v| v.is_finite()));
    assert_eq!(out.chunk.dreams.len(), cfg.video_dit.future_frames * 2);
    assert_eq!(out.chunk.dreams[0].image.height, 224);
}
