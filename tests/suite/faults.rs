//! Storage faults against the real binary: the database on a small tmpfs
//! that fills up, or that is remounted read-only, while a job trains and
//! clients submit. Every acknowledged submission must exist after recovery
//! and after a restart, no id is given twice, readiness goes down and comes
//! back by itself, and nothing is reported succeeded that is not committed.
//!
//! Mounting needs root (CI runs the suite as root); elsewhere these tests
//! print why they skip.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::child::{Server, get, post, request, start, wait_for};
use serde_json::Value;

/// A small filesystem mounted for one test, unmounted on drop: a tmpfs, or
/// ext4 on a loop device with `errors=remount-ro` (an image file).
struct Mount {
    dir: PathBuf,
    image: Option<PathBuf>,
}

fn run(cmd: &str, args: &[&str]) -> Result<(), String> {
    let out = Command::new(cmd).args(args).output().map_err(|e| format!("{cmd}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("{cmd} {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

impl Mount {
    fn tmpfs(tag: &str, mib: usize) -> Result<Mount, String> {
        let dir = Mount::point(tag)?;
        run("mount", &["-t", "tmpfs", "-o", &format!("size={mib}m"), "tmpfs", dir.to_str().unwrap()])?;
        Ok(Mount { dir, image: None })
    }

    fn ext4(tag: &str, mib: usize) -> Result<Mount, String> {
        let dir = Mount::point(tag)?;
        let image = dir.with_extension("img");
        std::fs::File::create(&image).and_then(|f| f.set_len((mib as u64) << 20)).map_err(|e| e.to_string())?;
        run("mkfs.ext4", &["-q", "-F", image.to_str().unwrap()])?;
        let mount = Mount { dir, image: Some(image) };
        mount.mount_image()?;
        if !std::path::Path::new(&mount.error_trigger()).exists() {
            return Err("this kernel has no ext4 trigger_fs_error".into());
        }
        Ok(mount)
    }

    fn point(tag: &str) -> Result<PathBuf, String> {
        if !Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.starts_with(b"0\n")) {
            return Err("not root: cannot mount a filesystem".into());
        }
        Ok(common::temp_db(tag).parent().unwrap().to_path_buf())
    }

    fn mount_image(&self) -> Result<(), String> {
        let image = self.image.as_ref().ok_or("not an image")?;
        run("mount", &["-o", "loop,errors=remount-ro", image.to_str().unwrap(), self.dir.to_str().unwrap()])
    }

    /// What the kernel does on an ext4 error with errors=remount-ro: the
    /// filesystem turns read-only at once, open files or not.
    fn trigger_ext4_error(&self) {
        std::fs::write(self.error_trigger(), "sweep fault test").unwrap();
    }

    fn error_trigger(&self) -> String {
        let out = Command::new("findmnt").args(["-n", "-o", "SOURCE"]).arg(&self.dir).output();
        let source = out.map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string()).unwrap_or_default();
        let device = source.rsplit('/').next().unwrap_or_default().to_string();
        format!("/sys/fs/ext4/{device}/trigger_fs_error")
    }

    /// An operator's repair: unmount, fsck, mount again.
    fn repair(&self) {
        run("umount", &[self.dir.to_str().unwrap()]).unwrap();
        let image = self.image.as_ref().unwrap();
        // e2fsck exits 1 when it fixed something: not an error here.
        let _ = Command::new("e2fsck").args(["-fy", image.to_str().unwrap()]).output();
        self.mount_image().unwrap();
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.dir).output();
        if let Some(image) = &self.image {
            let _ = std::fs::remove_file(image);
        }
    }
}

/// Writes a file until the filesystem is full.
fn fill(dir: &Path) -> PathBuf {
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let chunk = vec![0u8; 64 << 10];
    while f.write_all(&chunk).is_ok() {}
    let _ = f.sync_all();
    path
}

#[derive(Clone, Copy, Debug)]
enum Fault {
    DiskFull,
    ReadOnly,
}

const LONG: &str = r#"{"map": "thesis-6x6", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 8000, "gradient_tolerance": 0}}"#;
const SMALL: &str = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 10, "optimizer": {"max_updates": 5}}"#;

