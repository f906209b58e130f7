//! The checkpoint's own chat template, checked at load against the prompt
//! this port builds ([`Processor::prompt_text`]).
//!
//! A Qwen3-VL directory carries its Jinja chat template in
//! `chat_template.jinja`, `chat_template.json` (`{"chat_template": …}`) or
//! `tokenizer_config.json` (`chat_template`: a string, or a list of named
//! templates whose `default` is used), read in that order. It is rendered
//! as transformers renders it (Jinja with `trim_blocks` and
//! `lstrip_blocks`, Python's string methods, `raise_exception`) for the
//! shape of every reasoner prompt — one user message of two images and a
//! text, the assistant's turn opened — and must give exactly the text the
//! port builds, or the load fails naming the file and both texts. A
//! directory without a template is taken as is (the port's prompt is
//! documented in [`super::processor`]).

use std::path::Path;

use minijinja::{Environment, Error, ErrorKind};
use serde::Deserialize;
use serde_json::json;

use super::processor::Processor;
use crate::error::{ConfigError, ModelError};

/// The files a template may be in, in the order read.
pub const TEMPLATE_FILES: [&str; 3] = [
    "chat_template.jinja",
    "chat_template.json",
    "tokenizer_config.json",
];

/// The text of the rendered check (any text without special tokens).
const PROBE_TEXT: &str = "Task: probe\nCurrent subtask: probe\nWhat is the next subtask?";

#[derive(Deserialize)]
#[serde(untagged)]
enum TemplateField {
    One(String),
    Named(Vec<NamedTemplate>),
}

#[derive(Deserialize)]
struct NamedTemplate {
    name: String,
    template: String,
}

#[derive(Deserialize)]
struct WithTemplate {
    chat_template: Option<TemplateField>,
}

/// The template of `dir` and the file it came from, if it has one.
pub fn read(dir: &Path) -> Result<Option<(String, String)>, ModelError> {
    for file in TEMPLATE_FILES {
        let path = dir.join(file);
        if !path.is_file() {
            continue;
        }
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
        if file.ends_with(".jinja") {
            return Ok(Some((text, file.to_string())));
        }
        let parsed: WithTemplate = serde_json::from_str(&text).map_err(|e| ConfigError::Parse {
            field: format!("{file}: chat_template"),
            reason: e.to_string(),
        })?;
        match parsed.chat_template {
            Some(TemplateField::One(t)) => return Ok(Some((t, file.to_string()))),
            Some(TemplateField::Named(list)) => {
                let t = list
                    .into_iter()
                    .find(|n| n.name == "default")
                    .ok_or_else(|| {
                        ConfigError::invalid(
                            format!("{file}: chat_template"),
                            "a list of named templates without `default`",
                        )
                    })?;
                return Ok(Some((t.template, file.to_string())));
            }
            None => continue,
        }
    }
    Ok(None)
}

/// `template` rendered for one user message of `images` images and `text`,
/// with the assistant's turn opened.
pub fn render(template: &str, images: usize, text: &str) -> Result<String, Error> {
    let mut env = Environment::new();
    env.set_trim_blocks(true);
    env.set_lstrip_blocks(true);
    env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
    env.add_function("raise_exception", |msg: String| -> Result<String, Error> {
        Err(Error::new(ErrorKind::InvalidOperation, msg))
    });
    env.add_template("chat", template)?;
    let mut content: Vec<serde_json::Value> =
        (0..images).map(|_| json!({"type": "image"})).collect();
    content.push(json!({"type": "text", "text": text}));
    env.get_template("chat")?.render(json!({
        "messages": [{"role": "user", "content": content}],
        "add_generation_prompt": true,
    }))
}

/// Checks `template` (read from `file`) against the port's prompt.
pub fn check(template: &str, file: &str) -> Result<(), ModelError> {
    let field = format!("{file}: chat_template");
    let got = render(template, 2, PROBE_TEXT)
        .map_err(|e| ConfigError::invalid(field.clone(), format!("does not render: {e:#}")))?;
    let want = Processor::prompt_text(&[1, 1], PROBE_TEXT);
    if got != want {
        return Err(ConfigError::invalid(
            field,
            format!(
                "renders {got:?} for a user turn of two images and a text, where this server builds {want:?}: the prompt template does not match the checkpoint"
            ),
        )
        .into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A compact ChatML template with images (a richer one in Qwen's
    /// style is checked against transformers in
    /// `models/tests/qwen3_vl_parity.rs`).
    const CHATML: &str = "{% for m in messages %}<|im_start|>{{ m.role }}\n\
        {% for c in m.content %}{% if c.type == 'image' %}<|vision_start|><|image_pad|><|vision_end|>\
        {% else %}{{ c.text.strip() }}{% endif %}{% endfor %}<|im_end|>\n{% endfor %}\
        {% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}";

    #[test]
    fn a_chatml_template_with_images_renders_the_ports_prompt() {
        check(CHATML, "chat_template.jinja").expect("matches");
        assert_eq!(
            render(CHATML, 1, " hi ").unwrap(),
            Processor::prompt_text(&[1], "hi")
        );
    }

    #[test]
    fn a_template_that_differs_is_refused_naming_the_file_and_both_texts() {
        let system = format!(
            "{{{{- '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}}}{CHATML}"
        );
        let e = check(&system, "tokenizer_config.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tokenizer_config.json: chat_template")
                && e.contains("You are a helpful assistant.")
                && e.contains("does not match the checkpoint"),
            "{e}"
        );
        let e = check("{% for m in messages %}", "chat_template.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("chat_template.json: chat_template") && e.contains("does not render"),
            "{e}"
        );
    }

    #[test]
    fn the_template_is_read_from_the_first_file_that_has_one() {
        let dir = tempfile::tempdir().unwrap();
        assert!(read(dir.path()).unwrap().is_none());
        std::fs::write(
            dir.path().join("tokenizer_config.json"),
            r#"{"chat_template": [{"name": "tool_use", "template": "x"}, {"name": "default", "template": "d"}]}"#,
        )
        .unwrap();
        assert_eq!(
            read(dir.path()).unwrap(),
            Some(("d".into(), "tokenizer_config.json".into()))
        );
        std::fs::write(
            dir.path().join("chat_template.json"),
            r#"{"chat_template": "j"}"#,
        )
        .unwrap();
        assert_eq!(
            read(dir.path()).unwrap(),
            Some(("j".into(), "chat_template.json".into()))
        );
        std::fs::write(dir.path().join("chat_template.jinja"), "k").unwrap();
        assert_eq!(
            read(dir.path()).unwrap(),
            Some(("k".into(), "chat_template.jinja".into()))
        );
    }
}
