//! Room left for the store, checked before new work is admitted. A full
//! disk fails every write, the results of work already accepted included,
//! so new work is refused first, while there is still room to finish.

use std::path::Path;

use super::{Backend, Idempotency, Store, internal};
use crate::service::error::{Result, ServiceError};

/// How long a refusal for want of room asks the client to wait.
const FULL_STORE_RETRY_AFTER: u64 = 60;

/// Bounds on the room the store may take (0: not checked).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SpaceLimits {
    /// The database's size beyond which new work is refused.
    pub max_store_bytes: u64,
    /// Free space of the SQLite file's file system below which new work is
    /// refused (PostgreSQL's disk is its server's to watch).
    pub min_free_disk_bytes: u64,
}

impl Default for SpaceLimits {
    fn default() -> Self {
        SpaceLimits { max_store_bytes: 0, min_free_disk_bytes: 512 << 20 }
    }
}

impl Store {
    /// The database's size in bytes: SQLite's pages in use, or PostgreSQL's
    /// `pg_database_size`.
    pub async fn size_bytes(&self) -> Result<u64> {
        let sql = match self.backend {
            Backend::Sqlite => {
                "SELECT (p.page_count - f.freelist_count) * s.page_size \
                 FROM pragma_page_count() p, pragma_freelist_count() f, pragma_page_size() s"
            }
            Backend::Postgres => "SELECT pg_database_size(current_database())",
        };
        let bytes: i64 = sqlx::query_scalar(sql).fetch_one(&self.reader).await.map_err(internal)?;
        Ok(bytes.max(0) as u64)
    }

    /// The submission `table` (`experiments` or `sweeps`) holds for the
    /// idempotency key, read as a submission reads it (a key reused for a
    /// different request is refused).
    pub async fn earlier_submission(&self, table: &'static str, key: Idempotency<'_>) -> Result<Option<String>> {
        let mut c = self.reader.acquire().await.map_err(internal)?;
        super::submission::earlier_submission(&mut c, table, key).await
    }

    /// Refuses (429 / `RESOURCE_EXHAUSTED`, naming the flag) when the
    /// store is past `limits`.
    pub async fn check_space(&self, limits: SpaceLimits) -> Result<()> {
        let mib = |b: u64| b >> 20;
        if limits.max_store_bytes > 0 {
            let size = self.size_bytes().await?;
            if size > limits.max_store_bytes {
                return Err(ServiceError::ResourceExhausted {
                    message: format!(
                        "the database holds {} MiB, more than the {} MiB allowed (--max-store-mib); \
                         no new work is accepted until it has room",
                        mib(size),
                        mib(limits.max_store_bytes)
                    ),
                    retry_after_seconds: FULL_STORE_RETRY_AFTER,
                });
            }
        }
        if limits.min_free_disk_bytes > 0 && self.backend == Backend::Sqlite {
            let file: String = sqlx::query_scalar("SELECT file FROM pragma_database_list WHERE name = 'main'")
                .fetch_one(&self.reader)
                .await
                .map_err(internal)?;
            // An in-memory database has no file.
            let Some(folder) = Path::new(&file).parent().filter(|_| !file.is_empty()) else { return Ok(()) };
            let free = free_bytes(folder)?;
            if free < limits.min_free_disk_bytes {
                return Err(ServiceError::ResourceExhausted {
                    message: format!(
                        "the disk holding the database has {} MiB free, less than the {} MiB kept for work \
                         already accepted (--min-free-disk-mib); no new work is accepted until it has room",
                        mib(free),
                        mib(limits.min_free_disk_bytes)
                    ),
                    retry_after_seconds: FULL_STORE_RETRY_AFTER,
                });
            }
        }
        Ok(())
    }
}

/// Bytes an unprivileged process may still write on `folder`'s file system.
fn free_bytes(folder: &Path) -> Result<u64> {
    let stat =
        rustix::fs::statvfs(folder).map_err(|e| internal(anyhow::anyhow!("statvfs {}: {e}", folder.display())))?;
    Ok(stat.f_bavail.saturating_mul(stat.f_frsize))
}
