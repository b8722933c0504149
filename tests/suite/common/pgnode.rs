//! PostgreSQL servers a test controls one by one: a primary and its
//! streaming standby, each of which the test can SIGKILL, restart on the
//! same port, or lose with its whole folder (a failed disk).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sqlx::Connection;

use super::postgres::{as_server_user, free_port, initdb, pg_bin, server_folder};

pub struct PgNode {
    /// Holds the data folder, the socket and the log.
    pub dir: PathBuf,
    pub port: u16,
    options: Vec<String>,
    /// The postmaster, leader of its process group.
    server: Option<std::process::Child>,
}

fn run_as_server_user(mut cmd: Command, what: &str) {
    as_server_user(&mut cmd);
    let out =
        cmd.output().unwrap_or_else(|e| panic!("{what}: {e} (install Debian's postgresql, or run ./scripts/test)"));
    assert!(out.status.success(), "{what} failed: {}", String::from_utf8_lossy(&out.stderr));
}

impl PgNode {
    /// A new primary (initdb, then started) with `options` (`name=value`).
    pub fn primary(tag: &str, options: &[&str]) -> PgNode {
        let dir = server_folder(&format!("sweep-pgnode-{tag}"));
        initdb(&dir.join("data"));
        PgNode::started(dir, options)
    }

    /// A streaming standby of `primary` (pg_basebackup, through a
    /// replication slot named `standby1`: one standby per primary), started.
    pub fn standby_of(primary: &PgNode, tag: &str, options: &[&str]) -> PgNode {
        let dir = server_folder(&format!("sweep-pgnode-{tag}"));
        let mut backup = Command::new(pg_bin("pg_basebackup"));
        backup
            .args(["-h", "127.0.0.1", "-p", &primary.port.to_string(), "-U", "sweep"])
            // A slot on the primary keeps the WAL the standby still needs
            // while it is away.
            .args(["-X", "stream", "-R", "-C", "-S", "standby1", "--no-sync", "-D"])
            .arg(dir.join("data"));
        run_as_server_user(backup, "pg_basebackup");
        PgNode::started(dir, options)
    }

    fn started(dir: PathBuf, options: &[&str]) -> PgNode {
        let mut node =
            PgNode { dir, port: free_port(), options: options.iter().map(|o| o.to_string()).collect(), server: None };
        node.start();
        node
    }

    /// Starts the server on its folder and port; returns once it answers.
    pub fn start(&mut self) {
        assert!(self.server.is_none(), "already running");
        let log = std::fs::OpenOptions::new().create(true).append(true).open(self.dir.join("log")).expect("the log");
        let mut postgres = Command::new(pg_bin("postgres"));
        postgres.arg("-D").arg(self.dir.join("data")).args(["-p", &self.port.to_string(), "-k"]).arg(&self.dir);
        postgres.args(["-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"]);
        for option in &self.options {
            postgres.args(["-c", option]);
        }
        postgres.stdin(Stdio::null()).stdout(log.try_clone().expect("the log")).stderr(log);
        // Its own process group, so that a kill reaches every backend too;
        // and this process its parent, which reaps it (the container's
        // init may not, and a dead postmaster left a zombie would hold its
        // lock file against a restart).
        std::os::unix::process::CommandExt::process_group(&mut postgres, 0);
        as_server_user(&mut postgres);
        let server = postgres.spawn().expect("start postgres");
        // A watcher stops the server once this test process is gone, so
        // nothing outlives the tests.
        let watcher = format!(
            "while [ -d /proc/{parent} ]; do sleep 1; kill -0 {pid} 2>/dev/null || exit 0; done; kill -INT {pid}",
            parent = std::process::id(),
            pid = server.id(),
        );
        let _ = Command::new("sh")
            .args(["-c", &watcher])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn();
        self.server = Some(server);
        let deadline = Instant::now() + Duration::from_secs(30);
        while !self.answers() {
            assert!(Instant::now() < deadline, "postgres did not start; its log:\n{}", self.log());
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
        if let Some(mut server) = self.server.take() {
            let _ = Command::new("kill").args(["-KILL", "--", &format!("-{}", server.id())]).status();
            let _ = server.wait();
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
