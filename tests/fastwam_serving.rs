//! End-to-end: a converted Fast-WAM release served by `adawam serve` over
//! real sockets on 127.0.0.1 (HTTP with reqwest, gRPC with tonic), against
//! the offline `adawam run` of the same directory, whose actions are
//! parity-tested against the PyTorch reference (`tests/cli.rs`).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use adawam_proto::v1 as pb;
use adawam_proto::v1::policy_service_client::PolicyServiceClient;
use base64::Engine;
use common::{adawam, metric, Server};
use serde_json::{json, Value as Json};

struct Release {
    _tmp: tempfile::TempDir,
    rel: std::path::PathBuf,
    model: String,
    task: String,
    state: Vec<f64>,
}

fn release() -> Release {
    let (tmp, rel) = common::fastwam_release();
    let (out, model) = common::convert_fastwam(&rel);
    assert!(
        out.status.success(),
        "convert: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let inputs: Json =
        serde_json::from_str(&std::fs::read_to_string(rel.join("inputs.json")).unwrap()).unwrap();
    Release {
        task: inputs["tasks"][0].as_str().unwrap().to_string(),
        state: inputs["states"][0]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect(),
        model: model.display().to_string(),
        rel,
        _tmp: tmp,
    }
}

impl Release {
    fn png(&self, name: &str) -> String {
        base64::engine::general_purpose::STANDARD
            .encode(std::fs::read(self.rel.join(name)).unwrap())
    }

    fn act_body(&self) -> Json {
        json!({
            "images": {"agentview": self.png("agentview0.png"), "wrist": self.png("wrist0.png")},
            "state": self.state,
        })
    }

    /// `adawam run` of `batch` samples with seeds `seed..seed + batch`:
    /// each sample's `H × A` actions.
    fn offline(&self, mode: &str, seed: u64, batch: usize) -> Vec<Vec<f64>> {
        let state: Vec<String> = self.state.iter().map(|v| v.to_string()).collect();
        let agent = format!("agentview={}", self.rel.join("agentview0.png").display());
        let wrist = format!("wrist={}", self.rel.join("wrist0.png").display());
        let out = adawam(&[
            "run",
            "--model-dir",
            &self.model,
            "--image",
            &agent,
            "--image",
            &wrist,
            "--state",
            &state.join(","),
            "--task",
            &self.task,
            "--mode",
            mode,
            "--seed",
            &seed.to_string(),
            "--batch",
            &batch.to_string(),
            "--json",
        ]);
        assert!(
            out.status.success(),
            "run: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| flat(&serde_json::from_str::<Json>(l).unwrap()["actions"]))
            .collect()
    }
}

fn flat(actions: &Json) -> Vec<f64> {
    actions
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

async fn get(c: &reqwest::Client, url: String) -> Json {
    c.get(url).send().await.unwrap().json().await.unwrap()
}

async fn post(c: &reqwest::Client, url: String, body: &Json) -> (u16, Json) {
    let r = c.post(url).json(body).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_converted_fastwam_release_serves_batched_sessions_with_the_offline_actions() {
    let r = release();
    let server = Server::start(&["--model-dir", &r.model, "--max-wait-us", "200000"]);
    let c = reqwest::Client::new();
    let base = server.http.clone();

    // The model as the APIs describe it.
    let info = get(&c, format!("{base}/v1/model")).await;
    assert_eq!(info["family"], "fastwam", "{info}");
    assert_eq!(info["name"], "fastwam-libero");
    assert_eq!(info["cameras"], json!(["agentview", "wrist"]));
    assert_eq!(
        (info["chunk_len"].as_u64(), info["action_dim"].as_u64()),
        (Some(32), Some(7))
    );
    let mut grpc = PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let pb_info = grpc
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(pb_info.name, "fastwam-libero");
    assert!(pb_info.config_json.contains("\"family\":\"fastwam\""));

    // A router-less model: no mode means action-only; adaptive is refused,
    // naming the field; forcing <TR> is refused.
    let (status, s) = post(
        &c,
        format!("{base}/v1/sessions"),
        &json!({"task": r.task, "seed": 5}),
    )
    .await;
    assert_eq!(status, 201, "{s}");
    assert_eq!(s["mode"], "action_only");
    for mode in ["adaptive", "forced:tr=1,vr=0"] {
        let (status, e) = post(
            &c,
            format!("{base}/v1/sessions"),
            &json!({"task": r.task, "mode": mode}),
        )
        .await;
        assert_eq!(status, 400, "{mode}: {e}");
        assert!(
            e["error"]["message"].as_str().unwrap().contains("mode"),
            "{e}"
        );
    }

    // Three sessions stepping at once are batched, and each gets the
    // actions the offline run computes for its seed.
    let want = r.offline("action_only", 10, 3);
    let mut ids = Vec::new();
    for seed in 10..13 {
        let (status, s) = post(
            &c,
            format!("{base}/v1/sessions"),
            &json!({"task": r.task, "seed": seed, "mode": "action_only"}),
        )
        .await;
        assert_eq!(status, 201, "{s}");
        ids.push(s["session_id"].as_str().unwrap().to_string());
    }
    let before = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let body = r.act_body();
    let replies = futures::future::join_all(
        ids.iter()
            .map(|id| post(&c, format!("{base}/v1/sessions/{id}/act"), &body)),
    )
    .await;
    let after = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for ((status, reply), want) in replies.iter().zip(&want) {
        assert_eq!(*status, 200, "{reply}");
        assert_eq!(reply["step"], 0);
        assert_eq!(reply["router"]["visual"], false);
        let got = flat(&reply["actions"]);
        assert!(max_diff(&got, want) < 1e-4, "{}", max_diff(&got, want));
    }
    let key = "adawam_batch_size_count{stage=\"perceive\"}";
    let batches = metric(&after, key) - metric(&before, key);
    assert!(
        batches < 3.0,
        "three concurrent steps ran in {batches} batches"
    );

    // IDM (<VR>) with dreams: the same actions as the offline IDM run, and
    // the dreamed frames cut back into the two cameras.
    let want = r.offline("always_visual", 20, 1);
    let (status, s) = post(
        &c,
        format!("{base}/v1/sessions"),
        &json!({"task": r.task, "seed": 20, "mode": "always_visual", "return_dreams": true}),
    )
    .await;
    assert_eq!(status, 201, "{s}");
    let id = s["session_id"].as_str().unwrap();
    let (status, reply) = post(&c, format!("{base}/v1/sessions/{id}/act"), &body).await;
    assert_eq!(status, 200, "{reply}");
    assert_eq!(reply["router"]["visual"], true);
    assert!(max_diff(&flat(&reply["actions"]), &want[0]) < 1e-4);
    let dreams = reply["dreams"].as_array().unwrap();
    assert_eq!(dreams.len(), 8 * 2, "8 future frames x 2 cameras");
    let png = base64::engine::general_purpose::STANDARD
        .decode(dreams[0]["png"].as_str().unwrap())
        .unwrap();
    let img = image::load_from_memory(&png).unwrap();
    assert_eq!((img.width(), img.height()), (224, 224));

    // The session advanced; a bad observation names its field and leaves it as it was.
    let (status, reply) = post(&c, format!("{base}/v1/sessions/{id}/act"), &body).await;
    assert_eq!((status, reply["step"].as_u64()), (200, Some(1)));
    let (status, e) = post(
        &c,
        format!("{base}/v1/sessions/{id}/act"),
        &json!({"images": {"agentview": r.png("agentview0.png")}, "state": r.state}),
    )
    .await;
    assert_eq!(status, 400, "{e}");
    assert!(
        e["error"]["message"].as_str().unwrap().contains("wrist"),
        "{e}"
    );
    let s = get(&c, format!("{base}/v1/sessions/{id}")).await;
    assert_eq!(s["step"], 2);
    server.terminate();
}
