//! Dashboard server time with a big database: 10 000 experiments for the
//! list page, and one experiment of 10 runs x 10 000 updates for the curve.
//!
//! `cargo bench --bench dashboard` (about a minute). Requests go over real
//! HTTP on loopback to the real server, so the times include the client.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use sweep::service::store::Store;
use sweep::service::{App, JobSettings, serve};

const EXPERIMENTS: i64 = 10_000;
const CURVE_RUNS: i64 = 10;
const CURVE_UPDATES: i64 = 10_000;

async fn seed(db: &str, app: &App) -> String {
    // One real submission of each kind; SQL clones them, so every row has
    // what the server itself writes (resolved spec, runs).
    let template = app
        .submit(
            &sweep::service::auth::Identity::open(),
            r#"{"name": "template", "map": "thesis-6x6", "agents": 2, "runs": 4}"#,
            None,
        )
        .await
        .expect("template")
        .0
        .id;
    let curve_id = app
        .submit(
            &sweep::service::auth::Identity::open(),
            r#"{"name": "long curve", "map": "thesis-6x6", "runs": 10, "optimizer": {"max_updates": 10000}}"#,
            None,
        )
        .await
        .expect("curve experiment")
        .0
        .id;
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{db}")).await.unwrap();
    let mut tx = pool.begin().await.unwrap();
    let summary = r#"{"mean_steps": 9.81, "std_steps": 4.2, "percent_of_single_agent": 64.9, "bad_runs": 0, "mean_policy_updates": 3000, "mean_steps_during_learning": 2.1e7, "mean_discounted_return": 3.2, "greedy_mean_steps": 9.5}"#;
    sqlx::query(
        "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < ?1) \
         INSERT INTO experiments (id, seq, name, spec_json, policy_channel, priority, state, runs_total, updates_max, summary_json, created_at, updated_at) \
         SELECT printf('exp_bench%011d', i), 1000 + i, 'bench ' || i, spec_json, policy_channel, priority, \
                CASE i % 5 WHEN 0 THEN 'running' WHEN 1 THEN 'queued' WHEN 4 THEN 'failed' ELSE 'succeeded' END, \
                runs_total, updates_max, CASE WHEN i % 5 IN (2, 3) THEN ?2 END, created_at, updated_at \
         FROM experiments, n WHERE id = ?3",
    )
    .bind(EXPERIMENTS - 2)
    .bind(summary)
    .bind(&template)
    .execute(&mut *tx)
    .await
    .unwrap();
    sqlx::query(
        "INSERT INTO runs (experiment_id, run_index, priority, seq, state, updates_done) \
         SELECT e.id, r.run_index, 0, e.seq, e.state, 100 FROM experiments e, runs r \
         WHERE e.id LIKE 'exp_bench%' AND r.experiment_id = ?",
    )
    .bind(&template)
    .execute(&mut *tx)
    .await
    .unwrap();
    sqlx::query(
        "WITH RECURSIVE u(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM u WHERE i < ?1), \
                       r(j) AS (SELECT 0 UNION ALL SELECT j + 1 FROM r WHERE j < ?2 - 1) \
         INSERT INTO curve_points (experiment_id, run_index, update_index, mean_steps, mean_reward, gradient_norm_sq, steps_during_learning, step_size) \
         SELECT ?3, j, i, 15.1 + 200.0 / (1 + i / 50.0) + ((i * 7919 + j * 104729) % 97) / 10.0, 0.1, 1e-3, i * 2000, 0.01 FROM u, r",
    )
    .bind(CURVE_UPDATES)
    .bind(CURVE_RUNS)
    .bind(&curve_id)
    .execute(&mut *tx)
    .await
    .unwrap();
    tx.commit().await.unwrap();
    sqlx::query("ANALYZE").execute(&pool).await.unwrap();
    curve_id
}

/// Median and 95th percentile of `n` sequential GETs, after two warm-ups.
async fn time_get(client: &reqwest::Client, url: &str, n: usize) -> (Duration, Duration, usize) {
    let mut times = Vec::with_capacity(n);
    let mut bytes = 0;
    for k in 0..n + 2 {
        let start = Instant::now();
        let r = client.get(url).send().await.unwrap();
        assert!(r.status().is_success(), "{url}: {}", r.status());
        bytes = r.bytes().await.unwrap().len();
        if k >= 2 {
            times.push(start.elapsed());
        }
    }
    times.sort();
    (times[n / 2], times[n * 95 / 100], bytes)
}

fn main() {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    runtime.block_on(async {
        let dir = std::env::temp_dir().join(format!("sweep-bench-dashboard-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("sweep.db");
        let db = db.to_str().unwrap();
        let store = Store::open(db).await.unwrap();
        // No workers: nothing trains, the database stays as seeded.
        let settings = JobSettings {
            workers: 0,
            lease: Duration::from_secs(30),
            checkpoint_every: 100,
            checkpoints_kept: 3,
            max_attempts: 3,
            ..JobSettings::default()
        };
        let app = App::new(store, settings);
        let seeding = Instant::now();
        let curve_id = seed(db, &app).await;
        println!(
            "seeded {EXPERIMENTS} experiments and {CURVE_RUNS} x {CURVE_UPDATES} curve points in {:.1} s",
            seeding.elapsed().as_secs_f64()
        );
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", http.local_addr().unwrap());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve(
            app,
            http,
            grpc,
            async move {
                let _ = stopped.await;
            },
            Duration::from_secs(5),
        ));
        let client = reqwest::Client::new();
        // A page token from the middle of the list: keyset paging must not slow down.
        let middle = format!("{}", 1000 + EXPERIMENTS / 2);
        for (label, path) in [
            ("list, first page", "/".to_string()),
            ("list, state=succeeded", "/?state=succeeded".to_string()),
            ("list, page in the middle", format!("/?page_token={middle}")),
            ("REST list, 50", "/v1/experiments?page_size=50".to_string()),
            ("experiment page, 10 x 10 000-update curve", format!("/experiments/{curve_id}")),
            ("curve fragment", format!("/experiments/{curve_id}/curve")),
        ] {
            let (median, p95, bytes) = time_get(&client, &format!("{base}{path}"), 40).await;
            println!(
                "{label:45} median {:7.2} ms  p95 {:7.2} ms  {:7} bytes",
                median.as_secs_f64() * 1e3,
                p95.as_secs_f64() * 1e3,
                bytes
            );
        }
        let page = client.get(format!("{base}/experiments/{curve_id}")).send().await.unwrap().text().await.unwrap();
        let points = page
            .split("data-points=\"")
            .nth(1)
            .and_then(|s| s.split('"').next())
            .and_then(|s| s.parse::<usize>().ok())
            .unwrap_or(0);
        println!("curve: {} stored points rendered from {points} downsampled points", CURVE_RUNS * CURVE_UPDATES);
        let _ = stop.send(());
        let _ = server.await;
        let _ = std::fs::remove_dir_all(&dir);
    });
}
