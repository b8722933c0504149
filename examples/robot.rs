//! A robot-side client: fetches the latest policy of a channel, runs it on
//! board (the engine's own sensor and network, no server round trip per
//! step), keeps acting when the link drops, and switches to a new version as
//! soon as one is published (WatchPolicy).
//!
//! cargo run --release --example robot -- http://127.0.0.1:50051 CHANNEL

use std::sync::{Arc, Mutex};
use std::time::Duration;

use sweep::engine::env::{ACTIONS, EnvState, World};
use sweep::engine::policy::{self, OUTPUTS, Policy, Shape};
use sweep::engine::rng::Rng;
use sweep::engine::spec::Experiment;
use sweep::service::grpc::pb;
use sweep::service::grpc::pb::policy_service_client::PolicyServiceClient;

/// What the robot runs: the policy and how to build its observations.
struct OnBoard {
    version: u64,
    experiment: Experiment,
    net: Policy,
}

fn load(p: &pb::Policy) -> Result<OnBoard, String> {
    let experiment = Experiment::from_json(&p.spec_json).map_err(|e| e.to_string())?;
    let shape = Shape { inputs: p.inputs as usize, hidden: p.hidden as usize };
    if p.weights.len() != shape.params() {
        return Err(format!("policy has {} weights, expected {}", p.weights.len(), shape.params()));
    }
    if sweep::engine::experiment::parameters_sha256(&p.weights) != p.sha256 {
        return Err("weights do not match their sha256".into());
    }
    Ok(OnBoard { version: p.version, experiment, net: Policy::new(shape, &p.weights) })
}

/// Keeps `current` up to date from the server; reconnects with backoff.
async fn follow(server: String, channel: String, current: Arc<Mutex<Option<OnBoard>>>) {
    let mut backoff = Duration::from_millis(200);
    loop {
        let stream = async {
            let mut client = PolicyServiceClient::connect(server.clone()).await?;
            let mut updates =
                client.watch_policy(pb::WatchPolicyRequest { channel: channel.clone() }).await?.into_inner();
            while let Some(p) = updates.message().await? {
                match load(&p) {
                    Ok(board) => {
                        eprintln!("robot: now running {}@{} ({})", p.channel, p.version, &p.sha256[..12]);
                        if let Ok(mut slot) = current.lock() {
                            *slot = Some(board);
                        }
                    }
                    Err(e) => eprintln!("robot: ignoring version {}: {e}", p.version),
                }
            }
            Ok::<(), Box<dyn std::error::Error + Send + Sync>>(())
        };
        match stream.await {
            Ok(()) => eprintln!("robot: watch ended; reconnecting"),
            Err(e) => eprintln!("robot: link down ({e}); acting on board, retrying in {backoff:?}"),
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(10));
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let mut args = std::env::args().skip(1);
    let server = args.next().unwrap_or_else(|| "http://127.0.0.1:50051".into());
    let channel = args.next().unwrap_or_else(|| "latest".into());
    let current = Arc::new(Mutex::new(None));
    tokio::spawn(follow(server, channel, current.clone()));
    let mut rng = Rng::new(7, 0);
    for episode in 0.. {
        tokio::time::sleep(Duration::from_millis(500)).await;
        // One episode on board with whatever version is current.
        let (steps, version) = {
            let Ok(guard) = current.lock() else { return };
            let Some(board) = guard.as_ref() else {
                eprintln!("robot: no policy yet");
                continue;
            };
            let exp = &board.experiment;
            let world = World::new(exp.map(), exp.agents, exp.rewards, exp.reward);
            let sensor = exp.sensor_for_grid(world.map.width(), world.map.height(), exp.agents);
            let mut env = EnvState::new(&world);
            env.reset_random(&world, &mut rng);
            let (mut x, mut hidden, mut probs) = (vec![0.0; sensor.input_len()], vec![0.0; exp.hidden], [0.0; OUTPUTS]);
            let (mut actions, mut rewards) = (vec![0; exp.agents], vec![0.0; exp.agents]);
            while !env.done() && env.steps < exp.max_episode_steps {
                for (a, act) in actions.iter_mut().enumerate() {
                    sensor.observe(&env.values, &env.positions, a, env.last_move(a), &mut x);
                    board.net.forward(&x, &mut hidden, &mut probs);
                    *act = policy::sample(&probs, &mut rng);
                }
                env.step(&world, &actions, &mut rewards);
            }
            (env.steps, board.version)
        };
        println!(
            "episode {episode}: searched the map in {steps} steps with version {version} (first move order: {ACTIONS:?})"
        );
    }
}
