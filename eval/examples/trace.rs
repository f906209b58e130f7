//! Traces episodes chunk by chunk against a running server, to see how a
//! policy fails: for each chunk, the gripper, the current subtask's target,
//! the distance to it, and the motion the executed actions add up to.
//!
//! ```sh
//! cargo run --release -p adawam-eval --example trace -- http://127.0.0.1:8080 adaptive 2000000 2
//! ```

use adawam_client::{Client, SessionConfig};
use adawam_eval::observation;
use adawam_world::task::Split;
use adawam_world::World;

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let url = args.get(1).map_or("http://127.0.0.1:8080", String::as_str);
    let mode = args.get(2).map_or("adaptive", String::as_str);
    let first: u64 = args.get(3).map_or(Ok(2_000_000), |s| s.parse())?;
    let count: u64 = args.get(4).map_or(Ok(2), |s| s.parse())?;
    let client = Client::http(url);
    // The stride the served model was trained to be executed at.
    let info = client.model_info().await?;
    let stride = info.execute_len.unwrap_or(info.chunk_len);
    for seed in first..first + count {
        let mut world = World::new(seed, Split::Seen);
        let task = world.instruction();
        println!("world {seed}: {task}");
        let session = client
            .create_session(SessionConfig {
                task,
                mode: mode.into(),
                seed,
            })
            .await?;
        while !world.finished() {
            let chunk = session.act(&observation(&world, 64)).await?;
            let g = world.scene.gripper.pos;
            let target = world.target_xy().unwrap_or([f32::NAN; 2]);
            let (mut dx, mut dy, mut dz) = (0.0, 0.0, 0.0);
            for j in 0..stride.min(chunk.horizon) {
                let a = chunk.action(j);
                dx += a[0].clamp(-0.04, 0.04);
                dy += a[1].clamp(-0.04, 0.04);
                dz += a[2].clamp(-0.04, 0.04);
            }
            let last_grip = chunk.action(stride.min(chunk.horizon) - 1)[6];
            println!(
                "  t {:3} done {} g ({:.3}, {:.3}, {:.3}) {} target ({:.3}, {:.3}) dist {:.3} | move ({:+.3}, {:+.3}, {:+.3}) want ({:+.3}, {:+.3}) grip {:+.2} tr {} vr {} '{}'",
                world.steps,
                world.done,
                g[0],
                g[1],
                g[2],
                if world.scene.gripper.closed { "closed" } else { "open  " },
                target[0],
                target[1],
                world.target_distance().unwrap_or(f32::NAN),
                dx,
                dy,
                dz,
                target[0] - g[0],
                target[1] - g[1],
                last_grip,
                u8::from(chunk.router.text),
                u8::from(chunk.router.visual),
                chunk.subtask
            );
            for j in 0..stride.min(chunk.horizon) {
                let ev = world.step(chunk.action(j));
                if ev != adawam_world::scene::Event::None {
                    let p = world.scene.gripper.pos;
                    println!(
                        "    {ev:?} at ({:.3}, {:.3}, {:.3}), target distance {:.3}",
                        p[0],
                        p[1],
                        p[2],
                        world.target_distance().unwrap_or(f32::NAN)
                    );
                }
                if world.finished() {
                    break;
                }
            }
        }
        println!("  success {} done {}", world.success(), world.done);
        session.close().await.ok();
    }
    Ok(())
}
