//! A robot-side client: fetches what a channel serves, refuses any version
//! whose signature does not verify against the trusted key, runs it on board
//! (the engine's own sensor and network, no server round trip per step),
//! keeps acting when the link drops, and switches as soon as the channel
//! serves another version (WatchPolicy: a promotion, a pin, an unpin).
//!
//! cargo run --release --example robot -- http://127.0.0.1:50051 CHANNEL [PUBLIC_KEY_HEX]
//!
//! The trusted key (64 hex digits, `sweep key list`) may also come from
//! SWEEP_TRUSTED_KEY (several separated by commas). SWEEP_TOKEN is the
//! robot's token (`sweep token create --role robot --channel CHANNEL`), sent
//! on every call; SWEEP_CA a PEM CA certificate for an `https://` server. Without one the robot
//! trusts the keys the server lists when it starts, which guards only
//! against changes after that moment.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use sweep::engine::env::{ACTIONS, EnvState, World};
use sweep::engine::policy::{self, OUTPUTS, Policy, Shape};
use sweep::engine::rng::Rng;
use sweep::engine::signing::{self, PolicyFields, VerifyingKey};
use sweep::engine::spec::Experiment;
use sweep::service::grpc::pb;
use sweep::service::grpc::pb::policy_service_client::PolicyServiceClient;

/// What the robot runs: the policy and how to build its observations.
struct OnBoard {
    version: u64,
    experiment: Experiment,
    net: Policy,
}

/// The signed fields of a policy as received.
fn fields(p: &pb::Policy) -> PolicyFields {
    PolicyFields {
        channel: p.channel.clone(),
        version: p.version,
        experiment_id: p.experiment_id.clone(),
        run: p.run,
        inputs: p.inputs,
        hidden: p.hidden,
        agents: p.agents,
        observe_others: p.observe_others.clone(),
        sensor_layers: p.sensor_layers.clone(),
        sensor_window: p.sensor_window,
        observe_last_move: p.observe_last_move,
        actions: p.actions.clone(),
        weights: p.weights.clone(),
        spec_json: p.spec_json.clone(),
        observe_nearest_targets: p.observe_nearest_targets,
        observe_teammate_distances: p.observe_teammate_distances,
        nearest_targets_relative: p.nearest_targets_proximity == sweep::engine::signing::PROXIMITY_RELATIVE,
    }
}

/// Builds what the robot runs, or says why the version is refused. Only
/// signed fields are used: the spec (for the sensor) is among them.
fn load(p: &pb::Policy, trusted: &[VerifyingKey]) -> Result<OnBoard, String> {
    signing::verify(&fields(p), &p.signature, &p.key_id, trusted).map_err(|e| e.to_string())?;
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

/// Adds the robot's token to every call.
#[derive(Clone)]
struct Token(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Token {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(t) = &self.0 {
            req.metadata_mut().insert("authorization", t.clone());
        }
        Ok(req)
    }
}

type Client = PolicyServiceClient<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Token>>;

/// A client for `server` with SWEEP_TOKEN and SWEEP_CA applied.
async fn connect(server: &str) -> Result<Client, Box<dyn std::error::Error + Send + Sync>> {
    let mut endpoint = tonic::transport::Endpoint::from_shared(server.to_string())?;
    if let Ok(ca) = std::env::var("SWEEP_CA") {
        let pem = std::fs::read(ca)?;
        let tls = tonic::transport::ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(pem));
        endpoint = endpoint.tls_config(tls)?;
    }
    let token = match std::env::var("SWEEP_TOKEN") {
        Ok(t) => Some(format!("Bearer {t}").parse()?),
        Err(_) => None,
    };
    Ok(PolicyServiceClient::with_interceptor(endpoint.connect().await?, Token(token)))
}

/// Keeps `current` up to date from the server; reconnects with backoff.
async fn follow(server: String, channel: String, trusted: Vec<VerifyingKey>, current: Arc<Mutex<Option<OnBoard>>>) {
    let mut backoff = Duration::from_millis(200);
    loop {
        let stream = async {
            let mut client = connect(&server).await?;
            let mut updates =
                client.watch_policy(pb::WatchPolicyRequest { channel: channel.clone() }).await?.into_inner();
            while let Some(p) = updates.message().await? {
                match load(&p, &trusted) {
                    Ok(board) => {
                        eprintln!("robot: now running {}@{} ({})", p.channel, p.version, &p.sha256[..12]);
                        if let Ok(mut slot) = current.lock() {
                            *slot = Some(board);
                        }
                    }
                    Err(e) => {
                        eprintln!("robot: refusing {}@{}: {e}; keeping the version on board", p.channel, p.version)
                    }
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

/// The public keys the server lists (trust on first use).
async fn server_keys(server: &str) -> Result<Vec<VerifyingKey>, Box<dyn std::error::Error + Send + Sync>> {
    let mut client = connect(server).await?;
    let keys = client.list_keys(pb::ListKeysRequest {}).await?.into_inner().keys;
    Ok(keys.iter().map(|k| signing::parse_public_key(&k.public_key)).collect::<Result<_, _>>()?)
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let mut args = std::env::args().skip(1);
    let server = args.next().unwrap_or_else(|| "http://127.0.0.1:50051".into());
    let channel = args.next().unwrap_or_else(|| "latest".into());
    let keys = args.next().or_else(|| std::env::var("SWEEP_TRUSTED_KEY").ok());
    let trusted = match keys {
        Some(text) => match text.split(',').map(signing::parse_public_key).collect::<Result<Vec<_>, _>>() {
            Ok(keys) => keys,
            Err(e) => {
                eprintln!("robot: trusted key: {e}");
                std::process::exit(2);
            }
        },
        None => match server_keys(&server).await {
            Ok(keys) => {
                eprintln!("robot: no trusted key given; trusting the {} key(s) the server lists now", keys.len());
                keys
            }
            Err(e) => {
                eprintln!("robot: no trusted key given and the server's keys cannot be read ({e})");
                std::process::exit(2);
            }
        },
    };
    let current = Arc::new(Mutex::new(None));
    tokio::spawn(follow(server, channel, trusted, current.clone()));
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