fn ready(server: &Server) -> u16 {
    request("GET", &format!("{}/readyz", server.http), None, &[]).0
}

fn storage_fault(fault: Fault) {
    let tag = format!("{fault:?}").to_lowercase();
    let mount = match fault {
        Fault::DiskFull => Mount::tmpfs(&tag, 24),
        Fault::ReadOnly => Mount::ext4(&tag, 32),
    };
    let mount = match mount {
        Ok(m) => m,
        Err(why) => {
            eprintln!("SKIPPED storage fault test {fault:?}: {why}");
            return;
        }
    };
    let db = mount.dir.join("sweep.db");
    let db = db.to_str().unwrap();
    // No free-space floor: on this small disk it would refuse the first
    // submission; here the disk fills to the last byte, the case the floor
    // is there to keep away, and writes must still fail honestly.
    let no_floor = ["--min-free-disk-mib", "0"];
    let server = start(db, &no_floor);
    let submit = |server: &Server, n: usize| {
        request(
            "POST",
            &format!("{}/v1/experiments", server.http),
            Some(SMALL),
            &[("idempotency-key", &format!("k{n}"))],
        )
    };
    let long = post(&format!("{}/v1/experiments", server.http), LONG)["id"].as_str().unwrap().to_string();
    wait_for(&server, &long, "a checkpoint", |e| e["checkpoints"].as_u64().unwrap_or(0) >= 1);

    let mut acknowledged: Vec<String> = Vec::new();
    let mut refused = 0;
    let mut reported_succeeded = HashSet::new();
    let mut n = 0;
    let note = |e: &Value, set: &mut HashSet<String>| {
        if e["state"] == "succeeded" {
            set.insert(e["id"].as_str().unwrap().to_string());
        }
    };

    // The fault, while the job trains and clients keep submitting.
    assert_eq!(get(&format!("{}/v1/experiments/{long}", server.http))["state"], "running");
    let filler = match fault {
        Fault::DiskFull => Some(fill(&mount.dir)),
        Fault::ReadOnly => {
            mount.trigger_ext4_error();
            None
        }
    };
    let mut saw_unready = false;
    let deadline = Instant::now() + Duration::from_secs(30);
    while (refused < 5 || !saw_unready) && Instant::now() < deadline {
        n += 1;
        let (status, body) = submit(&server, n);
        match status {
            201 => acknowledged.push(body["id"].as_str().unwrap().to_string()),
            503 => {
                refused += 1;
                assert_eq!(body["error"]["code"], "unavailable", "{body}");
            }
            other => panic!("submission answered {other} during {fault:?}: {body}"),
        }
        saw_unready |= ready(&server) == 503;
        note(&get(&format!("{}/v1/experiments/{long}", server.http)), &mut reported_succeeded);
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!(
        "{fault:?}: {} submissions acknowledged, {refused} refused (503) while the fault lasted",
        acknowledged.len()
    );
    assert!(refused >= 5, "the fault never refused a write ({} acknowledged)", acknowledged.len());
    assert!(saw_unready, "/readyz stayed 200 while writes failed");

    // The fault goes away. Space returning heals without a restart; an ext4
    // error needs the operator's unmount and fsck, so the server restarts.
    let server = match filler {
        Some(path) => {
            std::fs::remove_file(path).unwrap();
            server
        }
        None => {
            server.kill();
            mount.repair();
            start(db, &no_floor)
        }
    };
    let healed = Instant::now();
    while ready(&server) != 200 {
        assert!(healed.elapsed() < Duration::from_secs(15), "/readyz did not recover");
        std::thread::sleep(Duration::from_millis(100));
    }
    for _ in 0..5 {
        n += 1;
        let (status, body) = submit(&server, n);
        assert_eq!(status, 201, "{body}");
        acknowledged.push(body["id"].as_str().unwrap().to_string());
    }
    // A retried submission (same key) is the same experiment, not a new one.
    let (status, again) = submit(&server, n);
    assert_eq!(status, 200, "{again}");
    assert_eq!(again["id"].as_str(), acknowledged.last().map(String::as_str));

    // The job that trained through the fault finishes and publishes.
    let done = wait_for(&server, &long, "the long job", |e| e["state"] != "running" && e["state"] != "queued");
    assert_eq!(done["state"], "succeeded", "{done}");
    note(&done, &mut reported_succeeded);
    server.kill();

    // After a restart: everything acknowledged is there, once.
    let server = start(db, &no_floor);
    let unique: HashSet<&String> = acknowledged.iter().collect();
    assert_eq!(unique.len(), acknowledged.len(), "an id was given twice");
    for id in &acknowledged {
        let (status, e) = request("GET", &format!("{}/v1/experiments/{id}", server.http), None, &[]);
        assert_eq!(status, 200, "acknowledged {id} lost after {fault:?}: {e}");
    }
    for id in &reported_succeeded {
        assert_eq!(get(&format!("{}/v1/experiments/{id}", server.http))["state"], "succeeded", "{id}");
    }
    let policy = request("GET", &format!("{}/v1/policies/{long}", server.http), None, &[]);
    assert_eq!(policy.0, 200, "{}", policy.1);
    server.kill();
}

#[test]
fn disk_full_refuses_writes_honestly_and_recovers_without_restart() {
    storage_fault(Fault::DiskFull);
}

#[test]
fn read_only_remount_refuses_writes_honestly_and_recovers_without_restart() {
    storage_fault(Fault::ReadOnly);
}

/// With a free-space floor, a disk filling up refuses new work (429 naming
/// the flag) while writes still succeed, so the job already accepted trains
/// on, checkpoints and finishes; space coming back admits work again.
#[test]
fn a_filling_disk_refuses_new_work_before_it_fails_accepted_work() {
    let mount = match Mount::tmpfs("floor", 48) {
        Ok(m) => m,
        Err(why) => {
            eprintln!("SKIPPED free-space floor test: {why}");
            return;
        }
    };
    let db = mount.dir.join("sweep.db");
    let server = start(db.to_str().unwrap(), &["--min-free-disk-mib", "16"]);
    let url = format!("{}/v1/experiments", server.http);
    let long = post(&url, LONG)["id"].as_str().unwrap().to_string();
    wait_for(&server, &long, "a checkpoint", |e| e["checkpoints"].as_u64().unwrap_or(0) >= 1);
    // Leave about 8 MiB free: under the floor, far from full.
    let filler = mount.dir.join("filler");
    let free = rustix::fs::statvfs(&mount.dir).map(|s| s.f_bavail * s.f_frsize).unwrap();
    std::fs::write(&filler, vec![0u8; (free - (8 << 20)) as usize]).unwrap();
    // A check that passed is trusted for a second.
    std::thread::sleep(Duration::from_millis(1100));
    let (status, body) = request("POST", &url, Some(SMALL), &[]);
    assert_eq!(status, 429, "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("--min-free-disk-mib"), "{body}");
    assert_eq!(ready(&server), 200, "writes still work");
    let done = wait_for(&server, &long, "the long job", |e| e["state"] != "running" && e["state"] != "queued");
    assert_eq!(done["state"], "succeeded", "{done}");
    std::fs::remove_file(&filler).unwrap();
    std::thread::sleep(Duration::from_millis(1100));
    let (status, body) = request("POST", &url, Some(SMALL), &[]);
    assert_eq!(status, 201, "{body}");
    server.kill();
}
