//! A real PostgreSQL for the tests, never a mock.
//!
//! `./scripts/test` starts one server for the whole run and names it in
//! `SWEEP_TEST_POSTGRES` (a URL without a database). Without it, the first
//! test of a process that needs one starts its own: `initdb` into a
//! temporary folder, `postgres` on a free loopback port, stopped when the
//! test process ends. Either way each test gets a database of its own.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use sqlx::Connection;

/// The server's URL without a database, e.g. `postgres://sweep@127.0.0.1:5433`.
pub fn server_url() -> &'static str {
    static URL: OnceLock<String> = OnceLock::new();
    URL.get_or_init(|| match std::env::var("SWEEP_TEST_POSTGRES") {
        Ok(url) if !url.is_empty() => url.trim_end_matches('/').to_string(),
        _ => start_own_server(),
    })
}

/// A new, empty database on the test server; returns its URL.
pub async fn fresh_database(tag: &str) -> String {
    let name = format!(
        "t_{}_{}_{}",
        tag.replace(|c: char| !c.is_ascii_alphanumeric(), "_"),
        std::process::id(),
        sweep::service::clock::now_ms() % 1_000_000_000
    );
    // A server that has just opened its port may still be starting up.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut admin = loop {
        match sqlx::PgConnection::connect(&format!("{}/postgres", server_url())).await {
            Ok(c) => break c,
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("connect to the test PostgreSQL at {}: {e}", server_url()),
        }
    };
    sqlx::query(&format!("CREATE DATABASE \"{name}\"")).execute(&mut admin).await.expect("CREATE DATABASE");
    format!("{}/{name}", server_url())
}

pub fn pg_bin(tool: &str) -> PathBuf {
    if let Ok(dir) = std::env::var("SWEEP_PG_BIN") {
        return Path::new(&dir).join(tool);
    }
    let mut versions: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path().join("bin").join(tool)).filter(|p| p.exists()).collect())
        .unwrap_or_default();
    versions.sort();
    versions.pop().unwrap_or_else(|| PathBuf::from(tool))
}

/// PostgreSQL refuses to run as root: as root, run it as the `postgres`
/// user the Debian package creates.
pub fn as_server_user(cmd: &mut Command) -> Option<(u32, u32)> {
    let is_root = Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.starts_with(b"0\n"));
    if !is_root {
        return None;
    }
    let field = |flag: &str| -> u32 {
        let out = Command::new("id").args([flag, "postgres"]).output().expect("id postgres (is postgresql installed?)");
        String::from_utf8_lossy(&out.stdout).trim().parse().expect("numeric id of the postgres user")
    };
    let (uid, gid) = (field("-u"), field("-g"));
    std::os::unix::process::CommandExt::uid(cmd, uid);
    std::os::unix::process::CommandExt::gid(cmd, gid);
    Some((uid, gid))
}

fn start_own_server() -> String {
    start_server(|_| Vec::new(), "")
}

/// A server of its own that takes only TLS connections, with `cert` and
/// `key` (PEM) as its certificate; returns its URL (no database, no TLS
/// options: the caller adds them).
pub fn start_tls_only_server(cert: &str, key: &str) -> String {
    let (cert, key) = (cert.to_string(), key.to_string());
    start_server(
        move |data| {
            std::fs::write(data.join("server.crt"), &cert).expect("write server.crt");
            std::fs::write(data.join("server.key"), &key).expect("write server.key");
            std::fs::write(data.join("pg_hba.conf"), "local all all trust\nhostssl all all 127.0.0.1/32 trust\n")
                .expect("write pg_hba.conf");
            vec![data.join("server.crt"), data.join("server.key"), data.join("pg_hba.conf")]
        },
        "-c ssl=on",
    )
}

/// A fresh folder under the temporary directory, owned by the server's
/// user.
pub fn server_folder(prefix: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("{prefix}-{}-{}", std::process::id(), sweep::service::clock::now_ms()));
    std::fs::create_dir_all(&dir).expect("create the PostgreSQL folder");
    let mut probe = Command::new("true");
    if let Some((uid, gid)) = as_server_user(&mut probe) {
        let status = Command::new("chown").arg(format!("{uid}:{gid}")).arg(&dir).status().expect("chown");
        assert!(status.success(), "chown of the PostgreSQL folder failed");
    }
    dir
}

/// A new cluster in `data`, user `sweep`, trusted.
pub fn initdb(data: &Path) {
    let mut initdb = Command::new(pg_bin("initdb"));
    initdb.args(["-A", "trust", "-U", "sweep", "-E", "UTF8", "--no-sync", "-D"]).arg(data);
    as_server_user(&mut initdb);
    let out = initdb.output().expect("run initdb (install Debian's postgresql, or run ./scripts/test)");
    assert!(out.status.success(), "initdb failed: {}", String::from_utf8_lossy(&out.stderr));
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port").port()
}

/// initdb, then `configure(data folder)` (returning files it wrote, which
/// are handed to the server's user), then the server on a free port.
fn start_server(configure: impl FnOnce(&Path) -> Vec<PathBuf>, options: &str) -> String {
    let dir = server_folder("sweep-test-pg");
    let data = dir.join("data");
    initdb(&data);
    let written = configure(&data);
    let mut probe = Command::new("true");
    if let Some((uid, gid)) = as_server_user(&mut probe) {
        for file in &written {
            let status = Command::new("chown").arg(format!("{uid}:{gid}")).arg(file).status().expect("chown");
            assert!(status.success());
        }
    }
    for file in &written {
        // The server refuses a key others can read.
        let _ = Command::new("chmod").arg("600").arg(file).status();
    }
    let port = free_port();
    // The shell stays beside the server and stops it (and removes its
    // folder) once this test process is gone, so nothing outlives the tests.
    let script = format!(
        "{postgres} -D {data} -p {port} -k {dir} -c listen_addresses=127.0.0.1 -c max_connections=200 {options} \
         -c fsync=off -c synchronous_commit=off >{dir}/log 2>&1 & pg=$!; \
         while [ -d /proc/{parent} ] && kill -0 $pg 2>/dev/null; do sleep 1; done; kill -INT $pg 2>/dev/null; \
         wait $pg; rm -rf {dir}",
        postgres = pg_bin("postgres").display(),
        data = data.display(),
        dir = dir.display(),
        parent = std::process::id(),
    );
    let mut server = Command::new("sh");
    server.args(["-c", &script]).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null());
    as_server_user(&mut server);
    let mut child = server.spawn().expect("start postgres");
    std::thread::spawn(move || child.wait());
    let url = format!("postgres://sweep@127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "postgres did not start; see {}/log", dir.display());
        std::thread::sleep(Duration::from_millis(100));
    }
    url
}
