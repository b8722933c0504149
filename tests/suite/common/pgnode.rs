//! PostgreSQL servers a test controls one by one: a primary and its
//! streaming standby, each of which the test can SIGKILL, restart on the
//! same port, or lose with its whole folder (a failed disk).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sqlx::Connection;

use super::postgres::{as_server_user, pg_bin};

pub struct PgNode {
    /// Holds the data folder, the socket and the log.
    pub dir: PathBuf,
    pub port: u16,
    options: Vec<String>,
    /// The process group of the server and the shell watching it.
    group: Option<u32>,
}

fn run_as_server_user(mut cmd: Command, what: &str) {
    as_server_user(&mut cmd);
    let out =
        cmd.output().unwrap_or_else(|e| panic!("{what}: {e} (install Debian's postgresql, or run ./scripts/test)"));
    assert!(out.status.success(), "{what} failed: {}", String::from_utf8_lossy(&out.stderr));
}

fn own_folder(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "sweep-pgnode-{tag}-{}-{}",
        std::process::id(),
        sweep::service::clock::now_ms()
    ));
    std::fs::create_dir_all(&dir).expect("create the PostgreSQL folder");
    let mut probe = Command::new("true");
    if let Some((uid, gid)) = as_server_user(&mut probe) {
        let status = Command::new("chown").arg(format!("{uid}:{gid}")).arg(&dir).status().expect("chown");
        assert!(status.success(), "chown of the PostgreSQL folder failed");
    }
    dir
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port").port()
}

impl PgNode {
    /// A new primary (initdb, then started) with `options` (`name=value`).
    pub fn primary(tag: &str, options: &[&str]) -> PgNode {
        let dir = own_folder(tag);
        let mut initdb = Command::new(pg_bin("initdb"));
        initdb.args(["-A", "trust", "-U", "sweep", "-E", "UTF8", "--no-sync", "-D"]).arg(dir.join("data"));
        run_as_server_user(initdb, "initdb");
        PgNode::started(dir, options)
    }

    /// A streaming standby of `primary` (pg_basebackup), started.
    pub fn standby_of(primary: &PgNode, tag: &str, options: &[&str]) -> PgNode {
        let dir = own_folder(tag);
        let mut backup = Command::new(pg_bin("pg_basebackup"));
        backup
            .args(["-h", "127.0.0.1", "-p", &primary.port.to_string(), "-U", "sweep"])
            .args(["-X", "stream", "-R", "--no-sync", "-D"])
            .arg(dir.join("data"));
        run_as_server_user(backup, "pg_basebackup");
        PgNode::started(dir, options)
    }

    fn started(dir: PathBuf, options: &[&str]) -> PgNode {
        let mut node =
            PgNode { dir, port: free_port(), options: options.iter().map(|o| o.to_string()).collect(), group: None };
        node.start();
        node
    }

    /// Starts the server on its folder and port; returns once it answers.
    pub fn start(&mut self) {
        assert!(self.group.is_none(), "already running");
        let options: String = self.options.iter().map(|o| format!(" -c {o}")).collect();
        // The shell stays beside the server and stops it once this test
        // process is gone, so nothing outlives the tests.
        let script = format!(
            "{postgres} -D {dir}/data -p {port} -k {dir} -c listen_addresses=127.0.0.1 -c fsync=off{options} \
             >>{dir}/log 2>&1 & pg=$!; \
             while [ -d /proc/{parent} ] && kill -0 $pg 2>/dev/null; do sleep 1; done; kill -INT $pg 2>/dev/null; wait $pg",
            postgres = pg_bin("postgres").display(),
            dir = self.dir.display(),
            port = self.port,
            parent = std::process::id(),
        );
        let mut server = Command::new("sh");
        server.args(["-c", &script]).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null());
        std::os::unix::process::CommandExt::process_group(&mut server, 0);
        as_server_user(&mut server);
        let mut child = server.spawn().expect("start postgres");
        self.group = Some(child.id());
        std::thread::spawn(move || child.wait());
        let deadline = Instant::now() + Duration::from_secs(30);
        while !self.answers() {
            assert!(Instant::now() < deadline, "postgres did not start; see {}/log", self.dir.display());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn answers(&self) -> bool {
        let url = self.url("postgres");
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("a runtime")
            .block_on(async { sqlx::PgConnection::connect(&url).await.is_ok() })
    }

    /// SIGKILL to the server and every backend: no shutdown path runs.
    pub fn kill(&mut self) {
        if let Some(group) = self.group.take() {
            let _ = Command::new("kill").args(["-KILL", "--", &format!("-{group}")]).status();
            // The backends notice the postmaster's death within moments; the
            // port is free once they are gone.
            let deadline = Instant::now() + Duration::from_secs(10);
            while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_ok() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }

    /// The server killed and its folder gone: what a failed disk leaves.
    pub fn lose_disk(&mut self) {
        self.kill();
        std::fs::remove_dir_all(&self.dir).expect("remove the server's folder");
    }

    /// A standby made primary (waits until it takes writes).
    pub fn promote(&self) {
        let mut promote = Command::new(pg_bin("pg_ctl"));
        promote.args(["promote", "-w", "-D"]).arg(self.dir.join("data"));
        run_as_server_user(promote, "pg_ctl promote");
    }

    /// The URL of `database` on this server.
    pub fn url(&self, database: &str) -> String {
        format!("postgres://sweep@127.0.0.1:{}/{database}", self.port)
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(Path::new(&self.dir).join("log")).unwrap_or_default()
    }
}

impl Drop for PgNode {
    fn drop(&mut self) {
        self.kill();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
