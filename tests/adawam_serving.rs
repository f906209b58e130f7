//! End-to-end: an AdaWAM model directory (the Fast-WAM backbone with a
//! router and a Qwen3-VL text reasoner), made by `adawam convert-fastwam
//! --text-reasoner` from a tiny random release
//! (`models/tests/fastwam/release.py`, `adawam_checkpoint.py`) and a tiny
//! random Qwen3-VL in the hub's layout (`models/tests/qwen3_vl/reference.py`),
//! served by `adawam serve` on 127.0.0.1 and stepped over HTTP in all six
//! modes: the router decides the bits, `<TR>` makes the reasoner write the
//! subtask the session then keeps, and a cut answer is reported in the reply
//! and in `adawam_subtask_truncated_total`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use base64::Engine;
use common::{metric, Server};
use serde_json::{json, Value as Json};

async fn get(c: &reqwest::Client, url: String) -> String {
    c.get(url).send().await.unwrap().text().await.unwrap()
}

async fn post(c: &reqwest::Client, url: String, body: &Json) -> (u16, Json) {
    let r = c.post(url).json(body).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_adawam_directory_serves_all_six_modes_and_the_reasoner_writes_the_subtask() {
    let (tmp, rel) = common::fastwam_release();
    common::model_script(
        "fastwam/adawam_checkpoint.py",
        &[rel.as_os_str(), "24".as_ref()],
    );
    let qwen = tmp.path().join("qwen");
    common::model_script("qwen3_vl/reference.py", &[&qwen]);
    let model = tmp.path().join("adawam");
    let out = common::convert_fastwam_with(
        &rel,
        "adawam.pt",
        &["--text-reasoner", &qwen.display().to_string()],
        &model,
    );
    assert!(
        out.status.success(),
        "convert: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A short answer budget, so the tiny reasoner (which never emits EOS
    // in these rows) is cut, as a real one is when its limit is too low.
    let cfg = model.join("config.json");
    let mut v: Json = serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    v["adawam"]["text_reasoner"]["max_new_tokens"] = 5.into();
    std::fs::write(&cfg, serde_json::to_string_pretty(&v).unwrap()).unwrap();

    let server = Server::start(&[
        "--model-dir",
        &model.display().to_string(),
        "--max-wait-us",
        "20000",
    ]);
    let c = reqwest::Client::new();
    let base = server.http.clone();
    let info: Json = serde_json::from_str(&get(&c, format!("{base}/v1/model")).await).unwrap();
    assert_eq!(info["family"], "adawam", "{info}");
    assert_eq!(info["name"], "adawam-libero", "{info}");

    let png = |name: &str| {
        base64::engine::general_purpose::STANDARD.encode(std::fs::read(rel.join(name)).unwrap())
    };
    let inputs: Json =
        serde_json::from_str(&std::fs::read_to_string(rel.join("inputs.json")).unwrap()).unwrap();
    let task = inputs["tasks"][0].as_str().unwrap().to_string();
    let body = json!({
        "images": {"agentview": png("agentview0.png"), "wrist": png("wrist0.png")},
        "state": inputs["states"][0],
    });

    // A session that names no mode is adaptive: the router decides.
    let (status, s) = post(
        &c,
        format!("{base}/v1/sessions"),
        &json!({"task": task, "seed": 3}),
    )
    .await;
    assert_eq!(status, 201, "{s}");
    assert_eq!(s["mode"], "adaptive");
    let id = s["session_id"].as_str().unwrap().to_string();
    let (status, a) = post(&c, format!("{base}/v1/sessions/{id}/act"), &body).await;
    assert_eq!(status, 200, "{a}");
    let (tp, vp) = (
        a["router"]["text_prob"].as_f64().unwrap(),
        a["router"]["visual_prob"].as_f64().unwrap(),
    );
    assert!(tp > 0.0 && tp < 1.0 && vp > 0.0 && vp < 1.0, "{a}");
    assert_eq!(a["router"]["text"].as_bool(), Some(tp > 0.5), "{a}");
    assert_eq!(a["router"]["visual"].as_bool(), Some(vp > 0.5), "{a}");

    // Every mode runs and applies its bits.
    let mut subtask_written = None;
    for (mode, text, visual) in [
        ("action_only", Some(false), Some(false)),
        ("always_visual", None, Some(true)),
        ("no_text_reasoning", Some(false), None),
        ("no_visual_reasoning", None, Some(false)),
        ("forced:tr=1,vr=1", Some(true), Some(true)),
    ] {
        let (status, s) = post(
            &c,
            format!("{base}/v1/sessions"),
            &json!({"task": task, "seed": 3, "mode": mode}),
        )
        .await;
        assert_eq!(status, 201, "{mode}: {s}");
        let sid = s["session_id"].as_str().unwrap().to_string();
        let (status, a) = post(&c, format!("{base}/v1/sessions/{sid}/act"), &body).await;
        assert_eq!(status, 200, "{mode}: {a}");
        let r = &a["router"];
        if let Some(t) = text {
            assert_eq!(r["text"].as_bool(), Some(t), "{mode}: {a}");
        }
        if let Some(vb) = visual {
            assert_eq!(r["visual"].as_bool(), Some(vb), "{mode}: {a}");
        }
        assert_eq!(
            r["text_prob"].as_f64(),
            Some(tp),
            "{mode}: the router still reports"
        );
        if r["text"] == true {
            let sub = a["subtask"].as_str().unwrap();
            assert_ne!(sub, task, "{mode}: the reasoner wrote a subtask");
            assert_eq!(r["subtask_truncated"], true, "{mode}: {a}");
            subtask_written = Some((sid.clone(), sub.to_string()));
        } else {
            assert_eq!(a["subtask"], task.as_str(), "{mode}");
            assert_eq!(r["subtask_truncated"], false, "{mode}: {a}");
        }
    }
    // The session keeps the subtask the reasoner wrote.
    let (sid, sub) = subtask_written.unwrap();
    let view: Json =
        serde_json::from_str(&get(&c, format!("{base}/v1/sessions/{sid}")).await).unwrap();
    assert_eq!(view["subtask"], sub.as_str(), "{view}");
    let text = get(&c, format!("{base}/metrics")).await;
    assert!(
        metric(&text, "adawam_subtask_truncated_total") >= 1.0,
        "{text}"
    );
    assert!(metric(&text, "adawam_router_fires_total{bit=\"text\"}") >= 1.0);
    drop(server);

    // The device memory plan: on a device sized for two and a half
    // sessions beside the weights, buffers and one batch, a third session
    // is refused with a 429 that names the plan; on one with room for a
    // batch of 1 only, --max-batch 4 fails the start-up, naming the parts
    // and the batch that fits.
    let plan = info["memory_plan"].clone();
    let bytes = |k: &str| plan[k].as_u64().unwrap_or_else(|| panic!("{k}: {plan}"));
    let te = &v["pipeline"]["text_encoder"];
    let (max_len, text_dim) = (
        te["max_len"].as_u64().unwrap(),
        v["text_dim"].as_u64().unwrap(),
    );
    assert_eq!(
        bytes("per_session_bytes"),
        2 * (max_len + 1) * text_dim * 4,
        "two cached f32 prompt embeddings and their averages per session: {plan}"
    );
    for k in [
        "weights_bytes",
        "reserved_bytes",
        "fast_row_bytes",
        "visual_row_bytes",
        "text_row_bytes",
    ] {
        assert!(bytes(k) > 0, "{k}: {plan}");
    }
    assert_eq!(info["session_limit"], 10_000, "{info}");
    assert_eq!(info["session_limit_bound"], "--max-sessions", "{info}");
    // One row of each stage at --max-batch 1.
    let fixed = bytes("weights_bytes")
        + bytes("reserved_bytes")
        + bytes("fast_row_bytes")
        + bytes("visual_row_bytes")
        + bytes("text_row_bytes");
    let device_gb = |sessions_bytes: u64| format!("{}", (fixed + sessions_bytes) as f64 / 1e9);
    let two = device_gb(bytes("per_session_bytes") * 5 / 2);
    let server = Server::start(&[
        "--model-dir",
        &model.display().to_string(),
        "--max-batch",
        "1",
        "--device-memory-gb",
        &two,
        "--device-memory-utilization",
        "1",
    ]);
    let base = server.http.clone();
    let info: Json = serde_json::from_str(&get(&c, format!("{base}/v1/model")).await).unwrap();
    assert_eq!(info["session_limit"], 2, "{info}");
    assert!(
        info["session_limit_bound"]
            .as_str()
            .unwrap()
            .contains("device memory plan"),
        "{info}"
    );
    let text = get(&c, format!("{base}/metrics")).await;
    assert_eq!(metric(&text, "adawam_session_limit"), 2.0, "{text}");
    let new_session = json!({"task": task});
    let create = || post(&c, format!("{base}/v1/sessions"), &new_session);
    let mut held = Vec::new();
    for _ in 0..2 {
        let (status, s) = create().await;
        assert_eq!(status, 201, "{s}");
        held.push(s["session_id"].as_str().unwrap().to_string());
    }
    let (status, e) = create().await;
    assert_eq!(status, 429, "{e}");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("maximum of 2 sessions") && msg.contains("device memory plan"),
        "{msg}"
    );
    // Both sessions still step; closing one makes room.
    for id in &held {
        let (status, a) = post(&c, format!("{base}/v1/sessions/{id}/act"), &body).await;
        assert_eq!(status, 200, "{a}");
    }
    let r = c
        .delete(format!("{base}/v1/sessions/{}", held[0]))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    assert_eq!(create().await.0, 201);
    drop(server);

    let out = common::serve_command(&[
        "--model-dir",
        &model.display().to_string(),
        "--max-batch",
        "4",
        "--device-memory-gb",
        &device_gb(bytes("per_session_bytes") * 3 / 2),
        "--device-memory-utilization",
        "1",
    ])
    .output()
    .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("does not fit")
            && err.contains("a batch of 4")
            && err.contains("a batch of at most 1 (--max-batch) fits"),
        "{err}"
    );
}
