//! A robot control loop against a running server (`scripts/serve.sh`):
//! one action per tick from a brokered session over gRPC.
//!
//! `cargo run -p adawam-client --example robot_loop -- http://127.0.0.1:50051`

use adawam_client::{
    ActionChunkBroker, BrokeredSession, Client, Image, Merge, Observation, SessionConfig,
};

fn camera_frame(tick: usize) -> Image {
    Image::Raw {
        height: 64,
        width: 64,
        channels: 3,
        data: vec![(tick % 256) as u8; 64 * 64 * 3],
    }
}

#[tokio::main]
async fn main() -> Result<(), adawam_client::ClientError> {
    let url = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
    let client = Client::grpc(url).await?;
    let session = client
        .create_session(SessionConfig {
            task: "put the red cube in the basket".into(),
            mode: "adaptive".into(),
            seed: 7,
        })
        .await?;
    println!("session {}", session.id());
    let mut robot = BrokeredSession::new(
        session,
        ActionChunkBroker::new(4, Merge::WeightedAverage { new_weight: 0.5 }),
    );
    for tick in 0..40 {
        let action = robot
            .tick(|| Observation {
                images: vec![
                    ("front".into(), camera_frame(tick)),
                    ("wrist".into(), camera_frame(tick / 2)),
                ],
                state: vec![0.0; 8],
                client_timestamp: None,
                prefix: None,
            })
            .await?;
        println!(
            "tick {tick:>2}: {:?}",
            action
                .iter()
                .map(|v| (v * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>()
        );
    }
    robot.session().clone().close().await?;
    Ok(())
}
