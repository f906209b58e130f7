//! How a sample's `<TR>` and `<VR>` bits are decided (paper §4's variants):
//! the router, one module off, both off or on, or forced bits.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// How a sample's `<TR>` and `<VR>` bits are decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReasoningMode {
    /// AdaWAM: the router decides both bits.
    #[default]
    Adaptive,
    /// Video-action joint prediction every chunk (Motus, LingBot-VA):
    /// `<VR>` always on; `<TR>` from the router.
    AlwaysVisual,
    /// Fast-WAM style: neither module runs; the subtask stays the task.
    ActionOnly,
    /// The paper's "w/o T.R.": `<TR>` off (subtask = task), `<VR>` from the router.
    NoTextReasoning,
    /// The paper's "w/o V.R.": `<VR>` off, `<TR>` from the router.
    NoVisualReasoning,
    /// Both bits fixed by the caller.
    Forced {
        /// `<TR>`.
        text: bool,
        /// `<VR>`.
        visual: bool,
    },
}

impl ReasoningMode {
    /// The five named modes (those without caller-fixed bits).
    pub const NAMED: [ReasoningMode; 5] = [
        ReasoningMode::Adaptive,
        ReasoningMode::AlwaysVisual,
        ReasoningMode::ActionOnly,
        ReasoningMode::NoTextReasoning,
        ReasoningMode::NoVisualReasoning,
    ];

    /// `(<TR>, <VR>)` given the router's own bits.
    pub fn decide(self, router_text: bool, router_visual: bool) -> (bool, bool) {
        match self {
            ReasoningMode::Adaptive => (router_text, router_visual),
            ReasoningMode::AlwaysVisual => (router_text, true),
            ReasoningMode::ActionOnly => (false, false),
            ReasoningMode::NoTextReasoning => (false, router_visual),
            ReasoningMode::NoVisualReasoning => (router_text, false),
            ReasoningMode::Forced { text, visual } => (text, visual),
        }
    }
}

impl fmt::Display for ReasoningMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReasoningMode::Adaptive => f.write_str("adaptive"),
            ReasoningMode::AlwaysVisual => f.write_str("always_visual"),
            ReasoningMode::ActionOnly => f.write_str("action_only"),
            ReasoningMode::NoTextReasoning => f.write_str("no_text_reasoning"),
            ReasoningMode::NoVisualReasoning => f.write_str("no_visual_reasoning"),
            ReasoningMode::Forced { text, visual } => {
                write!(f, "forced:tr={},vr={}", u8::from(*text), u8::from(*visual))
            }
        }
    }
}

impl FromStr for ReasoningMode {
    type Err = String;
    /// Parses the [`Display`](fmt::Display) forms; `forced:tr=B,vr=B` with B in {0, 1}.
    fn from_str(s: &str) -> Result<Self, String> {
        let err = || {
            format!(
                "mode `{s}`: expected adaptive, always_visual, action_only, no_text_reasoning, \
                 no_visual_reasoning or forced:tr=0|1,vr=0|1"
            )
        };
        if let Some(m) = ReasoningMode::NAMED.iter().find(|m| m.to_string() == s) {
            return Ok(*m);
        }
        let rest = s.strip_prefix("forced:").ok_or_else(err)?;
        let mut text = None;
        let mut visual = None;
        for part in rest.split(',') {
            let (k, v) = part.split_once('=').ok_or_else(err)?;
            let bit = match v {
                "0" | "false" => false,
                "1" | "true" => true,
                _ => return Err(err()),
            };
            match k {
                "tr" => text = Some(bit),
                "vr" => visual = Some(bit),
                _ => return Err(err()),
            }
        }
        match (text, visual) {
            (Some(text), Some(visual)) => Ok(ReasoningMode::Forced { text, visual }),
            _ => Err(err()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_round_trip_and_decide_as_named() {
        for m in ReasoningMode::NAMED {
            assert_eq!(m.to_string().parse::<ReasoningMode>(), Ok(m));
        }
        let f = ReasoningMode::Forced {
            text: true,
            visual: false,
        };
        assert_eq!(f.to_string(), "forced:tr=1,vr=0");
        assert_eq!(
            "forced:vr=1,tr=0".parse(),
            Ok(ReasoningMode::Forced {
                text: false,
                visual: true
            })
        );
        assert!("forced:tr=1".parse::<ReasoningMode>().is_err());
        assert!("sometimes"
            .parse::<ReasoningMode>()
            .unwrap_err()
            .contains("sometimes"));

        use ReasoningMode::*;
        for (rt, rv) in [(false, false), (true, false), (false, true), (true, true)] {
            assert_eq!(Adaptive.decide(rt, rv), (rt, rv));
            assert_eq!(AlwaysVisual.decide(rt, rv), (rt, true));
            assert_eq!(ActionOnly.decide(rt, rv), (false, false));
            assert_eq!(NoTextReasoning.decide(rt, rv), (false, rv));
            assert_eq!(NoVisualReasoning.decide(rt, rv), (rt, false));
            assert_eq!(
                Forced {
                    text: true,
                    visual: true
                }
                .decide(rt, rv),
                (true, true)
            );
        }
    }
}
